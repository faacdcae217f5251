"""Issue 6: a spec is untrusted input.

What each group of tests proves:

1. *No code execution*: no ``eval``/``exec``/``compile``/``sympify``/``parse_expr``/shell
   call in vigen's sources outside a documented allowlist (an AST scan, not a grep, so
   docstrings do not count); names and expressions from a spec cannot put text into the
   generated Python or C, nor into the compiler command (argument lists only).
2. *Resource limits*: each ceiling of :mod:`vigen.limits` stops ``vigen build`` with exit
   status 2 in seconds, naming the field and the ceiling; ``VIGEN_MAX_*`` overrides apply.
3. *One clear message*: malformed files (YAML syntax, empty, duplicate keys, non-UTF-8,
   a list, a scalar, a directory, a missing file, binary data, 50 MB) give exit 2,
   ``FILE:LINE:`` (and the field), no traceback, and nothing written.
4. *Nothing lost*: a failed build, SIGINT and SIGKILL in the symbolic phase or while
   writing leave the previous build byte-identical with only hidden leftovers; the C
   library cache rebuilds corrupt or half-written entries; two concurrent builds give a
   complete, verified folder.
5. *Runtime faults*: NaN/Inf data, a blow-up and a Newton failure stop with
   ``StepFailure`` naming the step (Python) and a nonzero status (C).
6. The hostile corpus ``tests/hostile/*.yaml`` (code injection, path traversal, huge
   numbers, deep nesting, billion laughs): every file exits 2 with its line and field.
   (The sanitizer build of generated C on random data is ``test_c_backend.py``.)
"""

from __future__ import annotations

import ast
import ctypes
import hashlib
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import vigen
from vigen.backends.c import compile as c_runtime
from vigen.build import Artifacts, generate, write_folder
from vigen.cli import main as cli_main
from vigen.errors import StepFailure, VigenError
from vigen.spec import parse_spec_text
from vigen.verify import verify

ROOT = Path(__file__).resolve().parent.parent
HOSTILE = ROOT / "tests" / "hostile"
PWNED = Path("/tmp/vigen-hostile-pwned")  # what the injection attempts in the corpus would create
GCC = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("gcc")

TRIANGLE = (ROOT / "examples" / "paper_triangle.yaml").read_text(encoding="utf-8")
Q0 = np.array([[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]])
V0 = np.array([[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]])


def ring(n: int, gain: float = 1.0, name: str = "ring") -> str:
    edges = ", ".join(f"[{i}, {(i + 1) % n}]" for i in range(n))
    return (f"name: {name}\ndimension: 2\nagents: {n}\ngraph:\n  edges: [{edges}]\n"
            f"potential: {{type: distance, distance: 1.0}}\nforce: {{type: consensus, gain: {gain}}}\n"
            f"discretization: {{step: 0.01, lagrangian: trapezoidal, force: trapezoidal}}\n")


def spec_with(**fields: str) -> str:
    """The paper's triangle with some top-level lines replaced (``key: value`` text)."""
    lines = TRIANGLE.splitlines()
    out: list[str] = []
    skip = False
    for line in lines:
        key = line.split(":", 1)[0]
        if not line.startswith(" ") and key in fields:
            out.append(f"{key}: {fields.pop(key)}")
            skip = True
            continue
        if skip and line.startswith(" "):
            continue
        skip = False
        out.append(line)
    out.extend(f"{k}: {v}" for k, v in fields.items())
    return "\n".join(out) + "\n"


