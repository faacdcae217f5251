"""Spec values from data files (vigen.datafiles): .csv and .npy beside the spec (docs/contract.md section 1.16).

A field given as a file name must load to exactly the spec its inline list gives; every
bad file must fail like a bad spec, ``FILE:LINE: field: ...`` with exit status 2 and no
traceback (the CSV line, or the .npy file alone); the normalized spec must refer to
canonical, deterministic .npy files by sha256, so that a stepper folder rebuilds from
itself and a changed data file is refused.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from click.testing import CliRunner, Result

from vigen import datafiles
from vigen.cli import main as cli_main
from vigen.errors import SpecError, SpecErrors
from vigen.limits import Limits
from vigen.schema import json_schema
from vigen.spec import load_spec, normalized_spec, normalized_yaml, parse_spec_text, plain_data
from vigen.spec_model import Spec
from vigen.yamlio import parse_yaml_text

ROOT = Path(__file__).resolve().parent.parent

TEMPLATE = """\
name: square
dimension: 2
agents: {agents}
graph:
  edges: {edges}
potential:
  type: distance
  distance: {distance}
force:
  type: consensus
  gain: {gain}
discretization:
  step: 0.01
  lagrangian: trapezoidal
  force: trapezoidal
initial:
  positions: {positions}
  velocities: {velocities}
