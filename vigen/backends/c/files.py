"""C backend: CasADi-generated kernels inside one self-contained C99 file.

``generate_c(spec, scheme, preamble)`` returns ``{"<name>.c": ..., "<name>.h": ...}``.

Layout of the generated C (``templates/stepper.c.jinja``):

- the numeric kernels, emitted by ``casadi.CodeGenerator`` and rewritten into
  ``static`` functions named ``<name>_<kernel>_agent`` / ``<name>_<kernel>_edge``
  with named pointer arguments (CasADi's exported wrappers, sparsity tables and
  version functions are dropped; no CasADi header is needed);
- parameter tables and the edge index arrays as ``static const`` data;
- assemblers that loop over agents and edges calling the kernels (the symbolic cost
  and the code size do not grow with the formation);
- for a small formation, the whole explicit step as one unrolled SX function with
  ``B^{-1}`` folded in (faster than any loop);
- the constant solve of explicit schemes, factored here, at build time: ``P B P^T = L U``
  in the envelope (profile) format after a reverse Cuthill-McKee ordering, computed in
  pure Python floats with a fixed elimination order (no pivoting, no BLAS), so the
  bytes do not depend on the machine. With ``B = B_s ⊗ I_n`` the s x s factor serves
  all n coordinates; a local scheme has an empty envelope (a diagonal scaling);
- for implicit schemes, Newton on ``p^-(q_k, x) = p`` with the exact Jacobian
  assembled densely on the stack and an LU with partial pivoting written in the
  template, returning a real status when the iteration cap is hit.

Ceilings: the envelope factor is refused above :data:`FACTOR_MAX_WORK` flops or
:data:`FACTOR_MAX_ENTRIES` stored entries (a dense ``s`` of about 400, a banded
``s = 10000`` with half-bandwidth up to ~50 after reordering); implicit schemes need
``s*n <=`` :data:`IMPLICIT_MAX_UNKNOWNS` (dense Jacobian on the stack).
"""

from __future__ import annotations

import re
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace

import casadi as ca

from ...errors import ImplicitNotSupported, UserError
from ...scheme import Scheme
from ...spec_model import Spec
from ...templating import render
from ..casadi.sx import KernelFunctions, constant_matrix, kernel_functions, sx_step_function

UNROLL_MAX_TERMS = 32
"""Unroll the whole step into one SX function when agents + edges <= this."""
UNROLL_MAX_UNKNOWNS = 64
"""... and s * n <= this (the folded B^{-1} costs (s n)^2 or s^2 n multiplications)."""
FACTOR_MAX_ENTRIES = 2_000_000
"""Stored off-diagonal entries of the envelope factor (L and U together)."""
FACTOR_MAX_WORK = 30_000_000
"""Multiply-adds of the build-time factorization (pure Python)."""
IMPLICIT_MAX_UNKNOWNS = 128
"""s * n ceiling of the implicit C stepper (dense n s x n s Jacobian on the stack)."""
PIVOT_RATIO = 1e-12
"""A pivot smaller than this times the largest entry of its row and column is refused."""


class FactorTooLarge(UserError):
    """The constant matrix of an explicit scheme is too large for the build-time factor."""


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


# ------------------------------------------------------------ build-time factor


@dataclass(frozen=True)
class EnvelopeFactor:
    """``P B P^T = L U`` in envelope storage (``perm[k]`` = original index of row k).

    Row k of L holds columns ``first[k] .. k-1`` at ``l[start[k] ..]`` (unit diagonal);
    column k of U holds rows ``first[k] .. k-1`` at ``u[start[k] ..]``; ``inv_diag[k]``
    is ``1 / U[k][k]``.
    """

    size: int
    perm: list[int]
    first: list[int]
    start: list[int]
    l: list[float]
    u: list[float]
    inv_diag: list[float]


