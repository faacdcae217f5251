"""Spec values stored in data files (``.csv`` or ``.npy``) instead of YAML lists.

A large formation does not fit in YAML (:attr:`Limits.yaml_nodes`): its edges, its per-edge
values, its masses and its initial state may each be a *data reference* instead of a list
(docs/contract.md section 1.16):

- a string, the file's path relative to the spec's folder, ending in ``.csv`` or ``.npy``;
- or a mapping ``{file: PATH, sha256: HEX}``: the same, and the file must have that sha256
  (the normalized spec writes this form, so a changed data file is refused, not used).

This module reads such files as untrusted input, with the care :mod:`vigen.yamlio` takes
for the spec: the path must be relative, free of NUL and of ``..``; only a regular file is
read (a FIFO, a device or a directory is refused before it is read, and the file is
opened with ``O_NONBLOCK`` and checked again on the descriptor); at most
:attr:`Limits.data_bytes` bytes. A ``.npy`` file is parsed from its header by hand:
only plain numeric dtypes, never a pickle, and its data must be exactly what the header
announces (a header claiming 10^12 elements costs nothing). A ``.csv`` file is UTF-8
text, one row per line, values separated by commas; blank lines and ``#`` comments are
skipped. It is parsed by numpy in one pass; only when that fails is it read again line
by line, to name the line at fault.

Every problem is a :class:`~vigen.errors.SpecError` in the ``FILE:LINE: field: ...`` form:
a bad reference (missing file, absolute path, wrong sha256) at the spec's line, a bad
content in the data file (its CSV line; no line for ``.npy``).

The values of a loaded file are validated by :mod:`vigen.spec`, as inline lists are, with
numpy. The other way round, :func:`data_file_bytes` writes the canonical data file of a
normalized spec: ``.npy`` version 1.0, little-endian int64 (edges) or float64, C order,
so the same values always give the same bytes.
"""

from __future__ import annotations

import errno
import hashlib
import io
import os
import re
import stat
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field as dc_field
from enum import Enum
from typing import Any

import numpy as np

from .errors import SpecError, SpecErrors
from .fsio import read_at_most
from .limits import Limits

__all__ = ["INLINE_MAX", "MAX_REPORTED", "DataArray", "DataProblem", "Kind", "agent_field", "data_file_bytes",
           "data_file_name", "edge_field", "load_data", "sha256_hex"]

SUFFIXES = (".csv", ".npy")
"""The data file formats, by file name suffix."""

MAX_REPORTED = 10
"""At most this many problems are reported for the values of one data file (then a count)."""

INLINE_MAX = 4096
"""Above this many agents (edges), the normalized spec writes every per-agent (per-edge) list
as a data file, whatever the source: a normalized spec must load again under the YAML
ceilings (:attr:`Limits.yaml_nodes`, :attr:`Limits.spec_bytes`)."""

_EDGE_FIELDS = ("graph.edges", "potential.distance", "force.gain")
_EDGE_PREFIXES = ("potential.parameters.", "force.parameters.", "potential.distance.", "force.gain.",
                  "potential.mismatch.")
_AGENT_FIELDS = ("agents.mass", "initial.positions", "initial.velocities")
_AGENT_PREFIXES = ("agent_force.parameters.", "lagrangian.parameters.")


def edge_field(path: str) -> bool:
    """Whether the normalized field ``path`` holds one value (or pair) per edge."""
    return path in _EDGE_FIELDS or path.startswith(_EDGE_PREFIXES)


def agent_field(path: str) -> bool:
    """Whether the normalized field ``path`` holds one value (or row) per agent."""
    return path in _AGENT_FIELDS or path.startswith(_AGENT_PREFIXES)


class Kind(str, Enum):
    """What a data file holds."""

    EDGES = "edges"    # E rows of 2 integers: int64 (E, 2)
    VECTOR = "vector"  # one number per row: float64 (K,)
    MATRIX = "matrix"  # rows of n numbers: float64 (s, n)


