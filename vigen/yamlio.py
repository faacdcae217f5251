"""Reading spec files: YAML 1.2, plain data only, every node located by line.

The spec is untrusted input, so the reader accepts only what a spec needs:

- a regular file (not a FIFO, a directory, a device or a socket: reading those can block
  forever or never end), checked before it is opened and again on the open descriptor;
- at most :attr:`Limits.spec_bytes` bytes of UTF-8 (a leading BOM is allowed);
- exactly one YAML 1.2 document whose top level is a mapping;
- no duplicate keys, no tags (``!!float``, ``!custom``), no anchors or aliases
  (aliases are how "billion laughs" files blow up), no ``%TAG`` directive and no
  ``%YAML`` version other than 1.2;
- at most :attr:`Limits.yaml_nodes` nodes, nested at most :attr:`Limits.yaml_depth` deep.

Plain scalars are resolved by the YAML 1.2 core schema only: ``<<`` is an ordinary
string (so a merge key is refused later as an unknown key, never merged), and so are
``=`` and dates, which ruamel.yaml would otherwise read with YAML 1.1 types.

The event stream is checked before anything is constructed, so a hostile file costs
one linear scan. The document is then built by ruamel.yaml's round-trip loader, whose
mappings and sequences remember the line of every key and item: :func:`line_of` turns
a field path such as ``("graph", "edges", 3)`` into a 1-based line. Every problem is
raised as a :class:`~vigen.errors.SpecError` with file and line.
"""

from __future__ import annotations

import os
import re
import stat
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from ruamel.yaml import YAML
from ruamel.yaml.comments import CommentedMap, CommentedSeq
from ruamel.yaml.error import MarkedYAMLError, YAMLError
from ruamel.yaml.events import (
    AliasEvent,
    CollectionEndEvent,
    CollectionStartEvent,
    DocumentStartEvent,
    Event,
    MappingStartEvent,
    NodeEvent,
)
from ruamel.yaml.reader import ReaderError
from ruamel.yaml.resolver import VersionedResolver

from .errors import SpecError
from .fsio import read_at_most
from .limits import DEFAULT_LIMITS, Limits

PathPart = str | int
"""One step of a field path: a mapping key or a sequence index."""

_PLAIN_KEY = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_-]{0,63}")
"""Keys shown as ``.key`` in a field path; any other key is shown as ``['key']``."""


def format_path(path: Sequence[PathPart]) -> str:
    """Dotted field path: ``("graph", "edges", 3)`` -> ``graph.edges[3]``."""
    out = ""
    for part in path:
        if isinstance(part, int):
            out += f"[{part}]"
        elif not _PLAIN_KEY.fullmatch(part):  # a hostile key stays on one quoted line
            out += f"[{part[:70]!r}]"
        else:
            out += f".{part}" if out else str(part)
    return out


_NOT_CORE = frozenset(("tag:yaml.org,2002:merge", "tag:yaml.org,2002:value",
                       "tag:yaml.org,2002:timestamp", "tag:yaml.org,2002:yaml"))
"""Implicit types ruamel.yaml resolves even in YAML 1.2 that the 1.2 core schema does not have."""


class CoreResolver(VersionedResolver):
    """ruamel.yaml's resolver without merge keys (``<<``), ``=`` values and timestamps.

    A plain ``<<`` is then the string ``'<<'``: the mapping keeps it as an ordinary key
    and validation refuses it like any unknown key, at its line.
    """

    @property
    def versioned_resolver(self) -> Any:
        table = super().versioned_resolver
        cached = getattr(self, "_core_table", None)
        if cached is None or cached[0] is not table:
            core = {first: [(tag, rx) for tag, rx in pairs if str(tag) not in _NOT_CORE]
                    for first, pairs in table.items()}
            cached = self._core_table = (table, core)
        return cached[1]


def _yaml() -> YAML:
    yaml = YAML(typ="rt")
    yaml.version = (1, 2)
    yaml.allow_duplicate_keys = False
    yaml.Resolver = CoreResolver
    return yaml


def _mark_line(mark: Any) -> int | None:
    line = getattr(mark, "line", None)
    return line + 1 if isinstance(line, int) else None


_FILE_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
               (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
               (stat.S_ISSOCK, "a socket"))


def _not_regular(name: str, mode: int) -> SpecError | None:
    """The error for a file that is not a regular file (None for a regular file)."""
    if stat.S_ISREG(mode):
        return None
    kind = next((text for test, text in _FILE_KINDS if test(mode)), "not a regular file")
    return SpecError(name, None, "", f"the spec is {kind}, not a regular file; expected a regular "
                     f"file holding the spec")


