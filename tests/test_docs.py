"""What the code and the generated files cite must be in the repository's own docs/."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CITING = [ROOT / "vigen", ROOT / "templates", ROOT / "generated", ROOT / "examples", ROOT / "README.md"]
CITE = re.compile(r"docs/(\w+)\.md(?: (?:sections? )?(\d+)(?:\.(\d+))?)?")


def _texts() -> list[tuple[Path, str]]:
    out = []
    for base in CITING:
        paths = [base] if base.is_file() else sorted(p for p in base.rglob("*") if p.is_file())
        for p in paths:
            if p.suffix in {".py", ".jinja", ".c", ".h", ".md", ".yaml", ".json"}:
                out.append((p, p.read_text(encoding="utf-8", errors="replace")))
    return out


def test_every_cited_doc_and_section_exists() -> None:
    missing = []
    seen = 0
    for path, text in _texts():
        for m in CITE.finditer(text):
            seen += 1
            doc = ROOT / "docs" / f"{m.group(1)}.md"
            if not doc.is_file():
                missing.append(f"{path.relative_to(ROOT)}: {m.group(0)} (no such file)")
                continue
            if m.group(2):
                heads = doc.read_text(encoding="utf-8")
                section = m.group(2) + (f".{m.group(3)}" if m.group(3) else "")
                if not re.search(rf"(?m)^#+ {re.escape(section)}[. ]", heads):
                    missing.append(f"{path.relative_to(ROOT)}: {m.group(0)} (no section {section})")
    assert seen > 20  # the code does cite its maths
    assert not missing, "\n".join(missing)


def test_no_citation_points_outside_the_repository() -> None:
    outside = [f"{p.relative_to(ROOT)}" for p, text in _texts()
               if re.search(r"(?<!docs/)\b(MATH|CONTRACT|STYLE)\.md", text)]
    assert not outside, outside
