"""C backend: CasADi-generated kernels inside one self-contained C99 file.

``generate_c(plan, preamble, tolerance, max_iterations)`` returns ``{"<name>.c": ...,
"<name>.h": ...}``; every number and decision comes from the plan (:mod:`vigen.plan`).
A composed plan (docs/math.md section 12) gives four files (:func:`generate_composed`):
``<name>_base.c`` / ``.h``, the base scheme as a stepper of its own with a run-time step
(this template, plus the stage solve and momenta the composition calls), and ``<name>.c`` /
``.h`` (``templates/c/composed.*.jinja``), which include them and add the composed loop,
hand-written in ``compose.c`` and pasted verbatim. A Galerkin plan (section 13) gives the
same four: its base is the augmented formation (r n coordinates per agent), its composed
layer one stage at h whose functions take and return the nodes (n per agent) through the
loop's node, embed and guess hooks.

Layout of the generated C (``templates/c/stepper.c.jinja``):

- the numeric kernels, emitted by ``casadi.CodeGenerator`` and rewritten into
  ``static`` functions named ``<name>_<kernel>_agent`` / ``<name>_<kernel>_edge``
  with named pointer arguments (CasADi's exported wrappers, sparsity tables and
  version functions are dropped; no CasADi header is needed);
- parameter tables and the edge index arrays as ``static const`` data;
- assemblers that loop over agents and edges calling the kernels (the symbolic cost
  and the code size do not grow with the formation);
- for a small formation, the whole explicit step as one unrolled SX function, the plan's
  factor applied by substitution with its numbers folded in (faster than any loop);
- the constant solve of explicit schemes: the plan's sparse factor ``P B P^T = L U``
  (ordered and computed by :mod:`vigen.factor`, docs/math.md §4.7) as named
  ``static const`` tables, the permutation folded into row and entry offsets. With
  ``B = B_s ⊗ I_n`` the s x s factor serves all n coordinates; a local scheme has an
  empty pattern (a diagonal scaling). With run-time parameters the numbers are computed
  by ``<name>_init`` into the caller's work struct (docs/contract.md §4.2.1);
- for implicit schemes, Newton on ``p^-(q_k, x) = p`` with the exact Jacobian
  assembled into the plan's pattern and factored with the same sparse LU each
  iteration, returning a real status when the iteration cap is hit; its scratch is on
  the stack for small steppers and in the work struct above 64 KiB;
- for a time-dependent plan (``plan.time``, docs/math.md section 11), ``<name>_set_time``
  writing t_k into the time column of every row of the work's tables; the simulate
  functions set t0 + k h before each step and restore t0; the sweep runs one at a time,
  each from t = 0 with a private work. Newton matches p^- to ``plan.solve_plus``
  (``p_target`` with prescribed agents); the header gets ``<NAME>_TIME_DEPENDENT``,
  ``<NAME>_LEADERS`` and ``<name>_leaders`` only when the plan has time or leaders, so an
  autonomous stepper's files are those of before;
- the numerics themselves (the sparse substitution and factor, Newton, the finiteness
  check, the batch driver) are hand-written C in ``numerics.c``, pasted verbatim by
  sections (:func:`numerics_source`): only the sections a stepper calls, so the file
  stays warning-free and self-contained (``<math.h>`` only).

Ceiling (:func:`unsupported`): implicit schemes need ``s*n <=``
:data:`IMPLICIT_MAX_UNKNOWNS`; above it the build writes the other backends and says why
there is no C. The factor's own ceilings are the plan's (:mod:`vigen.factor`) and apply
to every backend.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import casadi as ca

from ...errors import ImplicitNotSupported, UserError
from ...plan import Plan
from ...spec_model import Galerkin
from ...templating import render
from ..casadi.sx import KernelFunctions, kernel_functions, sx_step_function

# ------------------------------------------------------------------ CasADi C text

_SIG = re.compile(r"^static int casadi_f(\d+)\(const casadi_real\*\* arg, casadi_real\*\* res, "
                  r"casadi_int\* iw, casadi_real\* w, int mem\) \{$")
_HELPER = re.compile(r"^casadi_real casadi_(\w+)\((.*)$")


def _chunks(text: str) -> list[list[str]]:
    """Top-level items (brace depth 0 -> 0) of CasADi's output, as lists of lines."""
    items: list[list[str]] = []
    cur: list[str] = []
    depth = 0
    for line in text.split("\n"):
        if depth == 0 and not cur and not line.strip():
            continue
        cur.append(line)
        depth += line.count("{") - line.count("}")
        if depth == 0 and ("}" in line or line.startswith("#") or line.endswith(";")
                           or line.startswith("/*")):
            items.append(cur)
            cur = []
    if cur:
        items.append(cur)
    return items


