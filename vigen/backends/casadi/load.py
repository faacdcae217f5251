"""Loading a folder on the CasADi backend: the plain, composed or Galerkin stepper of its spec.

Apart from :mod:`.runtime` (the plain stepper) and :mod:`.compose` (the composed layer, which
builds on it), so that neither imports the other back.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ...errors import VigenError
from ...plan import make_plan
from .compose import ComposedCasadiStepper, GalerkinCasadiStepper
from .runtime import CasadiStepper


def load_casadi(folder: str | Path, manifest: dict[str, Any]) -> CasadiStepper:
    """The stepper of ``folder`` on CasADi, planned again from the folder's ``spec.yaml``; a
    composed spec (``discretization.composition``) gives the composed map's stepper
    (:class:`vigen.backends.casadi.compose.ComposedCasadiStepper`), a Galerkin spec
    (``discretization.lagrangian: {galerkin: ...}``) its subclass
    :class:`~vigen.backends.casadi.compose.GalerkinCasadiStepper`."""
    from ...scheme import scheme_for
    from ...spec import parse_spec_text

    folder = Path(folder)
    path = folder / "spec.yaml"
    if not path.is_file():
        raise VigenError(f"{folder}: no spec.yaml to derive the CasADi stepper from")
    spec = parse_spec_text(path.read_text(encoding="utf-8"), str(path))
    scheme = scheme_for(spec)
    said = manifest.get("scheme")
    if said is not None and scheme.scheme_class.value != said:
        raise VigenError(f"{folder}: manifest says {said!r} but spec.yaml derives "
                         f"{scheme.scheme_class.value!r}; rebuild the folder")
    d = spec.discretization
    plan = make_plan(spec, scheme)
    kind: type[CasadiStepper] = CasadiStepper
    if plan.galerkin is not None:  # docs/math.md section 13: one stage of the augmented formation
        kind = GalerkinCasadiStepper
    elif plan.composition is not None:  # docs/math.md section 12: the composed map of the base
        kind = ComposedCasadiStepper
    stepper = kind(plan, float(d.newton.tolerance), int(d.newton.max_iterations))
    stepper.spec, stepper.scheme = spec, scheme  # to plan the same scheme at another step
    return stepper