def cli(*args: str, env: dict[str, str] | None = None, cwd: Path | None = None,
        timeout: float = 120) -> tuple[subprocess.CompletedProcess[str], float]:
    """The real command line in a subprocess, and the CPU seconds it used (user + system:
    unlike wall time, not inflated by other work on a loaded machine)."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen([sys.executable, "-m", "vigen.cli", *args], stdout=out, stderr=err,
                                env={**os.environ, **(env or {})}, cwd=cwd)
        timer = threading.Timer(timeout, proc.kill)
        timer.start()
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        finally:
            timer.cancel()
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        result = subprocess.CompletedProcess(proc.args, proc.returncode, out.read(), err.read())
    return result, usage.ru_utime + usage.ru_stime


def cli_many(jobs: list[tuple[list[str], dict[str, str]]], cwd: Path | None = None
             ) -> list[tuple[subprocess.CompletedProcess[str], float]]:
    with ThreadPoolExecutor(max_workers=2) as pool:
        return list(pool.map(lambda job: cli(*job[0], env=job[1], cwd=cwd), jobs))


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def assert_one_clean_message(proc: subprocess.CompletedProcess[str], code: int = 2) -> None:
    assert proc.returncode == code, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.strip(), "no message"


# ------------------------------------------------------------------ 1. no code execution

FORBIDDEN_NAMES = {"eval", "exec", "compile", "__import__", "breakpoint", "sympify", "parse_expr",
                   "lambdify"}
"""Calls refused as bare names (``eval(...)``) or as attributes of any object (``sp.sympify``)."""
FORBIDDEN_ATTRS = {"sympify", "parse_expr", "lambdify", "eval", "exec"}
FORBIDDEN_METHODS = {
    "os": {"system", "popen", "execv", "execve", "execl", "execlp", "execvp", "spawnl", "spawnv", "startfile"},
    "pickle": {"load", "loads"}, "marshal": {"load", "loads"}, "yaml": {"load", "unsafe_load"},
    "sp": {"S", "sympify"}, "sympy": {"S", "sympify"},
}
"""Calls refused on these module names (``os.system``, ``pickle.loads``, ``sympy.S(text)``)."""
ALLOWLIST: dict[tuple[str, str], str] = {
    ("vigen/reference_expr.py", "lambdify"):
        "numpy callables of SymPy objects built by the whitelist parser (vigen.expr); the text "
        "lambdify prints and runs contains only SymPy's printing of them, whose symbols are "
        "validated identifiers (spec.IDENT_RE, no keywords, no '__' names) or vigen's own",
    ("vigen/simulate.py", "lambdify"): "same as vigen/reference_expr.py",
    ("vigen/simulate_common.py", "lambdify"): "same as vigen/reference_expr.py (vigen simulate's kernels)",
    ("vigen/rigid_verify.py", "lambdify"): "same as vigen/reference_expr.py (the attitude expressions)",
    ("vigen/factor.py", "sympify"):
        "applied to SymPy expressions (and ints) built by vigen, never to text",
    ("vigen/runtime.py", "compile"):
        "the generated module's bytes, after their sha256 matched the manifest (what importing "
        "the file would run, minus the window between check and read)",
    ("vigen/runtime.py", "exec"): "same as compile: the verified bytes of the generated module",
    ("vigen/check.py", "compile"):
        "the folder's generated module, after its bytes matched a rebuild of its spec; never run: "
        "its code object is compared with the one of a .pyc beside it",
    ("vigen/check.py", "loads"):
        "marshal.loads of a .pyc in a checked folder, only to compare its code object with the "
        "source's compilation (marshal runs no code; a malformed file is ValueError/EOFError/"
        "TypeError, and a check that crashed on a crafted one fails, never passes)",
    ("vigen/yamlio.py", "load"):
        "ruamel's round-trip loader, after the event scan refused tags, anchors and aliases",
}


def _forbidden_calls(path: Path) -> Iterator[tuple[str, ast.Call]]:
    """``(name, call)`` of every forbidden call in the Python file at ``path``."""
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        if isinstance(f, ast.Name) and f.id in FORBIDDEN_NAMES:
            yield f.id, node
        elif isinstance(f, ast.Attribute):
            owner = f.value.id if isinstance(f.value, ast.Name) else ""
            if f.attr in FORBIDDEN_ATTRS or f.attr in FORBIDDEN_METHODS.get(owner, ()):
                yield f.attr, node
        for kw in node.keywords:
            if kw.arg == "shell" and not (isinstance(kw.value, ast.Constant) and kw.value.value is False):
                yield "shell=", node
        name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
        if name in ("run", "Popen", "call", "check_call", "check_output") and node.args:
            if isinstance(node.args[0], ast.Constant | ast.JoinedStr | ast.BinOp):
                yield "a command string", node


def test_no_eval_exec_sympify_or_shell_in_sources() -> None:
    hits = [f"{path.relative_to(ROOT)}:{call.lineno}: {name}"
            for path in sorted((ROOT / "vigen").rglob("*.py"))
            for name, call in _forbidden_calls(path)
            if (str(path.relative_to(ROOT)), name) not in ALLOWLIST]
    assert not hits, "forbidden calls (extend ALLOWLIST only with a reason):\n" + "\n".join(hits)
    for template in sorted((ROOT / "templates").glob("*.jinja")):
        text = template.read_text(encoding="utf-8")
        bad = re.findall(r"\b(eval|exec|__import__|compile|system|popen|subprocess|pickle)\s*\(", text)
        assert not bad, f"{template.name}: {bad}"


def test_the_scan_finds_what_it_forbids(tmp_path: Path) -> None:
    """The scan is not vacuous: each forbidden form is caught."""
    bad = tmp_path / "bad.py"
    bad.write_text("import os, subprocess, sympy as sp\n"
                   "eval(t)\nexec(t)\nsp.sympify(t)\nsp.S(t)\nos.system(t)\n"
                   "subprocess.run(t, shell=True)\nsubprocess.run('gcc x.c')\nparse_expr(t)\n",
                   encoding="utf-8")
    found = [name for name, _ in _forbidden_calls(bad)]
    assert found == ["eval", "exec", "sympify", "S", "system", "shell=", "a command string", "parse_expr"]


NAMES_SPEC = """
name: names_ok
dimension: 2
agents: 3
graph: {edges: [[0, 1], [1, 2], [0, 2]]}
potential:
  type: expression
  expr: "(dot(r, r) - np**2)**2/4 + STEP/dot(r, r)"
  parameters: {np: 10.0, STEP: 50.0}
