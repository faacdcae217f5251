"""Regions of attraction: many runs of a stepper, each until it settles, classified.

``vigen sweep SPEC -o OUT`` and :func:`sweep` (docs/contract.md sections 2.8 and 3.6,
docs/math.md section 8). The work is cut into chunks of ``chunk`` samples; chunk ``c``
draws its initial states (and varied parameters) from its own seed,
``SeedSequence(seed, spawn_key=(c,))``, and runs in the generated C sweep kernel
(``<name>_sweep``, contract section 4.6). So a sample's result depends only on the seed,
its index and the settings: not on the number of threads, of Dask workers, on which
worker ran which chunk, nor on an interrupted run resumed (``--resume``) or a worker
lost and its chunk recomputed.

Chunks run in this process (the threaded kernel: the default, measured faster than a
local Dask cluster on one machine, benchmarks/bench_sweep.py), on an embedded
``LocalCluster`` (``workers``), or on a Dask scheduler (``scheduler``), whose workers
compile the stepper from the C source shipped with the tasks (:func:`run_chunk`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import stat
import sys
import tempfile
import threading
import time
import zipfile
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._version import __version__, tool_versions
from .backends.c.sweep import OUTCOMES  # noqa: E402  (names by code: <NAME>_SWEEP_TARGET .. _FAILED)
from .errors import Interrupted, UserError, VigenError

DEFAULT_CHUNK = 65536
"""Samples per chunk (the unit of resumption, of Dask tasks and of progress) for formations
of up to :data:`CHUNK_VALUES` / 65536 values; larger ones get fewer, so that a chunk (and
the wait for Ctrl-C to be seen, which happens between chunks) stays short."""
CHUNK_VALUES = 4_000_000
"""The default chunk holds about this many state values: ``min(65536, CHUNK_VALUES // (s n))``."""

MAX_VALUES = 100_000_000
"""At most samples * agents * dim values per state array (4 of them are kept: 3.2 GB)."""

_BOUNDS = {"m": "positive", "d": "positive", "h": "positive", "w": "nonnegative"}
_OURS = frozenset({"sweep.npz", "sweep.json", "outcomes.png", "basin.png"})


@dataclass(frozen=True)
class Vary:
    """A run-time parameter drawn uniformly from [lo, hi] per sample (``--vary NAME=LO:HI``)."""

    name: str
    lo: float
    hi: float


@dataclass(frozen=True)
class SweepSettings:
    """Everything that decides a sweep's numbers (and so its chunks' identity)."""

    samples: int
    seed: int
    steps: int
    check_every: int
    early_exit: bool
    q_spread: float
    v_spread: float
    distribution: str
    vary: tuple[Vary, ...]
    shape_tol: float
    speed_tol: float
    bound: float
    chunk: int
    slice_agent: int | None
    grid: int
    target: tuple[float, ...] | None

    def key(self, spec_sha: str) -> str:
        """The identity of the chunks these settings make from the spec ``spec_sha``."""
        text = json.dumps({"settings": self.to_json(), "spec": spec_sha, "vigen": __version__}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["vary"] = [asdict(v) for v in self.vary]
        d["target"] = list(self.target) if self.target is not None else None
        return d


@dataclass
class SweepOutcome:
    """A finished sweep: the arrays of ``sweep.npz`` and the summary of ``sweep.json``."""

    name: str
    arrays: dict[str, NDArray[Any]]
    summary: dict[str, Any]
    files: tuple[str, ...] = ()

    def __getitem__(self, key: str) -> NDArray[Any]:
        return self.arrays[key]

    @property
    def outcome_names(self) -> tuple[str, ...]:
        return OUTCOMES


# ------------------------------------------------------------------ settings


_NUMBER = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?", re.ASCII)


def parse_vary(text: str) -> Vary:
    """``NAME=LO:HI`` -> :class:`Vary` (UserError for anything else)."""
    name, eq, rng = text.partition("=")
    lo_s, colon, hi_s = rng.partition(":")
    if not eq or not colon or not name.strip():
        raise UserError(f"--vary {text!r}: expected NAME=LO:HI, e.g. d=8:12")
    ends = []
    for end, part in (("LO", lo_s), ("HI", hi_s)):
        if not _NUMBER.fullmatch(part.strip()):  # float() would also take 1_0 and other digits
            raise UserError(f"--vary {text!r}: {end} = {part!r} is not a finite number; expected NAME=LO:HI, "
                            "e.g. d=8:12")
        ends.append(float(part))
    return Vary(name.strip(), ends[0], ends[1])


def _finite(value: Any, what: str, low: float | None = None, strict: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise UserError(f"{what}: expected a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v) or (low is not None and (v <= low if strict else v < low)):
        rel = ">" if strict else ">="
        raise UserError(f"{what}: {value!r} is not a finite number{'' if low is None else f' {rel} {low:g}'}")
    return v


def _integer(value: Any, what: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise UserError(f"{what}: expected an integer, got {type(value).__name__} {value!r}")
    v = int(value)
    if not low <= v <= high:
        raise UserError(f"{what}: {v} is out of range; expected {low} .. {high}")
    return v


# ------------------------------------------------------------------ the stepper


@dataclass(frozen=True)
class Bundle:
    """What a worker needs to run chunks: the C stepper's sources and how to draw samples.

    ``base_q``/``base_v`` (s, n) are the centres of the sampling box; ``targets`` the edges'
    target lengths (None: a varied ``d`` gives them per sample).
    """

    name: str
    c_source: bytes
    h_source: bytes
    settings: SweepSettings
    base_q: tuple[tuple[float, ...], ...]
    base_v: tuple[tuple[float, ...], ...]
    targets: tuple[float, ...] | None
    edges: int
    vigen: str = __version__

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.base_q), len(self.base_q[0])

    @property
    def key(self) -> str:
        return hashlib.sha256(self.c_source + b"\0" + self.h_source).hexdigest()


def _check_vary(spec: Any, vary: Sequence[Vary]) -> None:
    """Each varied name names exactly one parameter of ``spec`` (the rules of ``runtime``,
    contract 1.17), once, with a range inside the parameter's bound."""
    from .spec import RUNTIME_BUILTINS, runtime_places

    places = runtime_places(spec)
    bounds = {"h": "positive", "m": "positive", "d": "positive", "w": "nonnegative"}
    seen: set[str] = set()
    for v in vary:
        if v.name in seen:
            raise UserError(f"--vary {v.name}: given twice; expected each parameter once")
        seen.add(v.name)
        if v.name not in places:
            raise UserError(f"--vary {v.name}: not a parameter of {spec.name}; expected one of: "
                            f"{', '.join(sorted(places))}")
        if len(places[v.name]) > 1:
            raise UserError(f"--vary {v.name}: ambiguous, it names {' and '.join(places[v.name])}; expected the "
                            "name of one parameter (rename the other in the spec)")
        for end, val in (("LO", v.lo), ("HI", v.hi)):
            _finite(val, f"--vary {v.name} {end}")
        if not v.lo <= v.hi:
            raise UserError(f"--vary {v.name}={v.lo:g}:{v.hi:g}: LO is above HI; expected LO <= HI")
        builtin = v.name in RUNTIME_BUILTINS and places[v.name][0] == RUNTIME_BUILTINS[v.name]
        bound = bounds[v.name] if builtin else "finite"  # an expression parameter: any finite value
        if (bound == "positive" and v.lo <= 0) or (bound == "nonnegative" and v.lo < 0):
            raise UserError(f"--vary {v.name}={v.lo:g}:{v.hi:g}: {v.name} must be {bound}; expected LO "
                            f"{'> 0' if bound == 'positive' else '>= 0'}")


def vary_meanings(spec: Any, vary: Sequence[Vary]) -> dict[str, str]:
    """What each varied name is, for sweep.json (``w``: the consensus gain, ...)."""
    from .spec import runtime_places

    places = runtime_places(spec)
    return {v.name: places[v.name][0] for v in vary}


def _code_identity() -> str:
    """The sha256 of vigen's own code and templates: generated sources depend on nothing else
    (besides the spec and the pinned sympy and casadi)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    from .templating import template_dir

    for folder, pattern in ((root, "**/*.py"), (root, "**/*.c"), (template_dir(), "**/*.jinja")):
        for path in sorted(folder.glob(pattern)):
            h.update(str(path.relative_to(folder)).encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def _source_cache_path(spec: Any) -> Path | None:
    """Where the C sources of ``spec`` are kept between sweeps (the C compile cache's folder)."""
    from .backends.c.compile import _cache_root
    from .spec import normalized_spec

    text, _ = normalized_spec(spec)
    parts = [text, _code_identity(), *tool_versions().values()]
    key = hashlib.sha256("\0".join(parts).encode()).hexdigest()
    try:
        root = _cache_root() / "sweep-sources"
        root.mkdir(mode=0o700, exist_ok=True)
    except (OSError, UserError, VigenError):
        return None
    return root / f"{spec.name}-{key[:40]}.json"


def _stepper_sources(spec: Any) -> tuple[bytes, bytes]:
    """The C stepper of ``spec`` (with its run-time names): ``<name>.c``, ``<name>.h``.

    Generated once per spec and vigen code, then read from the cache (a sweep run again
    skips the symbolic work); a cache file that is not a regular file of this stepper's
    sources is ignored and rewritten."""
    from .fsio import read_at_most

    path = _source_cache_path(spec)
    if path is not None:
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError, UnicodeError):
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
            try:
                if not os.fstat(fd).st_size or not stat.S_ISREG(os.fstat(fd).st_mode):
                    raise ValueError("not a regular file")
                data = json.loads(read_at_most(fd, 1 << 30).decode())
            finally:
                os.close(fd)
            c_src, h_src = data["c"].encode(), data["h"].encode()
            if data["name"] == spec.name and f"{spec.name.upper()}_SWEEP_LANES".encode() in h_src:
                return c_src, h_src
    from .build import generate

    art = generate(spec)
    c_name, h_name = f"{spec.name}.c", f"{spec.name}.h"
    if c_name not in art.files:
        note = "; ".join(art.notes) or "no C stepper"
        raise UserError(f"{spec.source}: the sweep runs the C stepper, and this spec has none ({note})")
    if path is not None:
        blob = json.dumps({"name": spec.name, "c": art.files[c_name].decode(), "h": art.files[h_name].decode()})
        with contextlib.suppress(OSError):
            _write_atomic(path, lambda fh: fh.write(blob.encode()))
    return art.files[c_name], art.files[h_name]


_LIBRARIES: dict[str, Any] = {}
"""Sweep kernels loaded in this process, by :attr:`Bundle.key` (workers reuse theirs)."""


def kernel_for(bundle: Bundle) -> Any:
    """The compiled sweep kernel of ``bundle`` (compiled once per machine: the C cache)."""
    hit = _LIBRARIES.get(bundle.key)
    if hit is not None:
        return hit
    from .backends.c.sweep import sweep_library

    with tempfile.TemporaryDirectory(prefix="vigen-sweep-") as tmp:
        folder = Path(tmp)
        (folder / f"{bundle.name}.c").write_bytes(bundle.c_source)
        (folder / f"{bundle.name}.h").write_bytes(bundle.h_source)
        kernel = sweep_library(folder, bundle.name)
    _LIBRARIES[bundle.key] = kernel
    return kernel


# ------------------------------------------------------------------ samples


def chunk_count(settings: SweepSettings) -> int:
    return (settings.samples + settings.chunk - 1) // settings.chunk


def chunk_range(settings: SweepSettings, index: int) -> tuple[int, int]:
    lo = index * settings.chunk
    return lo, min(settings.samples, lo + settings.chunk)


def draw(bundle: Bundle, index: int) -> tuple[NDArray[np.float64], NDArray[np.float64], dict[str, NDArray[np.float64]]]:
    """The initial states (m, s, n) and varied parameter values (m,) of chunk ``index``.

    Random samples: ``q0 = base_q + q_spread * X``, ``v0 = base_v + v_spread * Y`` with X, Y
    uniform on [-1, 1] (or standard normal), then each varied parameter uniform on
    [lo, hi], drawn in that order from ``SeedSequence(seed, spawn_key=(index,))``. A slice
    (``slice_agent``) is the grid: sample ``g = r * grid + c`` puts the agent at
    ``base + q_spread * (-1 + 2 c / (grid - 1), -1 + 2 r / (grid - 1))`` in its first two
    coordinates, every other value at its base.
    """
    st = bundle.settings
    lo, hi = chunk_range(st, index)
    m = hi - lo
    s, n = bundle.shape
    base_q = np.asarray(bundle.base_q, dtype=np.float64)
    base_v = np.asarray(bundle.base_v, dtype=np.float64)
    if st.slice_agent is not None:
        g = np.arange(lo, hi)
        axis = np.linspace(-1.0, 1.0, st.grid)
        q0 = np.broadcast_to(base_q, (m, s, n)).copy()
        q0[:, st.slice_agent, 0] += st.q_spread * axis[g % st.grid]
        q0[:, st.slice_agent, 1] += st.q_spread * axis[g // st.grid]
        v0 = np.broadcast_to(base_v, (m, s, n)).copy()
        return q0, v0, {}
    rng = np.random.default_rng(np.random.SeedSequence(st.seed, spawn_key=(index,)))
    if st.distribution == "normal":
        x, y = rng.standard_normal((m, s, n)), rng.standard_normal((m, s, n))
    else:
        x, y = rng.uniform(-1.0, 1.0, (m, s, n)), rng.uniform(-1.0, 1.0, (m, s, n))
    q0 = base_q + st.q_spread * x
    v0 = base_v + st.v_spread * y
    values = {v.name: rng.uniform(v.lo, v.hi, m) if v.hi > v.lo else np.full(m, v.lo) for v in st.vary}
    return q0, v0, values


def run_samples(bundle: Bundle, q0: NDArray[np.float64], v0: NDArray[np.float64],
                values: dict[str, NDArray[np.float64]], threads: int = 1,
                out: dict[str, NDArray[Any]] | None = None) -> Any:
    """Runs from (q0, v0) (m, s, n) with the varied values (m,) each, in the C kernel."""
    kernel = kernel_for(bundle)
    st = bundle.settings
    m = q0.shape[0]
    params = None
    if st.vary:
        # Every run gets the stepper's default parameters with the varied ones written in.
        stepper = kernel.stepper
        params = np.empty((m, stepper.params_size))
        params[:] = stepper._pack(stepper.params())
        at, pos = {}, 0
        for name, kind, _ in stepper.fields:
            count = stepper._count_of(kind)
            at[name] = (pos, count)
            pos += count
        for v in st.vary:
            p, c = at[v.name]
            params[:, p:p + c] = values[v.name][:, None]
    if bundle.targets is None:
        targets = np.ascontiguousarray(np.repeat(values["d"][:, None], bundle.edges, axis=1))
        stride = bundle.edges
    else:
        targets = np.asarray(bundle.targets, dtype=np.float64)
        stride = 0
    return kernel.run(np.ascontiguousarray(q0), np.ascontiguousarray(v0), params, targets, stride,
                      steps=st.steps, check_every=st.check_every, early_exit=st.early_exit, threads=threads,
                      shape_tol=st.shape_tol, speed_tol=st.speed_tol, bound=st.bound, out=out)


def spot_check(bundle: Bundle, chunk: dict[str, Any], runs: int = 3) -> bool:
    """A kept chunk agrees with its first, middle and last runs computed again (a chunk file
    rewritten with other numbers, but well formed, is then not trusted)."""
    m = len(chunk["outcome"])
    pick = np.unique(np.linspace(0, m - 1, min(runs, m)).astype(np.int64))
    values = {v.name: np.asarray(chunk[f"param_{v.name}"])[pick] for v in bundle.settings.vary}
    res = run_samples(bundle, np.asarray(chunk["q0"])[pick], np.asarray(chunk["v0"])[pick], values)
    return bool(np.array_equal(res.q_final, chunk["q_final"][pick], equal_nan=True)
                and np.array_equal(res.v_final, chunk["v_final"][pick], equal_nan=True)
                and np.array_equal(res.steps_run, chunk["steps_run"][pick])
                and np.array_equal(res.outcome, chunk["outcome"][pick]))


def run_chunk(bundle: Bundle, index: int, threads: int = 1,
              out: dict[str, NDArray[Any]] | None = None) -> dict[str, Any]:
    """Chunk ``index`` of the sweep: its samples drawn (:func:`draw`) and run in the C kernel.

    Returns the chunk's arrays (``q0``, ``v0``, ``q_final``, ``v_final``, ``steps_run``,
    ``outcome``, ``param_<name>``) and ``index``, ``vigen`` (this process's version, which
    must be the caller's). The function Dask workers run: it needs only vigen installed.
    ``out``: arrays the kernel writes its results into (the in-process sweep's own slices).
    """
    if bundle.vigen != __version__:
        raise VigenError(f"this worker runs vigen {__version__}, the sweep was planned by vigen {bundle.vigen}; "
                         "install the same version on every worker")
    q0, v0, values = draw(bundle, index)
    res = run_samples(bundle, q0, v0, values, threads, out)
    result: dict[str, Any] = {"index": index, "vigen": __version__, "q0": q0, "v0": v0, "q_final": res.q_final,
                              "v_final": res.v_final, "steps_run": res.steps_run, "outcome": res.outcome}
    for name, vals in values.items():
        result[f"param_{name}"] = vals
    return result


# ------------------------------------------------------------------ planning


@dataclass
class Plan:
    """A sweep ready to run: the bundle, the output places and what is already done."""

    bundle: Bundle
    spec_sha: str
    out: Path | None
    work: Path | None
    done: dict[int, dict[str, Any]] = field(default_factory=dict)


def _spec_sha(spec: Any) -> str:
    from .spec import normalized_spec

    text, _ = normalized_spec(spec)
    return hashlib.sha256(text.encode()).hexdigest()


def _check_sweepable(spec: Any) -> None:
    """A sweep's outcome is settling to the spec's distances from drawn initial states: refused
    for what it cannot judge (docs/math.md sections 10, 11): leaders (a drawn start would be off
    their prescription), directed edges (the shape settles distorted, never at the distances) and
    forces in time (runs would need a start time); and a composition or a Galerkin Lagrangian
    (docs/math.md sections 12-13), whose C steppers have no sweep kernel."""
    from .reference_expr import time_dependent

    if spec.rigid is not None:
        raise UserError(f"{spec.source}: agents: vigen sweep does not run rigid agents (docs/math.md section 14): "
                        "the sweep kernel is the point-mass stepper's; expected agents without inertia")
    comp = spec.discretization.composition
    if comp is not None:
        raise UserError(f"{spec.source}: discretization.composition: vigen sweep does not run a composed stepper "
                        f"({comp.name}): its C stepper has no sweep kernel (docs/math.md section 12); expected a "
                        "spec without composition (sweep the base scheme, which settles to the same shapes)")
    if spec.discretization.galerkin is not None:
        raise UserError(f"{spec.source}: discretization.lagrangian: vigen sweep does not run a Galerkin stepper "
                        f"({spec.discretization.galerkin.describe()}): its C stepper has no sweep kernel (docs/math.md "
                        "section 13); expected a quadrature rule as the lagrangian")
    what = ("prescribed agents (leaders)" if spec.leaders else
            "values per edge end (a mismatch settles off the target distances)"
            if spec.potential.directed or spec.force.directed else
            "forces that depend on time" if time_dependent(spec) else None)
    if what is not None:
        raise UserError(f"{spec.source}: vigen sweep does not support {what} yet; expected a spec without them")


def settings_for(spec: Any, *, samples: int = 100_000, seed: int = 0, steps: int | None = None,
                 check_every: int = 50, early_exit: bool = True, q_spread: float | None = None,
                 v_spread: float | None = None, distribution: str = "uniform", vary: Iterable[Vary | str] = (),
                 shape_tol: float = 1e-2, speed_tol: float = 1e-2, bound: float = 100.0,
                 chunk: int | None = None, slice_agent: int | None = None, grid: int = 200,
                 target: float | Sequence[float] | None = None) -> SweepSettings:
    """Validated settings, defaults filled in from ``spec`` (UserError, exit 2, otherwise)."""
    _check_sweepable(spec)
    if isinstance(vary, (str, bytes)):
        raise UserError(f"vary: {vary!r} is one string; expected a list of NAME=LO:HI strings, e.g. ['d=8:12']")
    vary_t = tuple(parse_vary(v) if isinstance(v, str) else v for v in vary)
    for v in vary_t:
        if not isinstance(v, Vary):
            raise UserError(f"vary: expected NAME=LO:HI strings or Vary, got {type(v).__name__}")
    _check_vary(spec, vary_t)
    h = float(spec.discretization.step)
    if steps is None:
        steps = int(round(spec.horizon / h)) if spec.horizon else 2000
        steps = max(1, steps)
    steps = _integer(steps, "steps", 1, 10**9)
    check_every = _integer(check_every, "check_every", 1, 10**9)
    seed = _integer(seed, "seed", 0, 2**63 - 1)
    if chunk is None:
        chunk = max(16, min(DEFAULT_CHUNK, CHUNK_VALUES // (spec.agents * spec.dimension)))
    chunk = _integer(chunk, "chunk", 1, 10**6)
    if distribution not in ("uniform", "normal"):
        raise UserError(f"distribution: {distribution!r}; expected uniform or normal")
    if not isinstance(early_exit, bool):
        raise UserError(f"early_exit: expected true or false, got {early_exit!r}")
    targets = _targets(spec, target, vary_t)
    scale = max(targets) if targets else 1.0
    q_spread = scale if q_spread is None else _finite(q_spread, "q_spread", 0.0)
    if v_spread is None:
        speeds = np.abs(np.asarray(spec.initial.velocities)) if spec.initial is not None else np.zeros(1)
        v_spread = float(speeds.max()) if speeds.size and speeds.max() > 0 else 0.0
    v_spread = _finite(v_spread, "v_spread", 0.0)
    shape_tol = _finite(shape_tol, "shape_tol", 0.0)
    speed_tol = _finite(speed_tol, "speed_tol", 0.0)
    bound = _finite(bound, "bound", 1.0, strict=True)
    s, n = spec.agents, spec.dimension
    if slice_agent is not None:
        slice_agent = _integer(slice_agent, "slice", 0, s - 1)
        grid = _integer(grid, "grid", 2, 4000)
        if n < 2:
            raise UserError(f"--slice {slice_agent}: a basin map needs dimension >= 2; {spec.name} has {n}")
        if vary_t:
            raise UserError("--slice draws one basin map at fixed parameters; expected no --vary with it "
                            "(set the values in the spec)")
        samples = grid * grid
    else:
        grid = _integer(grid, "grid", 2, 4000)
    samples = _integer(samples, "samples", 1, 10**10)
    if samples * s * n > MAX_VALUES:
        raise UserError(f"samples: {samples} samples of {s} x {n} values exceed {MAX_VALUES} values per state "
                        f"array (about {32 * samples * s * n / 2**30:.1f} GiB in all); expected fewer samples, "
                        "or several sweeps with different seeds")
    return SweepSettings(samples, seed, steps, check_every, early_exit, float(q_spread), float(v_spread),
                         distribution, vary_t, shape_tol, speed_tol, bound, chunk, slice_agent, grid,
                         None if target is None else tuple(targets))


def _targets(spec: Any, target: float | Sequence[float] | None, vary: Sequence[Vary]) -> list[float]:
    """The edges' target lengths: ``target`` (one number or one per edge), else the spec's
    distances; a varied ``d`` is the target of each sample (its range is returned here)."""
    edges = len(spec.edges)
    if edges == 0:
        raise UserError(f"{spec.source}: the sweep classifies runs by their edge lengths and {spec.name} has no "
                        "edges; expected a formation with a graph")
    if target is not None:
        if isinstance(target, (str, bytes, bool)):
            raise UserError(f"target: {target!r}; expected a number, or a list of numbers (one per edge)")
        vals = [target] if isinstance(target, (int, float, np.integer, np.floating)) else list(target)
        if len(vals) not in (1, edges):
            raise UserError(f"target: {len(vals)} values; expected one, or one per edge ({edges})")
        out = [_finite(v, "target", 0.0, strict=True) for v in vals]
        return out * edges if len(out) == 1 else out
    if spec.potential.kind != "distance":
        raise UserError(f"{spec.source}: potential: the sweep needs target edge lengths and the "
                        f"{spec.potential.kind} potential has none; expected --target D (one length, or one "
                        "per edge)")
    d = [v for v in vary if v.name == "d"]
    if d:
        return [d[0].hi] * edges
    return [float(x) for x in spec.potential.distances]


def _base_states(spec: Any) -> tuple[tuple[tuple[float, ...], ...], tuple[tuple[float, ...], ...]]:
    if spec.initial is None:
        raise UserError(f"{spec.source}: initial: the sweep samples around the spec's initial positions and "
                        "velocities; expected an initial: section")
    return tuple(map(tuple, spec.initial.positions)), tuple(map(tuple, spec.initial.velocities))


def prepare(spec_path: str | Path | Any, settings: SweepSettings | None = None, **options: Any) -> tuple[Any, Bundle]:
    """Load the spec, settle the settings, generate the C stepper with the varied names as
    run-time parameters: ``(spec, bundle)``."""
    from .spec import load_spec

    spec = load_spec(spec_path) if isinstance(spec_path, (str, Path)) else spec_path
    if settings is None:
        settings = settings_for(spec, **options)
    else:
        _check_sweepable(spec)
    base_q, base_v = _base_states(spec)
    extra = tuple(v.name for v in settings.vary if v.name not in spec.runtime)
    run_spec = replace(spec, runtime=tuple(spec.runtime) + extra) if extra else spec
    c_src, h_src = _stepper_sources(run_spec)
    varied_d = any(v.name == "d" for v in settings.vary) and settings.target is None
    targets = None if varied_d else tuple(_targets(spec, settings.target, ()))
    bundle = Bundle(spec.name, c_src, h_src, settings, base_q, base_v, targets, len(spec.edges))
    return spec, bundle




# ------------------------------------------------------------------ chunks on disk



def _work_folder(out: Path, name: str) -> Path:
    """Where the chunks of an unfinished sweep of ``name`` live: ``OUT/.<name>.sweep/``."""
    return out / f".{name}.sweep"


def _write_atomic(path: Path, write: Callable[[Any], None]) -> None:
    """``write(fh)`` into a new temporary sibling, then rename it to ``path`` (no link followed)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


_SAVED_KEYS = ("q_final", "v_final", "steps_run", "outcome")
"""What a chunk file keeps: the inputs (q0, v0, varied values) are drawn again from the seed."""


def _digest(key: str, index: int, arrays: dict[str, Any]) -> bytes:
    """sha256 of a chunk's key, index and saved arrays (their dtype, shape and bytes)."""
    h = hashlib.sha256(f"{key}\0{index}".encode())
    for k in _SAVED_KEYS:
        a = np.ascontiguousarray(arrays[k])
        h.update(f"\0{k}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.digest()


def _save_chunk(work: Path, key: str, chunk: dict[str, Any]) -> None:
    index = int(chunk["index"])
    arrays = {k: chunk[k] for k in _SAVED_KEYS}
    arrays["key"] = np.frombuffer(key.encode(), dtype=np.uint8)
    arrays["index"] = np.array(index)
    arrays["digest"] = np.frombuffer(_digest(key, index, arrays), dtype=np.uint8)
    _write_atomic(work / f"chunk_{index:06d}.npz", lambda fh: np.savez(fh, **arrays))


def _load_chunk(path: Path, key: str, bundle: Bundle, index: int) -> dict[str, Any] | None:
    """A saved chunk with its inputs drawn again, or None when the file is not this sweep's
    chunk ``index`` in full (then it is computed again)."""
    lo, hi = chunk_range(bundle.settings, index)
    s, n = bundle.shape
    shapes = {"q_final": (hi - lo, s, n), "v_final": (hi - lo, s, n), "steps_run": (hi - lo,), "outcome": (hi - lo,)}
    try:
        if path.is_symlink() or not path.is_file():
            return None
        with np.load(path, allow_pickle=False) as z:
            if bytes(z["key"].tobytes()).decode() != key or int(z["index"]) != index:
                return None
            out: dict[str, Any] = {k: z[k] for k in _SAVED_KEYS}
            if bytes(z["digest"].tobytes()) != _digest(key, index, out):
                return None
    except (OSError, ValueError, KeyError, EOFError, UnicodeDecodeError, zipfile.BadZipFile, zlib.error):
        return None
    steps = bundle.settings.steps
    if (any(out[k].shape != shapes[k] for k in _SAVED_KEYS) or out["q_final"].dtype != np.float64
            or out["v_final"].dtype != np.float64 or out["steps_run"].dtype != np.int64
            or out["outcome"].dtype != np.int8 or not np.isin(out["outcome"], range(len(OUTCOMES))).all()
            or not ((out["steps_run"] >= 0) & (out["steps_run"] <= steps)).all()):
        return None
    q0, v0, values = draw(bundle, index)
    out |= {"q0": q0, "v0": v0, "index": index} | {f"param_{k}": v for k, v in values.items()}
    return out


def _not_replaceable(target: Path, names: Iterable[str]) -> str | None:
    """Why an existing ``OUT/<name>`` holding ``names`` must not be replaced by a sweep (None:
    it may): it must be empty or an earlier sweep's. The ``replaceable`` test that
    :func:`vigen.fsio.staged_folder` applies before it starts and again under the lock."""
    names = set(names)
    if not names:
        return None
    try:
        data = json.loads((target / "sweep.json").read_text(encoding="utf-8")) if "sweep.json" in names else None
    except (OSError, ValueError):
        data = None
    ours = isinstance(data, dict) and data.get("kind") == "vigen-sweep" and data.get("name") == target.name
    extra = sorted(names - _OURS)
    if ours and not extra:
        return None
    why = f"holds files that are not a sweep's ({', '.join(extra[:5])})" if ours else \
        "not a vigen sweep folder (no sweep.json of this name)"
    return (f"{why}; a sweep replaces the whole folder; expected OUT/<name> absent, empty or an earlier sweep's "
            "output (a stepper folder from vigen build is not: use another -o)")


def _check_out_folder(target: Path) -> None:
    """Refuse, before any work, an ``OUT/<name>`` the sweep could not replace at the end."""
    if not os.path.lexists(target):
        return
    if target.is_symlink() or not target.is_dir():
        raise UserError(f"{target}: not a folder; expected OUT/<name> absent, empty or an earlier sweep's output")
    problem = _not_replaceable(target, (p.name for p in target.iterdir()))
    if problem:
        raise UserError(f"{target}: {problem}")


# ------------------------------------------------------------------ running


Progress = Callable[[int, int, int], None]
"""``progress(chunks_done, chunks_total, samples_done)``."""


def _run_local(bundle: Bundle, todo: Sequence[int], threads: int, done: Callable[[dict[str, Any]], None],
               arrays: dict[str, NDArray[Any]]) -> None:
    """Chunks in this process, the kernel writing straight into the sweep's ``arrays``."""
    for index in todo:
        lo, hi = chunk_range(bundle.settings, index)
        done(run_chunk(bundle, index, threads, {k: arrays[k][lo:hi] for k in ("q_final", "v_final", "steps_run")}))


@contextlib.contextmanager
def _dask_client(scheduler: str | None, workers: int) -> Iterator[Any]:
    """A Dask client: of the scheduler at ``scheduler`` (connected now, so that a wrong
    address is exit 2 before any work), or of a LocalCluster of ``workers`` processes."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:  # pragma: no cover - a core dependency
        raise VigenError(f"dask.distributed is not installed ({exc}); pip install 'dask[distributed]'") from exc
    import logging

    # The client's own log lines (a lost connection, a retried task) would be tracebacks on
    # stderr; vigen reports what matters in one line.
    for logger in ("distributed", "distributed.client", "distributed.comm", "distributed.worker"):
        logging.getLogger(logger).setLevel(logging.CRITICAL)
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            raise UserError(f"--scheduler {scheduler}: cannot connect ({exc}); expected the address of a running "
                            "Dask scheduler, e.g. tcp://127.0.0.1:8786") from None
        try:
            yield client
        finally:
            client.close()
        return
    # dashboard_address ":0": no fixed port to clash with another scheduler on this machine.
    import signal

    # The worker processes inherit SIGINT ignored: a Ctrl-C at the terminal (which signals
    # the whole process group) interrupts this process only, which closes the cluster, rather
    # than printing a traceback from every worker.
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                               silence_logs=50)  # CRITICAL only: a closing cluster logs errors
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
    try:
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


def _run_dask(bundle: Bundle, todo: Sequence[int], client: Any, done: Callable[[dict[str, Any]], None]) -> None:
    """Chunks as Dask tasks of ``client``, each chunk handed to ``done`` as it finishes."""
    from distributed import as_completed

    shared = client.scatter(bundle, broadcast=True)
    # A task's key names the sweep (sources and settings) and the chunk: two clients running
    # the same sweep share its tasks, different sweeps never do; pure=False and retries:
    # a chunk whose worker is lost is run again.
    ident = hashlib.sha256((bundle.key + json.dumps(bundle.settings.to_json(), sort_keys=True)).encode())
    futures = [client.submit(run_chunk, shared, index, 1, pure=False, retries=2,
                             key=f"vigen-sweep-{ident.hexdigest()[:20]}-{index}")
               for index in todo]
    try:
        for fut in as_completed(futures):
            done(fut.result())
            fut.release()
    except (VigenError, KeyboardInterrupt):
        raise
    except Exception as exc:  # the scheduler lost, a worker killed too often, a task error
        said = " ".join(str(exc).split())[:300]  # Dask's messages span lines
        raise VigenError(f"the Dask cluster failed: {type(exc).__name__}: {said}; the chunks finished so far are "
                         "kept: run the same command with --resume to go on") from None


class _Collector:
    """The sweep's arrays, allocated once and filled in place chunk by chunk (no copy at the
    end), and the chunk files, written by one background thread while the next chunk runs
    (the kernel releases the GIL). ``placed``: chunks in the arrays; ``saved``: chunks
    whose files are in place (what an interrupt can promise to keep)."""

    def __init__(self, bundle: Bundle, work: Path | None, key: str) -> None:
        from concurrent.futures import ThreadPoolExecutor

        st = bundle.settings
        s, n = bundle.shape
        m = st.samples
        self.bundle, self.work, self.key = bundle, work, key
        self.arrays: dict[str, NDArray[Any]] = {
            "q0": np.empty((m, s, n)), "v0": np.empty((m, s, n)), "q_final": np.empty((m, s, n)),
            "v_final": np.empty((m, s, n)), "steps_run": np.empty(m, dtype=np.int64),
            "outcome": np.empty(m, dtype=np.int8)}
        for v in st.vary:
            self.arrays[f"param_{v.name}"] = np.empty(m)
        self.placed: set[int] = set()
        self.samples = 0  # in the placed chunks
        self.saved: set[int] = set()
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vigen-sweep-save") if work else None
        self._pending: list[Any] = []

    def place(self, chunk: dict[str, Any], saved: bool = False) -> None:
        index = int(chunk["index"])
        lo, hi = chunk_range(self.bundle.settings, index)
        for k, arr in self.arrays.items():
            part = arr[lo:hi]
            if not (isinstance(chunk[k], np.ndarray) and chunk[k].ctypes.data == part.ctypes.data
                    and chunk[k].shape == part.shape):  # the kernel wrote it in place already
                part[...] = chunk[k]
        self.placed.add(index)
        self.samples += hi - lo
        if saved:
            self.saved.add(index)
        elif self._pool is not None and self.work is not None:
            fut = self._pool.submit(self._save, chunk, index)
            self._pending.append(fut)

    def _save(self, chunk: dict[str, Any], index: int) -> None:
        assert self.work is not None
        try:
            _save_chunk(self.work, self.key, chunk)
        except OSError as exc:
            raise VigenError(f"{self.work}: cannot write chunk {index} ({exc.strerror or exc}); the chunks "
                             "written so far are kept for --resume") from None
        self.saved.add(index)

    def drain(self) -> None:
        """Wait for every chunk file; a failed write (a full disk) is raised here."""
        pending, self._pending = self._pending, []
        for fut in pending:
            fut.result()

    def close(self) -> None:
        if self._pool is not None:
            for fut in self._pending:
                with contextlib.suppress(BaseException):
                    fut.result()
            self._pool.shutdown(wait=True)

    def finish(self) -> dict[str, NDArray[Any]]:
        """The arrays of ``sweep.npz``."""
        st = self.bundle.settings
        arrays = dict(self.arrays)
        arrays["outcome_names"] = np.array(OUTCOMES)
        if st.slice_agent is not None:
            axis = np.linspace(-1.0, 1.0, st.grid) * st.q_spread
            arrays["grid_x"] = self.bundle.base_q[st.slice_agent][0] + axis
            arrays["grid_y"] = self.bundle.base_q[st.slice_agent][1] + axis
            arrays["basin"] = arrays["outcome"].reshape(st.grid, st.grid)
        return arrays


def _summary(spec: Any, bundle: Bundle, arrays: dict[str, NDArray[Any]], spec_sha: str, seconds: float,
             mode: str, threads: int) -> dict[str, Any]:
    st = bundle.settings
    counts = np.bincount(arrays["outcome"].astype(np.int64), minlength=len(OUTCOMES))
    total = int(counts.sum())
    versions = tool_versions() | {"numpy": np.__version__}
    return {
        "kind": "vigen-sweep",
        "name": spec.name,
        "spec_sha256": spec_sha,
        "samples": total,
        "counts": {name: int(counts[k]) for k, name in enumerate(OUTCOMES)},
        "fractions": {name: float(counts[k]) / total for k, name in enumerate(OUTCOMES)},
        "outcome_codes": {name: k for k, name in enumerate(OUTCOMES)},
        "steps_run_mean": float(arrays["steps_run"].mean()),
        "settings": st.to_json(),
        "varied": vary_meanings(spec, st.vary),
        "seed": st.seed,
        "chunks": chunk_count(st),
        "versions": versions,
        "run": {"mode": mode, "threads": threads, "seconds": round(seconds, 3),
                "samples_per_second": round(total / seconds, 1) if seconds > 0 else None},
    }


def sweep(spec: str | Path | Any, out: str | Path | None = None, *, samples: int = 100_000, seed: int = 0,
          steps: int | None = None, check_every: int = 50, early_exit: bool = True, q_spread: float | None = None,
          v_spread: float | None = None, distribution: str = "uniform", vary: Iterable[Vary | str] = (),
          shape_tol: float = 1e-2, speed_tol: float = 1e-2, bound: float = 100.0, chunk: int | None = None,
          slice_agent: int | None = None, grid: int = 200, target: float | Sequence[float] | None = None,
          threads: int | None = None, scheduler: str | None = None, workers: int = 0, resume: bool = False,
          pictures: bool = True, progress: Progress | None = None) -> SweepOutcome:
    """Run a sweep of ``spec`` (a path or a loaded Spec); write ``out/<name>/`` when ``out`` is given.

    Returns a :class:`SweepOutcome`: ``arrays`` as in ``sweep.npz`` (``q0``, ``v0``,
    ``q_final``, ``v_final`` (N, s, n), ``steps_run``, ``outcome`` (N,), ``param_<name>``,
    ``outcome_names``, and for a slice ``grid_x``, ``grid_y``, ``basin``) and ``summary``
    as in ``sweep.json``. ``threads`` (default: every core) for the in-process kernel;
    ``scheduler`` (a Dask address) or ``workers`` > 0 (an embedded LocalCluster) run the
    chunks as Dask tasks. ``resume`` keeps the chunks an interrupted run with the same
    settings saved in ``out``. Bad settings raise :class:`UserError` before any work.
    """
    from .spec import load_spec
    from .spec_model import Spec

    if not isinstance(spec, (str, Path, Spec)):
        raise UserError(f"spec: expected a path (str or Path) or a loaded Spec, got {type(spec).__name__}")
    if out is not None and not isinstance(out, (str, Path)):
        raise UserError(f"out: expected a folder path (str or Path) or None, got {type(out).__name__}")
    if progress is not None and not callable(progress):
        raise UserError(f"progress: expected a callable (chunks_done, chunks_total, samples_done), got "
                        f"{type(progress).__name__}")
    spec_obj = load_spec(spec) if isinstance(spec, (str, Path)) else spec
    settings = settings_for(spec_obj, samples=samples, seed=seed, steps=steps, check_every=check_every,
                            early_exit=early_exit, q_spread=q_spread, v_spread=v_spread,
                            distribution=distribution, vary=vary, shape_tol=shape_tol, speed_tol=speed_tol,
                            bound=bound, chunk=chunk, slice_agent=slice_agent, grid=grid, target=target)
    if threads is None:
        threads = os.cpu_count() or 1
    threads = _integer(threads, "threads", 1, 4096)
    workers = _integer(workers, "workers", 0, 4096)
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise UserError(f"--scheduler {scheduler!r}: expected an address such as tcp://127.0.0.1:8786")
    if scheduler is not None and workers:
        raise UserError(f"--workers {workers} and --scheduler {scheduler}: expected one of them (--workers starts "
                        "a local cluster, --scheduler uses a running one)")
    for flag, value in (("resume", resume), ("pictures", pictures)):
        if not isinstance(value, bool):
            raise UserError(f"{flag}: expected true or false, got {value!r}")
    from .fsio import output_folder

    # Checked now, made only once the work can start (a refused run leaves nothing).
    out_dir = output_folder(out, create=False) if out is not None else None
    target_dir = out_dir / spec_obj.name if out_dir is not None else None
    if target_dir is not None:
        _check_out_folder(target_dir)
    if resume and out_dir is None:
        raise UserError("resume: needs the output folder (-o OUT) of the interrupted sweep")
    if pictures and target_dir is not None:
        # matplotlib takes about a second to import: on the other core, while the stepper is made.
        threading.Thread(target=_import_pictures, daemon=True).start()
    with contextlib.ExitStack() as held:
        client = held.enter_context(_dask_client(scheduler, 0)) if scheduler is not None else None
        spec_obj, bundle = prepare(spec_obj, settings)
        if out_dir is not None:
            out_dir = output_folder(out_dir)
            held.enter_context(_sweep_lock(out_dir, spec_obj.name))
        if client is None and workers > 0:
            client = held.enter_context(_dask_client(None, workers))
        mode = "local" if client is None else (f"dask {scheduler}" if scheduler is not None
                                               else f"dask LocalCluster({workers})")
        return _sweep_locked(spec_obj, bundle, settings, out_dir, target_dir, threads, client, mode, resume,
                             pictures, progress)


@contextlib.contextmanager
def _sweep_lock(out_dir: Path, name: str) -> Iterator[None]:
    """One sweep at a time per ``OUT/<name>``: the ``flock`` of ``OUT/.<name>.sweep.lock``
    (a second run is refused at once, not queued: it would redo the same chunks)."""
    import fcntl

    path = out_dir / f".{name}.sweep.lock"
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        raise UserError(f"{path}: cannot open the sweep's lock ({exc.strerror or exc}); expected a regular file "
                        "vigen can create") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise UserError(f"{out_dir / name}: another vigen sweep of {name} is running into {out_dir}; expected "
                            "one at a time per output folder (wait for it, or use another -o)") from None
        yield
    finally:
        os.close(fd)


def _sweep_locked(spec_obj: Any, bundle: Bundle, settings: SweepSettings, out_dir: Path | None,
                  target_dir: Path | None, threads: int, client: Any, mode: str, resume: bool,
                  pictures: bool, progress: Progress | None) -> SweepOutcome:
    spec_sha = _spec_sha(spec_obj)
    key = settings.key(spec_sha)
    work = _work_folder(out_dir, spec_obj.name) if out_dir is not None else None
    total = chunk_count(settings)
    found: list[dict[str, Any]] = []
    if work is not None:
        if resume and work.is_dir() and not work.is_symlink():
            _check_work(work)
            for index in range(total):
                got = _load_chunk(work / f"chunk_{index:06d}.npz", key, bundle, index)
                if got is not None and spot_check(bundle, got):
                    found.append(got)
        elif os.path.lexists(work):
            _remove_work(work)
        work.mkdir(exist_ok=True)
    collector = _Collector(bundle, work, key)
    try:
        for got in found:
            collector.place(got, saved=True)
        found.clear()
        return _run_and_write(spec_obj, bundle, settings, work, target_dir, spec_sha, collector, threads,
                              client, mode, pictures, progress)
    except BaseException:
        # A sweep that failed before keeping any chunk leaves no trace (an interrupted one
        # keeps its chunks for --resume).
        collector.close()
        if work is not None:
            with contextlib.suppress(OSError):
                work.rmdir()  # only if empty
        raise


def _run_and_write(spec_obj: Any, bundle: Bundle, settings: SweepSettings, work: Path | None,
                   target_dir: Path | None, spec_sha: str, collector: _Collector, threads: int, client: Any,
                   mode: str, pictures: bool, progress: Progress | None) -> SweepOutcome:
    total = chunk_count(settings)
    kernel_for(bundle)  # compile before the clock and the progress start
    start = time.perf_counter()

    if progress is not None:
        progress(len(collector.placed), total, collector.samples)

    def done(chunk_out: dict[str, Any]) -> None:
        if chunk_out.get("vigen") != __version__:
            raise VigenError(f"a worker ran vigen {chunk_out.get('vigen')}, this is {__version__}; install the "
                             "same version on every worker")
        collector.place(chunk_out)
        if progress is not None:
            progress(len(collector.placed), total, collector.samples)

    todo = [i for i in range(total) if i not in collector.placed]
    written = False
    try:
        if client is not None:
            _run_dask(bundle, todo, client, done)
        else:
            _run_local(bundle, todo, threads, done, collector.arrays)
        collector.drain()
        seconds = time.perf_counter() - start
        arrays = collector.finish()
        summary = _summary(spec_obj, bundle, arrays, spec_sha, seconds, mode,
                           threads if mode == "local" else 1)
        result = SweepOutcome(spec_obj.name, arrays, summary)
        if target_dir is not None and work is not None:
            result.files = _write_outputs(target_dir, bundle, arrays, summary, pictures)
            written = True
            _remove_work(work)
    except KeyboardInterrupt:
        if work is None:
            raise
        collector.close()  # the chunk files being written are finished, and counted
        if written:
            raise Interrupted(f"interrupted after {target_dir} was written (complete); the chunks in {work} are no "
                              "longer needed") from None
        raise Interrupted(f"interrupted; {len(collector.saved)} of {total} chunks are saved in {work}; run the same "
                          f"command with --resume to compute only the others") from None
    collector.close()
    return result


def _import_pictures() -> None:
    with contextlib.suppress(Exception):
        from . import sweep_plots  # noqa: F401
        from .plots import private_config

        with private_config():
            import matplotlib.backends.backend_agg  # noqa: F401
            import matplotlib.figure  # noqa: F401


_WORK_FILE = re.compile(r"(chunk_\d{6}\.npz|\.chunk_\d{6}\.npz\.\w+\.tmp)")
"""What a sweep's work folder holds: chunk files and the temporary files of their writes."""


def _remove_work(work: Path) -> None:
    """Remove ``OUT/.<name>.sweep``: a link or file there, or a folder of chunk files only
    (anything else in it is the user's: refused, exit 2)."""
    import shutil

    if work.is_symlink() or not work.is_dir():
        os.unlink(work)
        return
    _check_work(work)
    shutil.rmtree(work)


def _check_work(work: Path) -> None:
    """``OUT/.<name>.sweep`` holds only regular chunk files (and their temporary files):
    anything else is the user's, never deleted or read as a chunk (exit 2 before any work)."""
    foreign = sorted(p.name for p in work.iterdir() if p.is_symlink() or not p.is_file()
                     or not _WORK_FILE.fullmatch(p.name))
    if foreign:
        shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
        raise UserError(f"{work}: holds files that are not a sweep's chunks ({shown}); expected only "
                        "chunk_NNNNNN.npz files there (move the others away)")


def _write_outputs(target: Path, bundle: Bundle, arrays: dict[str, NDArray[Any]], summary: dict[str, Any],
                   pictures: bool) -> tuple[str, ...]:
    """``OUT/<name>/``: sweep.npz, sweep.json and the pictures, put in place at once."""
    from .fsio import interrupts_deferred, staged_folder

    files = ["sweep.npz", "sweep.json"]
    with contextlib.ExitStack() as held:
        try:
            stage = held.enter_context(staged_folder(target, replaceable=lambda names: _not_replaceable(target, names)))
        except UserError as exc:
            # A `vigen build` (or a user) put something there while the sweep ran: never replaced.
            raise UserError(f"{exc}; it changed while the sweep ran: the chunks are kept, move it away and run "
                            "the same command with --resume") from None
        with stage.open("sweep.npz") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]
        stage.write("sweep.json", (json.dumps(summary, indent=2, sort_keys=True) + "\n").encode())
        if pictures:
            from .sweep_plots import basin_png, outcomes_png

            stage.write("outcomes.png", outcomes_png(summary))
            files.append("outcomes.png")
            if bundle.settings.slice_agent is not None:
                stage.write("basin.png", basin_png(bundle, arrays))
                files.append("basin.png")
        with interrupts_deferred():
            stage.commit()
    return tuple(files)


def progress_bar(stream: Any = None) -> Progress:
    """A one-line progress bar on ``stream`` (stderr): chunks, samples and samples per second."""
    out = stream if stream is not None else sys.stderr
    tty = bool(getattr(out, "isatty", lambda: False)())
    last = [-1.0]
    first: list[tuple[float, int]] = []

    def show(done: int, total: int, samples: int) -> None:
        now = time.perf_counter()
        if not first:  # the clock starts with the work (resumed samples do not count as speed)
            first.append((now, samples))
        t0, s0 = first[0]
        if done < total and now - last[0] < (0.2 if tty else 5.0):
            return
        last[0] = now
        width = 30
        filled = int(width * done / total) if total else width
        rate = (samples - s0) / (now - t0) if now > t0 else 0.0
        line = (f"sweep [{'#' * filled}{'.' * (width - filled)}] {done}/{total} chunks, {samples} samples, "
                f"{rate:,.0f} samples/s")
        out.write(("\r" + line if tty else line + "\n") + ("\n" if tty and done == total else ""))
        out.flush()

    return show