def rcm_order(size: int, entries: dict[tuple[int, int], float]) -> list[int]:
    """Reverse Cuthill-McKee on the symmetrized pattern; ties broken by index."""
    adj: list[set[int]] = [set() for _ in range(size)]
    for r, c in entries:
        if r != c:
            adj[r].add(c)
            adj[c].add(r)
    deg = [len(a) for a in adj]
    seen = [False] * size
    order: list[int] = []
    for root in sorted(range(size), key=lambda v: (deg[v], v)):
        if seen[root]:
            continue
        seen[root] = True
        queue = deque([root])
        while queue:
            v = queue.popleft()
            order.append(v)
            for w in sorted(adj[v], key=lambda x: (deg[x], x)):
                if not seen[w]:
                    seen[w] = True
                    queue.append(w)
    order.reverse()
    return order


def _envelope(size: int, entries: dict[tuple[int, int], float], perm: list[int]) -> list[int]:
    pos = [0] * size
    for k, v in enumerate(perm):
        pos[v] = k
    first = list(range(size))
    for r, c in entries:
        a, b = pos[r], pos[c]
        hi, lo = max(a, b), min(a, b)
        first[hi] = min(first[hi], lo)
    return first


def envelope_factor(size: int, entries: dict[tuple[int, int], float]) -> EnvelopeFactor:
    """Factor B (given by its nonzero entries) once, in a fixed order (module docstring)."""
    natural = list(range(size))
    rcm = rcm_order(size, entries)
    f_nat, f_rcm = _envelope(size, entries, natural), _envelope(size, entries, rcm)
    stored_nat = sum(k - f for k, f in enumerate(f_nat))
    stored_rcm = sum(k - f for k, f in enumerate(f_rcm))
    perm, first = (natural, f_nat) if stored_nat <= stored_rcm else (rcm, f_rcm)
    stored = min(stored_nat, stored_rcm)
    work = sum((k - f) * (k - f) for k, f in enumerate(first))
    if 2 * stored > FACTOR_MAX_ENTRIES or work > FACTOR_MAX_WORK:
        raise FactorTooLarge(
            f"the constant matrix B ({size} x {size}) needs an envelope factor with {2 * stored} entries "
            f"and about {work} multiply-adds, above the C backend's ceilings ({FACTOR_MAX_ENTRIES} entries, "
            f"{FACTOR_MAX_WORK} operations); use the python backend or a sparser graph")
    pos = [0] * size
    for k, orig in enumerate(perm):
        pos[orig] = k
    a: dict[tuple[int, int], float] = {(pos[r], pos[c]): v for (r, c), v in entries.items()}
    rowmax = [0.0] * size
    for (r, c), v in a.items():
        rowmax[r] = max(rowmax[r], abs(v))
        rowmax[c] = max(rowmax[c], abs(v))
    L: list[list[float]] = []   # L[i][j - first[i]]
    U: list[list[float]] = []   # U[i][j - first[i]] = U[j][i] (column i of U)
    diag: list[float] = []
    for i in range(size):
        fi = first[i]
        li = [0.0] * (i - fi)
        ui = [0.0] * (i - fi)
        for j in range(fi, i):
            fj = first[j]
            k0 = max(fi, fj)
            # L[i][j] = (A[i][j] - sum_k L[i][k] U[k][j]) / U[j][j]
            s_l = a.get((i, j), 0.0)
            s_u = a.get((j, i), 0.0)
            for k in range(k0, j):
                s_l -= li[k - fi] * U[j][k - fj]
                s_u -= L[j][k - fj] * ui[k - fi]
            li[j - fi] = s_l / diag[j]
            ui[j - fi] = s_u
        d = a.get((i, i), 0.0)
        for k in range(fi, i):
            d -= li[k - fi] * ui[k - fi]
        if not abs(d) > PIVOT_RATIO * rowmax[i]:
            raise FactorTooLarge(f"the constant matrix B is singular or needs pivoting (pivot {d!r} "
                                 f"at row {perm[i]}); the C backend cannot factor it once")
        L.append(li)
        U.append(ui)
        diag.append(d)
    start = [0]
    for i in range(size):
        start.append(start[-1] + i - first[i])
    return EnvelopeFactor(size, perm, first, start, [x for row in L for x in row],
                          [x for row in U for x in row], [1.0 / d for d in diag])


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