"""

EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [0, 2]])
MASSES = np.array([1.0, 2.5, 0.75, 1.25])
DISTANCES = np.array([1.0, 1.0, 1.0, 1.0, 1.4142135623730951])
GAINS = np.array([0.5, 1.0, 2.0, 0.3, 0.001])
POSITIONS = np.array([[0.1, 0.0], [1.0, 0.1], [1.1, 1.0], [0.0, 0.9]])
VELOCITIES = np.array([[0.0, 0.1], [-0.1, 0.0], [0.2, 0.0], [0.0, -0.3]])


def _flow(a: np.ndarray) -> str:
    return repr(a.tolist())


INLINE = {"agents": "[" + ", ".join(f"{{mass: {m!r}}}" for m in MASSES.tolist()) + "]",
          "edges": _flow(EDGES), "distance": _flow(DISTANCES), "gain": _flow(GAINS),
          "positions": _flow(POSITIONS), "velocities": _flow(VELOCITIES)}
VALUES = {"agents": MASSES, "edges": EDGES, "distance": DISTANCES, "gain": GAINS,
          "positions": POSITIONS, "velocities": VELOCITIES}


def spec_text(**fields: str) -> str:
    return TEMPLATE.format(**{**INLINE, **fields})


def write_csv(path: Path, values: np.ndarray) -> None:
    a = values.reshape(len(values), -1)
    fmt = "%d" if a.dtype.kind in "iu" else "%r"
    path.write_text("".join(",".join(fmt % x for x in row.tolist()) + "\n" for row in a))


def write_files(folder: Path, fmt: str) -> dict[str, str]:
    """Every field as a data file of format ``fmt`` in ``folder``: the YAML values that name them."""
    out = {}
    for key, values in VALUES.items():
        name = f"{key}.{fmt}"
        if fmt == "npy":
            np.save(folder / name, values)
        else:
            write_csv(folder / name, values)
        out[key] = f"{{mass: {name}}}" if key == "agents" else name
    return out


def same(a: Spec, b: Spec) -> bool:
    return dataclasses.replace(a, source="") == dataclasses.replace(b, source="")


def build(tmp_path: Path, text: str, env: dict[str, str] | None = None,
          name: str = "spec.yaml") -> tuple[Path, Result]:
    """``vigen build`` through the click entry point (its error handling), in-process."""
    path = tmp_path / name
    path.write_text(text)
    result = CliRunner().invoke(cli_main, ["build", str(path), "-o", str(tmp_path / "out")], env=env or {},
                                catch_exceptions=False)
    return path, result


def refused(tmp_path: Path, text: str, env: dict[str, str] | None = None) -> str:
    """The stderr of a ``vigen build`` that must exit 2 with no traceback and write nothing."""
    _, result = build(tmp_path, text, env)
    assert result.exit_code == 2, (result.exit_code, result.stdout, result.stderr)
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "out").exists()
    return result.stderr


# -- round trips ---------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["csv", "npy"])
def test_files_give_the_inline_spec(tmp_path: Path, fmt: str) -> None:
    inline = parse_spec_text(spec_text(), str(tmp_path / "inline.yaml"))
    (tmp_path / "files.yaml").write_text(spec_text(**write_files(tmp_path, fmt)))
    spec = load_spec(tmp_path / "files.yaml")
    assert same(spec, inline)
    assert spec.masses == tuple(MASSES.tolist()) and spec.edges == tuple(map(tuple, EDGES.tolist()))
    assert spec.data_fields == ("agents.mass", "force.gain", "graph.edges", "initial.positions",
                                "initial.velocities", "potential.distance")
    assert inline.data_fields == ()


@pytest.mark.parametrize("key", sorted(VALUES))
def test_each_field_alone_from_a_file(tmp_path: Path, key: str) -> None:
    inline = parse_spec_text(spec_text(), "inline.yaml")
    for fmt in ("csv", "npy"):
        refs = write_files(tmp_path, fmt)
        path = tmp_path / f"{key}_{fmt}.yaml"
        path.write_text(spec_text(**{key: refs[key]}))
        spec = load_spec(path)
        assert same(spec, inline), (key, fmt)
        assert len(spec.data_fields) == 1


def test_target_and_parameters_from_files(tmp_path: Path) -> None:
    target = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0], [0.0, 4.0]])
    np.save(tmp_path / "target.npy", target)
    text = spec_text().replace("  distance: " + INLINE["distance"], "  target: target.npy")
    spec = load_spec(_write(tmp_path / "t.yaml", text))
    inline = parse_spec_text(spec_text().replace("  distance: " + INLINE["distance"],
                                                 "  target: " + _flow(target)), "x.yaml")
    assert same(spec, inline) and spec.potential.distances == (3.0, 4.0, 3.0, 4.0, 5.0)
    assert spec.data_fields == ("potential.distance",)   # a target is normalized as its distances
    expr = (spec_text().replace("  type: distance\n  distance: " + INLINE["distance"],
                                "  type: expression\n  expr: k * dot(r, r)\n  parameters: {k: k.csv}")
            + "agent_force:\n  type: expression\n  expr: -b * v\n  parameters: {b: b.npy, c: 2}\n")
    write_csv(tmp_path / "k.csv", GAINS)
    np.save(tmp_path / "b.npy", MASSES)
    spec = load_spec(_write(tmp_path / "e.yaml", expr))
    assert spec.potential.parameters[0].values == tuple(GAINS.tolist())
    assert spec.agent_force is not None and spec.agent_force.parameters[0].values == tuple(MASSES.tolist())
    assert spec.data_fields == ("agent_force.parameters.b", "potential.parameters.k")
    text, files = normalized_spec(spec)
    assert set(files) == {"data.potential.parameters.k.npy", "data.agent_force.parameters.b.npy",
                          "data.agent_force.parameters.c.npy", "data.agents.mass.npy", "data.graph.edges.npy",
                          "data.force.gain.npy", "data.initial.positions.npy", "data.initial.velocities.npy"}


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize("fmt", ["csv", "npy"])
def test_normalized_spec_refers_to_canonical_files(tmp_path: Path, fmt: str) -> None:
    (tmp_path / "s.yaml").write_text(spec_text(**write_files(tmp_path, fmt)))
    spec = load_spec(tmp_path / "s.yaml")
    text, files = normalized_spec(spec)
    assert normalized_yaml(spec) == text
    digest = hashlib.sha256(files["data.graph.edges.npy"]).hexdigest()
    assert f'  edges: {{file: "data.graph.edges.npy", sha256: "{digest}"}}\n' in text
    assert "agents: {mass: {file: \"data.agents.mass.npy\", sha256: " in text
    assert "    - [" not in text   # no per-edge YAML lines
    folder = tmp_path / "folder"
    folder.mkdir()
    (folder / "spec.yaml").write_text(text)
    for name, data in files.items():
        (folder / name).write_bytes(data)
    again = load_spec(folder / "spec.yaml")
    assert same(again, spec)
    assert normalized_spec(again) == (text, files)    # the same bytes, text and data


def test_data_files_are_deterministic(tmp_path: Path) -> None:
    """Little-endian int64 / float64, C order, format 1.0: the same values give the same bytes,
    whatever the source file's dtype, byte order or memory order."""
    refs_csv = write_files(tmp_path, "csv")
    a = normalized_spec(load_spec(_write(tmp_path / "a.yaml", spec_text(**refs_csv))))[1]
    np.save(tmp_path / "edges.npy", EDGES.astype(">i4"))
    np.save(tmp_path / "positions.npy", np.asfortranarray(POSITIONS.astype(">f8")))
    b = normalized_spec(load_spec(_write(tmp_path / "b.yaml", spec_text(edges="edges.npy",
                                                                         positions="positions.npy",
                                                                         agents="{mass: agents.csv}",
                                                                         distance="distance.csv",
                                                                         gain="gain.csv",
                                                                         velocities="velocities.csv"))))[1]
    assert a == b
    for name, data in a.items():
        fh = io.BytesIO(data)
        assert np.lib.format.read_magic(fh) == (1, 0)
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        assert not fortran and dtype.str in ("<i8", "<f8"), name
        assert (dtype.str == "<i8") == (name == "data.graph.edges.npy")
    assert datafiles.data_file_bytes(EDGES, integer=True) == datafiles.data_file_bytes(EDGES.tolist(), integer=True)


