"""Jinja2 environment for the generated sources: strict, with no logic of its own."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import jinja2


def template_dir() -> Path:
    """The ``templates/`` folder: inside the installed package, or at the repository top."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "templates", here.parent / "templates"):
        if (candidate / "python" / "stepper.py.jinja").is_file():
            return candidate
    raise FileNotFoundError("vigen's templates/ folder is missing from this installation")


def wrap(text: str, width: int = 92, prefix: str = "", indent: str = "") -> str:
    """``text`` filled to ``width`` columns, the first line after ``prefix`` and the others
    after ``prefix + indent`` (generated lines stay under about 100 characters)."""
    import textwrap

    return textwrap.fill(str(text), width=width, initial_indent=prefix, subsequent_indent=prefix + indent,
                         break_long_words=False, break_on_hyphens=False)


@lru_cache(maxsize=1)
def environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(template_dir())),
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
        autoescape=False,
    )
    env.filters["wrap"] = wrap
    return env


def render(template: str, **context: object) -> str:
    """Render ``template``; output always ends with exactly one LF."""
    text = environment().get_template(template).render(**context)
    return text.rstrip("\n").replace("\r\n", "\n") + "\n"