force:
  type: expression
  expr: "-AGENTS*(v_i - v_j) - include*(v_i - v_j)"
  parameters: {AGENTS: 0.5, include: 0.25}
discretization: {step: 0.005, lagrangian: trapezoidal, force: trapezoidal}
initial:
  positions:  [[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]]
  velocities: [[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]]
"""


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    path = tmp_path_factory.mktemp("vigen-cache")
    old = os.environ.get("VIGEN_CACHE")
    os.environ["VIGEN_CACHE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("VIGEN_CACHE", None)
    else:
        os.environ["VIGEN_CACHE"] = old


@pytest.mark.slow
def test_user_names_cannot_reach_generated_code_unchecked(tmp_path: Path, cache: Path) -> None:
    """Parameter names that shadow module names (np) or generated constants (STEP,
    AGENTS) or look like C preprocessor words stay prefixed, and the numbers are right."""
    spec = parse_spec_text(NAMES_SPEC, "names.yaml")
    art = generate(spec)
    write_folder(tmp_path / "names_ok", art.files)
    py = art.files["names_ok.py"].decode()
    tree = ast.parse(py)
    imports = {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import | ast.ImportFrom)
               for alias in node.names}
    modules = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    # numpy, the standard library's math.isfinite, and vigen's error type (optional).
    assert imports <= {"numpy", "StepFailure", "isfinite"} and modules <= {"vigen.errors", "math"}, (
        imports, modules)
    top = {t.id for node in tree.body if isinstance(node, ast.Assign) for t in node.targets
           if isinstance(t, ast.Name)}
    assert "np" not in top and top >= {"AGENTS", "STEP"}
    assert not re.search(r"\bnp\s*=", py)  # numpy is never rebound
    c_text = art.files.get("names_ok.c", b"").decode()
    # omp.h only under #ifdef _OPENMP (the sweep library is compiled with -fopenmp)
    assert set(re.findall(r"#\s*include\s*[<\"]([^>\"]+)", c_text)) <= {"math.h", "names_ok.h", "omp.h"}
    assert "#ifdef _OPENMP\n#include <omp.h>\n#endif" in c_text
    backends = ["python", "c"] if GCC else ["python"]
    for backend in backends:
        report = verify(vigen.load(tmp_path / "names_ok", backend=backend), spec, steps=30)
        assert report.ok(), report.line()


def test_compiler_gets_an_argument_list(tmp_path: Path, built: dict[str, Path], monkeypatch: pytest.MonkeyPatch
                                        ) -> None:
    calls: list[tuple[object, dict[str, object]]] = []
    real = subprocess.run

    def spy(args: object, **kwargs: object) -> subprocess.CompletedProcess[str]:
        calls.append((args, kwargs))
        return real(args, **kwargs)  # type: ignore[call-overload, no-any-return]

    monkeypatch.setattr(c_runtime.subprocess, "run", spy)
    monkeypatch.setenv("VIGEN_CACHE", str(tmp_path / "cache"))
    c_runtime._compiler_identity.cache_clear()
    c_runtime.shared_library(built["good"], "ring")
    assert calls
    for args, kwargs in calls:
        assert isinstance(args, list) and all(isinstance(a, str) for a in args), args
        assert not kwargs.get("shell")
    compile_args = calls[-1][0]
    assert isinstance(compile_args, list)
    assert compile_args[-2].endswith("/ring.c") and compile_args[-1] == "-lm"


def test_cache_refuses_a_hostile_manifest_name(tmp_path: Path) -> None:
    """A tampered manifest cannot make the cache write outside $VIGEN_CACHE."""
    with pytest.raises(VigenError, match="not a valid name"):
        c_runtime.shared_library(tmp_path, "../../evil")


# ------------------------------------------------------------------- 2. resource limits

LIMIT_CASES: dict[str, tuple[str, dict[str, str], str, str]] = {
    # case: (spec text, environment, field, ceiling text)
    "agents": (spec_with(agents="200001", initial="null"), {}, "agents:", "200000"),
    "agents_env": (TRIANGLE, {"VIGEN_MAX_AGENTS": "2"}, "agents:", "2"),
    "edges_env": (TRIANGLE, {"VIGEN_MAX_EDGES": "2"}, "graph.edges:", "2"),
    "dimension": (spec_with(dimension="7"), {}, "dimension:", "6"),
    "steps": (spec_with(horizon="1.0e7"), {}, "horizon:", "100000000"),
    "steps_env": (TRIANGLE, {"VIGEN_MAX_STEPS": "100"}, "horizon:", "100"),
    "expr_length": (spec_with(potential='{type: expression, expr: "' + "+".join(["dot(r, r)"] * 250) + '"}'),
                    {}, "potential.expr:", "2000"),
    "expr_depth": (spec_with(potential='{type: expression, expr: "' + "(" * 51 + "dot(r, r)" + ")" * 51 + '"}'),
                   {}, "potential.expr:", "50"),
    "expr_depth_env": (spec_with(potential='{type: expression, expr: "((((dot(r, r)))))"}'),
                       {"VIGEN_MAX_EXPR_DEPTH": "3"}, "potential.expr:", "3"),
    "exponent": (spec_with(potential='{type: expression, expr: "dot(r, r)**65"}'), {}, "potential.expr:", "64"),
    "exponent_tower": (spec_with(potential='{type: expression, expr: "9**9**9**9"}'), {}, "potential.expr:", "64"),
    "spec_bytes_env": (TRIANGLE, {"VIGEN_MAX_SPEC_BYTES": "100"}, "", "100 bytes"),
    "yaml_nodes_env": (TRIANGLE, {"VIGEN_MAX_YAML_NODES": "10"}, "", "10 YAML nodes"),
    "bad_env_value": (TRIANGLE, {"VIGEN_MAX_AGENTS": "1e3"}, "VIGEN_MAX_AGENTS", "positive decimal integer"),
}


def test_each_limit_exits_2_fast_naming_field_and_ceiling(tmp_path: Path) -> None:
    """In-process through click (the installed entry point and its error handling), so the
    time measured is vigen's own; the subprocess path is exercised in section 3."""
    runner = CliRunner()
    for case, (text, env, field, ceiling) in LIMIT_CASES.items():
        path = tmp_path / f"{case}.yaml"
        path.write_text(text, encoding="utf-8")
        start = time.process_time()
        result = runner.invoke(cli_main, ["build", str(path), "-o", str(tmp_path / "out")], env=env,
                               catch_exceptions=False)
        seconds = time.process_time() - start
        assert result.exit_code == 2, (case, result.exit_code, result.stderr, result.stdout)
        assert "Traceback" not in result.stderr
        assert field in result.stderr and ceiling in result.stderr, (case, result.stderr)
        if case != "bad_env_value":
            assert re.match(rf"{re.escape(str(path))}(:\d+)?: ", result.stderr), result.stderr
        assert seconds < 5, (case, seconds)
    assert not (tmp_path / "out").exists()