def casadi_c(functions: Sequence[ca.Function], prefix: str) -> str:
    """C text of ``functions`` as ``static void <prefix><fname>(inputs..., outputs...)``.

    Inputs are ``const double *restrict <name_in>``, outputs ``double *restrict out_<name_out>``;
    every input is read and every output written (CasADi's null checks are removed
    because the wrapper always passes every pointer). Helpers such as ``casadi_sq``
    become ``static`` ``<prefix>sq``.
    """
    cg = ca.CodeGenerator("vigen", {"with_header": False, "casadi_real": "double", "casadi_int": "long",
                                    "mex": False, "main": False, "cpp": False, "with_export": False,
                                    "with_mem": False, "include_math": False, "indent": 4})
    for f in functions:
        cg.add(f)
    text = cg.dump()
    helpers: list[str] = []
    bodies: list[str] = []
    names: dict[str, str] = {}
    for item in _chunks(text):
        head = item[0]
        sig = _SIG.match(head)
        if sig:
            f = functions[int(sig.group(1))]
            ins = [f"const double *restrict {f.name_in(k)}" for k in range(f.n_in())]
            outs = [f"double *restrict out_{f.name_out(k)}" for k in range(f.n_out())]
            in_names = [str(f.name_in(k)) for k in range(f.n_in())]
            out_names = [str(f.name_out(k)) for k in range(f.n_out())]
            body = []
            for line in item[1:-1]:
                if line.strip() == "return 0;":
                    continue
                body.append("    " + _rewrite(line, in_names, out_names).strip())
            text_body = "\n".join(body)
            decls = [ln for ln in body if ln.lstrip().startswith("double ")]
            rest = [ln for ln in body if not ln.lstrip().startswith("double ")]
            unused = [f"    (void){f.name_in(k)};" for k in range(f.n_in())
                      if not re.search(rf"\b{f.name_in(k)}\[", text_body)]
            bodies.append("\n".join([f"/* {f.name()}: {_describe(f)} */",
                                     f"static void {prefix}{f.name()}({', '.join(ins + outs)}) {{",
                                     *decls, *unused, *rest, "}"]))
            continue
        hm = _HELPER.match(head)
        if hm:
            names[f"casadi_{hm.group(1)}"] = f"{prefix}{hm.group(1)}"
            helpers.append("\n".join(["static " + head.replace("casadi_real", "double"), *item[1:]]))
    out = "\n\n".join(helpers + bodies)
    for old, new in sorted(names.items(), key=lambda kv: -len(kv[0])):
        out = re.sub(rf"\b{old}\b", new, out)
    out = out.replace("casadi_real", "double")
    leftover = re.findall(r"\b(arg\[|res\[|iw\b|casadi_\w+)", out)
    if "casadi_inf" in leftover or "casadi_nan" in leftover:
        raise UserError("a constant of the kernels is not a finite double (the step, distances, gains or masses "
                        "have powers or ratios that overflow); expected values whose products stay within the "
                        "range of doubles")
    if leftover:
        raise RuntimeError(f"unexpected CasADi constructs left in the generated C: {sorted(set(leftover))}")
    return out


_ARG = re.compile(r"arg\[(\d+)\]\? arg\[\1\]\[(\d+)\] : 0")
_RES = re.compile(r"if \(res\[(\d+)\]!=0\) res\[\1\]\[(\d+)\]=")


def _rewrite(line: str, in_names: list[str], out_names: list[str]) -> str:
    """``arg[k]? arg[k][m] : 0`` -> ``<input k>[m]``; ``if (res[k]!=0) res[k][m]=`` -> ``out_<output k>[m]=``."""
    def arg(m: re.Match[str]) -> str:
        return f"{in_names[int(m.group(1))]}[{m.group(2)}]"

    def res(m: re.Match[str]) -> str:
        return f"out_{out_names[int(m.group(1))]}[{m.group(2)}]="

    return _RES.sub(res, _ARG.sub(arg, line))


def _describe(f: ca.Function) -> str:
    ins = ", ".join(f"{f.name_in(k)}[{f.size1_in(k)}]" for k in range(f.n_in()))
    outs = ", ".join(f"{f.name_out(k)}[{f.size1_out(k)}]" for k in range(f.n_out()))
    return f"({ins}) -> ({outs})"


# ------------------------------------------------------------ hand-written numerics

NUMERICS = Path(__file__).with_name("numerics.c")
"""The hand-written C pasted into every generated stepper (by sections)."""

_SECTION = re.compile(r"^/\* @section (\w+):([\w ]*)\*/$")
_END = "/* @end */"


def numerics_sections(text: str | None = None) -> dict[str, tuple[tuple[str, ...], str]]:
    """The sections of ``numerics.c`` (or of ``text``), in file order: name -> (the
    sections it needs, its text). A section runs from ``/* @section NAME: NEEDS */`` to
    ``/* @end */``; the marker lines are not part of it."""
    if text is None:
        text = NUMERICS.read_text(encoding="utf-8")
    sections: dict[str, tuple[tuple[str, ...], str]] = {}
    current: tuple[str, tuple[str, ...]] | None = None
    body: list[str] = []
    for number, line in enumerate(text.split("\n"), 1):
        m = _SECTION.match(line)
        if m:
            if current is not None:
                raise ValueError(f"numerics.c:{number}: @section inside section {current[0]}")
            name, needs = m.group(1), tuple(m.group(2).split())
            if name in sections:
                raise ValueError(f"numerics.c:{number}: section {name} defined twice")
            unknown = [d for d in needs if d not in sections]
            if unknown:
                raise ValueError(f"numerics.c:{number}: section {name} needs {unknown}, not defined above it")
            current, body = (name, needs), []
        elif line == _END:
            if current is None:
                raise ValueError(f"numerics.c:{number}: @end outside a section")
            sections[current[0]] = (current[1], "\n".join(body).strip("\n"))
            current = None
        elif current is not None:
            body.append(line)
        elif line.startswith("/* @"):
            raise ValueError(f"numerics.c:{number}: malformed marker: {line!r}")
    if current is not None:
        raise ValueError(f"numerics.c: section {current[0]} has no @end")
    return sections


def numerics_source(names: Iterable[str], text: str | None = None) -> str:
    """The sections ``names`` of ``numerics.c`` and every section they need, verbatim and in
    file order (a section only needs sections above it), separated by blank lines."""
    sections = numerics_sections(text)
    wanted: set[str] = set()
    todo = list(names)
    while todo:
        name = todo.pop()
        if name not in sections:
            raise KeyError(f"numerics.c has no section {name!r}")
        if name not in wanted:
            wanted.add(name)
            todo.extend(sections[name][0])
    return "\n\n".join(body for name, (_, body) in sections.items() if name in wanted)


