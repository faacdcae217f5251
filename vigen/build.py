"""``vigen build``: from a spec to a folder of generated steppers, atomically.

The pipeline is ``spec -> model -> discrete -> scheme -> backends``; this module runs it
and writes ``OUT/<name>/``: ``<name>.py``, ``<name>.c``/``<name>.h`` (C backend),
``spec.yaml`` (the normalized spec), ``equations.md`` and ``manifest.json``.
The same spec gives the same bytes on every run, whatever ``PYTHONHASHSEED``.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from ._version import tool_versions
from .backends.c import files as c_backend
from .backends.python import files as python_files
from .consistency import ConsistencyReport, consistency_of
from .equations import equations_markdown
from .errors import ImplicitNotSupported, UserError
from .factor import FactorTooLarge, SingularMatrix
from .fsio import output_folder, write_folder
from .manifest import Manifest
from .model import directed_note
from .plan import Plan, make_plan
from .provenance import preamble
from .provenance import rule_json as _rule_json
from .scheme import Scheme, scheme_for
from .selfcheck import self_check
from .spec import load_spec, normalized_spec
from .spec_model import Discretization, Spec


@dataclass(frozen=True)
class Artifacts:
    """The files of one generated stepper folder, in memory, and the scheme they implement."""

    name: str
    files: dict[str, bytes]
    scheme: Scheme
    spec: Spec
    notes: tuple[str, ...] = ()


derive = scheme_for  # the name the rest of vigen used before the stages were split


def python_stepper_files(spec: Spec, plan: Plan, spec_sha: str) -> dict[str, bytes]:
    """``<name>.py`` and, for a large formation, the ``<name>.npz`` of its tables."""
    d = spec.discretization
    return python_files.files(plan, preamble(spec, python_files.TEMPLATE, spec_sha),
                              float(d.newton.tolerance), int(d.newton.max_iterations))


def extreme_values(spec: Spec, big: float = 1e100, small: float = 1e-100) -> list[str]:
    """``field = value`` for every number of ``spec`` whose size is extreme (nonzero and
    below ``small``, or above ``big``): the likely cause of an overflow in B or a kernel,
    which the numbers alone cannot attribute to one field."""
    out: list[str] = []

    def look(field: str, values: tuple[float, ...]) -> None:
        for k, v in enumerate(values):
            if v != 0 and not small <= abs(v) <= big:
                out.append(f"{field}[{k}] = {v!r}" if len(values) > 1 else f"{field} = {v!r}")

    look("agents.mass", spec.masses)
    look("potential.distance", spec.potential.distances)
    look("force.gain", spec.force.gains)
    look("discretization.step", (float(spec.discretization.step),))
    for where, term in (("potential", spec.potential), ("force", spec.force), ("lagrangian", spec.lagrangian),
                        ("agent_force", spec.agent_force)):
        for par in getattr(term, "parameters", ()) if term is not None else ():
            look(f"{where}.parameters.{par.name}", tuple(par.values))
    return out


def _with_cause(spec: Spec, exc: UserError) -> UserError:
    """``exc`` with the file and, where some numbers are extreme, which fields hold them."""
    text = str(exc)
    if not text.startswith(str(spec.source)):
        text = f"{spec.source}: {text}"
    fields = extreme_values(spec)
    if fields:
        text += "; the extreme values in the spec: " + ", ".join(fields[:6])
    return type(exc)(text)


def galerkin_consistency(d: Discretization) -> ConsistencyReport:
    """A Galerkin discrete Lagrangian is not Taylor-expanded (its inner control points are unknowns,
    docs/math.md section 13): it is consistent with the model by construction when its force rule
    is (the Gauss and Lobatto quadratures integrate constants exactly), and its order is measured."""
    assert d.galerkin is not None
    ok = d.galerkin.force is None or d.galerkin.force.consistent
    text = ("not expanded for a Galerkin discrete Lagrangian: consistent by construction "
            f"(docs/math.md section 13), {d.galerkin.describe()}")
    return ConsistencyReport(ok, text, text, "0" if ok else "the force rule is inconsistent", None, 1, "1")


def generate(spec: Spec) -> Artifacts:
    """Every file of the stepper folder for ``spec``, in memory (nothing is written)."""
    if spec.rigid is not None:  # rigid agents: the Lie group variational integrator (docs/math.md 14)
        from .rigid_build import generate_rigid

        rigid_files, rigid_scheme, rigid_notes = generate_rigid(spec)
        return Artifacts(spec.name, rigid_files, rigid_scheme, spec, rigid_notes)  # type: ignore[arg-type]
    spec_text, data_files = normalized_spec(spec)  # data files: the lists spec.yaml keeps in .npy files
    spec_sha = hashlib.sha256(spec_text.encode()).hexdigest()
    scheme = derive(spec)
    d = spec.discretization
    consistency = galerkin_consistency(d) if d.galerkin is not None else \
        consistency_of(scheme.system, extra_orders=0)  # leading order: cheap
    if not consistency.consistent and not d.allow_inconsistent:
        raise UserError(
            f"{spec.source}: discretization: the scheme is not consistent with the model; at leading "
            f"order it solves {consistency.scheme_equation} instead of {consistency.model_equation}; "
            "expected a consistent rule pair, or discretization.allow_inconsistent: true")
    try:
        plan = make_plan(spec, scheme)
    except (SingularMatrix, FactorTooLarge) as exc:
        raise _with_cause(spec, exc) from None
    files: dict[str, str] = {
        "spec.yaml": spec_text,
        "equations.md": equations_markdown(plan),
    }
    c_skipped: str | None = None
    try:
        files.update(c_backend.generate_c(plan, preamble(spec, "c/stepper.c.jinja", spec_sha),
                                          float(d.newton.tolerance), int(d.newton.max_iterations)))
    except ImplicitNotSupported as exc:  # over a C ceiling: the Python stepper is still built
        c_skipped = str(exc)
    except UserError as exc:  # e.g. a kernel constant that is not a finite double
        raise _with_cause(spec, exc) from None
    encoded = {k: v.encode() for k, v in files.items()}
    encoded.update(python_stepper_files(spec, plan, spec_sha))
    encoded.update(data_files)
    manifest = Manifest.create(
        name=spec.name, scheme=scheme.scheme_class.value, reason=scheme.reason, kronecker=scheme.kronecker,
        order=scheme.order, start=d.start.value, step=d.step, agents=spec.agents, dimension=spec.dimension,
        edges=len(spec.edges),
        rules={"lagrangian": _rule_json(d.lagrangian), "potential": _rule_json(d.potential_rule),
               "force": _rule_json(d.force)},
        preset=d.preset,
        consistency={"consistent": consistency.consistent, "equation": consistency.scheme_equation},
        energy=d.energy.value, c_backend="generated" if c_skipped is None else f"skipped: {c_skipped}",
        spec_sha256=spec_sha, tools=tool_versions(), files=encoded)
    encoded["manifest.json"] = manifest.to_json()
    notes: tuple[str, ...] = () if c_skipped is None else (f"no C stepper: {c_skipped}",)
    split = directed_note(scheme.system.model)
    if split is not None:
        notes = (split, *notes)
    return Artifacts(spec.name, encoded, scheme, spec, notes)


def build(spec_path: str | Path, out: str | Path = "generated",
          warn: Callable[[str], None] | None = None) -> Artifacts:
    """``vigen build SPEC -o OUT``: generate and write ``OUT/<name>/``.

    Spec warnings go to ``warn`` before any symbolic work.
    """
    # A bad OUT ("", /dev/null, FILE/sub, read-only) is exit 2 before any symbolic work.
    out_dir = output_folder(out, create=False)
    spec = load_spec(spec_path)
    for w in spec.warnings:
        if warn is not None:
            warn(w)
    target = out_dir / spec.name
    _refuse_foreign(target)
    art = generate(spec)
    # Never write a stepper that its own check would fail (vigen.selfcheck).
    if spec.rigid is not None:
        from .rigid_build import self_check_rigid

        notes = self_check_rigid(spec, art.files)
    else:
        notes = self_check(spec, art.files)
    write_folder(target, art.files)
    return replace(art, notes=art.notes + tuple(notes))


def _refuse_foreign(target: Path) -> None:
    """``OUT/<name>`` is replaced whole: refuse a non-empty folder that vigen did not write.

    A spec named ``tests`` or ``docs`` built with ``-o .`` must not replace ``./tests`` or a
    ``./docs`` that happens to hold some other program's ``manifest.json``: the folder must
    be empty, or hold a manifest that reads as a vigen stepper's of this name (its ``name``,
    ``scheme`` and ``files``; the bytes need not match, a stale or edited stepper folder is
    what a build replaces).
    """
    if not target.is_dir() or target.is_symlink():
        return
    names = {p.name for p in target.iterdir()}
    if not names:
        return
    problem = "not a vigen stepper folder (no manifest.json)"
    if "manifest.json" in names:
        try:
            with open(target / "manifest.json", "rb", opener=_nofollow) as fh:
                data = json.loads(fh.read(1 << 20).decode("utf-8"))
        except (OSError, ValueError):
            data = None
        ours = (isinstance(data, dict) and data.get("name") == target.name and isinstance(data.get("files"), dict)
                and data.get("scheme") in ("explicit-local", "explicit-global", "implicit"))
        if ours:
            assert isinstance(data, dict)
            # Everything in the folder must be the stepper's own: a user's results kept
            # beside it (a file, a folder) would be lost in the swap.
            listed = set(data["files"]) | {"manifest.json"}
            extra = sorted(n for n in names if n not in listed and not _bytecode_cache(target / n))
            if not extra:
                return
            shown = ", ".join(extra[:5]) + (", ..." if len(extra) > 5 else "")
            raise UserError(f"{target}: holds files that are not the stepper's ({shown}); a build replaces the "
                            "whole folder, so it would lose them; expected a stepper folder with only the files "
                            "its manifest.json lists (move the others away)")
        problem = "its manifest.json is not a vigen stepper's manifest for this name"
    raise UserError(f"{target}: a folder vigen did not write ({problem}); expected an output folder where "
                    "OUT/<name> is absent, empty or a stepper folder of that name")


def _bytecode_cache(path: Path) -> bool:
    """A ``__pycache__`` that Python made when someone imported the generated module: only
    ``.pyc`` files, safe to drop with the folder."""
    if path.name != "__pycache__" or path.is_symlink() or not path.is_dir():
        return False
    return all(p.suffix == ".pyc" and p.is_file() and not p.is_symlink() for p in path.iterdir())


def _nofollow(path: str, flags: int) -> int:
    return os.open(path, flags | os.O_NOFOLLOW | os.O_NONBLOCK)


def generate_from_folder(folder: Path) -> Artifacts:
    """Regenerate a stepper folder from the ``spec.yaml`` it holds (for ``vigen check``)."""
    return generate(load_spec(Path(folder) / "spec.yaml"))