class DataProblem(Exception):
    """A bad data reference (the path, the file's kind, size or sha256): reported at the spec's line."""


@dataclass(frozen=True, eq=False)
class DataArray:
    """The values of one data file, as read (not yet validated against the spec).

    ``values``: int64 ``(E, 2)`` for :attr:`Kind.EDGES`, float64 ``(K,)`` for
    :attr:`Kind.VECTOR`, float64 ``(rows, cols)`` for :attr:`Kind.MATRIX`. ``file`` is the
    file as messages show it (the spec's folder joined with the reference), ``field`` the
    spec field it fills. For a CSV file, :meth:`line` gives the line of a row.
    """

    values: np.ndarray
    file: str
    field: str
    sha256: str
    _lines: tuple[str, ...] | None = dc_field(default=None, repr=False, compare=False)
    _rows: list[np.ndarray] = dc_field(default_factory=list, repr=False, compare=False)

    def line(self, row: int | None) -> int | None:
        """The 1-based line of data row ``row`` in a CSV file (None for ``.npy``, or no row)."""
        if self._lines is None or row is None:
            return None
        if not self._rows:
            self._rows.append(np.array([k + 1 for k, text in enumerate(self._lines) if _content(text)],
                                       dtype=np.int64))
        rows = self._rows[0]
        return int(rows[row]) if 0 <= row < len(rows) else None

    def error(self, problem: str, row: int | None = None, path: str | None = None) -> SpecError:
        """A :class:`SpecError` in this file, at the line of ``row``, for ``path`` (default the field)."""
        return SpecError(self.file, self.line(row), self.field if path is None else path, problem)


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# -- the reference ----------------------------------------------------------------------------


def _check_reference(name: str) -> None:
    """A relative path inside the spec's folder, naming a .csv or .npy file."""
    shown = repr(name[:200])
    if "\0" in name:
        raise DataProblem(f"the file name {shown} holds a NUL character; expected a file name relative to the "
                          "spec's folder")
    if os.path.isabs(name) or name.startswith(("/", "\\")) or (os.name == "nt" and re.match(r"[A-Za-z]:", name)):
        raise DataProblem(f"{shown} is an absolute path; expected a path relative to the spec's folder")
    if ".." in re.split(r"[/\\]", name):
        raise DataProblem(f"{shown} leaves the spec's folder ('..'); expected a path inside the spec's folder")
    if not name.endswith(SUFFIXES):
        raise DataProblem(f"{shown} is not a .csv or .npy file; expected a file name ending in .csv or .npy")


_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"))


def _regular(shown: str, mode: int) -> None:
    if not stat.S_ISREG(mode):
        kind = next((text for test, text in _KINDS if test(mode)), "not a regular file")
        raise DataProblem(f"the data file {shown} is {kind}; expected a regular .csv or .npy file")


def _os_problem(shown: str, exc: OSError) -> DataProblem:
    if exc.errno == errno.ELOOP:
        return DataProblem(f"the data file {shown} is a symbolic link loop; expected a regular .csv or .npy file")
    if exc.errno == errno.ENOENT:
        return DataProblem(f"the data file {shown} does not exist; expected a .csv or .npy file relative to the "
                           "spec's folder")
    return DataProblem(f"cannot read the data file {shown}: {exc.strerror or exc}; expected a readable regular file")


def _inside(path: str, base: str, shown: str) -> None:
    """A symbolic link may rename a file, not reach outside the spec's folder: the file's
    real path must lie below the folder's real path (else its content, or a part of it in
    an error message, would come from anywhere: /etc/passwd, /proc/self/environ)."""
    try:
        real, root = os.path.realpath(path, strict=True), os.path.realpath(base)
    except OSError as exc:
        raise _os_problem(shown, exc) from None
    if os.path.commonpath([real, root]) != root:
        raise DataProblem(f"the data file {shown} is a link to {real!r}, outside the spec's folder; expected a "
                          "file inside the spec's folder")


