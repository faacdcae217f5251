"""``vigen estimate``: extended Kalman filters on the integrator (:mod:`vigen.estimation`)."""

from __future__ import annotations

from pathlib import Path

import click

from .cli_run import guarded


def register(main: click.Group) -> None:
    """Add the ``estimate`` command to ``main`` (idempotent)."""
    if "estimate" in main.commands:
        return

    from .estimation_options import (
        DEFAULT_NOISE,
        DEFAULT_PROCESS_NOISE,
        DEFAULT_Q0_SIGMA,
        DEFAULT_UNSEEN_NOISE,
        DEFAULT_V0_SIGMA,
        FILTERS,
        MEASURES,
    )

    @main.command()
    @click.argument("spec", type=click.Path(dir_okay=False, path_type=Path))
    @click.option("-o", "--out", default="estimates", show_default=True, type=str,
                  help="Folder that receives OUT/<name>/ (estimate.npz, estimate.json, errors.png, stepper/).")
    @click.option("--measure", type=click.Choice(MEASURES), default="distances", show_default=True,
                  help="What is measured at every step: every agent's position, q_a - q_b per edge, or "
                  "|q_a - q_b| per edge (plus the anchors' positions).")
    @click.option("--noise", default=DEFAULT_NOISE, show_default=True, type=float,
                  help="Standard deviation of the measurement noise (every value).")
    @click.option("--seed", default=0, show_default=True, type=int,
                  help="Seed of the initial-estimate error and of the measurement noise.")
    @click.option("--steps", default=None, type=int, help="Filter steps K [default: the spec's horizon / h].")
    @click.option("--anchors", default=None, metavar="LIST",
                  help="Agents whose positions are measured too, e.g. 0,1, or none [default: none for "
                  "positions, 0 for relative, 0..n-1 for distances].")
    @click.option("--process-noise", default=DEFAULT_PROCESS_NOISE, show_default=True, type=float,
                  help="sigma_a: intensity of the white acceleration noise both filters model.")
    @click.option("--q0-sigma", default=DEFAULT_Q0_SIGMA, show_default=True, type=float,
                  help="Standard deviation of the initial position estimate's error.")
    @click.option("--v0-sigma", default=DEFAULT_V0_SIGMA, show_default=True, type=float,
                  help="Standard deviation of the initial velocity estimate's error.")
    @click.option("--backend", type=click.Choice(["python", "c", "casadi"]), default="python", show_default=True,
                  help="The stepper the VI filter runs on.")
    @click.option("--filter", "filter_", type=click.Choice(FILTERS), default="centralized", show_default=True,
                  help="centralized: the VI and RK4 filters; decentralized: also one VI filter per agent "
                  "(explicit-local schemes).")
    @click.option("--unseen-noise", default=DEFAULT_UNSEEN_NOISE, show_default=True, type=float,
                  help="Decentralized filter: sigma_u, the acceleration noise of one interaction an agent "
                  "cannot see.")
    @click.option("--no-pictures", is_flag=True, help="Write no errors.png.")
    @click.option("--quiet", is_flag=True, help="No summary line.")
    @guarded
    def estimate(spec: Path, out: str, measure: str, noise: float, seed: int, steps: int | None,
                 anchors: str | None, process_noise: float, q0_sigma: float, v0_sigma: float, backend: str,
                 filter_: str, unseen_noise: float, no_pictures: bool, quiet: bool) -> int:
        """Estimate SPEC's trajectory from noisy measurements: EKF with the VI and with RK4 prediction."""
        from .estimation import estimate as run

        res = run(spec, out, measure=measure, noise=noise, seed=seed, steps=steps, anchors=anchors,
                  process_noise=process_noise, q0_sigma=q0_sigma, v0_sigma=v0_sigma, backend=backend,
                  filter=filter_, unseen_noise=unseen_noise, pictures=not no_pictures,
                  warn=lambda text: click.echo(f"warning: {text}", err=True))
        if not quiet:
            s = res.summary
            bits = []
            for name, f in s["filters"].items():
                rmse = "failed" if f["rmse"] is None else f"RMSE {f['rmse']:.4g}"
                bits.append(f"{name} {rmse}, {f['us_per_step']:.1f} us/step")
            click.echo(f"{s['name']}: {s['steps']} steps of {s['step']!r}, {s['settings']['measure']} "
                       f"(noise {s['settings']['noise']:g}): {'; '.join(bits)}; wrote {Path(out) / s['name']}/")
        return 0
