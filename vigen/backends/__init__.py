"""Code generators: each turns a derived :class:`vigen.scheme.Scheme` into source text."""