# ------------------------------------------------- 3. one clear message for bad files


def _file_cases(tmp: Path) -> list[tuple[str, Path, str]]:
    """(case, path, expected stderr start) of every malformed-file case."""
    cases: list[tuple[str, bytes | None, str]] = [
        ("syntax", b"name: x\ngraph:\n  edges: [[0, 1]\n  bad: : :\n", ":4: "),
        ("empty", b"", ":1: "),
        ("duplicate_key", TRIANGLE.encode() + b"dimension: 3\n", ":23: "),
        ("non_utf8", b"name: x\ndimension: 2\nagents: \xff\xfe\n", ":3: "),
        ("top_list", b"- name: x\n- dimension: 2\n", ":1: "),
        ("top_scalar", b"\n\n42\n", ":3: "),
        ("binary_nul", b"\x00\x01\x02\x03PNG\x00\x00" * 16, ":1: "),
        ("huge_file", None, ": "),
        ("missing", None, ": "),
    ]
    out = []
    for case, data, start in cases:
        path = tmp / f"{case}.yaml"
        if case == "huge_file":
            with open(path, "wb") as fh:  # 50 MB, mostly a valid YAML comment
                fh.write(b"name: big\n# " + b"x" * (50 * 2**20) + b"\n")
        elif data is not None:
            path.write_bytes(data)
        out.append((case, path, start))
    return out


