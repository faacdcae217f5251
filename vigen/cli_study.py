"""``vigen simulate`` and ``vigen consistency``, added to the ``vigen`` group by :func:`register`.

Call ``register(main)`` once from :mod:`vigen.cli`; a second call does nothing.
"""

from __future__ import annotations

from pathlib import Path

import click

from .cli_run import guarded


def register(main: click.Group) -> None:
    """Add the ``simulate`` and ``consistency`` commands to ``main`` (idempotent)."""
    if "simulate" in main.commands and "consistency" in main.commands:
        return

    @main.command()
    @click.argument("spec", type=click.Path(dir_okay=False, path_type=Path))
    @click.option("-o", "--out", default="simulations", show_default=True,
                  type=str, help="Folder that receives OUT/<name>/.")
    @click.option("--compare", default="euler,rk4,exact", show_default=True,
                  help="Comma-separated comparisons: euler, rk4, exact (DOP853), or none.")
    @click.option("--horizon", type=float, default=None, help="Simulated time T (default: the spec's horizon).")
    @click.option("--backend", type=click.Choice(["python", "c"]), default="python", show_default=True)
    @click.option("--quiet", is_flag=True, help="No progress bar and no summary.")
    @guarded
    def simulate(spec: Path, out: str, compare: str, horizon: float | None, backend: str, quiet: bool) -> int:
        """Run the VI of SPEC from its initial data; compare; write simulation.npz and figures."""
        from .simulate import run_simulation

        run_simulation(spec, out, compare, horizon, backend, quiet)
        return 0

    @main.command()
    @click.argument("spec", type=click.Path(dir_okay=False, path_type=Path))
    @click.option("--strict", is_flag=True, help="Exit 1 when the scheme is not consistent with the model.")
    @guarded
    def consistency(spec: Path, strict: bool) -> int:
        """Taylor-expand the DEL residual of SPEC in h: which equation is the scheme consistent with?"""
        from .consistency import consistency_report
        from .spec import load_spec

        loaded = load_spec(spec)
        if loaded.rigid is not None:
            click.echo("consistent by construction: the trapezoidal split of the Lie group variational integrator "
                       "(docs/math.md section 14), order 2, measured against DOP853; not Taylor-expanded")
            return 0
        if loaded.discretization.galerkin is not None:
            from .build import galerkin_consistency

            click.echo(galerkin_consistency(loaded.discretization).scheme_equation)
            return 0
        report = consistency_report(loaded)
        click.echo(report.text())
        comp = loaded.discretization.composition
        if comp is not None:
            click.echo(f"note: this is the base scheme, each of the {comp.stages} stages of the composition "
                       f"{comp.name} (order {comp.order}, docs/math.md section 12): its consistency is the "
                       "composed map's")
        return 1 if strict and not report.consistent else 0