def test_inline_specs_keep_their_bytes() -> None:
    """Every generated folder's spec.yaml is still what its spec normalizes to, with no data file."""
    folders = sorted(ROOT.glob("generated/*/spec.yaml"))
    assert folders
    for path in folders:
        text, files = normalized_spec(load_spec(path))
        assert files == {} and text == path.read_text(), path


def test_large_inline_lists_go_to_files() -> None:
    """Above INLINE_MAX edges the normalized spec writes its per-edge lists as files even when
    they were inline, so that it loads again under the YAML ceilings."""
    s = datafiles.INLINE_MAX + 1
    edges = ", ".join(f"[{i}, {i + 1}]" for i in range(s))
    text = spec_text(agents=str(s + 1), edges=f"[{edges}]", distance="1.0", gain="1.0")
    text = text[: text.index("initial:")]
    spec = parse_spec_text(text, "big.yaml")
    out, files = normalized_spec(spec)
    assert set(files) == {"data.graph.edges.npy", "data.potential.distance.npy", "data.force.gain.npy"}
    assert f"agents: {s + 1}\n" in out and len(out) < 2000


def test_sha_mismatch_is_refused(tmp_path: Path) -> None:
    np.save(tmp_path / "d.npy", DISTANCES)
    digest = hashlib.sha256((tmp_path / "d.npy").read_bytes()).hexdigest()
    good = spec_text(distance=f'{{file: d.npy, sha256: "{digest}"}}')
    assert same(load_spec(_write(tmp_path / "g.yaml", good)), parse_spec_text(spec_text(), "x"))
    np.save(tmp_path / "d.npy", DISTANCES * 2)
    with pytest.raises(SpecError) as info:
        load_spec(tmp_path / "g.yaml")
    assert str(info.value).startswith(f"{tmp_path / 'g.yaml'}:8: potential.distance: the data file ")
    assert f"not the {digest} the spec names" in str(info.value)


def test_base_folder_of_parse_spec_text(tmp_path: Path) -> None:
    np.save(tmp_path / "d.npy", DISTANCES)
    text = spec_text(distance="d.npy")
    assert parse_spec_text(text, str(tmp_path / "any.yaml")).potential.distances == tuple(DISTANCES.tolist())
    assert parse_spec_text(text, "elsewhere.yaml", base=tmp_path).potential.distances == tuple(DISTANCES.tolist())