@pytest.mark.slow
def test_bad_files_give_one_message_with_line_and_no_traceback(tmp_path: Path) -> None:
    cases = _file_cases(tmp_path)
    folder = tmp_path / "a_directory.yaml"
    folder.mkdir()
    jobs: list[tuple[list[str], dict[str, str]]] = [
        (["build", str(path), "-o", str(tmp_path / "out")], {}) for _, path, _ in cases]
    jobs.append((["build", str(folder), "-o", str(tmp_path / "out")], {}))
    results = cli_many(jobs)
    for (case, path, start), (proc, seconds) in zip(cases, results[:-1], strict=True):
        assert_one_clean_message(proc)
        assert proc.stderr.startswith(f"{path}{start}"), (case, proc.stderr)
        assert "expected" in proc.stderr, (case, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1, (case, proc.stderr)
        assert seconds < 5, (case, seconds)
    by_case = {case: proc.stderr for (case, _, _), (proc, _) in zip(cases, results[:-1], strict=True)}
    assert "duplicate key 'dimension'" in by_case["duplicate_key"]
    assert "0xff" in by_case["non_utf8"]
    assert "the top level is a list" in by_case["top_list"]
    assert "larger than 1048576 bytes" in by_case["huge_file"]
    assert "No such file" in by_case["missing"]
    directory, _ = results[-1]
    assert_one_clean_message(directory)
    assert str(folder) in directory.stderr and "directory" in directory.stderr
    assert not (tmp_path / "out").exists()


def test_debug_shows_the_traceback(tmp_path: Path) -> None:
    path = tmp_path / "x.yaml"
    path.write_text("- 1\n", encoding="utf-8")
    proc, _ = cli("--debug", "build", str(path), "-o", str(tmp_path / "out"))
    assert proc.returncode == 2 and "Traceback" in proc.stderr


# --------------------------------------------------------- 4. atomic builds, signals

DRIVER = r"""
import os, sys, time
mode, marker = sys.argv[1], sys.argv[2]
real_fsync, real_replace = os.fsync, os.replace

def mark():
    open(marker, "w").close()

if mode == "slow-derive":
    import vigen.build as b
    real_derive = b.derive
    def derive(spec):
        mark(); time.sleep(60)
        return real_derive(spec)
    b.derive = derive
elif mode == "slow-write":
    # Paused while the stepper folder is being written (after the build's self check).
    import vigen.fsio as vf
    real_write = vf.Stage.write
    def write(self, relpath, data):
        real_write(self, relpath, data); mark(); time.sleep(60)
    vf.Stage.write = write
elif mode == "fail-write":
    def fsync(fd):
        raise OSError(28, "No space left on device")
    os.fsync = fsync
elif mode == "slow-swap":
    # Killed right after the atomic exchange, before the old folder is removed.
    import vigen.fsio as vb
    real_exchange = vb._exchange
    def exchange(a, b):
        done = real_exchange(a, b)
        mark(); time.sleep(60)
        return done
    vb._exchange = exchange
from vigen.cli import main
main(sys.argv[3:])
"""


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory, cache: Path) -> dict[str, Path]:
    """``good``: a previous good build of ``ring``; ``spec``: a spec of the same name with
    other numbers (so a half-installed build would show); stepper folders for section 5."""
    root = tmp_path_factory.mktemp("hostile-built")
    good = parse_spec_text(ring(8, 1.0), "ring.yaml")
    write_folder(root / "good" / "ring", generate(good).files)
    (root / "ring.yaml").write_text(ring(8, 2.0), encoding="utf-8")
    folders = {"good": root / "good" / "ring", "spec": root / "ring.yaml", "root": root}
    for name, disc in (("blow_newton", "step: 5.0, lagrangian: midpoint, force: midpoint, "
                                        "newton: {max_iterations: 5}"),
                       ("blow_explicit", "step: 5.0, lagrangian: trapezoidal, force: trapezoidal")):
        text = (f"name: {name}\ndimension: 2\nagents: 3\ngraph: {{edges: [[0, 1], [1, 2], [0, 2]]}}\n"
                f"potential: {{type: distance, distance: 10.0}}\nforce: {{type: consensus, gain: 1.0}}\n"
                f"discretization: {{{disc}}}\n")
        write_folder(root / name, generate(parse_spec_text(text, f"{name}.yaml")).files)
        folders[name] = root / name
    return folders