def numerics_for(plan: Plan) -> tuple[str, ...]:
    """The sections of ``numerics.c`` the stepper of ``plan`` calls (without what they need):
    the sparse solve (the step's, unless it is unrolled, and the Jacobians' column by column),
    the sparse factor where the numbers are computed in C (at init or in Newton), Newton
    for implicit schemes."""
    names = ["finite", "simulate_batch"]
    if not plan.explicit:
        names += ["newton", "sparse_solve", "sparse_factor"]
    else:
        names.append("sparse_solve")  # the step's (unless unrolled) and the Jacobians' column solves
        if plan.solve.runtime_factor:
            names.append("sparse_factor")
    return tuple(names)


# ---------------------------------------------------------------------- rendering


def _c_double(x: float) -> str:
    text = repr(float(x))
    if text in ("inf", "-inf", "nan"):
        raise ValueError(f"non-finite constant {text} in generated C")
    return text if ("e" in text or "." in text) else text + ".0"


def _c_array(values: Sequence[float | int], per_line: int = 4, kind: str = "double") -> list[str]:
    """Initializer lines for a static const array."""
    texts = [_c_double(v) if kind == "double" else str(int(v)) for v in values]
    return [", ".join(texts[k:k + per_line]) + ("," if k + per_line < len(texts) else "")
            for k in range(0, len(texts), per_line)]


@dataclass(frozen=True)
class Assembler:
    """One looped kernel: ``<name>_<kernel>(inputs..., out)``, out has ``width`` per agent."""

    kernel: str
    params: str
    width: int
    agent_call: str
    edge_call: str | None
    doc: str
    add: bool


def _assembler(name: str, kf: KernelFunctions, has_edge_par: bool, apar: str, epar: str,
               add: bool = False) -> Assembler:
    kp = kf.kernel
    roles = list(kp.roles)
    width = kp.width
    params = ", ".join([f"const double *{r}" for r in roles] + ["double *out"])
    a_args = [f"{r} + i * {name.upper()}_DIM" for r in roles]
    a_args += [f"{apar}[i]", "ca" if add else f"out + i * {width}"]
    agent_call = f"{name}_k_{kp.name}_agent({', '.join(a_args)})"
    edge_call = None
    if kf.edge is not None:
        e_args: list[str] = []
        for r in kp.edge_roles:
            e_args += [f"{r} + a * {name.upper()}_DIM", f"{r} + b * {name.upper()}_DIM"]
        if has_edge_par:
            e_args.append(f"{epar}[i]")
        e_args += ["ci", "cj"]
        edge_call = f"{name}_k_{kp.name}_edge({', '.join(e_args)})"
    return Assembler(kp.name, params, width, agent_call, edge_call, kp.doc, add)


IMPLICIT_MAX_UNKNOWNS = 60_000
"""s * n ceiling of the implicit C stepper (VIGEN_MAX_AGENTS' default times the largest
dimension): Newton refactors its sparse matrix every iteration, and the work struct holds
it; a guard against hostile sizes, not a limit of the method."""

STACK_BUDGET = 65536
"""Bytes of Newton's scratch an implicit stepper may put on the stack; above it (or with
run-time parameters) the scratch lives in the caller's ``<name>_work``."""

def unsupported(plan: Plan) -> str | None:
    """Why the C backend cannot build ``plan``, or None."""
    s, n = plan.agents, plan.dim
    if plan.layered and "p_jump" not in plan.kernels:
        return (f"{plan.name}: the plan has no p_jump kernel, which the stages of a composed C stepper need; "
                "use the python backend")
    if not plan.explicit and s * n > IMPLICIT_MAX_UNKNOWNS:
        return (f"{plan.name}: the implicit C stepper refactors its {s * n} x {s * n} sparse Newton matrix every "
                f"iteration; it supports s * n <= {IMPLICIT_MAX_UNKNOWNS} (here {s} x {n}); use the python backend")
    if not plan.edges and any(r and t.kind == "edge" and nm != "h" for t in (plan.edge_params,)
                              for r, nm in zip(t.runtime, t.names, strict=True)):
        return f"{plan.name}: a run-time edge parameter on a graph without edges has no C field; remove it from runtime"
    return None


def _field(name: str, index: int, builtin: bool) -> str:
    """The field of run-time parameter ``index`` (its place in ``runtime:``) in ``<name>_params``.

    vigen's own parameters keep their names (``m``, ``d``, ``w``, ``h``); a user's parameter
    is ``p<index>_<name>``: the position makes it unique and keeps it clear of C keywords,
    of macros of the C library (``errno``, ``math_errhandling``) and of other fields
    (``int`` next to ``int_``), the way kernels name parameters by position.
    """
    return name if builtin else f"p{index}_{name}"


_NONZERO = "(isfinite(VALUE) && VALUE != 0.0)"
"""The step's test in the init of a composition's base (a stage step may be negative)."""

_TESTS = {"positive": "(isfinite(VALUE) && VALUE > 0.0)", "nonnegative": "(isfinite(VALUE) && VALUE >= 0.0)",
          "finite": "isfinite(VALUE)"}


def runtime_fields(plan: Plan) -> list[dict[str, object]]:
    """The fields of ``<name>_params`` in spec order: name, C field, kind (agent, edge,
    step), bound, count of values, the column of its table, and the C test of a value."""
    out: list[dict[str, object]] = []
    for index, name in enumerate(plan.runtime):
        if name == "h" and plan.runtime_step:
            out.append({"name": "h", "field": _field("h", index, True), "kind": "step", "bound": "positive",
                        "count": 1, "column": -1, "test": _TESTS["positive"]})
            continue
        for table, count in ((plan.agent_params, plan.agents), (plan.edge_params, len(plan.edges))):
            if name in table.names:
                k = table.names.index(name)
                builtin = bool(table.builtin[k]) if table.builtin else False
                out.append({"name": name, "field": _field(name, index, builtin), "kind": table.kind,
                            "bound": table.bounds[k], "count": count, "column": k, "test": _TESTS[table.bounds[k]]})
                break
        else:  # the plan validated the names
            raise ValueError(f"run-time parameter {name!r} is in no table")
    return out


