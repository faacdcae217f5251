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


@lru_cache(maxsize=1)
def environment() -> jinja2.Environment:
    return jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(template_dir())),
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
        autoescape=False,
    )


def render(template: str, **context: object) -> str:
    """Render ``template``; output always ends with exactly one LF."""
    text = environment().get_template(template).render(**context)
    return text.rstrip("\n").replace("\r\n", "\n") + "\n"
