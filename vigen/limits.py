"""Ceilings on the size of what vigen accepts, checked before any heavy work.

A spec is untrusted input: a 10^9-agent graph, a billion-laughs YAML file or an
expression nested a thousand levels deep must fail fast with a clear message
(exit status 2) instead of exhausting memory or the symbolic engine.

Every ceiling has a default (:data:`DEFAULT_LIMITS`) and can be overridden from the
environment with :func:`limits_from_env`:

=================  ======================  =======  ====================================
field              environment variable    default  what it bounds
=================  ======================  =======  ====================================
agents             VIGEN_MAX_AGENTS        200000   number of agents s
edges              VIGEN_MAX_EDGES         2000000  number of graph edges
dimension          VIGEN_MAX_DIMENSION     6        dimension n of each agent's space
steps              VIGEN_MAX_STEPS         10**8    simulated steps (horizon / step)
expression_length  VIGEN_MAX_EXPR_LENGTH   2000     characters in one expr
expression_depth   VIGEN_MAX_EXPR_DEPTH    50       nesting depth of one expression
exponent           VIGEN_MAX_EXPONENT      64       magnitude of a literal exponent
spec_bytes         VIGEN_MAX_SPEC_BYTES    1048576  size of a spec file (1 MiB)
yaml_nodes         VIGEN_MAX_YAML_NODES    200000   YAML nodes (scalars and collections)
yaml_depth         VIGEN_MAX_YAML_DEPTH    64       nesting depth of YAML collections
jacobian_ops       VIGEN_MAX_JACOBIAN_OPS  300000   estimated size of the Newton matrix
derivative_ops     VIGEN_MAX_DERIVATIVE_OPS 30000   estimated size of the step's derivatives
data_bytes         VIGEN_MAX_DATA_BYTES    2**28    size of one data file (256 MiB)
=================  ======================  =======  ====================================

``agents`` and ``edges`` admit formations of 10^5 agents and their edges, which come from
data files (:mod:`vigen.datafiles`); the YAML ceilings (``spec_bytes``, ``yaml_nodes``)
stay small, since big data does not belong in YAML.

``jacobian_ops`` bounds the operations of d p^-/d q_{k+1} (all blocks), estimated with
:func:`vigen.expr.derivative_size` before anything is differentiated: under an
implicit rule a product of 40 sums in the potential would need about 3 million
(minutes of SymPy and of code generation); a product of 15 needs 160000.

``derivative_ops`` bounds the estimated operations of the derivative kernels dR/dq_{k-1},
dR/dq_k (docs/math.md section 9); above it a stepper is built without derivatives (every
backend refuses ``jacobian`` and the others, saying why) instead of refusing the spec: the
step itself does not need them. The README's expression example needs about 20000.

Each variable must hold a positive decimal integer made of digits only (``100000000``;
``1_000`` or ``10**8`` are refused); anything else is a :class:`UserError`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace

from .errors import UserError


@dataclass(frozen=True)
class Limits:
    """Upper bounds on spec sizes; see the module docstring for the meaning of each field."""

    agents: int = 200_000
    edges: int = 2_000_000
    dimension: int = 6
    steps: int = 10**8
    expression_length: int = 2000
    expression_depth: int = 50
    exponent: int = 64
    spec_bytes: int = 1 << 20
    yaml_nodes: int = 200_000
    yaml_depth: int = 64
    jacobian_ops: int = 300_000
    derivative_ops: int = 30_000
    data_bytes: int = 1 << 28


DEFAULT_LIMITS = Limits()
"""The limits used when the caller gives none."""

ENV_VARIABLES: dict[str, str] = {
    "agents": "VIGEN_MAX_AGENTS",
    "edges": "VIGEN_MAX_EDGES",
    "dimension": "VIGEN_MAX_DIMENSION",
    "steps": "VIGEN_MAX_STEPS",
    "expression_length": "VIGEN_MAX_EXPR_LENGTH",
    "expression_depth": "VIGEN_MAX_EXPR_DEPTH",
    "exponent": "VIGEN_MAX_EXPONENT",
    "spec_bytes": "VIGEN_MAX_SPEC_BYTES",
    "yaml_nodes": "VIGEN_MAX_YAML_NODES",
    "yaml_depth": "VIGEN_MAX_YAML_DEPTH",
    "jacobian_ops": "VIGEN_MAX_JACOBIAN_OPS",
    "derivative_ops": "VIGEN_MAX_DERIVATIVE_OPS",
    "data_bytes": "VIGEN_MAX_DATA_BYTES",
}
"""Environment variable overriding each field of :class:`Limits`."""

_DIGITS = re.compile(r"[0-9]{1,19}")

if set(ENV_VARIABLES) != {f.name for f in fields(Limits)}:  # keep the table complete
    raise RuntimeError("ENV_VARIABLES must name every field of Limits")


def limits_from_env(environ: Mapping[str, str] | None = None,
                    base: Limits = DEFAULT_LIMITS) -> Limits:
    """``base`` with every field whose ``VIGEN_MAX_*`` variable is set replaced by its value.

    ``environ`` defaults to :data:`os.environ`. A value that is not a positive
    decimal integer raises :class:`UserError` naming the variable.
    """
    env = os.environ if environ is None else environ
    changes: dict[str, int] = {}
    for name, variable in ENV_VARIABLES.items():
        raw = env.get(variable)
        if raw is None:
            continue
        text = raw.strip()
        if not _DIGITS.fullmatch(text) or int(text) < 1:
            raise UserError(f"{variable}={raw!r}: expected a positive decimal integer")
        changes[name] = int(text)
    return replace(base, **changes)