def test_schema_accepts_data_references(tmp_path: Path) -> None:
    validator = jsonschema.Draft202012Validator(json_schema())
    refs = write_files(tmp_path, "npy")
    data = plain_data(parse_yaml_text(spec_text(**refs), "s.yaml"))
    assert not list(validator.iter_errors(data))
    spec = load_spec(_write(tmp_path / "s.yaml", spec_text(**refs)))
    normalized = plain_data(parse_yaml_text(normalized_yaml(spec), "n.yaml"))
    assert not list(validator.iter_errors(normalized))
    data["graph"]["edges"] = {"file": "e.npy", "sha256": "ABC"}
    assert list(validator.iter_errors(data))
    data["graph"]["edges"] = "edges.txt"
    assert list(validator.iter_errors(data))


# -- bad files: FILE:LINE: field: ..., exit 2 ---------------------------------------------------------


CSV_CASES = {
    # name: (field, file content, the first error line expected)
    "columns": ("edges", "0,1\n1,2\n2,3,1\n3,0\n0,2\n", "edges.csv:3: graph.edges: expected 2 integers per row, got 3"),
    "float_index": ("edges", "0,1\n# comment\n\n1,2.5\n", "edges.csv:4: graph.edges: '2.5' is not an integer; "
                    "expected 2 integers per row, separated by commas"),
    "word": ("distance", "1\n1\nfar\n1\n1\n", "distance.csv:3: potential.distance: 'far' is not a number"),
    "nan": ("distance", "1\n1\n1\nnan\n1\n", "distance.csv:4: potential.distance[3]: got non-finite nan; "
            "expected a distance > 0 (finite)"),
    "negative": ("gain", "1\n-2\n1\n1\n1\n", "gain.csv:2: force.gain[1]: got -2.0; expected a gain > 0"),
    "count": ("gain", "1\n1\n1\n", "gain.csv: force.gain: got 3 values; expected 5 (one per edge)"),
    "range": ("edges", "0,1\n1,2\n2,7\n3,0\n0,2\n", "edges.csv:3: graph.edges[2]: agent 7 does not exist; "
              "expected indices in agents: 0..3"),
    "self_loop": ("edges", "0,1\n1,1\n2,3\n3,0\n0,2\n", "edges.csv:2: graph.edges[1]: self loop [1, 1]; "
                  "expected two different agents"),
    "duplicate": ("edges", "0,1\n1,2\n2,3\n# the same as the first\n1,0\n0,2\n",
                  "edges.csv:5: graph.edges[3]: duplicate edge [1, 0] (same as graph.edges[0]); "
                  "expected each undirected edge once"),
    "utf8": ("distance", "1\n1\n\xff\n", "distance.csv:3: potential.distance: byte 0xff is not valid UTF-8"),
    "mass": ("agents", "1\n0\n1\n1\n", "agents.csv:2: agents.mass[1]: got 0.0; expected a mass > 0"),
    "rows": ("positions", "0,0\n1,1\n", "positions.csv: initial.positions: got 2 rows; expected 4 (one per agent)"),
    "dimension": ("velocities", "0,0,0\n1,1,1\n0,0,0\n1,1,1\n",
                  "velocities.csv:1: initial.velocities: expected 2 numbers per row, got 3"),
    "empty_masses": ("agents", "# none\n", "agents.csv: agents.mass: holds no masses; expected at least one agent"),
}


@pytest.mark.parametrize("case", sorted(CSV_CASES))
def test_bad_csv_file(tmp_path: Path, case: str) -> None:
    key, content, expected = CSV_CASES[case]
    refs = write_files(tmp_path, "csv")
    data = content.encode("latin-1") if case == "utf8" else content.encode()
    (tmp_path / f"{key}.csv").write_bytes(data)
    stderr = refused(tmp_path, spec_text(**refs))
    first = next(line for line in stderr.splitlines() if f"{key}.csv" in line)
    assert first.startswith(f"{tmp_path / expected.split(':', 1)[0]}:{expected.split(':', 1)[1]}"), stderr


