"""The stepper folder of a formation of rigid agents (docs/math.md section 14).

``vigen build`` takes this path when the spec's agents have inertias: the kernels of
:mod:`vigen.rigid_kernels`, the Python module (``templates/python/rigid.py.jinja``), the C stepper
(``templates/c/rigid.c.jinja``), ``equations.md`` and the manifest (``rigid: true``). The self check
(:func:`self_check_rigid`) runs the Python module and the C library against the hand-written
reference LGVI before anything is written.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import sympy as sp

from .errors import CompilerNotFound, StepFailure, VigenError
from .manifest import Manifest
from .rigid_kernels import RigidKernels, derive_rigid
from .spec_model import Spec

ORDER = 2
TOLERANCE = 1e-9
"""Agreement with the reference (relative, over the self check's steps) of a correct stepper:
both solve the same equations to round-off (the generated Newton stops within newton.tolerance)."""
C_TOLERANCE = 1e-11
"""Agreement of the C stepper with the Python module (relative): the same algorithm in doubles."""


@dataclass(frozen=True)
class RigidScheme:
    """What ``vigen build`` reports of a rigid stepper (the point-mass :class:`~vigen.scheme.Scheme`'s
    ``reason`` and ``order``)."""

    reason: str
    order: int = ORDER


def reason_of(spec: Spec, kernels: RigidKernels) -> str:
    """The one-line description ``vigen build`` prints and the manifest keeps."""
    attitude = ("F_k in SO(3) by Newton in Cayley coordinates per agent" if kernels.dim == 3
                else "the angle increment arcsin(g/J) per agent")
    pos = ("the chord velocity by Newton (velocity-dependent forces)" if kernels.velocity_forces
           else "the chord velocity in closed form")
    torque = "; the end torque by Newton" if kernels.implicit_torque else ""
    return (f"implicit: a Lie group variational integrator for {spec.agents} rigid agents in {kernels.dim}-D "
            f"(the trapezoidal split of Lee, Leok and McClamroch, docs/math.md section 14): each step solves "
            f"{attitude}, then {pos}{torque}; expected order {ORDER}")


def equations_markdown(spec: Spec, kernels: RigidKernels) -> str:
    """``equations.md``: the scheme and every kernel, in LaTeX."""
    lines = [f"# {spec.name}: the equations of the rigid formation", "",
             "The trapezoidal split of the Lie group variational integrator (docs/math.md section 14):", "",
             "$$h\\,\\hat\\Pi_k + \\tfrac{h^2}{2}\\hat M_k = F_k J_d - J_d F_k^T,\\quad R_{k+1} = R_k F_k,$$",
             "$$m u = p_k + \\tfrac h2 (f_k + F(q_k, u)),\\quad q_{k+1} = q_k + h u,\\quad "
             "p_{k+1} = m u + \\tfrac h2 (f_{k+1} + F(q_{k+1}, u)),$$",
             "$$\\Pi_{k+1} = F_k^T \\Pi_k + \\tfrac h2 F_k^T M_k + \\tfrac h2 M_{k+1},\\quad "
             "J_d = \\tfrac12 \\operatorname{tr}(J) I - J.$$", "",
             "Kernels (one agent or one edge; attitudes as `R` row-major in 3-D, the angle in 2-D):", ""]
    for kern in kernels.kernels:
        lines.append(f"## `{kern.name}` (per {kern.per})")
        lines.append("")
        if kern.zero:
            lines += ["Zero for this spec.", ""]
            continue
        names = ", ".join(f"`{n}`" for n, _ in kern.inputs)
        lines += [f"Inputs {names}; parameters {', '.join(map(str, kern.params)) or 'none'}.", ""]
        for name, out in kern.outputs:
            if all(e == 0 for e in out):
                lines.append(f"- `{name}` = 0")
                continue
            body = ", ".join(sp.latex(e) for e in out)
            lines.append(f"- `{name}`: $\\left({body}\\right)$")
        lines.append("")
    return "\n".join(lines).rstrip("\n") + "\n"


def generate_rigid(spec: Spec) -> tuple[dict[str, bytes], RigidScheme, tuple[str, ...]]:
    """Every file of the folder (in memory), the scheme report and the notes."""
    from ._version import tool_versions
    from .backends.c.rigid_files import generate_rigid_c, rigid_unsupported
    from .backends.python.rigid_files import generate_python
    from .provenance import preamble, rule_json
    from .spec import normalized_spec

    spec_text, data_files = normalized_spec(spec)
    spec_sha = hashlib.sha256(spec_text.encode()).hexdigest()
    kernels = derive_rigid(spec)
    rigid = spec.rigid
    assert rigid is not None
    d = spec.discretization
    reason = reason_of(spec, kernels)
    common = dict(name=spec.name, step=d.step, masses=spec.masses, inertias=rigid.inertias, edges=spec.edges,
                  newton_tolerance=float(d.newton.tolerance), newton_max_iterations=int(d.newton.max_iterations),
                  reason=reason)
    files: dict[str, bytes] = {"spec.yaml": spec_text.encode(),
                               "equations.md": equations_markdown(spec, kernels).encode()}
    files[f"{spec.name}.py"] = generate_python(
        kernels, preamble=preamble(spec, "python/rigid.py.jinja", spec_sha), **common).encode()  # type: ignore[arg-type]
    skipped = rigid_unsupported(kernels, spec.agents, spec.dimension)
    if skipped is None:
        c_files = generate_rigid_c(kernels, preamble=preamble(spec, "c/rigid.c.jinja", spec_sha),
                                   **common)  # type: ignore[arg-type]
        files.update({k: v.encode() for k, v in c_files.items()})
    files.update(data_files)
    manifest = Manifest.create(
        name=spec.name, scheme="implicit", reason=reason, kronecker=False, order=ORDER, start=d.start.value,
        step=d.step, agents=spec.agents, dimension=spec.dimension, edges=len(spec.edges),
        rules={k: rule_json(r) for k, r in (("lagrangian", d.lagrangian), ("potential", d.potential_rule),
                                             ("force", d.force))},
        preset=None, consistency={"consistent": True, "equation": "the trapezoidal split (docs/math.md 14)"},
        energy=d.energy.value, c_backend="generated" if skipped is None else f"skipped: {skipped}",
        spec_sha256=spec_sha, tools=tool_versions(), files=files, rigid=True)
    files["manifest.json"] = manifest.to_json()
    notes = () if skipped is None else (f"no C stepper: {skipped}",)
    return files, RigidScheme(reason), notes


def self_check_rigid(spec: Spec, files: dict[str, bytes]) -> list[str]:
    """Run the generated Python module (and the C library, with a compiler) against the reference LGVI
    for a few steps from the spec's initial data; raise VigenError on a wrong stepper."""
    import tempfile
    from pathlib import Path

    from .fsio import private_temp_folder
    from .rigid_verify import compare, initial_data
    from .runtime import load_python_module
    from .selfcheck import quiet_numbers

    notes: list[str] = []
    name = spec.name
    with quiet_numbers(), tempfile.TemporaryDirectory(prefix="check-", dir=private_temp_folder("selfcheck")) as tmp:
        folder = Path(tmp)
        for fname, blob in files.items():
            (folder / fname).write_bytes(blob)
        module = load_python_module(folder / f"{name}.py", files[f"{name}.py"])
        data = initial_data(spec)
        try:
            report = compare(module, spec, data=data)
        except StepFailure as exc:
            return [f"not verified: from the initial data the first steps fail ({exc})"]
        if not report.worst <= TOLERANCE:
            raise VigenError(f"{spec.source}: internal error: the generated rigid stepper disagrees with the "
                             f"reference LGVI ({report.line()}); this is a vigen bug, nothing was written")
        if f"{name}.c" in files:
            try:
                from .backends.c.rigid_runtime import CRigidStepper

                c = CRigidStepper.from_files(folder, name)
            except CompilerNotFound as exc:
                notes.append(f"the C stepper was not compiled ({exc})")
                return notes
            q0, v0, R0, W0 = data
            got = c.trajectory(q0, v0, 12, R0, W0)
            want = module.trajectory(q0, v0, 12, R0, W0)
            gap = max(_rel(getattr(got, k), getattr(want, k)) for k in ("q", "p", "R", "Pi"))
            if not gap <= C_TOLERANCE:
                raise VigenError(f"{spec.source}: internal error: the C rigid stepper disagrees with the Python "
                                 f"module by {gap:.1e} (relative); this is a vigen bug, nothing was written")
    return notes


def _rel(a: object, b: object) -> float:
    import numpy as np

    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.max(np.abs(x - y))) / max(float(np.max(np.abs(y))), 1.0)