def read_data_bytes(path: str, shown: str, limits: Limits) -> bytes:
    """The bytes of the regular file ``path`` (at most ``limits.data_bytes``); :class:`DataProblem` otherwise."""
    try:
        _regular(shown, os.stat(path).st_mode)
    except OSError as exc:
        raise _os_problem(shown, exc) from None
    flags = (os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0)
             | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0))
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        raise _os_problem(shown, exc) from None
    try:
        st = os.fstat(fd)
        _regular(shown, st.st_mode)  # the file opened is the file checked
        if st.st_nlink > 1:
            # A hard link is another name of a file that may live anywhere on the file
            # system: no path check can tell, so a data file must have one name.
            raise DataProblem(f"the data file {shown} has {st.st_nlink} hard links; expected a file with one "
                              "name, inside the spec's folder (copy it instead of linking it)")
        cap = limits.data_bytes
        if st.st_size > cap:
            raise DataProblem(f"the data file {shown} has {st.st_size} bytes, above the limit {cap}; expected a "
                              f"smaller file (raise it with VIGEN_MAX_DATA_BYTES)")
        data = read_at_most(fd, cap, 1 << 24)
    except OSError as exc:
        raise _os_problem(shown, exc) from None
    finally:
        os.close(fd)
    if len(data) > cap:  # it grew while it was read
        raise DataProblem(f"the data file {shown} has more than {cap} bytes; expected a smaller file "
                          f"(raise it with VIGEN_MAX_DATA_BYTES)")
    return data


def load_data(name: str, sha256: str | None, kind: Kind, field_path: str, base: str, limits: Limits,
              cols: int | None = None) -> DataArray:
    """Read the data file ``name`` (relative to the folder ``base``) for the spec field ``field_path``.

    ``cols`` is the expected number of columns of a :attr:`Kind.MATRIX` (None: any, the
    same in every row). Raises :class:`DataProblem` for a bad reference, :class:`SpecError`
    or :class:`SpecErrors` (in the data file) for a bad content.
    """
    _check_reference(name)
    path = os.path.join(base, name)
    shown = repr(path)
    _inside(path, base, shown)
    data = read_data_bytes(path, shown, limits)
    digest = sha256_hex(data)
    if sha256 is not None and digest != sha256:
        raise DataProblem(f"the data file {shown} has sha256 {digest}, not the {sha256} the spec names; expected "
                          "the data file the spec was written with (restore it, or rebuild from the original spec)")
    if name.endswith(".npy"):
        values = _read_npy(data, path, field_path, kind, cols)
        return DataArray(values, path, field_path, digest)
    return _read_csv(data, path, field_path, kind, cols, digest)


# -- .npy -------------------------------------------------------------------------------------

_SHAPES = {Kind.EDGES: "(E, 2): one row [i, j] per edge", Kind.VECTOR: "(K,): one number per edge or agent",
           Kind.MATRIX: "(rows, n): one row of n numbers per agent"}