def test_many_bad_rows_are_counted_not_listed(tmp_path: Path) -> None:
    refs = write_files(tmp_path, "csv")
    (tmp_path / "edges.csv").write_text("0,1\n" + "1,x\n" * 50)
    stderr = refused(tmp_path, spec_text(**refs))
    lines = [ln for ln in stderr.splitlines() if "edges.csv" in ln]
    assert len(lines) == datafiles.MAX_REPORTED + 1
    assert lines[-1].endswith(f"graph.edges: {50 - datafiles.MAX_REPORTED} more bad lines; expected every row of "
                              "numbers separated by commas")
    (tmp_path / "edges.csv").write_text("".join(f"{i},{i}\n" for i in range(4)) * 10)
    stderr = refused(tmp_path, spec_text(**refs))
    assert f"graph.edges: {40 - datafiles.MAX_REPORTED} more bad edges;" in stderr


def _npy_header(shape: tuple[int, ...], descr: str = "<f8", version: tuple[int, int] = (1, 0)) -> bytes:
    fh = io.BytesIO()
    header = {"descr": descr, "fortran_order": False, "shape": shape}
    if version == (1, 0):
        np.lib.format.write_array_header_1_0(fh, header)
    else:
        np.lib.format.write_array_header_2_0(fh, header)
    return fh.getvalue()


def _v3(values: np.ndarray) -> bytes:
    fh = io.BytesIO()
    np.lib.format.write_array(fh, values, version=(3, 0))
    return fh.getvalue()


def _npy(values: np.ndarray, allow_pickle: bool = False) -> bytes:
    fh = io.BytesIO()
    np.save(fh, values, allow_pickle=allow_pickle)
    return fh.getvalue()


NPY_CASES = {
    # name: (field, file bytes, expected message after "FILE: field: ")
    "strings": ("distance", _npy(np.array(["a", "b"])), "dtype str32 is not a supported numeric type"),
    "pickle": ("distance", _npy(np.array([1.0, None], dtype=object), allow_pickle=True),
               "an array of Python objects (dtype |O, loaded only by unpickling); expected a numeric array "
               "(pickles are never loaded)"),
    "bool": ("gain", _npy(np.ones(5, dtype=bool)), "dtype bool is not a supported numeric type"),
    "complex": ("gain", _npy(np.ones(5, dtype=complex)), "dtype complex128 is not a supported numeric type"),
    "structured": ("gain", _npy(np.zeros(5, dtype=[("a", "<f8")])), "a structured dtype"),
    "shape": ("distance", _npy(np.ones((5, 1))), "an array of shape (5, 1); expected shape (K,)"),
    "edge_shape": ("edges", _npy(np.zeros((5, 3), dtype=np.int64)), "an array of shape (5, 3); expected shape (E, 2)"),
    "float_edges": ("edges", _npy(EDGES.astype(float)), "dtype float64 is not an integer type; expected integer "
                    "agent indices (int64)"),
    "nan": ("positions", _npy(np.where(POSITIONS > 1.05, np.nan, POSITIONS)),
            None),  # at [2][0]: no line in a .npy file
    "truncated": ("distance", _npy(DISTANCES)[:-3], "the header announces 5 values of float64 (40 bytes) but the "
                  "file holds 37 bytes of data"),
    "trailing": ("distance", _npy(DISTANCES) + b"\0", "the header announces 5 values of float64 (40 bytes) but the "
                 "file holds 41 bytes of data"),
    "huge_header": ("distance", _npy_header((10**12,)) + b"\0" * 16, "the header announces 1000000000000 values"),
    "magic": ("distance", b"not a numpy file at all", "not a .npy file (no numpy magic string)"),
    "version3": ("distance", _v3(DISTANCES), ".npy format version 3.0; expected version 1.0 or 2.0"),
    "huge_index": ("edges", _npy(np.array([[0, 2**64 - 1]] * 5, dtype=np.uint64)), "index 18446744073709551615 is "
                   "too large"),
    "range": ("edges", _npy(np.array([[0, 1], [1, 2], [2, 3], [3, 0], [0, -1]])), None),
}


