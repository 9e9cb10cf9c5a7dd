"""``alvimg simulate``: run the paper's simulation study (or a part of it)."""

from __future__ import annotations

import shutil
import time
from dataclasses import replace
from pathlib import Path

import click

from alvimg.errors import AlvimgError
from alvimg.utils import atomic_path, default_workers


def _floats(text: str, n: int, option: str) -> tuple[float, ...]:
    try:
        values = tuple(float(t) for t in text.split(","))
    except ValueError:
        values = ()
    if len(values) != n:
        raise AlvimgError(f"{option} {text!r} must be {n} comma-separated numbers")
    return values


@click.command("simulate")
@click.option(
    "--paper",
    is_flag=True,
    help="The whole study of the paper; also writes docs/reproduction.md and "
    "docs/figures/simulate_*.png.",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default="results/simulate",
    show_default=True,
    help="Folder for runs.csv, summary.csv/json and plots.",
)
@click.option(
    "--parameters",
    default="",
    help="Comma-separated Table 2 rows to run "
    "(wall_length,noise,features,fake,removed,rotation); default all.",
)
@click.option(
    "--values",
    "value_sets",
    multiple=True,
    metavar="NAME=V1,V2",
    help="Run these values of a parameter instead of Table 2's (repeatable).",
)
@click.option("--worlds", default="1,2,3,4", show_default=True, help="Worlds of Table 1.")
@click.option(
    "--runs", type=int, default=20, show_default=True, help="Runs per parameter value and world."
)
@click.option(
    "--extra-fake",
    default="100000",
    show_default=True,
    help="Fake-feature counts run beyond Table 2 (comma-separated; '' for none).",
)
@click.option("--seed", type=int, default=2007, show_default=True, help="Base seed.")
@click.option("--workers", type=int, default=None, help="Worker processes (default: all cores).")
@click.option(
    "--arrival-radius",
    type=float,
    default=None,
    help="Arrival radius around the goal, metres (default 0.07).",
)
@click.option(
    "--fov", default=None, help="Vertical field of view 'lo,hi', degrees (default -30,30)."
)
@click.option(
    "--projection",
    type=click.Choice(["cylinder", "sphere"]),
    default=None,
    help="Projection surface (default cylinder).",
)
@click.option("--gain", type=float, default=None, help="Step = gain x homing vector (default 1).")
@click.option("--max-step", type=float, default=None, help="Cap on one step, metres (0: none).")
@click.option("--start", default=None, help="Start 'x,y' in metres (default -1,-1).")
@click.option("--goal", default=None, help="Goal 'x,y' in metres (default 1,1).")
@click.option(
    "--home-view",
    type=click.Choice(["snapshot", "same_features"]),
    default=None,
    help="Home ALV from one snapshot (default) or recomputed from the same features.",
)
@click.option("--noise-accumulates", is_flag=True, help="Noise moves the features for good.")
@click.option(
    "--projection-radius",
    type=float,
    default=None,
    help="Radius of the projection cylinder, metres (default 1): scales the ALV and the step.",
)
@click.option(
    "--scale-start-goal",
    is_flag=True,
    help="Start and goal are given for the 5 x 5 m room and scale with the room's size.",
)
@click.option(
    "--stop-hv",
    type=float,
    default=None,
    help="A run also ends, successfully, once the homing vector is shorter than this (metres).",
)
@click.option(
    "--report",
    type=click.Path(dir_okay=False),
    default=None,
    help="Also write the reproduction report here (default with --paper: docs/reproduction.md).",
)
def simulate(
    paper,
    out_dir,
    parameters,
    value_sets,
    worlds,
    runs,
    extra_fake,
    seed,
    workers,
    arrival_radius,
    fov,
    projection,
    gain,
    max_step,
    start,
    goal,
    home_view,
    noise_accumulates,
    projection_radius,
    scale_start_goal,
    stop_hv,
    report,
) -> None:
    """Re-run the simulation study of Goldhoorn et al. (2007) with the ALV.

    Every Table 2 parameter at every value in worlds 1-4; per run success, iterations, excess
    distance and mean homing-vector length; per cell success rate, medians and Wilcoxon
    rank-sum tests against the default. Finished cells are cached in OUT/cells, so a rerun
    resumes.
    """
    from alvimg.simulate import SimSettings
    from alvimg.study import PAPER_DISCUSSION, StudySettings, run_study, write_report

    model = {}
    if arrival_radius is not None:
        model["arrival_radius_m"] = arrival_radius
    if fov is not None:
        model["vertical_fov_deg"] = _floats(fov, 2, "--fov")
    if projection is not None:
        model["projection"] = projection
    if gain is not None:
        model["gain"] = gain
    if max_step is not None:
        model["max_step_m"] = max_step
    if start is not None:
        model["start_xy_m"] = _floats(start, 2, "--start")
    if goal is not None:
        model["goal_xy_m"] = _floats(goal, 2, "--goal")
    if home_view is not None:
        model["home_view"] = home_view
    if noise_accumulates:
        model["noise_accumulates"] = True
    if projection_radius is not None:
        model["projection_radius_m"] = projection_radius
    if scale_start_goal:
        model["scale_start_goal"] = True
    if stop_hv is not None:
        model["stop_hv_m"] = stop_hv
    base = replace(SimSettings(), **model)
    if paper:
        if parameters or value_sets or worlds != "1,2,3,4" or runs != 20 or extra_fake != "100000":
            raise AlvimgError(
                "--paper runs the whole study: drop --parameters/--values/"
                "--worlds/--runs/--extra-fake, or drop --paper"
            )
        report = report or "docs/reproduction.md"
    try:
        world_list = tuple(int(w) for w in worlds.split(","))
        extra = tuple(int(float(v)) for v in extra_fake.split(",") if v.strip())
    except ValueError as exc:
        raise AlvimgError(f"--worlds {worlds!r} / --extra-fake {extra_fake!r}: {exc}") from None
    values = {}
    for item in value_sets:
        name, _, text = item.partition("=")
        try:
            values[name.strip()] = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise AlvimgError(f"--values {item!r} must look like NAME=V1,V2") from None
    names = tuple(p.strip() for p in parameters.split(",") if p.strip())
    study = StudySettings(
        runs=runs,
        worlds=world_list,
        extra_fake=extra,
        seed=seed,
        base=base,
        values=values,
        **({"parameters": names} if names else {}),
    )
    workers = default_workers() if workers is None else workers
    t0 = time.perf_counter()
    result = run_study(study, out_dir, workers=workers)
    seconds = time.perf_counter() - t0
    cache_note = (
        f" ({result.n_cached} of {result.n_cells} cells from the cache)"
        if (result.n_cached)
        else ""
    )
    click.echo(f"simulated {result.n_runs} runs in {seconds:.1f} s{cache_note} -> {result.folder}")
    if report:
        report_path = Path(report)
        figures = {}
        fig_dir = report_path.parent / "figures"
        for fig in result.figures:
            with atomic_path(fig_dir / fig.name) as tmp:
                shutil.copyfile(fig, tmp)
            figures[fig.stem.removeprefix("simulate_")] = f"figures/{fig.name}"
        write_report(
            study,
            result.summary,
            report_path,
            figures,
            discussion=PAPER_DISCUSSION if paper else "",
            timing=f"The study took {seconds:.0f} s with {workers} worker(s){cache_note}.",
        )
        click.echo(f"report -> {report_path} (figures in {fig_dir})")