def _read_npy(data: bytes, file: str, field_path: str, kind: Kind, cols: int | None) -> np.ndarray:
    """The array of a ``.npy`` file, checked from its header before any data is touched."""
    def bad(problem: str) -> SpecError:
        return SpecError(file, None, field_path, problem)

    fmt = np.lib.format
    fh = io.BytesIO(data)
    try:
        version = fmt.read_magic(fh)
    except ValueError:
        raise bad("not a .npy file (no numpy magic string); expected a file written by numpy.save") from None
    try:
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(fh, max_header_size=10000)
        elif version == (2, 0):
            shape, fortran, dtype = fmt.read_array_header_2_0(fh, max_header_size=10000)
        else:
            raise bad(f".npy format version {version[0]}.{version[1]}; expected version 1.0 or 2.0 (numpy.save)")
    except (ValueError, SyntaxError, TypeError) as exc:
        # numpy's own text may name Python internals (an AST node and its address): keep
        # only what says which part of the header is wrong, and nothing that changes by run.
        said = re.sub(r"<[^<>]* at 0x[0-9a-fA-F]+>", "an expression", str(exc).splitlines()[0])[:120]
        raise bad(f"invalid .npy header ({said}); expected a file written by numpy.save") from None
    if dtype.hasobject:
        raise bad(f"an array of Python objects (dtype {dtype.str}, loaded only by unpickling); expected a numeric "
                  "array (pickles are never loaded)")
    if dtype.fields is not None or dtype.subdtype is not None:
        raise bad(f"a structured dtype {str(dtype)[:80]}; expected a plain numeric array")
    if kind is Kind.EDGES and dtype.kind not in "iu":
        raise bad(f"dtype {dtype.name} is not an integer type; expected integer agent indices (int64)")
    if dtype.kind not in "iuf" or (dtype.kind == "f" and dtype.itemsize > 8):
        raise bad(f"dtype {dtype.name} is not a supported numeric type; expected float64 (or another integer or "
                  "float type of at most 64 bits)")
    ndim = 1 if kind is Kind.VECTOR else 2
    shown = "(" + ", ".join(str(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"
    if (len(shape) != ndim or (kind is Kind.EDGES and shape[1] != 2)
            or (kind is Kind.MATRIX and cols is not None and shape[1] != cols)):
        expected = _SHAPES[kind] if kind is not Kind.MATRIX or cols is None else f"(rows, {cols}): one row of " \
            f"{cols} numbers (the dimension) per agent"
        raise bad(f"an array of shape {shown}; expected shape {expected}")
    count = 1
    for n in shape:
        count *= int(n)
    offset = fh.tell()
    size = len(data) - offset
    if count * dtype.itemsize != size:
        raise bad(f"the header announces {count} values of {dtype.name} ({count * dtype.itemsize} bytes) but the "
                  f"file holds {size} bytes of data; expected a complete file written by numpy.save")
    array = np.frombuffer(data, dtype=dtype, count=count, offset=offset).reshape(
        tuple(int(n) for n in shape), order="F" if fortran else "C")
    if kind is Kind.EDGES:
        if dtype.kind == "u" and dtype.itemsize == 8 and array.size and int(array.max()) > np.iinfo(np.int64).max:
            raise bad(f"index {int(array.max())} is too large; expected agent indices")
        return np.ascontiguousarray(array, dtype=np.int64)
    return np.ascontiguousarray(array, dtype=np.float64)


# -- .csv -------------------------------------------------------------------------------------

_INT = re.compile(r"[+-]?[0-9]+")
_INT64_MAX = int(np.iinfo(np.int64).max)
_FLOAT = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*(?:[eE][+-]?[0-9]+)?|\.[0-9]+(?:[eE][+-]?[0-9]+)?|nan|inf|infinity)",
                    re.IGNORECASE)


def _content(line: str) -> str:
    """A CSV line without its ``#`` comment and surrounding blanks ('' for a blank or comment line)."""
    return line.partition("#")[0].strip()


def _decode(data: bytes, file: str, field_path: str) -> str:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise SpecError(file, line, field_path, f"byte 0x{data[exc.start]:02x} is not valid UTF-8; expected a "
                        "UTF-8 text file") from None
    return text.removeprefix("\ufeff")


def _noun(kind: Kind, cols: int) -> str:
    if kind is Kind.EDGES:
        return "2 integers"
    return "1 number" if cols == 1 else f"{cols} numbers"