def _factor_context(plan: Plan, work: bool) -> dict[str, object] | None:
    """The sparse factor's tables and the arguments of vg_sparse_solve / vg_sparse_factor."""
    sv = plan.solve
    pattern, assembly = sv.pattern, sv.assembly
    if pattern is None:
        return None
    name = plan.name
    size, nnz = pattern.size, pattern.nnz
    identity = pattern.perm == tuple(range(size))
    assemble = not plan.explicit or sv.runtime_factor
    numbers_static = plan.explicit and not sv.runtime_factor
    f = sv.factor
    ctx: dict[str, object] = {
        "size": size, "nnz": nnz, "width": sv.width, "kronecker": sv.kronecker, "identity": identity,
        "ptr": _c_array(pattern.ptr, 12, "int"),
        "cols": _c_array(pattern.cols, 12, "int"), "numbers_static": numbers_static, "assemble": assemble,
        "need_ptr": nnz > 0 or assemble,
        "ptr_arg": f"{name}_lu_ptr" if nnz else "0",
        "cols_arg": f"{name}_lu_cols" if nnz else "0",
        # vg_sparse_solve takes the permutation folded into offsets (one load per entry).
        "roff": _c_array([v * sv.width for v in pattern.perm], 12, "int"),
        "off": _c_array([pattern.perm[c] * sv.width for c in pattern.cols], 12, "int"),
        "need_roff": not identity,
        "need_off": nnz > 0 and not (identity and sv.width == 1),
        # cols: read by the factor at init (and Newton), or as the offsets of an identity width-1 solve.
        "need_cols": nnz > 0 and (assemble or (identity and sv.width == 1)),
        "roff_arg": "0" if identity else f"{name}_lu_roff",
        "off_arg": ("0" if not nnz else f"{name}_lu_cols" if identity and sv.width == 1 else f"{name}_lu_off"),
    }
    if numbers_static:
        assert f is not None
        ctx |= {"l": _c_array(f.l), "u": _c_array(f.u), "inv_diag": _c_array(f.inv_diag),
                "l_arg": f"{name}_lu_l" if nnz else "0", "u_arg": f"{name}_lu_u" if nnz else "0",
                "inv_arg": f"{name}_lu_inv_diag"}
    elif plan.explicit:
        ctx |= {"l_arg": f"w->lu + {size}" if nnz else "0", "u_arg": f"w->lu + {size + nnz}" if nnz else "0",
                "inv_arg": "w->lu_inv"}
    if assemble:
        assert assembly is not None
        ctx |= {
            "agent_entries_count": len(assembly.agent_entries),
            "agent_entries": ", ".join(str(k) for k in assembly.agent_entries),
            "agent_slots": _c_array(assembly.agent_slots, 12, "int"),
            "edge_entries_count": len(assembly.edge_entries) if plan.edges else 0,
            "edge_tags": ", ".join(str(t) for t, _ in assembly.edge_entries),
            "edge_pos": ", ".join(str(k) for _, k in assembly.edge_entries),
            "edge_slots": _c_array(assembly.edge_slots, 12, "int"),
        }
    return ctx


SWEEP_LANES = 32
"""Runs the sweep advances together when the stepper has an unrolled step (a multiple of
the vector width; 32 measured fastest for the triangle on AVX-512, benchmarks/bench_sweep.py)."""


