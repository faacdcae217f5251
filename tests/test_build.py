"""`vigen build` and `vigen check`: the folder, determinism, freshness, no partial output."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import pytest

from tests.helpers import EXAMPLES, GENERATED, ROOT, run_vigen


def _env(seed: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONHASHSEED"] = seed
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _tree(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.mark.slow
def test_build_writes_the_contract_folder(tmp_path: Path) -> None:
    res = run_vigen("build", str(EXAMPLES / "paper_triangle.yaml"), "-o", str(tmp_path), env=_env("0"))
    assert res.returncode == 0, res.stderr
    assert "explicit-global" in res.stdout
    folder = tmp_path / "paper_triangle"
    names = {p.name for p in folder.iterdir()}
    assert {"paper_triangle.py", "spec.yaml", "equations.md", "manifest.json"} <= names
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["scheme"] == "explicit-global"
    assert manifest["order"] == 2
    assert manifest["rules"]["lagrangian"]["name"] == "trapezoidal"
    assert len(manifest["spec_sha256"]) == 64
    assert set(manifest["tools"]) >= {"vigen", "sympy", "casadi"}
    import hashlib

    for name, digest in manifest["files"].items():
        assert hashlib.sha256((folder / name).read_bytes()).hexdigest() == digest
    assert "\\begin{pmatrix}" in (folder / "equations.md").read_text()


@pytest.mark.slow
def test_same_bytes_under_different_hash_seeds(tmp_path: Path) -> None:
    trees = []
    for seed in ("0", "12345"):
        out = tmp_path / seed
        for spec in ("paper_triangle.yaml", "paper_triangle_fine.yaml", "paper_triangle_yoshida6.yaml",
                     "paper_triangle_gauss2.yaml"):
            res = run_vigen("build", str(EXAMPLES / spec), "-o", str(out), env=_env(seed))
            assert res.returncode == 0, res.stderr
        trees.append({f"{d.name}/{k}": v for d in sorted(out.iterdir()) if d.is_dir() for k, v in _tree(d).items()})
    assert trees[0] == trees[1]


@pytest.mark.derivatives  # generated/ is built with them, as a user's build is
@pytest.mark.parametrize("folder", sorted(p.name for p in GENERATED.iterdir() if (p / "manifest.json").is_file()))
def test_generated_folder_is_fresh(folder: str) -> None:
    """Every byte of generated/ is what a rebuild of its spec.yaml writes. (Its numbers are
    verified on every backend by ``vigen check generated``, which .ci/run runs after the suite:
    running it here too cost the suite 100 s.)"""
    from vigen.build import generate_from_folder

    art = generate_from_folder(GENERATED / folder)
    on_disk = {p.name: p.read_bytes() for p in (GENERATED / folder).iterdir() if p.is_file()}
    assert on_disk.keys() == art.files.keys()
    stale = sorted(name for name, data in art.files.items() if on_disk[name] != data)
    assert not stale, f"generated/{folder}: {stale} differ from a rebuild (vigen build it again)"


@pytest.mark.slow
def test_check_fails_with_a_diff_on_a_stale_file(tmp_path: Path) -> None:
    shutil.copytree(GENERATED / "paper_triangle", tmp_path / "paper_triangle")
    module = tmp_path / "paper_triangle" / "paper_triangle.py"
    module.write_text(module.read_text().replace("ORDER = 2", "ORDER = 3"))
    res = run_vigen("check", str(tmp_path), env=_env("0"))
    assert res.returncode == 1
    assert "-ORDER = 3" in res.stderr and "+ORDER = 2" in res.stderr
    assert "STALE" in res.stderr


def test_check_fails_when_the_numbers_are_wrong(tmp_path: Path) -> None:
    """A consistent-looking but wrong stepper (spec and module edited together) is caught by numbers."""
    from vigen.build import generate_from_folder, write_folder

    folder = tmp_path / "paper_triangle"
    shutil.copytree(GENERATED / "paper_triangle", folder)
    art = generate_from_folder(folder)
    name = "paper_triangle.py"
    files = dict(art.files)
    files[name] = files[name].replace(b"_E0_d = np.array([10.0,", b"_E0_d = np.array([10.001,", 1)
    assert files[name] != art.files[name]
    # A consistent forgery: the manifest lists the edited module's sha256.
    import hashlib
    import json

    manifest = json.loads(files["manifest.json"])
    manifest["files"][name] = hashlib.sha256(files[name]).hexdigest()
    files["manifest.json"] = (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode()
    write_folder(folder, files)
    from vigen.check import check_folder

    res = check_folder(folder, ("python",))
    assert res.diffs  # the golden comparison sees it ...
    from vigen import load
    from vigen.verify import verify

    report = verify(load(folder), art.spec, steps=50)
    assert not report.ok()  # ... and so do the numbers


@pytest.mark.slow
def test_failed_build_leaves_previous_output_intact(tmp_path: Path) -> None:
    spec = tmp_path / "paper_triangle.yaml"
    spec.write_text((EXAMPLES / "paper_triangle.yaml").read_text())
    assert run_vigen("build", str(spec), "-o", str(tmp_path / "out"), env=_env("0")).returncode == 0
    before = _tree(tmp_path / "out" / "paper_triangle")
    spec.write_text(spec.read_text().replace("step: 0.005", "step: -0.005"))
    res = run_vigen("build", str(spec), "-o", str(tmp_path / "out"), env=_env("0"))
    assert res.returncode == 2
    assert "discretization.step" in res.stderr and "Traceback" not in res.stderr
    assert _tree(tmp_path / "out" / "paper_triangle") == before
    assert sorted(p.name for p in (tmp_path / "out").iterdir() if not p.name.startswith(".")) == ["paper_triangle"]


def test_interrupted_swap_keeps_old_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from vigen import fsio

    target = tmp_path / "stepper"
    fsio.write_folder(target, {"a.txt": b"old"})

    def interrupted(a: tuple[int, str], b: tuple[int, str]) -> bool:
        raise KeyboardInterrupt

    monkeypatch.setattr(fsio, "_exchange", interrupted)
    with pytest.raises(KeyboardInterrupt):
        fsio.write_folder(target, {"a.txt": b"new"})
    assert _tree(target) == {"a.txt": b"old"}
    assert [p.name for p in tmp_path.iterdir() if not p.name.startswith(".")] == ["stepper"]


def test_interrupted_fallback_rename_keeps_old_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Where no atomic exchange exists, the two-rename fallback still keeps the old folder."""
    from vigen import fsio

    target = tmp_path / "stepper"
    fsio.write_folder(target, {"a.txt": b"old"})
    monkeypatch.setattr(fsio, "_exchange", lambda a, b: False)
    real_rename = fsio._rename
    calls = {"n": 0}

    def flaky(a: tuple[int, str], b: tuple[int, str]) -> None:
        calls["n"] += 1
        if calls["n"] == 2:  # the rename of the new folder into place
            raise KeyboardInterrupt
        real_rename(a, b)

    monkeypatch.setattr(fsio, "_rename", flaky)
    with pytest.raises(KeyboardInterrupt):
        fsio.write_folder(target, {"a.txt": b"new", "b.txt": b"x"})
    monkeypatch.setattr(fsio, "_rename", real_rename)
    assert _tree(target) == {"a.txt": b"old"}
    assert [p.name for p in tmp_path.iterdir() if not p.name.startswith(".")] == ["stepper"]


def test_cli_usage_errors_exit_2(tmp_path: Path) -> None:
    res = run_vigen("build", str(tmp_path / "missing.yaml"), env=_env("0"))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    res = run_vigen("frobnicate", env=_env("0"))
    assert res.returncode == 2


def test_module_runs_without_vigen_installed(tmp_path: Path) -> None:
    """The generated module needs numpy only: import it in an interpreter that cannot see vigen."""
    import subprocess

    folder = GENERATED / "paper_triangle"
    # sys.modules['vigen'] = None makes every `import vigen...` fail, as where it is not installed.
    code = ("import sys; sys.modules['vigen'] = None; "
            "import importlib.util as u; s = u.spec_from_file_location('m', sys.argv[1]); m = u.module_from_spec(s); "
            "s.loader.exec_module(m); import numpy as np; "
            "t = m.simulate(np.zeros((3, 2)) + np.arange(6).reshape(3, 2), np.zeros((3, 2)), 5); print(t.shape)")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run([sys.executable, "-I", "-c", code, str(folder / "paper_triangle.py")],
                         capture_output=True, text=True, env=env, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "(6, 3, 2)" in res.stdout