@pytest.mark.parametrize("case", sorted(NPY_CASES))
def test_bad_npy_file(tmp_path: Path, case: str) -> None:
    key, data, expected = NPY_CASES[case]
    refs = write_files(tmp_path, "npy")
    (tmp_path / f"{key}.npy").write_bytes(data)
    stderr = refused(tmp_path, spec_text(**refs))
    field = {"agents": "agents.mass", "edges": "graph.edges", "distance": "potential.distance",
             "gain": "force.gain", "positions": "initial.positions", "velocities": "initial.velocities"}[key]
    if case == "nan":
        assert stderr.startswith(f"{tmp_path / 'positions.npy'}: initial.positions[2][0]: got non-finite nan; "
                                 f"expected a position (finite)"), stderr
    elif case == "range":
        assert stderr.startswith(f"{tmp_path / 'edges.npy'}: graph.edges[4]: agent -1 does not exist"), stderr
    else:
        assert stderr.startswith(f"{tmp_path / (key + '.npy')}: {field}: {expected}"), stderr


def test_version_2_npy_is_read(tmp_path: Path) -> None:
    data = _npy_header(DISTANCES.shape, version=(2, 0)) + DISTANCES.astype("<f8").tobytes()
    (tmp_path / "d.npy").write_bytes(data)
    spec = load_spec(_write(tmp_path / "s.yaml", spec_text(distance="d.npy")))
    assert spec.potential.distances == tuple(DISTANCES.tolist())


def _fifo(tmp_path: Path) -> str:
    os.mkfifo(tmp_path / "fifo.csv")
    return "fifo.csv"


def _device(tmp_path: Path) -> str:
    os.symlink("/dev/zero", tmp_path / "zero.npy")
    return "zero.npy"


def _outside(tmp_path: Path) -> str:
    """A link out of the folder: its content (and so any part of it an error would quote)
    must not be read (found from the outside: /etc/passwd lines echoed in errors)."""
    os.symlink("/etc/passwd", tmp_path / "passwd.csv")
    return "passwd.csv"


def _loop(tmp_path: Path) -> str:
    os.symlink("loop.csv", tmp_path / "loop.csv")
    return "loop.csv"


def _folder(tmp_path: Path) -> str:
    (tmp_path / "dir.csv").mkdir()
    return "dir.csv"


REF_CASES = {
    # name: (make the reference, expected message after "SPEC:8: potential.distance: ")
    "missing": (lambda p: "nothing.csv", "the data file '{d}/nothing.csv' does not exist; expected a .csv or .npy "
                "file relative to the spec's folder"),
    "directory": (_folder, "the data file '{d}/dir.csv' is a directory; expected a regular .csv or .npy file"),
    "fifo": (_fifo, "the data file '{d}/fifo.csv' is a FIFO (named pipe); expected a regular .csv or .npy file"),
    "device": (_device, "the data file '{d}/zero.npy' is a link to '/dev/zero', outside the spec's folder; "
               "expected a file inside the spec's folder"),
    "outside": (_outside, "the data file '{d}/passwd.csv' is a link to '/etc/passwd', outside the spec's folder; "
                "expected a file inside the spec's folder"),
    "loop": (_loop, "the data file '{d}/loop.csv' is a symbolic link loop; expected a regular .csv or .npy file"),
    "absolute": (lambda p: str(p / "distance.csv"), "'{d}/distance.csv' is an absolute path; expected a path "
                 "relative to the spec's folder"),
    "nul": (lambda p: '"a\\0b.csv"', "the file name 'a\\x00b.csv' holds a NUL character; expected a file name "
            "relative to the spec's folder"),
    "parent": (lambda p: "../distance.csv", "'../distance.csv' leaves the spec's folder ('..'); expected a path "
               "inside the spec's folder"),
    "suffix": (lambda p: "distance.txt", "got string 'distance.txt'; expected a distance > 0: one number, a list "
               "with one number per edge, or a .csv or .npy data file"),
    "bad_sha": (lambda p: "{file: distance.csv, sha256: abc}", None),
    "unknown_key": (lambda p: "{path: distance.csv}", None),
}