def c_context(plan: Plan, newton_tolerance: float, newton_max_iterations: int,
              composed_base: bool = False, galerkin: Galerkin | None = None) -> dict[str, object]:
    """Everything the C templates need; every decision is the plan's, this only prints.

    ``composed_base``: ``plan`` is the base of a composition (:func:`base_plan`); the base
    then also exports ``<name>_solve_momentum``, ``<name>_p_minus``, ``<name>_p_initial`` and
    ``<name>_p_jump``, which the composed layer calls, and its init takes a negative step (a
    backward stage). With ``galerkin`` it is the augmented formation of that Galerkin discrete
    Lagrangian (docs/math.md section 13), run at the whole step only (its init takes h > 0).
    Without them the output is that of a plain stepper, byte for byte."""
    name = plan.name
    s, n, n_edges = plan.agents, plan.dim, len(plan.edges)
    reason = unsupported(plan)
    if reason is not None:
        raise ImplicitNotSupported(reason)
    explicit = plan.explicit
    legendre = plan.legendre
    unrolled = plan.unrolled is not None
    k = plan.kernels
    sv = plan.solve
    ap, ep = plan.agent_params, plan.edge_params
    has_edge_par = len(ep) > 0 and n_edges > 0
    # Newton's scratch: p, g (N each), the matrix [diag | lower | upper], 1 / diag, 3 work vectors.
    newton_doubles: list[tuple[str, int]] = []
    if not explicit:
        assert sv.pattern is not None
        size, nnz = sv.pattern.size, sv.pattern.nnz
        newton_doubles = [("p", s * n), ("g", s * n), ("lu", size + 2 * nnz), ("inv", size), ("tmp", 3 * size)]
    scratch_bytes = 8 * sum(c for _, c in newton_doubles)
    work = plan.has_runtime or (not explicit and scratch_bytes > STACK_BUDGET)
    wconst = "const " if explicit else ""
    # A time-dependent stepper's simulate functions (and the sweep's runs) write t_k into the work.
    time_dependent = plan.time is not None
    wsim = "" if time_dependent else wconst
    if time_dependent and unrolled:
        # The unrolled step (and the sweep's lanes, which share one table) has no time column.
        raise RuntimeError(f"{name}: a time-dependent plan has an unrolled step")
    apar = "w->agent_par" if work else f"{name}_agent_par"
    epar = "w->edge_par" if work else f"{name}_edge_par"
    # (member, doubles, comment): every member is doubles, so the struct has no padding.
    members: list[tuple[str, int, str]] = []
    if work:
        members.append((f"agent_par[{s}][{len(ap)}]", s * len(ap), f"{', '.join(ap.names)} per agent"))
        if has_edge_par:
            members.append((f"edge_par[{n_edges}][{len(ep)}]", n_edges * len(ep), f"{', '.join(ep.names)} per edge"))
        members.append(("h", 1, "the step"))
        if explicit and sv.runtime_factor:
            assert sv.pattern is not None
            size, nnz = sv.pattern.size, sv.pattern.nnz
            members += [(f"lu[{size + 2 * nnz}]", size + 2 * nnz, "B's factor: diag(U) | L | U"),
                        (f"lu_inv[{size}]", size, "1 / diag(U)"),
                        (f"lu_tmp[{3 * size}]", 3 * size, "init's work vectors")]
    work_fields = [f"double {m};  /* {c} */" for m, _, c in members]
    work_doubles = sum(k for _, k, _ in members)
    if work and not explicit:
        work_fields.append(f"struct {name}_newton_work newton;  /* Newton's scratch */")
        work_doubles += scratch_bytes // 8
    fields = runtime_fields(plan)
    if composed_base and galerkin is None:
        # A stage of a symmetric composition may run backwards (gamma_i < 0): the base's init
        # takes any finite nonzero step; the composed init checks the step itself (h > 0).
        fields = [r | {"test": _NONZERO} if r["kind"] == "step" else r for r in fields]
    control = plan.control
    agent_step = explicit and plan.scheme_class == "explicit-local" and sv.kind == "diagonal"
    if explicit:
        # Increment form: B (q_{k+1} - q_k) = p^+ - p^-(q_k, q_k); keeps momentum to round-off.
        # The unrolled step replaces the looped right-hand side (a controlled step adds its
        # inputs' impulse to the looped one).
        looped = (([] if unrolled and control is None else [k["step_rhs"]]) + ([k["start_rhs"]] if legendre else []))
        if composed_base:
            looped.append(k["p_minus"])  # <name>_p_minus, the composed layer's momentum iteration
    else:
        looped = [k["p_minus"]]
    looped += [k["p_plus"], k["residual"], k["energy"], k["energy_paper"]]
    if composed_base:
        looped.append(k["p_jump"])  # <name>_p_jump, a stage's momentum update
    if legendre:
        looped.append(k["p_initial"])
    if not explicit and plan.solve_plus != "p_plus":
        # Newton's target (p^+ with the prescribed agents' rows pinned); explicit schemes have
        # it folded into the pinned step_rhs.
        looped.append(k[plan.solve_plus])
    kfs = [kernel_functions(plan, kp, plan.step) for kp in looped]
    functions: list[ca.Function] = []
    for kf in kfs:
        functions.append(kf.agent)
        if kf.edge is not None:
            functions.append(kf.edge)
    factor = _factor_context(plan, work)
    if factor is not None and factor["assemble"]:
        jf = kernel_functions(plan, k["jacobian"], plan.step)
        functions.append(jf.agent)
        if jf.edge is not None:
            functions.append(jf.edge)
        elif factor["edge_entries_count"]:
            raise RuntimeError("the jacobian kernel has edge entries but no edge block")
    # The step's derivatives (docs/math.md section 9): the block kernels and dR/d theta.
    by_name = {kf.kernel.name: kf for kf in kfs}
    if factor is not None and factor["assemble"]:
        by_name["jacobian"] = jf
    # (kernel, its agent part is called, its edge part is called): dR/d theta of a per-agent
    # parameter reads only the agent part, of a per-edge one only the edge part (as in Python).
    kind_of = {str(r["name"]): str(r["kind"]) for r in fields}
    wanted = [(kn, True, True) for kn in ["jacobian", "dr_dqprev", "dr_dq"]
              + (["dstart_dq", "dstart_dv0"] if legendre else []) + (["step_rhs"] if agent_step else [])]
    wanted += [(kn, kind_of[pn] != "edge", kind_of[pn] != "agent") for pn, kn in plan.param_kernels]
    for kname, use_agent, use_edge in wanted:
        if kname not in by_name:
            kf = kernel_functions(plan, k[kname], plan.step)
            by_name[kname] = kf
            if use_agent:
                functions.append(kf.agent)
            if use_edge and kf.edge is not None:
                functions.append(kf.edge)
    if unrolled:
        functions.append(sx_step_function(plan, plan.step, "step_full"))
    kernels_text = casadi_c(functions, f"{name}_k_")
    if unrolled:
        kernels_text = kernels_text.replace(f"static void {name}_k_step_full(",
                                            f"static VG_INLINE void {name}_k_step_full(")
    # The sweep (docs/contract.md section 4.6): lanes of the unrolled step, or runs one at a time with
    # their own work (run-time parameters, Newton's scratch) and three states each.
    sweep_lanes = SWEEP_LANES if unrolled else 1
    sweep_scratch = 0 if unrolled else (8 * work_doubles if work else 0) // 8 + 3 * s * n
    assemblers = [_assembler(name, kf, has_edge_par, apar, epar, add=explicit and kf.kernel.name == "p_initial")
                  for kf in kfs]
    sections = numerics_for(plan)
    agent_par = [_c_array(ap.row(i), 8) for i in range(s)]
    edge_par = [_c_array(ep.row(e), 8) for e in range(n_edges)] if has_edge_par else []
    if work:
        pub = f"{wconst}{name}_work *w, "
        call = "w, " if explicit else "w, &w->newton, "
    else:
        pub = ""
        call = "" if explicit else "&s, "
    calls = _Calls(name, by_name, apar, epar)
    deriv = _derivative_context(plan, by_name, agent_step, factor)
    return {
        **deriv,
        "composed_base": composed_base,
        "galerkin_base": galerkin,
        "layout": galerkin_layout(galerkin.degree) if galerkin is not None else "",
        "agent_call": calls.agent,
        "edge_call": calls.edge,
        "own_call": calls.own,
        "pair_call": calls.pair,
        "control": control,
        "c_minus": _c_double(control.c_minus) if control else "0.0",
        "c_plus": _c_double(control.c_plus) if control else "0.0",
        "SP": ("&w->newton" if work else "&s") if not explicit else "",
        "plan": plan,
        "name": name,
        "NAME": name.upper(),
        "agents": s,
        "dim": n,
        "edge_count": n_edges,
        "step": _c_double(plan.step),
        "scheme_class": plan.scheme_class,
        "reason": plan.reason,
        "order": plan.order,
        "start": plan.start,
        "legendre": legendre,
        "energy_name": plan.energy,
        "energy_kernel": plan.energy_kernel,
        "explicit": explicit,
        "unrolled": unrolled,
        "numerics": numerics_source(sections),
        "kernels_c": kernels_text,
        "sweep_lanes": sweep_lanes,
        "sweep_scratch": sweep_scratch,
        "agent_param_count": len(ap),
        "agent_param_names": ", ".join(f"{c} = {nm}" for c, nm in zip(ap.code, ap.names, strict=True)),
        "edge_param_count": len(ep),
        "edge_param_names": ", ".join(f"{c} = {nm}" for c, nm in zip(ep.code, ep.names, strict=True)),
        "agent_par": agent_par,
        "edge_par": edge_par,
        "has_edge_par": has_edge_par,
        "edge_i": _c_array([e[0] for e in plan.edges], 12, "int") if n_edges else [],
        "edge_j": _c_array([e[1] for e in plan.edges], 12, "int") if n_edges else [],
        "has_edges": n_edges > 0,
        "assemblers": assemblers,
        "factor": factor,
        "runtime_factor": explicit and sv.runtime_factor,
        "newton_tolerance": _c_double(float(newton_tolerance)),
        "newton_max_iterations": int(newton_max_iterations),
        # the work-struct API (docs/contract.md section 4.2)
        "work": work,
        "wconst": wconst,
        "work_fields": work_fields,
        "work_bytes": 8 * work_doubles if work else 0,
        "newton_fields": [f"double {nm}[{c}];" for nm, c in newton_doubles],
        "scratch_bytes": scratch_bytes,
        "local_scratch": not explicit and not work,
        "runtime_fields": fields,
        "params_type": f"{name}_params" if fields else "void",
        "params_text": " ".join(f"{r['name']}:{r['kind']}:{r['bound']}" for r in fields),
        "params_size": sum(int(str(r["count"])) for r in fields),
        "apar": apar,
        "epar": epar,
        "hval": "w->h" if work else f"{name.upper()}_STEP",
        "PUB": pub,
        "PA": "w, " if work else "",
        "WP": "const " + name + "_work *w, " if work else "",
        "WA": "w, " if work else "",
        "CALL": call,
        "wsim": wsim,
        "PUBS": f"{wsim}{name}_work *w, " if work else "",
        # time (plan.time) and prescribed agents (plan.leaders), docs/math.md section 11
        "time_dependent": time_dependent,
        "time_agent_col": plan.time[0] if plan.time is not None else -1,
        "time_edge_col": plan.time[1] if plan.time is not None else -1,
        "leaders": list(plan.leaders),
        "leader_list": _c_array(list(plan.leaders), 12, "int") if plan.leaders else [],
        "solve_plus": plan.solve_plus if not explicit else "p_plus",
    }


