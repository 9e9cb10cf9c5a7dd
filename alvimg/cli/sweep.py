"""``alvimg sweep``: run a parameter study (a TOML spec) serially or on a Dask cluster."""

from __future__ import annotations

import os
from pathlib import Path

import click

from alvimg.cli.common import resolve_workers, workers_option


def _cell_line(axes: dict) -> str:
    """One cell: its dataset, features, alignment, method and the disturbances it applies."""
    from alvimg.sweep.perturb import PERTURBATION_AXES, Perturbation

    base = Perturbation()
    disturbed = [f"{a}={axes[a]:g}" for a in PERTURBATION_AXES if axes[a] != getattr(base, a)]
    homes = f" (homes {axes['homes_from']})" if axes["homes_from"] else ""
    return (
        f"{axes['dataset']}{homes}  features={axes['features']}  align={axes['align']}  "
        f"method={axes['method']}  " + (" ".join(disturbed) or "undisturbed")
    )


@click.command("sweep")
@click.argument("spec", type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--out",
    type=click.Path(path_type=Path),
    default=None,
    help="Output folder [default: ./<spec name>_sweep]; a rerun computes only missing cells.",
)
@click.option(
    "--scheduler",
    default="local",
    show_default=True,
    help="'local' (a LocalCluster, one single-threaded worker process per core), "
    "'serial' (this process), or a scheduler address such as tcp://HOST:8786.",
)
@workers_option(
    "Workers of the local cluster (one single-threaded process each): N, or 0 or -1 for every core"
)
@click.option("--dry-run", is_flag=True, help="List the cells (and which are done); run nothing.")
@click.option("--no-figures", is_flag=True, help="Skip the figures (table and report only).")
def sweep(spec, out, scheduler, workers, dry_run, no_figures):
    """Run the study in SPEC (TOML): every combination of datasets, feature settings,
    alignments, homing methods and keypoint disturbances is a cell.

    Writes OUT/results.csv (one row per cell), results.parquet (with pyarrow), a figure per
    disturbance axis and report.md; finished cells are kept in OUT/cells/ (a rerun or a
    killed worker loses only unfinished cells). See examples/paper_on_images.toml.
    """
    from alvimg.parallel import make_backend
    from alvimg.sweep import load_spec, run_sweep
    from alvimg.sweep.runner import list_cells

    settings = load_spec(spec)  # the whole spec is checked before any work
    out = out or Path(f"{spec.stem}_sweep")
    if dry_run:
        rows = list_cells(settings, out)
        for axes, done in rows:
            click.echo(("done  " if done else "todo  ") + _cell_line(axes))
        n_done = sum(d for _, d in rows)
        click.echo(f"{len(rows)} cells, {n_done} done, {len(rows) - n_done} to compute -> {out}")
        return
    backend = make_backend(
        scheduler, resolve_workers(workers, every_core=os.cpu_count() or 1)
    )  # an unreachable scheduler fails here

    def started(b):
        if b.dashboard_link:
            click.echo(f"dashboard: {b.dashboard_link}", err=True)

    try:
        run, paths = run_sweep(
            settings, out, backend=backend, on_start=started, figures=not no_figures
        )
    finally:
        backend.close()
    click.echo(
        f"{len(run.records)} cells ({run.computed} computed, {run.skipped} on disk) on "
        f"{run.workers} worker(s) in {run.seconds:.1f} s"
    )
    names = [Path(paths["csv"]).name]
    if "parquet" in paths:
        names.append("results.parquet")
    click.echo(
        f"wrote {out}/" + ", ".join(names) + f", {len(paths['figures'])} figure(s), report.md"
    )