@pytest.mark.parametrize("case", sorted(REF_CASES))
def test_bad_reference(tmp_path: Path, case: str) -> None:
    make, expected = REF_CASES[case]
    write_files(tmp_path, "csv")
    ref = make(tmp_path)
    stderr = refused(tmp_path, spec_text(distance=ref))   # a FIFO or a device is never read: no hang
    prefix = f"{tmp_path / 'spec.yaml'}:8: potential.distance"
    if case == "bad_sha":
        assert stderr.startswith(f"{prefix}.sha256: got string 'abc'; expected the sha256 of the data file: 64 "
                                 "lowercase hex digits"), stderr
    elif case == "unknown_key":
        assert f"{prefix}.path: unknown key 'path' for a data file reference; expected one of: file, sha256" \
            in stderr
        assert f"{prefix}.file: missing required key 'file' for a data file reference" in stderr
    else:
        assert expected is not None and stderr.startswith(f"{prefix}: {expected.format(d=tmp_path)}"), stderr


def test_size_ceilings(tmp_path: Path) -> None:
    refs = write_files(tmp_path, "npy")
    size = (tmp_path / "distance.npy").stat().st_size
    stderr = refused(tmp_path, spec_text(**refs), env={"VIGEN_MAX_DATA_BYTES": str(size - 1)})
    assert f"potential.distance: the data file '{tmp_path / 'distance.npy'}' has {size} bytes, above the limit " \
           f"{size - 1}; expected a smaller file (raise it with VIGEN_MAX_DATA_BYTES)" in stderr
    stderr = refused(tmp_path, spec_text(**refs), env={"VIGEN_MAX_AGENTS": "3"})
    assert stderr.startswith(f"{tmp_path / 'agents.npy'}: agents.mass: got 4 agents, above the limit 3; "
                             "expected at most 3 (raise it with VIGEN_MAX_AGENTS)"), stderr
    stderr = refused(tmp_path, spec_text(**refs), env={"VIGEN_MAX_EDGES": "4"})
    assert stderr.startswith(f"{tmp_path / 'edges.npy'}: graph.edges: got 5 edges, above the limit 4; "), stderr


def test_spec_errors_come_before_data_file_errors(tmp_path: Path) -> None:
    refs = write_files(tmp_path, "csv")
    (tmp_path / "gain.csv").write_text("1\n1\n")
    text = spec_text(**refs).replace("  step: 0.01", "  step: -1")
    with pytest.raises(SpecErrors) as info:
        load_spec(_write(tmp_path / "s.yaml", text))
    files = [e.file for e in info.value.errors]
    assert files == [str(tmp_path / "s.yaml"), str(tmp_path / "gain.csv")]


@pytest.mark.slow
def test_bad_data_file_in_a_subprocess(tmp_path: Path) -> None:
    """The installed command: exit 2, the message on stderr, no traceback, no hang on a FIFO."""
    write_files(tmp_path, "csv")
    os.mkfifo(tmp_path / "pipe.csv")
    (tmp_path / "edges.csv").write_text("0,1\n1,2,3\n")
    for ref, expected in (("pipe.csv", r":8: potential\.distance: the data file .* is a FIFO"),
                          ("distance.csv", r"edges\.csv:2: graph\.edges: expected 2 integers per row, got 3")):
        path = _write(tmp_path / "s.yaml", spec_text(distance=ref, edges="edges.csv"))
        result = subprocess.run([sys.executable, "-m", "vigen.cli", "build", str(path), "-o", str(tmp_path / "o")],
                                capture_output=True, text=True, timeout=120)
        assert result.returncode == 2, result.stderr
        assert re.search(expected, result.stderr) and "Traceback" not in result.stderr, result.stderr


# -- a stepper folder built from data files ---------------------------------------------------------