class _Calls:
    """C calls of the kernels' CasADi functions with their arguments by role, for the templates.

    ``roles`` is ``"role=pointer, ..."``: the states the call site has (a kernel takes the roles
    it reads, in its own order; extra ones are ignored, a missing one is an error here).
    """

    def __init__(self, name: str, kernels: dict[str, KernelFunctions], apar: str, epar: str) -> None:
        self.name, self.kernels, self.apar, self.epar = name, kernels, apar, epar
        self.dim = f"{name.upper()}_DIM"

    @staticmethod
    def _roles(text: str) -> dict[str, str]:
        return {k.strip(): v.strip() for k, v in (pair.split("=", 1) for pair in text.split(",") if pair.strip())}

    def _call(self, fn: ca.Function, given: dict[str, str], outs: str) -> str:
        try:
            ins = [given[str(fn.name_in(k))] for k in range(fn.n_in())]
        except KeyError as exc:
            raise RuntimeError(f"{fn.name()} reads {exc}, which the call site does not give") from None
        return f"{self.name}_k_{fn.name()}({', '.join([*ins, outs])})"

    def has_edge(self, kernel: str) -> bool:
        """The kernel has an edge part."""
        return self.kernels[kernel].edge is not None

    def agent(self, kernel: str, roles: str, outs: str, index: str = "i") -> str:
        """Agent ``index``'s part, from whole-formation state arrays."""
        given = {r: f"{v} + {index} * {self.dim}" for r, v in self._roles(roles).items()}
        return self._call(self.kernels[kernel].agent, given | {"par": f"{self.apar}[{index}]"}, outs)

    def own(self, kernel: str, roles: str, outs: str, index: str = "i") -> str:
        """Agent ``index``'s part, from that agent's own states."""
        return self._call(self.kernels[kernel].agent, self._roles(roles) | {"par": f"{self.apar}[{index}]"}, outs)

    def edge(self, kernel: str, roles: str, outs: str, index: str = "i") -> str:
        """Edge ``index`` = (a, b)'s part, from whole-formation state arrays."""
        fn = self.kernels[kernel].edge
        assert fn is not None
        given = {"par": f"{self.epar}[{index}]"}
        for r, v in self._roles(roles).items():
            given |= {f"{r}_i": f"{v} + a * {self.dim}", f"{r}_j": f"{v} + b * {self.dim}"}
        return self._call(fn, given, outs)

    def pair(self, kernel: str, ends_i: str, ends_j: str, outs: str, index: str = "e") -> str:
        """Edge ``index``'s part from the states of its two ends."""
        fn = self.kernels[kernel].edge
        assert fn is not None
        given = {"par": f"{self.epar}[{index}]"}
        given |= {f"{r}_i": v for r, v in self._roles(ends_i).items()}
        given |= {f"{r}_j": v for r, v in self._roles(ends_j).items()}
        return self._call(fn, given, outs)


