"""``vigen sweep``: regions of attraction (:mod:`vigen.sweeper`)."""

from __future__ import annotations

from pathlib import Path

import click

from .cli_run import guarded


def register(main: click.Group) -> None:
    """Add the ``sweep`` command to ``main`` (idempotent)."""
    if "sweep" in main.commands:
        return

    @main.command()
    @click.argument("spec", type=click.Path(dir_okay=False, path_type=Path))
    @click.option("-o", "--out", default="sweeps", show_default=True, type=str,
                  help="Folder that receives OUT/<name>/ (sweep.npz, sweep.json, pictures).")
    @click.option("--samples", default=100_000, show_default=True, type=int, help="Random initial conditions.")
    @click.option("--seed", default=0, show_default=True, type=int, help="Seed of the whole sweep.")
    @click.option("--steps", default=None, type=int, help="Horizon in steps [default: the spec's horizon / h].")
    @click.option("--check-every", default=50, show_default=True, type=int,
                  help="Steps between the checks of a run (settled, diverged).")
    @click.option("--no-early-exit", is_flag=True, help="Run every sample to the horizon (only a divergence "
                  "stops one early).")
    @click.option("--q-spread", default=None, type=float,
                  help="Half-width of the box of initial positions around the spec's [default: the largest "
                  "target edge length].")
    @click.option("--v-spread", default=None, type=float,
                  help="Half-width of the box of initial velocities around the spec's [default: the largest "
                  "|v0| component of the spec].")
    @click.option("--distribution", type=click.Choice(["uniform", "normal"]), default="uniform",
                  show_default=True, help="Box (uniform) or Gaussian (normal, spread = standard deviation).")
    @click.option("--vary", multiple=True, metavar="NAME=LO:HI",
                  help="A run-time parameter drawn uniformly per sample (repeatable): h, m, d, w or a "
                  "parameter of the spec's expressions.")
    @click.option("--shape-tol", default=1e-2, show_default=True, type=float,
                  help="Target reached when every |l_e - d_e| <= shape_tol * d_e.")
    @click.option("--speed-tol", default=1e-2, show_default=True, type=float,
                  help="Settled when every relative speed <= speed_tol * d_e (per unit time) at two checks.")
    @click.option("--bound", default=100.0, show_default=True, type=float,
                  help="Diverged when an edge is longer than bound * d_e.")
    @click.option("--target", "targets", multiple=True, type=float,
                  help="Target edge length(s) [default: the spec's distances]; one, or one per edge.")
    @click.option("--slice", "slice_agent", default=None, type=int, metavar="AGENT",
                  help="Basin map: a grid of AGENT's initial position (first two coordinates, +- q-spread), "
                  "the others at the spec's; --samples is then grid^2.")
    @click.option("--grid", default=200, show_default=True, type=int, help="Points per side of the --slice grid.")
    @click.option("--chunk", default=None, type=int,
                  help="Samples per chunk, the unit of --resume and of Dask tasks [default: 65536, fewer for "
                  "large formations].")
    @click.option("--threads", default=None, type=int, help="Threads of the local kernel [default: every core].")
    @click.option("--scheduler", default=None, metavar="ADDRESS",
                  help="Run the chunks on this Dask scheduler (tcp://host:port).")
    @click.option("--workers", default=0, show_default=True, type=int,
                  help="Run the chunks on an embedded Dask LocalCluster of this many worker processes.")
    @click.option("--resume", is_flag=True, help="Keep the chunks an interrupted run saved in OUT.")
    @click.option("--no-pictures", is_flag=True, help="Write no PNG files.")
    @click.option("--quiet", is_flag=True, help="No progress bar, no summary line.")
    @guarded
    def sweep(spec: Path, out: str, samples: int, seed: int, steps: int | None, check_every: int,
              no_early_exit: bool, q_spread: float | None, v_spread: float | None, distribution: str,
              vary: tuple[str, ...], shape_tol: float, speed_tol: float, bound: float, targets: tuple[float, ...],
              slice_agent: int | None, grid: int, chunk: int | None, threads: int | None, scheduler: str | None,
              workers: int, resume: bool, no_pictures: bool, quiet: bool) -> int:
        """Run many initial conditions of SPEC until each settles; classify, count and draw them."""
        from .sweeper import progress_bar
        from .sweeper import sweep as run

        res = run(spec, out, samples=samples, seed=seed, steps=steps, check_every=check_every,
                  early_exit=not no_early_exit, q_spread=q_spread, v_spread=v_spread, distribution=distribution,
                  vary=vary, shape_tol=shape_tol, speed_tol=speed_tol, bound=bound,
                  target=None if not targets else (targets[0] if len(targets) == 1 else targets),
                  slice_agent=slice_agent, grid=grid, chunk=chunk, threads=threads, scheduler=scheduler,
                  workers=workers, resume=resume, pictures=not no_pictures,
                  progress=None if quiet else progress_bar())
        if not quiet:
            s = res.summary
            counts = ", ".join(f"{k} {v}" for k, v in s["counts"].items())
            click.echo(f"{res.name}: {s['samples']} samples in {s['run']['seconds']:.2f} s "
                       f"({s['run']['mode']}): {counts}; wrote {Path(out) / res.name}/ ({', '.join(res.files)})")
        return 0
