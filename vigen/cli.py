"""The ``vigen`` command: build, check (and more as they come).

Exit status: 0 on success, 2 on bad input (a spec, a usage error: one message, no
traceback), 1 on any other failure. ``--debug`` shows tracebacks.
"""

from __future__ import annotations

from pathlib import Path

import click

from .cli_run import guarded
from .errors import UserError


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--debug", is_flag=True, help="Show tracebacks on failure.")
@click.version_option(package_name="vigen")
def main(debug: bool) -> None:
    """vigen: symbolic generator of forced variational integrators for formations."""


@main.command()
@click.argument("spec", type=click.Path(path_type=Path))
@click.option("-o", "--out", default="generated", show_default=True, type=str,
              help="Folder that receives OUT/<name>/.")
@guarded
def build(spec: Path, out: str) -> int:
    """Derive, classify and generate the stepper of SPEC into OUT/<name>/."""
    from .build import build as do_build

    art = do_build(spec, out, warn=lambda w: click.echo(f"warning: {w}", err=True))
    click.echo(f"{art.name}: {art.scheme.reason}")
    for note in art.notes:
        click.echo(f"{art.name}: note: {note}", err=True)
    click.echo(f"{art.name}: expected order {art.scheme.order}; wrote {Path(out) / art.name}/ "
               f"({', '.join(sorted(art.files))})")
    return 0


@main.command()
@click.argument("folder", required=False, default="generated", type=click.Path(path_type=Path))
@click.option("--backend", "backends", multiple=True, type=click.Choice(["python", "c", "casadi"]),
              help="Backends to verify (default: every backend the folder has).")
@click.option("--steps", default=200, show_default=True, help="Steps of the numeric verification.")
@guarded
def check(folder: Path, backends: tuple[str, ...], steps: int) -> int:
    """Rebuild every stepper under FOLDER and fail on any byte difference or wrong number."""
    from .check import check_folder, stepper_folders

    if not folder.exists():
        raise UserError(f"{folder}: no such folder")
    folders = stepper_folders(folder)
    if not folders:
        raise UserError(f"{folder}: no stepper folders (no */manifest.json)")
    bad = noted = 0
    for f in folders:
        res = check_folder(f, backends or ("python", "c", "casadi"), steps=steps)
        for d in res.diffs:
            click.echo(d, err=True)
        for r in res.reports:
            click.echo(("ok    " if r.ok() else "FAIL  ") + r.line())
        for msg in res.failures:
            click.echo(f"{f}: {msg}", err=True)
        for msg in res.notes:
            click.echo(f"{f}: note: {msg}", err=True)
        if res.diffs:
            click.echo(f"STALE {f}: generated files differ from a rebuild of its spec.yaml", err=True)
        bad += not res.ok
        noted += bool(res.notes)
    if bad:
        click.echo(f"vigen check: {bad} of {len(folders)} stepper folders failed", err=True)
        return 1
    unexercised = f" ({noted} of them fresh but not exercised at their initial data: see the notes)" if noted else ""
    click.echo(f"vigen check: {len(folders)} stepper folders fresh and verified{unexercised}")
    return 0


@main.command()
@guarded
def schema() -> int:
    """Print the JSON Schema of the spec (draft 2020-12; same bytes on every run)."""
    from .schema import json_schema_text

    click.echo(json_schema_text(), nl=False)
    return 0


# simulate and consistency live in their own module.
from .cli_study import register  # noqa: E402

register(main)

from .cli_sweep import register as register_sweep  # noqa: E402

register_sweep(main)

from .cli_estimate import register as register_estimate  # noqa: E402

register_estimate(main)

def entry() -> None:
    """The ``vigen`` program (``[project.scripts]``): :func:`main` in a process of its own."""
    from . import cli_run

    cli_run.STANDALONE = True
    main()


if __name__ == "__main__":  # pragma: no cover
    entry()
