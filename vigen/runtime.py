"""Load a generated stepper folder behind one interface, whichever backend runs it."""

from __future__ import annotations

import hashlib
import importlib.util
import json
from pathlib import Path
from types import ModuleType
from typing import Any

from .errors import UserError

BACKENDS = ("python", "c", "casadi")


class Stepper:
    """The API of CONTRACT.md: ``AGENTS, DIM, STEP, start, step, simulate, momentum, energy``.

    ``module`` is the object that does the work (the generated Python module, the
    ctypes wrapper of the compiled C, or the CasADi wrapper).
    """

    def __init__(self, module: Any, backend: str, folder: Path, manifest: dict[str, Any]) -> None:
        self.module = module
        self.backend = backend
        self.folder = folder
        self.manifest = manifest
        self.AGENTS: int = module.AGENTS
        self.DIM: int = module.DIM
        self.STEP: float = module.STEP
        self.SCHEME: str = manifest["scheme"]
        self.ORDER: int = manifest["order"]
        self.NAME: str = manifest["name"]

    def start(self, q0: Any, v0: Any) -> Any:
        return self.module.start(q0, v0)

    def step(self, q_prev: Any, q: Any) -> Any:
        return self.module.step(q_prev, q)

    def simulate(self, q0: Any, v0: Any, steps: int) -> Any:
        return self.module.simulate(q0, v0, steps)

    def momentum(self, q_prev: Any, q: Any) -> Any:
        return self.module.momentum(q_prev, q)

    def energy(self, q: Any, q_next: Any) -> Any:
        return self.module.energy(q, q_next)

    def __getattr__(self, name: str) -> Any:  # extras: residual, energy_paper, simulate_batch...
        return getattr(self.module, name)

    def __repr__(self) -> str:
        return f"<vigen stepper {self.NAME!r} ({self.SCHEME}, {self.backend}) from {self.folder}>"


def read_manifest(folder: Path) -> dict[str, Any]:
    path = folder / "manifest.json"
    if not path.is_file():
        raise UserError(f"{folder}: not a vigen stepper folder (no manifest.json)")
    data: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    return data


def load_python_module(path: Path) -> ModuleType:
    """Import a generated module from its file, under a name unique to its content."""
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    spec = importlib.util.spec_from_file_location(f"_vigen_{path.stem}_{digest}", path)
    if spec is None or spec.loader is None:
        raise UserError(f"{path}: cannot be imported")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load(folder: str | Path, backend: str = "python") -> Stepper:
    """The stepper in ``folder`` (written by ``vigen build``) on the chosen backend."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    name = manifest["name"]
    if backend == "python":
        return Stepper(load_python_module(folder / f"{name}.py"), backend, folder, manifest)
    if backend == "c":
        from .backends.c.runtime import load_c

        return Stepper(load_c(folder, manifest), backend, folder, manifest)
    if backend == "casadi":
        from .backends.casadi.runtime import load_casadi

        return Stepper(load_casadi(folder, manifest), backend, folder, manifest)
    raise UserError(f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
