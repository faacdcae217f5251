"""``vigen check``: generated steppers are fresh (same bytes) and correct (same numbers).

One golden mechanism: every stepper folder under a directory is regenerated in memory
from the ``spec.yaml`` it holds; any byte that differs is reported as a unified diff.
Each stepper is then imported (and, for C, compiled) and checked against the
hand-written reference (:mod:`vigen.verify`).
"""

from __future__ import annotations

import difflib
import types
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .build import generate_from_folder
from .derivative_verify import DerivativeReport, derivative_report
from .errors import CheckFailure, StepFailure, UserError
from .manifest import read_manifest
from .rigid_verify import RigidReport
from .runtime import load
from .selfcheck import iteration_slack, quiet_numbers, unverifiable
from .spec_model import Spec
from .sweep_verify import SweepReport
from .verify import Report, cross_verify, initial_data, verify


@dataclass
class CheckResult:
    folder: Path
    diffs: list[str] = field(default_factory=list)
    reports: list[Report | SweepReport | DerivativeReport | RigidReport] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    """What could not be checked and why (the build's self check says the same): not failures."""

    @property
    def ok(self) -> bool:
        return not self.diffs and not self.failures


def position_form_floor(spec: Spec, stepper: Any) -> float:
    """The relative round-off of a composed or Galerkin stepper's position form: its momentum
    between two positions q_{k-1}, q_k is found from their difference, so it carries
    eps max|q| / max|q_k - q_{k-1}| (relative), and so do its step, momentum and drift beside
    another algorithm's (the reference's shooting). 100 times that; 0 for other steppers (their
    figures are the same formula's in every backend). 1e-11 at the paper's h = 0.005, 1e-7 at
    h = 1e-6 (docs/math.md section 12.3)."""
    d = spec.discretization
    if d.composition is None and d.galerkin is None:
        return 0.0
    q0, v0 = initial_data(spec)
    try:
        traj = np.asarray(stepper.simulate(q0, v0, 1))
    except StepFailure:
        return 0.0
    moved = float(np.max(np.abs(traj[1] - traj[0])))
    if moved == 0.0:
        return 0.0
    return 100.0 * float(np.finfo(np.float64).eps) * float(np.max(np.abs(traj))) / moved


def _foreign_folders(folder: Path) -> list[str]:
    """The folders inside a stepper folder, which has none of its own: each is a difference,
    but for a ``__pycache__`` whose every ``.pyc`` is this interpreter's compilation of one of
    the folder's modules (a direct ``import`` of the module writes one, and imports it before
    the source when its header says so: a forged one would run instead of the checked code).
    Called once the files matched a rebuild."""
    out = []
    for path in sorted(folder.iterdir()):
        if path.is_symlink() or not path.is_dir():
            continue
        if path.name != "__pycache__":
            out.append(f"{path.name}/: a folder the stepper does not have\n")
            continue
        for pyc in sorted(path.iterdir()):
            problem = _bytecode_problem(folder, pyc)
            if problem is not None:
                out.append(f"__pycache__/{pyc.name}: {problem} (delete __pycache__)\n")
    return out


def _bytecode_problem(folder: Path, pyc: Path) -> str | None:
    """None when ``pyc`` is the compilation of its module in ``folder`` by this interpreter: its
    code object and the one compiled from the (checked) source under the same file name marshal
    to the same bytes. (Comparing the .pyc's bytes with a fresh compilation's is not enough:
    marshal's output depends on reference counts.)"""
    import importlib.util
    import marshal
    import sys

    stem, _, rest = pyc.name.partition(".")
    tag = sys.implementation.cache_tag
    source = folder / f"{stem}.py"
    if pyc.is_symlink() or not pyc.is_file() or pyc.suffix != ".pyc" or not source.is_file():
        return "not the bytecode of a module of the folder"
    if not rest.startswith(f"{tag}."):
        return f"bytecode of another interpreter than {tag}, which this check cannot verify"
    level = rest[len(tag) + 1:-len(".pyc")]
    optimize = int(level[len("opt-"):]) if level.startswith("opt-") and level[len("opt-"):].isdigit() else 0
    data = pyc.read_bytes()
    if data[:4] != importlib.util.MAGIC_NUMBER:
        return "not this interpreter's bytecode"
    try:
        code = marshal.loads(data[16:])
        if not isinstance(code, types.CodeType):
            return "not a module's bytecode"
        want = compile(source.read_bytes(), code.co_filename, "exec", dont_inherit=True, optimize=optimize)
    except (ValueError, EOFError, TypeError, SyntaxError):
        return "not readable bytecode"
    if marshal.dumps(code) != marshal.dumps(want):
        return f"not the compilation of {source.name}"
    return None


def stepper_folders(root: Path) -> list[Path]:
    """Every folder under ``root`` (or ``root`` itself) holding a manifest.json."""
    root = Path(root)
    if (root / "manifest.json").is_file():
        return [root]
    return sorted(p.parent for p in root.glob("*/manifest.json"))