def _assembler(name: str, kf: KernelFunctions, width: int, doc: str, has_edge_par: bool,
               add: bool = False) -> Assembler:
    roles = list(kf.kernel.roles)
    params = ", ".join([f"const double *{r}" for r in roles] + ["double *out"])
    a_args = [f"{r} + i * {name.upper()}_DIM" for r in roles]
    a_args += [f"{name}_agent_par[i]", "ca" if add else f"out + i * {width}"]
    agent_call = f"{name}_k_{kf.kernel.name}_agent({', '.join(a_args)})"
    edge_call = None
    if kf.edge is not None:
        e_args: list[str] = []
        for r in roles:
            if r == "v0":
                continue
            e_args += [f"{r} + a * {name.upper()}_DIM", f"{r} + b * {name.upper()}_DIM"]
        if has_edge_par:
            e_args.append(f"{name}_edge_par[i]")
        e_args += ["ci", "cj"]
        edge_call = f"{name}_k_{kf.kernel.name}_edge({', '.join(e_args)})"
    return Assembler(kf.kernel.name, params, width, agent_call, edge_call, doc, add)


_DOCS = {
    "step_rhs": "p^+(q_{k-1}, q_k) - p^-(q_k, q_k): the right-hand side of B (q_{k+1} - q_k) = ...",
    "start_rhs": "-p^-(q_0, q_0): with p_0 the right-hand side of B (q_1 - q_0) = ...",
    "p_initial": "p_0 = dL/dv(q_0, v_0)",
    "p_plus": "p^+(q_{k-1}, q_k) = D2 L_d(q_{k-1}, q_k) + F_d^+(q_{k-1}, q_k): the momentum p_k",
    "p_minus": "p^-(q_k, q_{k+1}) = -D1 L_d(q_k, q_{k+1}) - F_d^-(q_k, q_{k+1})",
    "energy": "discrete energy per agent (MATH.md section 5)",
    "energy_paper": "the paper's printed discrete energy per agent, h (T_i + sum_j V_ij)",
    "jacobian": "blocks of d p^-(q_k, q_{k+1}) / d q_{k+1}, row-major",
}