def _previous(built: dict[str, Path], tmp: Path) -> tuple[Path, dict[str, bytes]]:
    out = tmp / "out"
    shutil.copytree(built["good"], out / "ring")
    return out, snapshot(out / "ring")


def _run_driver(mode: str, built: dict[str, Path], out: Path, sig: signal.Signals | None
                ) -> subprocess.CompletedProcess[str]:
    marker = out.parent / f"marker-{mode}"
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, mode, str(marker), "build", str(built["spec"]),
                             "-o", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        if sig is not None:
            deadline = time.monotonic() + 60
            while not marker.exists():
                assert proc.poll() is None, proc.communicate()
                assert time.monotonic() < deadline, "the build never reached the phase"
                time.sleep(0.02)
            proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)


def _assert_previous_intact(out: Path, before: dict[str, bytes]) -> list[str]:
    assert (out / "ring").is_dir(), "the previous build is gone"
    assert snapshot(out / "ring") == before
    visible = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    assert visible == ["ring"], visible
    hidden = sorted(p.name for p in out.iterdir() if p.name.startswith("."))
    assert all(re.fullmatch(r"\.ring\.(lock|tmp-\w+|old-\w+)", h) for h in hidden), hidden
    return hidden


@pytest.mark.slow
@pytest.mark.parametrize(("mode", "sig"), [("slow-derive", signal.SIGINT), ("slow-derive", signal.SIGKILL),
                                           ("slow-write", signal.SIGINT), ("slow-write", signal.SIGKILL),
                                           ("fail-write", None)])
def test_failed_or_killed_build_keeps_previous_build(built: dict[str, Path], tmp_path: Path, mode: str,
                                                     sig: signal.Signals | None) -> None:
    out, before = _previous(built, tmp_path)
    proc = _run_driver(mode, built, out, sig)
    assert "Traceback" not in proc.stderr, proc.stderr
    if sig == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL
    elif sig == signal.SIGINT:
        assert proc.returncode == 130 and "interrupted" in proc.stderr, proc.stderr
    else:
        assert proc.returncode == 1 and "No space left on device" in proc.stderr, proc.stderr
    hidden = _assert_previous_intact(out, before)
    if sig != signal.SIGKILL:  # an orderly exit cleans up after itself
        assert all(not h.startswith((".ring.tmp-", ".ring.old-")) for h in hidden), hidden