@pytest.mark.slow
def test_folder_from_data_files_passes_check(tmp_path: Path) -> None:
    refs = write_files(tmp_path, "csv")
    _, result = build(tmp_path, spec_text(**refs))
    assert result.exit_code == 0, result.stderr
    folder = tmp_path / "out" / "square"
    names = {p.name for p in folder.iterdir()}
    assert {"data.graph.edges.npy", "data.agents.mass.npy", "data.initial.positions.npy"} <= names
    manifest = (folder / "manifest.json").read_text()
    assert '"data.graph.edges.npy": "' + hashlib.sha256((folder / "data.graph.edges.npy").read_bytes()).hexdigest() \
        in manifest
    runner = CliRunner()
    check = runner.invoke(cli_main, ["check", str(tmp_path / "out")], catch_exceptions=False)  # every backend
    assert check.exit_code == 0, check.stderr
    assert check.stdout.count("ok    square [") == 4, check.stdout  # python, c, its sweep kernel, casadi
    assert "ok    square [c sweep]" in check.stdout, check.stdout
    # A data file changed behind the spec's back is refused, not used.
    np.save(folder / "data.force.gain.npy", GAINS * 2)
    check = runner.invoke(cli_main, ["check", str(tmp_path / "out"), "--backend", "python"], catch_exceptions=False)
    assert check.exit_code != 0 and "potential.distance" not in check.stderr
    assert "force.gain: the data file" in check.stderr and "the spec names" in check.stderr


# -- speed: numpy, not per-element validation ----------------------------------------------------------


def _big(folder: Path, agents: int) -> tuple[Path, Path]:
    """A ring with chords (about 1.33 edges per agent) in both formats; the two spec files."""
    rng = np.random.default_rng(1)
    ring = np.stack([np.arange(agents), (np.arange(agents) + 1) % agents], axis=1)
    chords = np.stack([np.arange(0, agents, 3), (np.arange(0, agents, 3) + 7) % agents], axis=1)
    values = {"edges": np.concatenate([ring, chords]).astype(np.int64), "agents": 1.0 + rng.random(agents)}
    values["distance"] = 1.0 + rng.random(len(values["edges"]))
    values["positions"] = rng.normal(size=(agents, 2))
    values["velocities"] = rng.normal(size=(agents, 2))
    specs = []
    for fmt in ("npy", "csv"):
        for key, v in values.items():
            if fmt == "npy":
                np.save(folder / f"{key}.npy", v)
            else:
                np.savetxt(folder / f"{key}.csv", v, fmt="%d" if v.dtype.kind == "i" else "%.17g", delimiter=",")
        specs.append(_write(folder / f"big_{fmt}.yaml", TEMPLATE.format(
            agents=f"{{mass: agents.{fmt}}}", edges=f"edges.{fmt}", distance=f"distance.{fmt}", gain="1.0",
            positions=f"positions.{fmt}", velocities=f"velocities.{fmt}")))
    return specs[0], specs[1]


def _measure(folder: Path, agents: int) -> None:
    npy, csv = _big(folder, agents)
    specs = []
    for path in (npy, csv):
        start = time.perf_counter()
        spec = load_spec(path, Limits())
        loaded = time.perf_counter()
        text, files = normalized_spec(spec)
        done = time.perf_counter()
        specs.append(spec)
        print(f"\nbenchmark {path.name}: {spec.agents} agents, {len(spec.edges)} edges: load_spec "
              f"{loaded - start:.2f} s, normalized_spec {done - loaded:.2f} s ({len(text)} bytes of YAML, "
              f"{sum(map(len, files.values()))} bytes of data)")
        assert len(text) < 2000
    assert same(specs[0], specs[1])


def test_moderate_size_benchmark(tmp_path: Path) -> None:
    _measure(tmp_path, 20_000)


@pytest.mark.slow
def test_hundred_thousand_agents_benchmark(tmp_path: Path) -> None:
    _measure(tmp_path, 100_000)


def test_a_link_inside_the_folder_is_followed(tmp_path: Path) -> None:
    """A symbolic link that stays inside the spec's folder names the file it points to."""
    write_files(tmp_path, "csv")
    (tmp_path / "data").mkdir()
    os.replace(tmp_path / "distance.csv", tmp_path / "data" / "real.csv")
    os.symlink("data/real.csv", tmp_path / "distance.csv")
    _, result = build(tmp_path, spec_text(distance="distance.csv"), None)
    assert result.exit_code == 0, result.stderr