def c_context(spec: Spec, scheme: Scheme) -> dict[str, object]:
    """Everything the C templates need; every decision is made here."""
    system = scheme.system
    model = system.model
    sy = system.symbols
    name = spec.name
    d = spec.discretization
    step = float(d.step)
    s, n, n_edges = model.agents, model.dim, len(model.edges)
    explicit = scheme.explicit
    if not explicit and s * n > IMPLICIT_MAX_UNKNOWNS:
        raise ImplicitNotSupported(
            f"{name}: the implicit C stepper assembles a dense {s * n} x {s * n} Jacobian on the stack; "
            f"it supports s * n <= {IMPLICIT_MAX_UNKNOWNS} (here {s} x {n}); use the python backend")
    legendre = d.start.value == "legendre"
    energy_kernel = system.energy_paper if d.energy.value == "paper" else system.energy
    if explicit:
        # Increment form: B (q_{k+1} - q_k) = p^+ - p^-(q_k, q_k); keeps momentum to round-off.
        step_rhs, start_rhs = (replace(k, name=short) for k, short in
                               zip(system.increment_kernels(), ("step_rhs", "start_rhs")))
        unrolled = s + n_edges <= UNROLL_MAX_TERMS and s * n <= UNROLL_MAX_UNKNOWNS
        # The unrolled step replaces the looped right-hand side.
        looped = (([] if unrolled else [step_rhs]) + ([start_rhs] if legendre else [])
                  + [system.p_plus, energy_kernel])
    else:
        unrolled = False
        looped = [system.p_minus, system.p_plus, energy_kernel]
    if legendre:
        looped.append(system.p_initial)
    has_edge_par = bool(sy.edge_params) and n_edges > 0
    kfs = [kernel_functions(k, sy, step) for k in looped]
    if n_edges == 0:
        kfs = [KernelFunctions(kf.kernel, kf.agent, None) for kf in kfs]
    functions: list[ca.Function] = []
    for kf in kfs:
        functions.append(kf.agent)
        if kf.edge is not None:
            functions.append(kf.edge)
    jac_edge = False
    if not explicit:
        jf = kernel_functions(system.jacobian, sy, step)
        functions.append(jf.agent)
        if jf.edge is not None and n_edges > 0:
            functions.append(jf.edge)
            jac_edge = True
    if unrolled:
        functions.append(sx_step_function(scheme, step, "step_full"))
    assemblers = [_assembler(name, kf, 1 if kf.kernel.name.startswith("energy") else n,
                             _DOCS[kf.kernel.name], has_edge_par,
                             add=explicit and kf.kernel.name == "p_initial") for kf in kfs]

    factor = None
    if explicit:
        cm = constant_matrix(scheme, step)
        f = envelope_factor(cm.size, cm.entries)
        factor = {
            "size": f.size,
            "width": n if cm.kronecker else 1,
            "offdiag": len(f.l) > 0,
            "stored": len(f.l),
            "perm": _c_array(f.perm, 12, "int"),
            "identity": f.perm == list(range(f.size)),
            "first": _c_array(f.first, 12, "int"),
            "start": _c_array(f.start, 12, "int"),
            "l": _c_array(f.l),
            "u": _c_array(f.u),
            "inv_diag": _c_array(f.inv_diag),
            "kronecker": cm.kronecker,
            "pk": "k" if f.perm == list(range(f.size)) else f"{name}_lu_perm[k]",
            "pj": "j" if f.perm == list(range(f.size)) else f"{name}_lu_perm[j]",
        }
    agent_par = [_c_array([col[i] for col in model.agent.values], 8) for i in range(s)]
    edge_par = [_c_array([col[e] for col in model.edge.values], 8) for e in range(n_edges)] if has_edge_par else []
    return {
        "name": name,
        "NAME": name.upper(),
        "agents": s,
        "dim": n,
        "edge_count": n_edges,
        "step": _c_double(step),
        "scheme_class": scheme.scheme_class.value,
        "reason": scheme.reason,
        "order": scheme.order,
        "start": d.start.value,
        "legendre": legendre,
        "energy_name": d.energy.value,
        "energy_kernel": energy_kernel.name,
        "explicit": explicit,
        "unrolled": unrolled,
        "needs_solve": explicit and (legendre or not unrolled),
        "kernels_c": casadi_c(functions, f"{name}_k_"),
        "agent_param_count": len(sy.agent_params),
        "agent_param_names": ", ".join(str(p) for p in sy.agent_params),
        "edge_param_count": len(sy.edge_params),
        "edge_param_names": ", ".join(str(p) for p in sy.edge_params),
        "agent_par": agent_par,
        "edge_par": edge_par,
        "has_edge_par": has_edge_par,
        "edge_i": _c_array([e[0] for e in model.edges], 12, "int") if n_edges else [],
        "edge_j": _c_array([e[1] for e in model.edges], 12, "int") if n_edges else [],
        "has_edges": n_edges > 0,
        "assemblers": assemblers,
        "factor": factor,
        "jac_edge": jac_edge,
        "newton_tolerance": _c_double(float(d.newton.tolerance)),
        "newton_max_iterations": int(d.newton.max_iterations),
    }


def generate_c(spec: Spec, scheme: Scheme, preamble: str) -> dict[str, str]:
    """The stepper's ``<name>.c`` and ``<name>.h`` (module docstring)."""
    ctx = c_context(spec, scheme)
    header_preamble = preamble.replace("c/stepper.c.jinja", "c/stepper.h.jinja")
    return {
        f"{spec.name}.c": render("c/stepper.c.jinja", preamble=_comment(preamble), **ctx),
        f"{spec.name}.h": render("c/stepper.h.jinja", preamble=_comment(header_preamble), **ctx),
    }


def _comment(text: str) -> str:
    return text.replace("*/", "* /")
