"""``alvimg simulate``: run the paper's simulation study (or a part of it)."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import click

from alvimg.cli.common import DeprecatedChoice, deprecated, given, listed
from alvimg.errors import AlvimgError
from alvimg.parallel import default_workers
from alvimg.sim.parameters import PARAMETER_BY_NAME, WORLDS, StudySettings
from alvimg.sim.simulate import HOME_VIEWS, LEGACY_PROJECTIONS, PROJECTIONS, SimSettings
from alvimg.utils import atomic_path

_SIM = SimSettings()
_STUDY = StudySettings()

# The model options: (flag, SimSettings field, help, click keywords). Each parameter is named
# after its field, so that the command builds SimSettings(**those options).
_MODEL = (
    ("--arrival-radius", "arrival_radius_m", "Arrival radius around the goal, metres.", {}),
    (
        "--vertical-fov",
        "vertical_fov_deg",
        "Visible elevation band LO HI, degrees.",
        {"type": (float, float), "metavar": "LO HI"},
    ),
    (
        "--projection",
        "projection",
        "Projection surface: cylindrical (unit cylinder) or equirectangular (unit sphere).",
        {"type": DeprecatedChoice(PROJECTIONS, LEGACY_PROJECTIONS, "--projection")},
    ),
    ("--gain", "gain", "Step = gain x homing vector.", {}),
    ("--max-step", "max_step_m", "Cap on one step, metres (0: none).", {}),
    (
        "--start-xy",
        "start_xy_m",
        "Start X Y in metres.",
        {"type": (float, float), "metavar": "X Y"},
    ),
    ("--goal-xy", "goal_xy_m", "Goal X Y in metres.", {"type": (float, float), "metavar": "X Y"}),
    (
        "--home-view",
        "home_view",
        "Home ALV from one snapshot or recomputed from the same features.",
        {"type": click.Choice(HOME_VIEWS)},
    ),
    ("--noise-accumulates", "noise_accumulates", "Noise moves the features for good.", {}),
    (
        "--projection-radius",
        "projection_radius_m",
        "Radius of the projection cylinder, metres: scales the ALV and the step.",
        {},
    ),
    (
        "--scale-start-goal",
        "scale_start_goal",
        "Start and goal are given for the 5 x 5 m room and scale with the room's size.",
        {},
    ),
    (
        "--stop-hv",
        "stop_hv_m",
        "A run also ends, successfully, once the homing vector is shorter than this "
        "(metres; 0: off).",
        {},
    ),
)
_MODEL_FIELDS = tuple(field for _, field, _, _ in _MODEL)
# The spellings before 0.2, each a comma string 'A,B': (old flag, new flag, field); kept for one
# release with a deprecation line.
_OLD_PAIRS = (
    ("--fov", "--vertical-fov", "vertical_fov_deg"),
    ("--start", "--start-xy", "start_xy_m"),
    ("--goal", "--goal-xy", "goal_xy_m"),
)


def _model_options(command):
    for flag, field, help_text, kw in reversed(_MODEL):
        default = getattr(_SIM, field)
        if isinstance(default, bool):
            kw = {"is_flag": True, **kw}
        command = click.option(
            flag, field, default=default, show_default=True, help=help_text, **kw
        )(command)
    for old, new, field in _OLD_PAIRS:
        command = click.option(old, f"old_{field}", hidden=True, help=f"Use {new}.")(command)
    return command


def _pair(text: str, option: str, new: str) -> tuple[float, float]:
    deprecated(f"{option} 'A,B'", f"{new} A B")
    try:
        values = tuple(float(t) for t in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 2:
        raise AlvimgError(f"{option} {text!r} must be 2 comma-separated numbers")
    return values


@click.command("simulate")
@click.option(
    "--paper",
    is_flag=True,
    help="The whole study of the paper; also writes docs/reproduction.md and "
    "docs/figures/simulate_*.png.",
)
@click.option(
    "-o",
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default="results/simulate",
    show_default=True,
    help="Folder for runs.csv, summary.csv/json and plots.",
)
@click.option(
    "--parameters",
    multiple=True,
    callback=listed(str, tuple(PARAMETER_BY_NAME)),
    metavar="NAME",
    help=f"A Table 2 row to run (repeatable: {', '.join(PARAMETER_BY_NAME)}) [default: all].",
)
@click.option(
    "--values",
    "value_sets",
    multiple=True,
    metavar="NAME=V1,V2",
    help="Run these values of a parameter instead of Table 2's (repeatable).",
)
@click.option(
    "--worlds",
    multiple=True,
    callback=listed(int, WORLDS),
    default=[str(w) for w in _STUDY.worlds],
    show_default=True,
    metavar="N",
    help="A world of Table 1 (repeatable).",
)
@click.option(
    "--runs",
    type=int,
    default=_STUDY.runs,
    show_default=True,
    help="Runs per parameter value and world.",
)
@click.option(
    "--extra-fake",
    multiple=True,
    callback=listed(lambda v: int(float(v))),
    default=[str(n) for n in _STUDY.extra_fake],
    show_default=True,
    metavar="N",
    help="A fake-feature count run beyond Table 2 (repeatable; '' for none).",
)
@click.option("--seed", type=int, default=_STUDY.seed, show_default=True, help="Base seed.")
@click.option(
    "-j", "--workers", type=int, default=None, help="Worker processes [default: all cores]."
)
@_model_options
@click.option(
    "--report",
    type=click.Path(dir_okay=False),
    default=None,
    help="Also write the reproduction report here [default with --paper: docs/reproduction.md].",
)
@click.pass_context
def simulate(
    ctx,
    paper,
    out_dir,
    parameters,
    value_sets,
    worlds,
    runs,
    extra_fake,
    seed,
    workers,
    report,
    **options,
) -> None:
    """Re-run the simulation study of Goldhoorn et al. (2007) with the ALV.

    Every Table 2 parameter at every value in worlds 1-4; per run success, iterations, excess
    distance and mean homing-vector length; per cell success rate, medians and Wilcoxon
    rank-sum tests against the default. Finished cells are cached in OUT/cells, so a rerun
    resumes.
    """
    from alvimg.sim.reproduction import paper_discussion, write_report
    from alvimg.sim.study import run_study

    for old, new, field in _OLD_PAIRS:
        text = options.pop(f"old_{field}")
        if text is not None:
            options[field] = _pair(text, old, new)
    base = SimSettings(**{k: options[k] for k in _MODEL_FIELDS})
    if paper:
        study_options = ("parameters", "value_sets", "worlds", "runs", "extra_fake")
        if any(given(ctx, name) for name in study_options):
            raise AlvimgError(
                "--paper runs the whole study: drop --parameters/--values/"
                "--worlds/--runs/--extra-fake, or drop --paper"
            )
        report = report or "docs/reproduction.md"
    values = {}
    for item in value_sets:
        name, _, text = item.partition("=")
        try:
            values[name.strip()] = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise AlvimgError(f"--values {item!r} must look like NAME=V1,V2") from None
    study = StudySettings(
        runs=runs,
        worlds=worlds,
        extra_fake=extra_fake,
        seed=seed,
        base=base,
        values=values,
        **({"parameters": parameters} if parameters else {}),
    )
    workers = default_workers() if workers is None else workers
    t0 = time.perf_counter()
    result = run_study(study, out_dir, workers=workers)
    seconds = time.perf_counter() - t0
    cache_note = (
        f" ({result.n_cached} of {result.n_cells} cells from the cache)" if result.n_cached else ""
    )
    click.echo(f"simulated {result.n_runs} runs in {seconds:.1f} s{cache_note} -> {result.folder}")
    if report:
        report_path = Path(report)
        figures = {}
        fig_dir = report_path.parent / "figures"
        for fig in result.figures:
            target = fig_dir / fig.name
            # Unchanged figures are left alone, so a tracked docs/ stays clean.
            if not (target.is_file() and target.read_bytes() == fig.read_bytes()):
                with atomic_path(target) as tmp:
                    shutil.copyfile(fig, tmp)
            figures[fig.stem.removeprefix("simulate_")] = f"figures/{fig.name}"
        write_report(
            study,
            result.summary,
            report_path,
            figures,
            discussion=paper_discussion() if paper else "",
        )
        click.echo(f"report -> {report_path} (figures in {fig_dir})")