def _read_csv(data: bytes, file: str, field_path: str, kind: Kind, cols: int | None, digest: str) -> DataArray:
    """The values of a CSV file: numpy's parser in one pass, and a scan by lines only to name a bad line."""
    text = _decode(data, file, field_path)
    lines = tuple(line.removesuffix("\r") for line in text.split("\n"))
    if text.endswith("\n"):
        lines = lines[:-1]
    want = 2 if kind is Kind.EDGES else 1 if kind is Kind.VECTOR else cols
    dtype = np.int64 if kind is Kind.EDGES else np.float64
    rows = [c for c in map(_content, lines) if c]
    values: np.ndarray | None = None
    if "\0" not in text:  # numpy's reader stops at a NUL: the scan names the line
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # an empty file: "input contained no data"
                values = np.loadtxt(rows, delimiter=",", comments=None, dtype=dtype, ndmin=2, encoding=None)
        except (ValueError, OverflowError, TypeError):
            values = None
    found = DataArray(np.zeros((0,)), file, field_path, digest, lines)
    if values is None or (want is not None and values.shape[1] != want and values.shape[0] > 0):
        errors = _scan(lines, kind, want, found)
        if errors:
            if len(errors) == 1:
                raise errors[0]
            raise SpecErrors(errors)
        # numpy refused what the scan accepts: read the rows here
        convert = int if kind is Kind.EDGES else float
        values = np.array([[convert(c.strip()) for c in row.split(",")] for row in rows], dtype=dtype)
    if values.shape[0] == 0:
        values = np.zeros((0, want or 0), dtype=dtype)
    out = values[:, 0].copy() if kind is Kind.VECTOR else np.ascontiguousarray(values)
    return DataArray(out, file, field_path, digest, lines)


def _scan(lines: Sequence[str], kind: Kind, want: int | None, data: DataArray) -> list[SpecError]:
    """The bad lines of a CSV file (at most :data:`MAX_REPORTED`, then a count)."""
    errors: list[SpecError] = []
    more = 0
    token = _INT if kind is Kind.EDGES else _FLOAT
    first: int | None = None  # the line that set the number of columns, when the spec does not
    for k, line in enumerate(lines, start=1):
        content = _content(line)
        if not content:
            continue
        cells = [c.strip() for c in content.split(",")]
        problem: str | None = None
        if want is None:
            want, first = len(cells), k
        if len(cells) != want:
            after = f" (as on line {first})" if first is not None else ""
            problem = f"expected {_noun(kind, want)} per row{after}, got {len(cells)}"
        else:
            bad = next((c for c in cells if not token.fullmatch(c)), None)
            if bad is not None:
                what = "an integer" if kind is Kind.EDGES else "a number"
                shown = repr(bad[:40]) if bad else "an empty value"
                problem = f"{shown} is not {what}; expected {_noun(kind, want)} per row, separated by commas"
            elif kind is Kind.EDGES and any(len(c.lstrip("+-")) > 19 or abs(int(c)) > _INT64_MAX for c in cells):
                problem = "an index too large for a 64-bit integer; expected agent indices"
        if problem is None:
            continue
        if len(errors) < MAX_REPORTED:
            errors.append(SpecError(data.file, k, data.field, problem))
        else:
            more += 1
    if more:
        errors.append(SpecError(data.file, None, data.field, f"{more} more bad lines; expected every row of "
                                "numbers separated by commas"))
    return errors


# -- the canonical data files of a normalized spec ----------------------------------------------


def data_file_name(path: str) -> str:
    """The canonical data file of the normalized field ``path``: ``data.graph.edges.npy``."""
    return f"data.{path}.npy"


def data_file_bytes(values: Any, integer: bool = False) -> bytes:
    """``values`` as a ``.npy`` file (version 1.0, little-endian int64 or float64, C order).

    The same values always give the same bytes, so the spec's sha256 pins its data.
    """
    array = np.ascontiguousarray(np.asarray(values, dtype="<i8" if integer else "<f8"))
    out = io.BytesIO()
    np.lib.format.write_array(out, array, version=(1, 0), allow_pickle=False)
    return out.getvalue()
