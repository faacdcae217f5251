"""``vigen.manifest``: the typed manifest, its JSON, and every hostile folder refused.

A stepper folder is input: ``vigen.load`` must refuse a manifest that names files
outside the folder, a symlink, a FIFO, a huge file, a field of the wrong type, an
unknown format, and any file whose bytes are not the ones the manifest lists, before
anything is imported or compiled.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

import vigen
from tests.helpers import GENERATED, ROOT
from vigen.errors import UserError
from vigen.manifest import (
    BACKENDS,
    ENERGIES,
    FORMAT_VERSION,
    PRESETS,
    SCHEMES,
    STARTS,
    Consistency,
    Manifest,
    ManifestError,
    Rule,
    Rules,
    read_file,
    read_files,
    read_manifest,
)

SOURCE = GENERATED / "paper_triangle"
NAME = "paper_triangle"


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    """A private copy of a generated stepper folder (whatever format it was written in)."""
    target = tmp_path / "out" / NAME
    shutil.copytree(SOURCE, target)
    return target


def _json(folder: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((folder / "manifest.json").read_bytes())
    return data


def _write(folder: Path, data: object) -> None:
    (folder / "manifest.json").write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")


def _v1(data: dict[str, Any]) -> dict[str, Any]:
    out = dict(data)
    out.pop("format_version", None)
    out.pop("backends", None)
    return out


def _v2(data: dict[str, Any]) -> dict[str, Any]:
    out = dict(data)
    out["format_version"] = 2
    out["backends"] = ["python", "c", "casadi"]
    return out


def _refused(folder: Path, field: str) -> ManifestError:
    with pytest.raises(ManifestError) as info:
        read_manifest(folder)
    err = info.value
    assert str(err).startswith(f"{folder / 'manifest.json'}: "), str(err)
    assert err.field == field, str(err)
    assert "; expected " in str(err)
    return err


def _create_args(data: dict[str, Any], folder: Path) -> dict[str, Any]:
    args = {k: v for k, v in data.items() if k not in ("files", "format_version", "backends")}
    args["files"] = {f: (folder / f).read_bytes() for f in data["files"]}
    return args


# ------------------------------------------------------------------ values and JSON


def test_value_sets_are_the_code_enums() -> None:
    from vigen.runtime import BACKENDS as RUNTIME_BACKENDS
    from vigen.scheme import SchemeClass
    from vigen.spec import PRESETS as SPEC_PRESETS
    from vigen.spec_model import EnergyDefinition, Start

    assert set(SCHEMES) == {s.value for s in SchemeClass}
    assert set(STARTS) == {s.value for s in Start}
    assert set(ENERGIES) == {e.value for e in EnergyDefinition}
    assert tuple(PRESETS) == tuple(SPEC_PRESETS)
    assert BACKENDS == RUNTIME_BACKENDS == ("python", "c", "casadi")


def test_round_trip_current_format(folder: Path) -> None:
    data = _json(folder)
    m = Manifest.create(**_create_args(data, folder))
    assert m.format_version == FORMAT_VERSION == 2
    assert m.backends == ("python", "c", "casadi")
    raw = m.to_json()
    assert raw.endswith(b"}\n") and raw.count(b"\n  \"agents\": 3,\n") == 1  # indent 2
    parsed = json.loads(raw)
    assert list(parsed) == sorted(parsed)
    assert parsed["format_version"] == 2 and parsed["backends"] == ["python", "c", "casadi"]
    assert parsed["files"] == data["files"]  # create() hashed the same bytes
    (folder / "manifest.json").write_bytes(raw)
    again = read_manifest(folder)
    assert again == m and hash(again) == hash(m)
    assert again.to_json() == raw  # deterministic
    assert Manifest.create(**_create_args(data, folder)).to_json() == raw
    assert isinstance(again.rules, Rules) and isinstance(again.rules.force, Rule)
    assert isinstance(again.consistency, Consistency)
    assert again.rules.force.nodes == tuple(data["rules"]["force"]["nodes"])
    with pytest.raises(TypeError):
        again.files["x"] = "y"  # type: ignore[index]
    with pytest.raises(AttributeError):
        again.name = "other"  # type: ignore[misc]


def test_version_1_is_read_and_written_back_unchanged(folder: Path) -> None:
    data = _v1(_json(folder))
    _write(folder, data)
    raw = (folder / "manifest.json").read_bytes()
    m = read_manifest(folder)
    assert m.format_version == 1
    assert m.backends == ("python", "c", "casadi")  # derived from the files
    assert m.to_json() == raw
    up = m.upgraded()
    assert up.format_version == 2 and json.loads(up.to_json())["backends"] == ["python", "c", "casadi"]


def test_version_1_without_c(folder: Path) -> None:
    data = _v1(_json(folder))
    data["c_backend"] = "skipped: over a C ceiling"
    for f in (f"{NAME}.c", f"{NAME}.h"):
        del data["files"][f]
        (folder / f).unlink()
    _write(folder, data)
    m = read_manifest(folder)
    assert m.backends == ("python", "casadi")
    with pytest.raises(UserError, match="no c backend"):
        vigen.load(folder, "c")


def test_the_generated_folders_are_read() -> None:
    for path in sorted(GENERATED.glob("*/manifest.json")):
        m = read_manifest(path.parent)
        assert m.name == path.parent.name
        assert set(read_files(path.parent, m)) == set(m.files)
        assert m.to_json() == path.read_bytes()


def test_build_writes_the_current_format(tmp_path: Path) -> None:
    """``vigen build`` writes its manifest with :meth:`Manifest.create` (format 2)."""
    from vigen.build import build

    art = build(ROOT / "examples" / "paper_triangle.yaml", tmp_path)
    raw = (tmp_path / art.name / "manifest.json").read_bytes()
    m = read_manifest(tmp_path / art.name)
    assert m.to_json() == raw
    assert m.format_version == FORMAT_VERSION
    assert set(m.files) == set(art.files) - {"manifest.json"}


def test_create_refuses_bad_values(folder: Path) -> None:
    args = _create_args(_json(folder), folder)
    with pytest.raises(ManifestError, match="name"):
        Manifest.create(**(args | {"name": "../evil"}))
    with pytest.raises(ManifestError, match="step"):
        Manifest.create(**(args | {"step": float("nan")}))
    with pytest.raises(ManifestError, match="files"):
        Manifest.create(**(args | {"files": args["files"] | {"../x": b""}}))
    with pytest.raises(ManifestError, match="backends"):
        Manifest.create(**(args | {"backends": ["python", "fortran"]}))


# ------------------------------------------------------------------ hostile fields

BAD_VALUES: list[tuple[str, object]] = [
    ("name", "../../evilmod"), ("name", "a/b"), ("name", "/tmp/evilmod"), ("name", "evil.."),
    ("name", "Paper"), ("name", "x" * 65), ("name", ""), ("name", 5), ("name", None), ("name", "a\nb"),
    ("scheme", "fast"), ("scheme", 1), ("reason", 3), ("kronecker", "yes"), ("kronecker", 1),
    ("order", -1), ("order", 1.5), ("order", True), ("order", "2"),
    ("start", "later"), ("step", 0), ("step", -0.1), ("step", "0.005"), ("step", True), ("step", None),
    ("agents", 0), ("agents", 2.0), ("agents", 10**40), ("dimension", "2"), ("edges", -1),
    ("rules", []), ("preset", "p"), ("preset", 1), ("consistency", "yes"), ("energy", 1), ("energy", "kinetic"),
    ("c_backend", "maybe"), ("c_backend", None), ("spec_sha256", "abc"), ("spec_sha256", "A" * 64),
    ("tools", []), ("files", []), ("files", "spec.yaml"),
]
"""(field, hostile value): each is refused, naming the field."""


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize(("field", "value"), BAD_VALUES, ids=[f"{f}={v!r}"[:40] for f, v in BAD_VALUES])
def test_hostile_field_refused(folder: Path, version: int, field: str, value: object) -> None:
    data = (_v1 if version == 1 else _v2)(_json(folder))
    data[field] = value
    _write(folder, data)
    err = _refused(folder, field)
    if field == "name":
        with pytest.raises(ManifestError):
            vigen.load(folder, "python")
    assert err.where.endswith("manifest.json")


NESTED: list[tuple[str, Any]] = [
    ("rules.force.nodes", lambda d: d["rules"]["force"].__setitem__("nodes", "01")),
    ("rules.force.weights[0]", lambda d: d["rules"]["force"].__setitem__("weights", ["x", "1/2"])),
    ("rules.force.weights[1]", lambda d: d["rules"]["force"].__setitem__("weights", ["1/2", "1/0"])),
    ("rules.force.weights", lambda d: d["rules"]["force"].__setitem__("weights", ["1"])),
    ("rules.force.symmetric", lambda d: d["rules"]["force"].__setitem__("symmetric", "true")),
    ("rules.force.name", lambda d: d["rules"]["force"].__setitem__("name", 7)),
    ("rules.force.extra", lambda d: d["rules"]["force"].__setitem__("extra", 1)),
    ("rules.potential", lambda d: d["rules"].pop("potential")),
    ("consistency.consistent", lambda d: d["consistency"].__setitem__("consistent", "true")),
    ("consistency.equation", lambda d: d["consistency"].__setitem__("equation", ["x"])),
    ("tools.vigen", lambda d: d["tools"].__setitem__("vigen", 1)),
    ("tools", lambda d: d["tools"].__setitem__("../x", "1")),
    ("files", lambda d: d["files"].__setitem__("../evil.py", "0" * 64)),
    ("files", lambda d: d["files"].__setitem__("/etc/passwd", "0" * 64)),
    ("files", lambda d: d["files"].__setitem__("sub/x.py", "0" * 64)),
    ("files", lambda d: d["files"].__setitem__(".hidden", "0" * 64)),
    ("files", lambda d: d["files"].__setitem__("manifest.json", "0" * 64)),
    ("files", lambda d: d["files"].__setitem__("..", "0" * 64)),
    ("files.spec.yaml", lambda d: d["files"].__setitem__("spec.yaml", 12)),
    ("files.spec.yaml", lambda d: d["files"].__setitem__("spec.yaml", "g" * 64)),
    ("files", lambda d: d["files"].pop("spec.yaml")),
    ("files", lambda d: d["files"].pop(f"{NAME}.py")),
    ("spec_sha256", lambda d: d.__setitem__("spec_sha256", "0" * 64)),
    ("unexpected", lambda d: d.__setitem__("unexpected", 1)),
    ("order", lambda d: d.pop("order")),
]
"""(field, edit of the JSON): nested and structural problems, each naming its field."""


@pytest.mark.parametrize(("field", "edit"), NESTED, ids=[f for f, _ in NESTED])
def test_hostile_nested_field_refused(folder: Path, field: str, edit: Any) -> None:
    data = copy.deepcopy(_v2(_json(folder)))
    edit(data)
    _write(folder, data)
    _refused(folder, field)


@pytest.mark.parametrize(("edit", "field"), [
    ({"format_version": 3}, "format_version"), ({"format_version": 0}, "format_version"),
    ({"format_version": "2"}, "format_version"), ({"format_version": True}, "format_version"),
    ({"backends": ["fortran"]}, "backends[0]"), ({"backends": ["c", "python"]}, "backends"),
    ({"backends": ["python", "python"]}, "backends[1]"), ({"backends": []}, "backends"),
    ({"backends": "python"}, "backends"), ({"backends": ["python", "casadi"]}, "backends"),
])
def test_hostile_version_and_backends(folder: Path, edit: dict[str, Any], field: str) -> None:
    _write(folder, _v2(_json(folder)) | edit)
    _refused(folder, field)


def test_version_2_needs_its_fields(folder: Path) -> None:
    data = _v2(_json(folder))
    del data["backends"]
    _write(folder, data)
    _refused(folder, "backends")
    data = _v1(_json(folder)) | {"backends": ["python"]}  # v1 has no such field
    _write(folder, data)
    _refused(folder, "backends")


@pytest.mark.parametrize(("text", "what"), [
    (b'{"name": "a", "name": "b"}', "twice"), (b'{"step": NaN}', "NaN"), (b'{"step": Infinity}', "Infinity"),
    (b"[1, 2]", "a JSON object"), (b"not json", "not JSON"), (b"\xff\xfe{}", "UTF-8"), (b"", "not JSON"),
    (b"[" * 100000 + b"]" * 100000, "JSON"), (b'{"agents": 1' + b"0" * 5000 + b"}", "JSON"),
])
def test_malformed_json_refused(folder: Path, text: bytes, what: str) -> None:
    (folder / "manifest.json").write_bytes(text)
    with pytest.raises(ManifestError, match=what):
        read_manifest(folder)


def test_name_traversal_does_not_import(tmp_path: Path) -> None:
    """The review's finding: ``"name": "../../evilmod"`` made load import a file outside the folder."""
    folder = tmp_path / "a" / "b" / NAME
    shutil.copytree(SOURCE, folder)
    marker = tmp_path / "imported"
    (folder / "../../evilmod.py").write_text(f"open({str(marker)!r}, 'w').close()\n", encoding="utf-8")
    data = _json(folder)
    data["name"] = "../../evilmod"
    _write(folder, data)
    for backend in BACKENDS:
        with pytest.raises(ManifestError, match="name"):
            vigen.load(folder, backend)
    assert not marker.exists()