def _diff(name: str, old: bytes | None, new: bytes | None) -> str:
    a = [] if old is None else old.decode("utf-8", "replace").splitlines(keepends=True)
    b = [] if new is None else new.decode("utf-8", "replace").splitlines(keepends=True)
    return "".join(difflib.unified_diff(a, b, f"{name} (on disk)", f"{name} (rebuilt)", n=2))


def check_folder(folder: Path, backends: tuple[str, ...] = ("python", "c"), steps: int = 200) -> CheckResult:
    """Rebuild the folder from its spec.yaml, diff the bytes, verify every backend (numbers).

    Whatever goes wrong in one folder fails that folder, not the whole run: an unexpected
    exception is one line of its result (``internal error: ...``)."""
    with quiet_numbers():
        try:
            return _check_folder(folder, backends, steps)
        except Exception as exc:  # noqa: BLE001  (one folder's failure, reported, not raised)
            return CheckResult(folder, failures=[f"internal error: {type(exc).__name__}: {' '.join(str(exc).split())}"])


def _check_folder(folder: Path, backends: tuple[str, ...], steps: int) -> CheckResult:
    result = CheckResult(folder)
    try:
        read_manifest(folder)  # what the folder says about itself is validated first
        art = generate_from_folder(folder)
    except UserError as exc:  # a broken spec.yaml fails this folder, not the whole check
        result.failures.append(str(exc))
        return result
    on_disk = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    for name in sorted(set(on_disk) | set(art.files)):
        old, new = on_disk.get(name), art.files.get(name)
        if old != new:
            result.diffs.append(_diff(name, old, new) or f"{name}: differs\n")
    if not result.diffs:  # (the sources are a rebuild's: compiling them is safe)
        result.diffs += _foreign_folders(folder)
    if result.diffs:
        return result
    if art.spec.rigid is not None:
        return _check_rigid(folder, art.spec, backends, steps, result)
    baseline = None
    for backend in backends:
        if backend == "c" and f"{art.name}.c" not in art.files:
            continue
        stepper = load(folder, backend=backend)
        n = steps
        while True:
            try:
                try:
                    report = verify(stepper, art.spec, steps=n)
                except CheckFailure:
                    # The hand-written reference cannot model this spec (e.g. a kinetic term
                    # other than m|v|^2/2): check the DEL residual of the kernels and agreement
                    # across backends instead, as the build's self check does.
                    if baseline is None:
                        baseline = load(folder, backend="python")
                    report = cross_verify(stepper, baseline, art.spec, steps=n)
                break
            except StepFailure as exc:
                # The spec's initial data blow up (the stepper says so, as it must): verify the
                # steps before the failure, as the build's self check does.
                shorter = min(n - 1, max(exc.step, 0) - 2)
                if shorter < 2:
                    result.notes.append(f"[{backend}] {unverifiable(art.spec, exc)}")
                    report = None
                    break
                n = shorter
        if report is None:
            continue
        report = replace(report, slack=max(iteration_slack(art.spec, stepper), position_form_floor(art.spec, stepper)))
        result.reports.append(report)
        if not report.ok():
            result.failures.append(f"verification failed: {report.line()}")
        try:
            derivatives = derivative_report(stepper, art.spec)
        except StepFailure as exc:  # initial data that blow up within two steps
            derivatives = None
            result.notes.append(f"[{backend} jacobian] {unverifiable(art.spec, exc)}")
        if derivatives is not None:
            result.reports.append(derivatives)
            if not derivatives.ok():
                result.failures.append(f"derivatives: {derivatives.line()}")
        if backend == "c":
            from .sweep_verify import sweep_report  # noqa: I001

            sweep = sweep_report(folder, art.spec)
            if sweep is not None:
                result.reports.append(sweep)
                if not sweep.ok():
                    result.failures.append(f"sweep kernel: {sweep.line()}: " + "; ".join(sweep.problems[:5]))
    return result


def _check_rigid(folder: Path, spec: Spec, backends: tuple[str, ...], steps: int, result: CheckResult) -> CheckResult:
    """A rigid folder's backends against the reference LGVI (:mod:`vigen.rigid_verify`)."""
    from .rigid_verify import compare
    from .runtime import load_rigid

    manifest = read_manifest(folder)
    for backend in backends:
        if not manifest.supports(backend):
            continue
        stepper = load_rigid(folder, backend)
        try:
            report = replace(compare(stepper, spec, steps), label=f"[{backend}] {spec.name}")
        except StepFailure as exc:
            result.notes.append(f"[{backend}] not verified: from the initial data the first steps fail ({exc})")
            continue
        result.reports.append(report)
        if not report.ok():
            result.failures.append(f"verification failed: {report.line()}")
    return result