def read_spec_bytes(path: str | Path, limits: Limits = DEFAULT_LIMITS) -> bytes:
    """The bytes of the regular file at ``path``, refusing files larger than ``limits.spec_bytes``.

    Anything but a regular file (a FIFO, a directory, ``/dev/zero``, a terminal or pipe
    behind ``/dev/stdin``, a socket) is refused before it is opened: reading it could
    block forever or never end. The file is then opened with ``O_NONBLOCK`` (opening a
    FIFO that replaced the file in the meantime does not block) and checked again with
    ``fstat`` on the descriptor, so the file read is the file checked. At most
    ``spec_bytes + 1`` bytes are read, whatever the file's size.
    """
    name = str(path)

    def unreadable(exc: OSError) -> SpecError:
        return SpecError(name, None, "", f"cannot read the spec: {exc.strerror or exc}; "
                         f"expected a readable spec file")

    try:
        bad = _not_regular(name, os.stat(path).st_mode)
    except OSError as exc:
        raise unreadable(exc) from None
    if bad is not None:
        raise bad
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        raise unreadable(exc) from None
    try:
        bad = _not_regular(name, os.fstat(fd).st_mode)
        if bad is not None:
            raise bad
        data = read_at_most(fd, limits.spec_bytes, 1 << 16)
    except OSError as exc:
        raise unreadable(exc) from None
    finally:
        os.close(fd)
    if len(data) > limits.spec_bytes:
        raise SpecError(name, None, "",
                        f"the spec file is larger than {limits.spec_bytes} bytes; "
                        f"expected a smaller file (limit VIGEN_MAX_SPEC_BYTES)")
    return data


def decode_spec_bytes(data: bytes, filename: str) -> str:
    """``data`` decoded as UTF-8 (BOM dropped); a :class:`SpecError` at the first bad byte."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise SpecError(filename, line, "",
                        f"byte 0x{data[exc.start]:02x} is not valid UTF-8; "
                        f"expected a UTF-8 text file") from None
    return text.removeprefix("\ufeff")


def _check_events(events: Iterable[Event], filename: str, limits: Limits) -> int | None:
    """Refuse tags, anchors, aliases, directives, several documents, too many or too deep nodes.

    Returns the 1-based line of the root node (None for an empty stream).
    """
    root_line: int | None = None
    # One entry per open collection: [is a mapping, nodes seen in it]; in a mapping,
    # the nodes at even positions are keys.
    open_collections: list[list[int]] = []
    nodes = 0
    depth = 0
    documents = 0
    for event in events:
        line = _mark_line(event.start_mark)
        if isinstance(event, DocumentStartEvent):
            documents += 1
            if documents > 1:
                raise SpecError(filename, line, "",
                                "a second YAML document; expected exactly one document")
            if event.version is not None and tuple(event.version) != (1, 2):
                version = ".".join(str(v) for v in event.version)
                raise SpecError(filename, line, "",
                                f"%YAML {version} directive; expected YAML 1.2 (or no directive)")
            if event.tags:
                raise SpecError(filename, line, "", "%TAG directive; expected plain data")
        if isinstance(event, AliasEvent):
            raise SpecError(filename, line, "",
                            f"alias *{event.anchor}; expected plain data "
                            f"(anchors and aliases are not allowed)")
        if isinstance(event, NodeEvent):
            if event.anchor is not None:
                raise SpecError(filename, line, "",
                                f"anchor &{event.anchor}; expected plain data "
                                f"(anchors and aliases are not allowed)")
            tag = getattr(event, "tag", None)
            if tag is not None:
                raise SpecError(filename, line, "",
                                f"tag {tag}; expected plain data (tags are not allowed)")
            if open_collections:
                top = open_collections[-1]
                if top[0] and top[1] % 2 == 0 and isinstance(event, CollectionStartEvent):
                    raise SpecError(filename, line, "",
                                    "a list or mapping used as a mapping key; expected a plain key")
                top[1] += 1
            nodes += 1
            if root_line is None:
                root_line = line
            if nodes > limits.yaml_nodes:
                raise SpecError(filename, line, "",
                                f"more than {limits.yaml_nodes} YAML nodes; expected a smaller "
                                f"spec (limit VIGEN_MAX_YAML_NODES)")
        if isinstance(event, CollectionStartEvent):
            open_collections.append([int(isinstance(event, MappingStartEvent)), 0])
            depth += 1
            if depth > limits.yaml_depth:
                raise SpecError(filename, line, "",
                                f"YAML collections nested more than {limits.yaml_depth} deep; "
                                f"expected a flatter spec (limit VIGEN_MAX_YAML_DEPTH)")
        elif isinstance(event, CollectionEndEvent):
            open_collections.pop()
            depth -= 1
    return root_line


def _yaml_error(exc: YAMLError, text: str, filename: str) -> SpecError:
    """A ruamel error turned into a one-line :class:`SpecError`."""
    line: int | None = None
    if isinstance(exc, MarkedYAMLError):
        line = _mark_line(exc.problem_mark) or _mark_line(exc.context_mark)
        problem = exc.problem or exc.context or "invalid YAML"
        context_line = _mark_line(exc.context_mark)
        if exc.problem and exc.context and context_line is not None and context_line != line:
            problem = f"{problem.strip()} ({exc.context.strip()} started on line {context_line})"
        if "duplicate key" in str(exc).lower():
            key = _duplicate_key(exc)
            problem = f"duplicate key {key!r}" if key else "duplicate key"
            problem += "; expected each key once per mapping"
        else:
            problem = f"invalid YAML: {problem.strip()}; expected valid YAML 1.2"
    elif isinstance(exc, ReaderError):
        line = text[: exc.position].count("\n") + 1
        char = exc.character
        code = char if isinstance(char, int) else ord(str(char)[:1] or "\0")
        problem = f"invalid character U+{code:04X}; expected printable text"
    else:
        problem = f"invalid YAML: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}"
    return SpecError(filename, line, "", problem)


def _duplicate_key(exc: MarkedYAMLError) -> str | None:
    """The key named in ruamel's duplicate-key message (``found duplicate key "x" ...``)."""
    problem = exc.problem or ""
    start = problem.find('"')
    end = problem.find('"', start + 1)
    return problem[start + 1 : end] if 0 <= start < end else None