@pytest.mark.parametrize("target", ["manifest.json", f"{NAME}.py", "equations.md", f"{NAME}.c"])
def test_symlink_refused(folder: Path, tmp_path: Path, target: str) -> None:
    real = tmp_path / f"real-{target}"
    shutil.copyfile(folder / target, real)
    (folder / target).unlink()
    (folder / target).symlink_to(real)
    with pytest.raises(ManifestError, match="symbolic link"):
        read_manifest(folder)


def test_listed_file_missing_or_a_directory(folder: Path) -> None:
    (folder / "equations.md").unlink()
    _refused(folder, "files.equations.md")
    (folder / "equations.md").mkdir()
    _refused(folder, "files.equations.md")


def test_huge_manifest_refused(folder: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    raw = (folder / "manifest.json").read_bytes()
    (folder / "manifest.json").write_bytes(raw + b" " * (1 << 20))  # valid JSON, past 1 MiB
    with pytest.raises(ManifestError, match="bytes"):
        read_manifest(folder)
    (folder / "manifest.json").write_bytes(raw)
    monkeypatch.setenv("VIGEN_MAX_MANIFEST_BYTES", str(len(raw) - 1))
    with pytest.raises(ManifestError, match=f"{len(raw)} bytes"):
        read_manifest(folder)
    monkeypatch.setenv("VIGEN_MAX_MANIFEST_BYTES", str(len(raw)))
    read_manifest(folder)
    monkeypatch.setenv("VIGEN_MAX_MANIFEST_BYTES", "1e6")
    with pytest.raises(UserError, match="VIGEN_MAX_MANIFEST_BYTES"):
        read_manifest(folder)


def test_huge_listed_file_refused(folder: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    m = read_manifest(folder)
    size = (folder / f"{NAME}.py").stat().st_size
    monkeypatch.setenv("VIGEN_MAX_STEPPER_FILE_BYTES", str(size - 1))
    with pytest.raises(ManifestError, match="bytes"):
        read_file(folder, m, f"{NAME}.py")
    with pytest.raises(ManifestError):
        vigen.load(folder, "python")


def test_fifo_manifest_refused_without_blocking(folder: Path) -> None:
    (folder / "manifest.json").unlink()
    os.mkfifo(folder / "manifest.json")
    code = ("import sys\nfrom vigen.manifest import read_manifest\n"
            "try:\n    read_manifest(sys.argv[1])\nexcept Exception as exc:\n    print(exc)\n    sys.exit(3)\n")
    res = subprocess.run([sys.executable, "-c", code, str(folder)], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert res.returncode == 3, res.stdout + res.stderr
    assert "FIFO" in res.stdout and "manifest.json" in res.stdout


def test_not_a_folder(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="no manifest.json"):
        read_manifest(tmp_path)
    with pytest.raises(UserError, match="not a directory"):
        read_manifest(tmp_path / "absent")
    (tmp_path / "manifest.json").mkdir()
    with pytest.raises(ManifestError, match="directory"):
        read_manifest(tmp_path)


# ------------------------------------------------------------------ tampered files


def _tamper_python(folder: Path, marker: Path) -> None:
    path = folder / f"{NAME}.py"
    path.write_text(path.read_text(encoding="utf-8") + f"\nopen({str(marker)!r}, 'w').close()\n",
                    encoding="utf-8")


def test_tampered_module_is_not_imported(folder: Path, tmp_path: Path) -> None:
    marker = tmp_path / "executed"
    _tamper_python(folder, marker)
    with pytest.raises(ManifestError, match=f"files.{NAME}.py") as info:
        vigen.load(folder, "python")
    assert "sha256" in str(info.value)
    assert not marker.exists()


@pytest.mark.parametrize(("backend", "file"), [
    ("python", f"{NAME}.py"), ("python", "equations.md"), ("c", f"{NAME}.c"), ("c", f"{NAME}.h"),
    ("casadi", "spec.yaml"), ("c", f"{NAME}.py"),
])
def test_tampered_file_refused_on_every_backend(folder: Path, backend: str, file: str) -> None:
    with open(folder / file, "ab") as fh:
        fh.write(b"\n/* edited */\n" if file.endswith((".c", ".h")) else b"\n# edited\n")
    with pytest.raises(ManifestError, match=f"files.{file}"):
        vigen.load(folder, backend)


def test_read_file_checks_the_hash(folder: Path) -> None:
    m = read_manifest(folder)
    data = read_file(folder, m, "spec.yaml")
    assert hashlib.sha256(data).hexdigest() == m.files["spec.yaml"] == m.spec_sha256
    with pytest.raises(ManifestError, match="not listed"):
        read_file(folder, m, "manifest.json")


def test_load_refuses_unknown_backend(folder: Path) -> None:
    with pytest.raises(UserError, match="unknown backend"):
        vigen.load(folder, "fortran")
    st = vigen.load(folder, "python")
    assert st.manifest == read_manifest(folder) and st.NAME == NAME