def test_sigkill_of_a_500_agent_build_after_one_second(built: dict[str, Path], tmp_path: Path) -> None:
    out, before = _previous(built, tmp_path)
    spec = tmp_path / "ring500.yaml"
    spec.write_text(ring(500), encoding="utf-8")
    proc = subprocess.Popen([sys.executable, "-m", "vigen.cli", "build", str(spec), "-o", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.0)
    proc.kill()
    rc = proc.wait(timeout=60)
    if rc == 0:  # the machine was fast enough to finish: the new build must be complete
        assert (out / "ring" / "manifest.json").is_file()
    else:
        _assert_previous_intact(out, before)


@pytest.mark.slow
def test_next_build_removes_leftovers_of_a_killed_build(built: dict[str, Path], tmp_path: Path) -> None:
    out, _ = _previous(built, tmp_path)
    _run_driver("slow-write", built, out, signal.SIGKILL)
    assert any(p.name.startswith(".ring.tmp-") for p in out.iterdir())
    art = generate(parse_spec_text(ring(8, 2.0), "ring.yaml"))
    write_folder(out / "ring", art.files)
    assert snapshot(out / "ring") == art.files
    leftovers = [p.name for p in out.iterdir() if p.name.startswith((".ring.tmp-", ".ring.old-"))]
    assert not leftovers


@pytest.mark.slow
def test_sigkill_between_the_two_renames_keeps_a_folder(built: dict[str, Path], tmp_path: Path) -> None:
    out, before = _previous(built, tmp_path)
    _run_driver("slow-swap", built, out, signal.SIGKILL)
    assert (out / "ring").is_dir()


@pytest.mark.slow
def test_two_concurrent_builds_give_a_verified_folder(tmp_path: Path) -> None:
    spec = tmp_path / "paper_triangle.yaml"
    spec.write_text(TRIANGLE, encoding="utf-8")
    out = tmp_path / "out"
    env = {**os.environ, "VIGEN_CACHE": str(tmp_path / "cache")}
    procs = [subprocess.Popen([sys.executable, "-m", "vigen.cli", "build", str(spec), "-o", str(out)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    results = [p.communicate(timeout=120) + (p.returncode,) for p in procs]
    for _, stderr, rc in results:
        assert "Traceback" not in stderr
        assert rc == 0 or (rc in (1, 2) and stderr.strip()), stderr
    assert any(rc == 0 for _, _, rc in results)
    check, _ = cli("check", str(out), "--steps", "50", env={"VIGEN_CACHE": str(tmp_path / "cache")})
    assert check.returncode == 0, check.stdout + check.stderr
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == ["paper_triangle"]


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["garbage_with_matching_checksum", "no_checksum", "binary_checksum",
                                    "empty_library", "stale_work_dir"])
def test_c_cache_rebuilds_damaged_entries(built: dict[str, Path], tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch, damage: str) -> None:
    monkeypatch.setenv("VIGEN_CACHE", str(tmp_path / "cache"))
    folder = built["good"]
    lib = c_runtime.shared_library(folder, "ring")
    check = lib.with_suffix(".sha256")
    if damage == "garbage_with_matching_checksum":  # passes the checksum, fails to load
        lib.write_bytes(b"not an ELF file")
        check.write_text(hashlib.sha256(b"not an ELF file").hexdigest() + "\n", encoding="ascii")
    elif damage == "no_checksum":  # killed between the two renames
        check.unlink()
        lib.write_bytes(lib.read_bytes()[:64])
    elif damage == "binary_checksum":
        check.write_bytes(b"\xff\xfe\x00")
    elif damage == "empty_library":
        lib.write_bytes(b"")
    else:  # a compiler run killed half-way
        (lib.parent / ".ring-build-deadbeef").mkdir()
        (lib.parent / ".ring-build-deadbeef" / "lib.so").write_bytes(b"\x7fELF")
    stepper = vigen.load(folder, backend="c")
    assert stepper.simulate(np.zeros((8, 2)) + np.arange(8)[:, None], np.zeros((8, 2)), 3).shape == (4, 8, 2)
    assert c_runtime._loadable(lib, check)


# ------------------------------------------------------------------- 5. runtime faults


def _backends() -> list[str]:
    return ["python", "c"] if GCC else ["python"]


@pytest.mark.parametrize("backend", _backends())
def test_nonfinite_initial_data_stops_at_step_1(built: dict[str, Path], backend: str, cache: Path) -> None:
    for name in ("blow_newton", "blow_explicit"):
        st = vigen.load(built[name], backend=backend)
        for bad in (np.nan, np.inf, -np.inf):
            q0 = Q0.copy()
            q0[2, 1] = bad
            with pytest.raises(StepFailure) as info, np.errstate(all="ignore"):
                st.simulate(q0, V0, 20)
            assert info.value.step == 1 and "q_1" in str(info.value)
            with pytest.raises(StepFailure), np.errstate(all="ignore"):
                st.step(Q0, q0)


@pytest.mark.parametrize("backend", _backends())
def test_blow_up_and_newton_failure_name_the_step(built: dict[str, Path], backend: str, cache: Path) -> None:
    newton = vigen.load(built["blow_newton"], backend=backend)
    with pytest.raises(StepFailure) as info:
        newton.simulate(Q0, V0, 200)
    err = info.value
    assert "Newton did not converge" in str(err) and err.step >= 1 and f"q_{err.step}" in str(err)
    assert err.trajectory.shape[0] == err.step  # type: ignore[attr-defined]
    if backend == "python":
        assert err.iterations == 5 and err.residual is not None and np.isfinite(err.residual)
    explicit = vigen.load(built["blow_explicit"], backend=backend)
    with pytest.raises(StepFailure) as info:
        with np.errstate(all="ignore"):
            explicit.simulate(Q0, V0, 200)
    err = info.value
    assert "non-finite" in str(err) and err.step > 1 and f"q_{err.step}" in str(err)
    traj = err.trajectory  # type: ignore[attr-defined]
    assert traj.shape[0] == err.step and np.all(np.isfinite(traj))


def test_c_returns_a_nonzero_status(built: dict[str, Path], cache: Path) -> None:
    lib = ctypes.CDLL(str(c_runtime.shared_library(built["blow_newton"], "blow_newton")))
    fn = lib.blow_newton_simulate
    dp = ctypes.POINTER(ctypes.c_double)
    fn.argtypes, fn.restype = [dp, dp, ctypes.c_long, dp], ctypes.c_int
    q0, v0 = np.ascontiguousarray(Q0), np.ascontiguousarray(V0)
    traj = np.full((51, 3, 2), 7.0)
    status = fn(q0.ctypes.data_as(dp), v0.ctypes.data_as(dp), 50, traj.ctypes.data_as(dp))
    assert status == c_runtime.NOT_CONVERGED
    assert np.array_equal(traj[0], Q0)  # filled up to the failing step


# ------------------------------------------------------------------ 6. hostile corpus

CORPUS = sorted(HOSTILE.glob("*.yaml"))
_EXPECT = re.compile(r"# expect: (\S+)")


def test_corpus_is_there() -> None:
    assert len(CORPUS) >= 50


def test_hostile_corpus_through_the_cli(tmp_path: Path) -> None:
    """Every hostile spec: exit 2, ``FILE:LINE: field:``, no traceback, nothing written,
    nothing executed. Run in-process through click (the same entry point and error
    handling as the installed command); a sample also runs as a subprocess below."""
    PWNED.unlink(missing_ok=True)
    runner = CliRunner()
    out = tmp_path / "out"
    for path in CORPUS:
        field = _EXPECT.match(path.read_text(encoding="utf-8").splitlines()[0])
        assert field, f"{path.name}: first line must be '# expect: field.path' (or <file>)"
        start = time.perf_counter()
        result = runner.invoke(cli_main, ["build", str(path), "-o", str(out)], catch_exceptions=False)
        seconds = time.perf_counter() - start
        stderr = result.stderr
        assert result.exit_code == 2, (path.name, result.exit_code, stderr, result.stdout)
        assert "Traceback" not in stderr
        expected = field.group(1)
        prefix = rf"{re.escape(str(path))}:\d+: " + ("" if expected == "<file>" else re.escape(expected))
        assert re.match(prefix, stderr), (path.name, stderr)
        assert "expected" in stderr or "not allowed" in stderr, (path.name, stderr)
        assert seconds < 5, (path.name, seconds)
    assert not out.exists()
    assert not PWNED.exists()
    assert not Path("/tmp/vigen-hostile-x").exists()


@pytest.mark.slow
def test_hostile_sample_as_subprocess(tmp_path: Path) -> None:
    cwd = tmp_path / "a" / "b" / "c"
    cwd.mkdir(parents=True)
    sample = ["name_path_traversal", "expr_import", "billion_laughs"]
    jobs: list[tuple[list[str], dict[str, str]]] = [
        (["build", str(HOSTILE / f"{s}.yaml"), "-o", "out"], {}) for s in sample]
    for name, (proc, seconds) in zip(sample, cli_many(jobs, cwd=cwd), strict=True):
        assert_one_clean_message(proc)
        assert proc.stderr.startswith(f"{HOSTILE / name}.yaml:"), proc.stderr
        assert seconds < 10
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []
    assert not PWNED.exists()


def test_generated_python_of_a_hostile_free_spec_is_the_only_output(tmp_path: Path) -> None:
    """A good build writes OUT/<name>/ and the hidden lock, nothing else."""
    art: Artifacts = generate(parse_spec_text(TRIANGLE, "paper_triangle.yaml"))
    write_folder(tmp_path / "out" / art.name, art.files)
    names = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    assert names == ["out", "out/.paper_triangle.lock", "out/paper_triangle",
                     *sorted(f"out/paper_triangle/{f}" for f in art.files)]