def parse_yaml_text(text: str, filename: str, limits: Limits = DEFAULT_LIMITS) -> CommentedMap:
    """The spec document in ``text``: a round-trip mapping with line information.

    Raises :class:`SpecError` for an oversized text, invalid YAML, anything beyond plain
    data (see the module docstring), an empty document or a top level that is not a mapping.
    """
    try:
        size = len(text.encode("utf-8"))
    except UnicodeEncodeError as exc:
        line = text[: exc.start].count("\n") + 1
        raise SpecError(filename, line, "", "text is not encodable as UTF-8; "
                        "expected a UTF-8 text file") from None
    if size > limits.spec_bytes:
        raise SpecError(filename, None, "",
                        f"the spec is larger than {limits.spec_bytes} bytes; expected a "
                        f"smaller file (limit VIGEN_MAX_SPEC_BYTES)")
    text = text.removeprefix("\ufeff")
    yaml = _yaml()
    try:
        root_line = _check_events(yaml.parse(text), filename, limits)
        doc = yaml.load(text)
    except YAMLError as exc:
        raise _yaml_error(exc, text, filename) from None
    except RecursionError:
        raise SpecError(filename, None, "", "YAML nested too deeply; expected a flatter spec") from None
    if doc is None:
        raise SpecError(filename, 1, "", "the spec is empty; expected a mapping of spec keys "
                        "(name, dimension, agents, ...)")
    if not isinstance(doc, CommentedMap):
        kind = "a list" if isinstance(doc, CommentedSeq) else f"the scalar {str(doc)[:40]!r}"
        line = root_line or 1
        raise SpecError(filename, line, "",
                        f"the top level is {kind}; expected a mapping of spec keys "
                        f"(name, dimension, agents, ...)")
    return doc


def load_yaml(path: str | Path, limits: Limits = DEFAULT_LIMITS) -> CommentedMap:
    """Read, decode and parse the spec file at ``path`` (see :func:`parse_yaml_text`)."""
    name = str(path)
    text = decode_spec_bytes(read_spec_bytes(path, limits), name)
    return parse_yaml_text(text, name, limits)


def _own_line(node: Any) -> int | None:
    """1-based line where a round-trip collection starts, or None for scalars."""
    lc = getattr(node, "lc", None)
    line = getattr(lc, "line", None) if lc is not None else None
    return line + 1 if isinstance(line, int) else None


def line_of(doc: Any, path: Sequence[PathPart]) -> int | None:
    """1-based line of the field at ``path`` in a round-trip document.

    A mapping entry is located by its key's line (any key, also a non-string one such as
    ``7``), a sequence item by the item's line.
    When the path leaves the document (a missing key, an index past the end, a step
    into a scalar), the line of the deepest field that exists is returned: a missing
    ``discretization.step`` is reported at ``discretization:``. ``None`` only when
    ``doc`` carries no line information at all.
    """
    node = doc
    line = _own_line(doc)
    for part in path:
        try:
            if isinstance(node, CommentedMap) and part in node:
                line = node.lc.key(part)[0] + 1
            elif (isinstance(node, CommentedSeq) and isinstance(part, int)
                  and 0 <= part < len(node)):
                line = node.lc.item(part)[0] + 1
            else:
                break
        except (KeyError, IndexError, TypeError, AttributeError):
            break
        node = node[part]
    return line