def _neighbour_tables(agents: int, edges: Sequence[tuple[int, int]]) -> tuple[list[int], list[int], list[int],
                                                                             list[int]]:
    """(ptr, agent, edge, slot): agent i's neighbours are agent[ptr[i]:ptr[i+1]], sorted, joined
    by the edges edge[...]; slot[ptr[i] + t] is the place in that list of i's t-th edge in edge
    order (the order the whole step adds the edges' contributions in)."""
    rows: list[list[tuple[int, int]]] = [[] for _ in range(agents)]
    for e, (a, b) in enumerate(edges):
        rows[a].append((b, e))
        rows[b].append((a, e))
    ptr, agent, edge, slot = [0], [], [], []
    for row in rows:
        ordered = sorted(row)
        agent += [j for j, _ in ordered]
        edge += [e for _, e in ordered]
        by_edge = sorted(range(len(ordered)), key=lambda t: ordered[t][1])
        slot += by_edge
        ptr.append(len(agent))
    return ptr, agent, edge, slot


def _derivative_context(plan: Plan, kernels: dict[str, KernelFunctions], agent_step: bool,
                        factor: dict[str, object] | None) -> dict[str, object]:
    """What the templates need for the Jacobians, the controlled steps and the agent's own step."""
    s, n, n_edges = plan.agents, plan.dim, len(plan.edges)
    kinds = {r["name"]: r["kind"] for r in runtime_fields(plan)}
    params = []
    columns = 0
    for pname, kname in plan.param_kernels:
        kind = str(kinds[pname])
        width = 1 if kind == "step" else s if kind == "agent" else n_edges
        params.append({"name": pname, "kernel": kname, "kind": kind, "width": width, "column": columns,
                       "has_edge": kernels[kname].edge is not None})
        columns += width
    dense = []
    for kname in ("dr_dqprev", "dr_dq") + (("dstart_dq", "dstart_dv0") if plan.legendre else ()):
        kp = plan.kernels[kname]
        dense.append({"kernel": kname, "roles": ", ".join(f"{r}={r}" for r in kp.roles),
                      "params": ", ".join(f"const double *{r}" for r in kp.roles),
                      "has_edge": kernels[kname].edge is not None, "doc": kp.doc})
    blocks = []
    for kname in ("jacobian", "dr_dqprev", "dr_dq"):
        kp = plan.kernels[kname]
        blocks.append({"kernel": kname, "roles": ", ".join(f"{r}={r}" for r in kp.roles),
                       "params": ", ".join(f"const double *{r}" for r in kp.roles),
                       "has_edge": kernels[kname].edge is not None, "doc": kp.doc})
    ptr, nb_agent, nb_edge, nb_slot = _neighbour_tables(s, plan.edges)
    ctx: dict[str, object] = {
        "dense_kernels": dense, "block_kernels": blocks, "param_kernels": params, "param_columns": columns,
        "edge_blocks_mask": sum(1 << t for t, b in enumerate(blocks) if b["has_edge"]),
        "agent_step": agent_step,
        "edge_list": _c_array([v for e in plan.edges for v in e] or [0, 0], 12, "int"),
        "edge_list_size": max(2 * n_edges, 2),
        "nb_ptr": _c_array(ptr, 12, "int"), "nb_agent": _c_array(nb_agent or [0], 12, "int"),
        "nb_edge": _c_array(nb_edge or [0], 12, "int"), "nb_slot": _c_array(nb_slot or [0], 12, "int"),
        "nb_size": max(len(nb_agent), 1),
        "max_neighbours": max((ptr[i + 1] - ptr[i] for i in range(s)), default=0),
        "has_edge_rhs": agent_step and kernels["step_rhs"].edge is not None,
        "has_edge_dprev": kernels["dr_dqprev"].edge is not None,
        "has_edge_dcur": kernels["dr_dq"].edge is not None,
    }
    if agent_step:
        sv = plan.solve
        assert sv.pattern is not None and factor is not None
        where = [0] * sv.pattern.size
        for k, row in enumerate(sv.pattern.perm):
            where[row] = k
        # B's diagonal: row r of the step is scaled by inv_diag[pos[r]] (rows of width values).
        ctx["agent_pos"] = _c_array([where[r // sv.width] for r in range(s * n)], 12, "int")
    return ctx


def generate_c(plan: Plan, preamble: str, newton_tolerance: float, newton_max_iterations: int) -> dict[str, str]:
    """The stepper's ``<name>.c`` and ``<name>.h`` (module docstring); for a composed plan also
    ``<name>_base.c`` and ``<name>_base.h`` (:func:`generate_composed`)."""
    if plan.layered:
        return generate_composed(plan, preamble, newton_tolerance, newton_max_iterations)
    ctx = c_context(plan, newton_tolerance, newton_max_iterations)
    header_preamble = preamble.replace("c/stepper.c.jinja", "c/stepper.h.jinja")
    return {
        f"{plan.name}.c": render("c/stepper.c.jinja", preamble=_comment(preamble), **ctx),
        f"{plan.name}.h": render("c/stepper.h.jinja", preamble=_comment(header_preamble), **ctx),
    }


# ------------------------------------------------------------------ composition

COMPOSE = Path(__file__).with_name("compose.c")
"""The hand-written composed map pasted into every composed stepper (docs/math.md section 12)."""

_NOT_PASTED = re.compile(r"/\* >>> not pasted.*?/\* <<< not pasted \*/\n", re.S)

COMPOSE_SCRATCH = (9, 2)
"""Doubles of the composed work's scratch: 9 base states and 2 public ones (AGENTS * the base's DIM
and AGENTS * DIM values; 11 states of a composition, whose are the same): residual holds three
momenta beside the momentum iteration's 6 and 2 (compose.c); step three and a public velocity."""


def compose_source(text: str | None = None) -> str:
    """``compose.c`` (or ``text``) without its not-pasted block (the standalone includes and
    status codes, which the base stepper's numerics define in a generated file)."""
    if text is None:
        text = COMPOSE.read_text(encoding="utf-8")
    out, count = _NOT_PASTED.subn("", text)
    if count != 1:
        raise ValueError(f"compose.c: expected one not-pasted block, found {count}")
    return out.strip("\n")


def galerkin_layout(degree: int) -> str:
    """An agent's augmented state of a Galerkin stepper of this degree, for the C comments."""
    if degree == 1:
        return "q (no inner control point)"
    inner = "Q_1" if degree == 2 else "Q_1, Q_2" if degree == 3 else f"Q_1, ..., Q_{degree - 1}"
    return f"({inner}, q)"


def base_plan(plan: Plan) -> Plan:
    """The base scheme of a composed or Galerkin ``plan`` as a plan of its own: ``<name>_base``,
    the step a run-time parameter (a complete stepper). A composition's base is second order with
    the base's reason; a Galerkin plan's is its augmented formation (``dim`` = r n, the DEL system
    whose nodes are the Galerkin trajectory: the plan's order and reason)."""
    assert plan.layered
    if plan.galerkin is not None:
        return replace(plan, name=f"{plan.name}_base", galerkin=None)
    reason = plan.reason.rpartition("; composed as ")[0] or plan.reason
    return replace(plan, name=f"{plan.name}_base", composition=None, order=2, reason=reason)


def generate_composed(plan: Plan, preamble: str, newton_tolerance: float,
                      newton_max_iterations: int) -> dict[str, str]:
    """The four files of a composed or Galerkin stepper: the base (``templates/c/stepper.*.jinja``
    with ``composed_base``) and the composed layer (``templates/c/composed.*.jinja``), which
    includes it. A Galerkin plan's layer runs one stage at h on the augmented states of its base
    and takes and returns the nodes (docs/math.md section 13)."""
    comp = plan.stages
    galerkin = plan.galerkin
    assert plan.layered and plan.runtime_step
    reason = unsupported(plan)
    if reason is not None:
        raise ImplicitNotSupported(reason)
    base = base_plan(plan)
    ctx = c_context(base, newton_tolerance, newton_max_iterations, composed_base=True, galerkin=galerkin)
    files = {
        f"{base.name}.c": render("c/stepper.c.jinja", preamble=_comment(preamble), **ctx),
        f"{base.name}.h": render("c/stepper.h.jinja",
                                 preamble=_comment(preamble.replace("c/stepper.c.jinja", "c/stepper.h.jinja")),
                                 **ctx),
    }
    s, n, m = plan.agents, plan.dim, plan.public_dim  # n: the base's (augmented) dimension, m: the public one
    time_dependent = plan.time is not None
    base_bytes = int(str(ctx["work_bytes"]))
    sizes = len(comp.sizes)
    big, small = COMPOSE_SCRATCH
    scratch = big * s * n + small * s * m
    chord = 2 * s * n if galerkin is not None else 0  # the Galerkin preconditioner's two augmented states
    work_bytes = sizes * base_bytes + 8 * (1 + (1 if time_dependent else 0) + chord + scratch)
    up, bup = plan.name.upper(), base.name.upper()
    cctx = {
        "name": plan.name,
        "NAME": plan.name.upper(),
        "base": base.name,
        "BASE": base.name.upper(),
        "comp": comp,
        "coefficients": _c_array(comp.gammas),
        "sizes": _c_array(comp.sizes),
        "stage_size": _c_array(comp.stage_size, 12, "int"),
        "offsets": _c_array(comp.offsets),
        "size_count": sizes,
        "order": plan.order,
        "agents": s,
        "dim": m,
        "edge_count": len(plan.edges),
        "step": ctx["step"],
        "scheme_class": plan.scheme_class,
        "base_reason": base.reason,
        "start": plan.start,
        "energy_name": plan.energy,
        "explicit": plan.explicit,
        "time_dependent": time_dependent,
        "runtime_fields": ctx["runtime_fields"],
        "params_text": ctx["params_text"],
        "params_size": ctx["params_size"],
        "base_work_bytes": base_bytes,
        "work_bytes": work_bytes,
        "scratch": (f"{big + small} * {up}_AGENTS * {up}_DIM" if galerkin is None
                    else f"({big} * {bup}_DIM + {small} * {up}_DIM) * {up}_AGENTS"),
        "galerkin": galerkin,
        "layout": ctx["layout"],
        "control_points": _c_array([nu / galerkin.degree for nu in range(1, galerkin.degree + 1)])
        if galerkin is not None else [],
        "tolerance": _c_double(float(newton_tolerance)),
        "max_iterations": int(newton_max_iterations),
        "compose": compose_source(),
        **{key: ctx[key] for key in ("edge_list", "edge_list_size", "nb_ptr", "nb_agent", "nb_edge", "nb_size",
                                     "max_neighbours")},
    }
    files[f"{plan.name}.c"] = render("c/composed.c.jinja",
                                     preamble=_comment(preamble.replace("c/stepper.c.jinja", "c/composed.c.jinja")),
                                     **cctx)
    files[f"{plan.name}.h"] = render("c/composed.h.jinja",
                                     preamble=_comment(preamble.replace("c/stepper.c.jinja", "c/composed.h.jinja")),
                                     **cctx)
    return files


def _comment(text: str) -> str:
    return text.replace("*/", "* /")
