"""The CasADi backend: the whole formation as ``casadi.Function`` objects."""
