"""``vigen check``: generated steppers are fresh (same bytes) and correct (same numbers).

One golden mechanism: every stepper folder under a directory is regenerated in memory
from the ``spec.yaml`` it holds; any byte that differs is reported as a unified diff.
Each stepper is then imported (and, for C, compiled) and checked against the
hand-written reference (:mod:`vigen.verify`).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field, replace
from pathlib import Path

from .build import generate_from_folder
from .derivative_verify import DerivativeReport, derivative_report
from .errors import CheckFailure, StepFailure, UserError
from .manifest import read_manifest
from .runtime import load
from .selfcheck import iteration_slack, quiet_numbers, unverifiable
from .sweep_verify import SweepReport
from .verify import Report, cross_verify, verify


@dataclass
class CheckResult:
    folder: Path
    diffs: list[str] = field(default_factory=list)
    reports: list[Report | SweepReport | DerivativeReport] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    """What could not be checked and why (the build's self check says the same): not failures."""

    @property
    def ok(self) -> bool:
        return not self.diffs and not self.failures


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
    if result.diffs:
        return result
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
        report = replace(report, slack=iteration_slack(art.spec, stepper))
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
