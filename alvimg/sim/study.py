"""The paper's simulation study (Goldhoorn et al. 2007, Table 2 and section 4), end to end.

:func:`run_study` runs every Table 2 parameter at every value (the italic second-experiment
values included) in worlds 1-4, 20 runs each, the other parameters at their bold defaults, plus
the 100,000 fake features of section 4.2. Each cell (one parameter value, all worlds and runs) is
one job for :func:`alvimg.simulate.simulate_runs`, cached on disk so an interrupted study resumes;
jobs are spread over worker processes. The default cell is shared by every parameter (the same
runs, simulated once).

Outputs, all in one folder: ``runs.csv`` (one row per run), ``summary.csv`` and
``summary.json`` (per parameter, value and world: success rate, medians, Wilcoxon rank-sum
tests against the default value), ``simulate_<parameter>.png`` (success rate against value, a
line per world), ``simulate_trajectory.png`` (one run, like the paper's Fig. 2a) and
``settings.json``. :func:`write_report` turns a summary into ``docs/reproduction.md``.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from alvimg.errors import AlvimgError
from alvimg.simulate import (
    REASONS,
    RunResults,
    SimSettings,
    _shared_key,
    simulate_run,
    simulate_runs,
)
from alvimg.utils import (
    atomic_path,
    atomic_write_json,
    atomic_write_text,
    default_workers,
    logger,
    parallel_map,
    settings_hash,
    to_json,
)

WORLDS = (1, 2, 3, 4)

# Written by hand after reading the results of `alvimg simulate --paper` (seed 2007) and of the
# alternative readings it names; the report quotes it verbatim.
PAPER_DISCUSSION = """
**What reproduces.** The shape of the occlusion experiment (success stays at 100% up to 50
removed features, then falls to about 40% with 95% removed, 15-30% with 99% and 0-15% with
99.5%), the failure of homing under random panorama rotation (most runs already fail at pi/10,
almost none succeed from 3 pi/10 on), the harmlessness of fake features (even 100,000 of
them, uniform in the room, leave every run successful: their mean bearing field points at the
room's centre and only strengthens the pull home, so runs need fewer iterations), 100% success
with 1000 features and more, and 100% in 5 m and 10 m rooms.

**Where our robot is more robust than the paper's.** Noise, few features and long rooms barely
hurt our robot, while the paper reports failures. The reason is the same in all three: with the
step equal to the homing vector, the robot closes a fixed fraction of its distance to the goal
each step (geometric convergence), and with a 7 cm arrival radius nothing but a large random
error in the homing vector can stop it.

- *Noise.* Fresh zero-mean noise of sd s on features about 2.5 m away moves each bearing by about
  s / 2.5 rad, and the ALV, a mean over some 1000 bearings, by about s / (2.5 sqrt(1000)): 0.006
  at s = 0.5 m, a tenth of the arrival radius. So nearly all our runs succeed even at s = 1 m
  (80-95%), where the paper's all fail. Two alternative readings move towards the paper
  without reaching it: noise that *accumulates* (the noisy positions are kept, the walls diffuse;
  `alvimg simulate --parameters noise --noise-accumulates`) gives 80/75/0/35% at s = 0.5 and
  45/45/10/0% at s = 1 (worlds 1-4), and a 1 mm arrival radius (`--arrival-radius 0.001`) gives
  35/15/30/15% and 5/15/0/5%. Neither gives the paper's 40% failures in world 4 at s = 0.001.
  For the same reason noise does not raise our iteration counts as the paper's (they stay
  level in worlds 1-2 and even fall in worlds 3-4 at s = 1 m).
- *Few features.* Twenty static features define a noise-free homing field that is exactly zero at
  home, and the robot follows it there in every world (also with the 1 mm radius). The paper's
  80% (world 1) to 50% (world 4) must come from something the paper does not describe, perhaps
  its visibility rule ("closeness") switching features in and out near the goal.
- *Long rooms.* The homing vector does shrink with the wall length (world 1: 0.18 m mean length
  at 5 m, 0.018 m at 50 m) and the iterations grow tenfold (median 15 to 168 in world 1), but
  geometric convergence stays far inside 2000 iterations, even with a 1 mm radius (377). The
  paper's 1e-6 m homing vectors in the 50 x 5 m room are 10,000 times shorter than ours; on the
  unit cylinder the homing vector at distance d from home is about d / (2 R) for walls at
  distance R, so 1e-6 m means a robot within about 1e-5 m of home for most of its run, which no
  reading of the text we tried produces. The 5 x 5 m value, 0.025 m (sd 0.007), lies between our
  worlds 4 (0.034 m) and 2 (0.081 m); the mean depends on the arrival rule, since a tighter rule
  adds many short final steps (1 mm radius: 0.014 to 0.089 m).

**The arrival radius is a trade-off.** Removing features at random before each projection makes
the homing vector noisy (the ALV of 50 random features of 1000 errs by about 0.1), so the robot
hovers around the goal and the arrival radius decides how often it passes close enough. A small
radius reproduces the paper's noise failures but makes every removal fail (1 mm: 12% success on
average with 500 removed, 0% with 95% removed); a large one keeps the 500-removed runs at 100%
(paper: no significant effect in worlds 1-3) but lifts the 95%-removed runs far above the paper's
38%. We calibrated the radius once, on the conclusion's "removing 50% of the features gives a mean
success of 85%", with another seed; the same radius then gives a mean of 40% with 95% removed
(paper: 38%, though spread differently over the worlds), but 75-90% rather than 100% in worlds
1-3 with 500 removed.

**World order.** In our model the homing vector is weakest in world 4 (one wall: all bearings in
one half-plane), so world 4 needs six times the iterations of world 1 (median 92 against 15),
as the paper's ordering suggests; but since the iteration limit is rarely reached, this shows in
iterations, not in success. Under random removal world 4 even does best: its bearings cluster,
so a random subset's ALV errs less. Mean success over all cells is within 2 points across worlds.

**Home snapshot versus eq. 2.** Evaluating eq. 2 literally with one disturbed feature set for
both places (`--home-view same_features`) makes removals and fakes cancel exactly at home: every
run with up to 995 removed features then succeeds, far from the paper's numbers, so the default
takes one home snapshot at the start of the run, like a robot.

**Other readings of the model, measured.** A second look tried the readings of the paper's
text that could plausibly change these figures; each is a setting (off by default) and each was
run as the whole study (`alvimg simulate --out DIR` plus the options shown; seed 2007, 20 runs;
a reading's cells draw their own seeds). Counts are of the 22 claims above, the calibrated
85% claim counted under the verdict it gets (c = still within 10 points of 85%).

| reading | options | reproduced / partly / not | what it changes |
|---|---|---|---|
| this report's model | (none) | 6 / 8 / 7, c | - |
| the same model, other seeds | `--seed 2008`, `--seed 2009` | 5 / 10 / 6, c (both) | occlusion verdicts flip with the seed: counts are good to about one claim |
| start and goal scale with the room (Fig. 2a's points as fractions of a 5 x 5 m room) | `--scale-start-goal` | 6 / 6 / 9, c | iterations now grow with the wall length in every world (median 15 -> 282 in world 1), but 30 m rooms still succeed 100%; 99% and 99.5% removed succeed more (22%, 21%) |
| a run ends when the homing vector is short (0.01, no arrival radius; success = no rule broken, as sec. 4 lists only failures) | `--stop-hv 0.01 --arrival-radius 1e-6` | 7 / 4 / 11 | a robot that stops at a false home succeeds, so removals stop hurting (95% removed: 60/100/80/100%; 99.5%: 15/40/5/95%); noise never fails |
| noise accumulates | `--noise-accumulates` | 3 / 11 / 7, c | the closest to "sd >= 0.5: all fail" (sd 0.5: 45/55/0/35%, sd 1: 35/35/0/0%), nothing else moves |
| eq. 2 with one feature set | `--home-view same_features` | 5 / 7 / 10 | removals and fakes cancel at home (every removal cell 100% up to 990); world 1 best and world 4 worst now hold |
| cylinder of radius 0.15 m (calibrated on the 0.025 m homing vector, world 1) | `--projection-radius 0.15` | 6 / 7 / 9 | 5 x 5 m: 0.025 m in world 1 (0.005-0.018 m in the others); 50 x 5 m: 2.7e-3 m; 30 m rooms still 100%; the 85% claim falls to 72% |
| cylinder of radius 0.05 m (calibrated on "30 m: about 60%") | `--projection-radius 0.05` | 7 / 9 / 6 | 30 m: 35/20/100/100% (mean 64%); 500 removed, world 4: 40%; world 4 needs 1000 features (20 features: 35%); 99% and 99.5% removed reproduced; but the 85% claim falls to 49%, 95% removed to 14%, homing vectors are 0.002-0.008 m and fakes hurt in 5 cells |
| the same, arrival radius recalibrated on the 85% claim (0.13 m, seed 99) | `--projection-radius 0.05 --arrival-radius 0.13` | 7 / 8 / 6, c | the larger radius undoes the long-room failures (30 m: 100%) and the world-4 ones (20 features: 95%); 500 removed: no significant drop in worlds 1-3 |

A cylinder of radius r scales the ALV, the homing vector and, with the step equal to the homing
vector, the step by r: it is the same robot as a step gain r (a test checks this), only the
reported lengths change. The slow robot of r = 0.05 fails the way sec. 4.4 explains, on the
2000-iteration limit (world 4 needs a median 1846 iterations in the 5 m room, so any slowdown
fails it), which is what brings the long-room and world-4 claims within reach; but the homing
vector length (0.025 m) asks for r = 0.15 and "30 m: 60%" for r = 0.05, a factor three apart,
and each then needs the arrival radius recalibrated, two settings fitted to two claims. No
reading reproduces clearly more claims than the seed-to-seed spread of one claim with one
calibrated setting, so the model above stays the default. No reading comes near the 50 x 5 m
homing vector of 1e-6 m: a radius scales the 5 m and 50 m lengths alike (their ratio stays
about 10, against the paper's 25,000), and scaling start and goal with the room makes the
50 m vectors longer, not shorter.
"""


@dataclass(frozen=True)
class Parameter:
    """One row of Table 2."""

    name: str  # short name used in files and on the command line
    field: str  # the SimSettings field it sets
    values: tuple  # tested values (first and second experiment)
    label: str  # axis label
    italic: tuple = ()  # values of the second experiment (Table 2's italics)


PARAMETERS = (
    Parameter(
        "wall_length", "wall_length_m", (3.0, 5.0, 10.0, 15.0, 20.0, 30.0, 50.0), "wall length (m)"
    ),
    Parameter(
        "noise",
        "noise_sd_m",
        (0.0, 0.001, 0.01, 0.05, 0.1, 0.5, 1.0),
        "sd of the Gaussian noise on feature positions (m)",
    ),
    Parameter(
        "features",
        "n_features",
        (20, 40, 100, 500, 1000, 5000, 10000),
        "number of features per world",
    ),
    Parameter(
        "fake",
        "n_fake",
        (0, 1, 5, 10, 20, 50, 500, 700, 900, 950, 980, 990, 995),
        "number of added fake features",
        italic=(500, 700, 900, 950, 980, 990, 995),
    ),
    Parameter(
        "removed",
        "n_removed",
        (0, 1, 5, 10, 20, 50, 500, 700, 900, 950, 980, 990, 995),
        "number of removed features",
        italic=(500, 700, 900, 950, 980, 990, 995),
    ),
    Parameter(
        "rotation",
        "max_rotation_rad",
        tuple(k * math.pi / 10 for k in range(11)),
        "maximum random rotation of the panorama (rad)",
    ),
)
PARAMETER_BY_NAME = {p.name: p for p in PARAMETERS}


@dataclass(frozen=True)
class StudySettings:
    """What the study runs; the defaults are the paper's study."""

    runs: int = 20  # runs per parameter value and world (sec. 4: "twenty times")
    worlds: tuple[int, ...] = WORLDS  # Table 1 worlds to run
    parameters: tuple[str, ...] = tuple(p.name for p in PARAMETERS)  # Table 2 rows to run
    extra_fake: tuple[int, ...] = (100_000,)  # sec. 4.2: fake-feature counts beyond Table 2
    values: dict = field(default_factory=dict)  # parameter name -> values run instead of Table 2's
    seed: int = 2007  # base seed; each run's generator is keyed by (seed, cell, world, run)
    alpha: float = 0.05  # significance level of the rank-sum tests (sec. 4)
    base: SimSettings = field(default_factory=SimSettings)  # the bold defaults and model choices
    chunk_points: int = 65536  # runs x points per lockstep batch (memory bound)
    # Projection arithmetic of the batched engine: float32 is ~15% faster overall and agrees
    # with the float64 plain loop in every run's success (4237 of 4240 iteration counts).
    dtype: str = "float32"

    def __post_init__(self) -> None:
        unknown = [p for p in self.parameters if p not in PARAMETER_BY_NAME]
        if unknown:
            raise AlvimgError(
                f"unknown study parameters {unknown}; choose from {sorted(PARAMETER_BY_NAME)}"
            )
        unknown = [p for p in self.values if p not in PARAMETER_BY_NAME]
        if unknown:
            raise AlvimgError(f"values given for unknown parameters {unknown}")
        bad = [w for w in self.worlds if w not in WORLDS]
        if bad or not self.worlds:
            raise AlvimgError(f"worlds={list(self.worlds)} must be a non-empty subset of {WORLDS}")
        if self.runs < 1:
            raise AlvimgError(f"runs={self.runs} must be at least 1")
        if self.dtype not in ("float32", "float64"):
            raise AlvimgError(f"dtype={self.dtype!r} must be 'float32' or 'float64'")


@dataclass(frozen=True)
class Cell:
    """One simulated parameter value (all worlds and runs)."""

    key: str  # file name of its cache, unique per settings
    settings: SimSettings  # world 1's settings; other worlds differ only in ``world``


def parameter_values(study: StudySettings, name: str) -> tuple:
    """The values the study runs for a parameter (Table 2, plus the extra fake counts)."""
    p = PARAMETER_BY_NAME[name]
    values = tuple(study.values.get(name, p.values))
    values += tuple(study.extra_fake) if name == "fake" else ()
    default = getattr(study.base, p.field)
    # The default is the reference of every test, so it is always run.
    return values if default in values else (default, *values)


def _cell_for(study: StudySettings, field_name: str, value) -> Cell:
    kind = type(getattr(study.base, field_name))
    if kind is int and float(value) != int(value):
        raise AlvimgError(f"{field_name}={value} must be a whole number")
    settings = replace(study.base, world=1, **{field_name: kind(value)})
    key = "default" if settings == replace(study.base, world=1) else f"{field_name}={value:g}"
    digest = settings_hash(
        {"settings": _seed_fields(settings), "runs": study.runs, "seed": study.seed}
    )
    return Cell(key=f"{key}-{digest}", settings=settings)


def _seed_fields(settings: SimSettings) -> dict:
    """The settings that key a cell's seeds: the later alternative-reading fields count only
    when set, so the default study keeps the seeds (and figures) it had before they existed."""
    later = {f.name: f.default for f in fields(SimSettings) if f.name in _LATER_FIELDS}
    return {k: v for k, v in asdict(settings).items() if not (k in later and v == later[k])}


_LATER_FIELDS = ("projection_radius_m", "scale_start_goal", "stop_hv_m")


def study_cells(study: StudySettings) -> dict[tuple[str, float], Cell]:
    """Map (parameter name, value) to its cell; the default value maps to one shared cell."""
    return {
        (name, value): _cell_for(study, PARAMETER_BY_NAME[name].field, value)
        for name in study.parameters
        for value in parameter_values(study, name)
    }


def run_seed(study: StudySettings, cell: Cell, world: int, run: int) -> tuple[int, ...]:
    """The seed of one run: independent of batching and workers, stable across reruns."""
    return (study.seed, int(cell.key.rsplit("-", 1)[1], 16), world, run)


def _cell_runs(study: StudySettings, cell: Cell):
    """The (settings, seed, world, run) of every run of a cell, world-major."""
    return [
        (replace(cell.settings, world=w), run_seed(study, cell, w, r), w, r)
        for w in study.worlds
        for r in range(study.runs)
    ]


def _cost(cell: Cell) -> float:
    """A rough relative cost, to start the slowest cells first."""
    s = cell.settings
    points = s.n_features + s.n_fake
    # Cells whose runs mostly end at the iteration limit take ~20x the steps of healthy ones.
    hard = (
        s.noise_sd_m >= 0.05 or s.n_removed >= 900 or s.max_rotation_rad > 0 or s.wall_length_m > 10
    )
    return points * (20.0 if hard else 1.0)


_RESULT_FIELDS = (
    "success",
    "reason",
    "iterations",
    "driven_m",
    "ideal_m",
    "mean_hv_m",
    "final_xy_m",
)


def _cache_path(cache_dir, cell: Cell, dtype: str) -> Path | None:
    return None if cache_dir is None else Path(cache_dir) / f"{cell.key}-{dtype}.npz"


def _load_cell(path: Path) -> RunResults:
    with np.load(path) as data:
        return RunResults(**{name: data[name] for name in _RESULT_FIELDS})


def _simulate_job(job) -> list[RunResults]:
    """Worker job: simulate several cells' runs as one lockstep batch, cache each cell.

    Batching cells together keeps the batch full when one cell's runs finish early.
    """
    study, cells, cache_dir = job
    runs = [r for cell in cells for r in _cell_runs(study, cell)]
    result = simulate_runs(
        [r[0] for r in runs], [r[1] for r in runs], study.chunk_points, study.dtype
    )
    per_cell = len(study.worlds) * study.runs
    out = []
    for k, cell in enumerate(cells):
        sl = slice(k * per_cell, (k + 1) * per_cell)
        part = RunResults(**{name: getattr(result, name)[sl] for name in _RESULT_FIELDS})
        path = _cache_path(cache_dir, cell, study.dtype)
        if path is not None:
            with atomic_path(path) as tmp, open(tmp, "wb") as f:
                np.savez(f, **{name: getattr(part, name) for name in _RESULT_FIELDS})
        out.append(part)
    return out


def simulate_cells(study: StudySettings, cells, cache_dir=None, workers=None) -> dict:
    """Simulate cells over ``workers`` processes, loading cached ones; {cell.key: RunResults}.

    Cells whose runs can share a batch (same feature counts and step rule) are simulated
    together, split into ``workers`` jobs; jobs start heaviest first.
    """
    workers = default_workers() if workers is None else workers
    unique = {c.key: c for c in cells}
    results = {}
    todo: dict[tuple, list[Cell]] = {}
    for cell in unique.values():
        path = _cache_path(cache_dir, cell, study.dtype)
        if path is not None and path.exists():
            results[cell.key] = _load_cell(path)
        else:
            todo.setdefault(_shared_key(cell.settings), []).append(cell)
    jobs = []
    for group in todo.values():
        group.sort(key=_cost, reverse=True)
        n_jobs = min(len(group), max(1, workers))
        jobs += [group[k::n_jobs] for k in range(n_jobs)]
    jobs.sort(key=lambda job: sum(_cost(c) for c in job), reverse=True)
    done = parallel_map(
        _simulate_job, [(study, job, cache_dir) for job in jobs], workers=workers, desc="simulate"
    )
    for job, parts in zip(jobs, done, strict=True):
        results.update({c.key: part for c, part in zip(job, parts, strict=True)})
    return {key: results[key] for key in unique}


# ------------------------------------------------------------------------------------------
# Statistics
# ------------------------------------------------------------------------------------------
def rank_sum_p(a, b) -> float:
    """Two-sided Wilcoxon rank-sum (Mann-Whitney U) p-value; NaN if a sample is empty.

    Two samples that hold one and the same value throughout are not different (p = 1).
    """
    from scipy.stats import mannwhitneyu

    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    if np.ptp(np.concatenate([a, b])) == 0:
        return 1.0
    return float(mannwhitneyu(a, b, alternative="two-sided").pvalue)


def _median(x) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if len(x) else float("nan")


def cell_stats(res: RunResults, default: RunResults, alpha: float) -> dict:
    """Per-cell statistics of one world's runs, with rank-sum tests against the default.

    Success is tested as 0/1 outcomes; iterations and excess distance over the successful
    runs only (sec. 4: "From the successful runs the difference ... will be compared").
    """
    ok, ok0 = res.success, default.success
    out = {
        "n_runs": len(res),
        "success_rate": float(ok.mean()),
        "median_iterations": _median(res.iterations[ok]),
        "median_excess_m": _median(res.excess_m[ok]),
        "mean_hv_m": float(np.nanmean(res.mean_hv_m))
        if np.isfinite(res.mean_hv_m).any()
        else float("nan"),
        "sd_hv_m": float(np.nanstd(res.mean_hv_m, ddof=1))
        if np.isfinite(res.mean_hv_m).sum() > 1
        else float("nan"),
        "median_hv_m": _median(res.mean_hv_m),
        "p_success": rank_sum_p(ok, ok0),
        "p_iterations": rank_sum_p(res.iterations[ok], default.iterations[ok0]),
        "p_excess": rank_sum_p(res.excess_m[ok], default.excess_m[ok0]),
    }
    for reason_code, reason in enumerate(REASONS[1:], start=1):
        out[f"fail_{reason}"] = int((res.reason == reason_code).sum())
    for name in ("success", "iterations", "excess"):
        p = out[f"p_{name}"]
        out[f"significant_{name}"] = bool(np.isfinite(p) and p < alpha)
    return out


def _world_slice(res: RunResults, study: StudySettings, world: int) -> RunResults:
    i = study.worlds.index(world)
    sl = slice(i * study.runs, (i + 1) * study.runs)
    return RunResults(**{name: getattr(res, name)[sl] for name in _RESULT_FIELDS})


def summarize(study: StudySettings, cells: dict, results: dict) -> list[dict]:
    """One summary row per (parameter, value, world), in Table 2 order."""
    rows = []
    for name in study.parameters:
        p = PARAMETER_BY_NAME[name]
        default = results[cells[(name, getattr(study.base, p.field))].key]
        for value in parameter_values(study, name):
            res = results[cells[(name, value)].key]
            for w in study.worlds:
                mine = _world_slice(res, study, w)
                base = _world_slice(default, study, w)
                rows.append(
                    {
                        "parameter": name,
                        "value": value,
                        "world": w,
                        "is_default": value == getattr(study.base, p.field),
                        "second_experiment": value in p.italic,
                        **cell_stats(mine, base, study.alpha),
                    }
                )
    return rows


# ------------------------------------------------------------------------------------------
# Files
# ------------------------------------------------------------------------------------------
def _csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(
            {k: ("" if isinstance(v, float) and not np.isfinite(v) else v) for k, v in row.items()}
        )
    return buf.getvalue()


def run_rows(study: StudySettings, cells: dict, results: dict) -> list[dict]:
    """One row per run per (parameter, value): the default cell appears under each parameter."""
    rows = []
    for (name, value), cell in cells.items():
        res = results[cell.key]
        for i, (_, seed, w, r) in enumerate(_cell_runs(study, cell)):
            rows.append(
                {
                    "parameter": name,
                    "value": value,
                    "world": w,
                    "run": r,
                    "seed": "-".join(map(str, seed)),
                    "success": int(res.success[i]),
                    "reason": REASONS[res.reason[i]],
                    "iterations": int(res.iterations[i]),
                    "driven_m": round(float(res.driven_m[i]), 6),
                    "ideal_m": round(float(res.ideal_m[i]), 6),
                    "excess_m": round(float(res.excess_m[i]), 6),
                    "mean_hv_m": float(res.mean_hv_m[i]),
                    "final_x_m": round(float(res.final_xy_m[i, 0]), 6),
                    "final_y_m": round(float(res.final_xy_m[i, 1]), 6),
                }
            )
    return rows


def _value_label(name: str, value) -> str:
    if name == "rotation":
        k = round(value / math.pi * 10)
        return {0: "0", 1: "π/10", 10: "π"}.get(k, f"{k}π/10")
    return f"{value:g}"


def plot_parameter(summary: list[dict], name: str, path) -> Path:
    """Success rate (top) and median iterations (bottom) against value, one line per world.

    The value axis is categorical in Table 2 order; worlds are nudged sideways so that equal
    values (often 100%) stay visible.
    """
    from alvimg.utils import pyplot

    plt = pyplot()

    rows = [r for r in summary if r["parameter"] == name]
    values = list(dict.fromkeys(r["value"] for r in rows))
    worlds = sorted({r["world"] for r in rows})
    p = PARAMETER_BY_NAME[name]
    fig, (top, bottom) = plt.subplots(
        2, 1, figsize=(7.5, 6.0), dpi=110, sharex=True, gridspec_kw={"height_ratios": [3, 2]}
    )
    x = np.arange(len(values), dtype=float)
    for k, w in enumerate(worlds):
        cell = {r["value"]: r for r in rows if r["world"] == w}
        dx = (k - (len(worlds) - 1) / 2) * 0.06
        rate = [100 * cell[v]["success_rate"] for v in values]
        its = [cell[v]["median_iterations"] for v in values]
        marker = "osD^v"[k % 5]
        top.plot(x + dx, rate, marker=marker, ms=5, label=f"world {w}")
        bottom.plot(x + dx, its, marker=marker, ms=4)
    top.set_ylim(-5, 105)
    top.set_ylabel("successful runs (%)")
    n = rows[0]["n_runs"]
    top.set_title(f"ALV homing, {n} runs per world and value", fontsize=10)
    top.legend(loc="best", fontsize=8)
    bottom.set_yscale("log")
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    bottom.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    bottom.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))
    bottom.yaxis.set_minor_formatter(NullFormatter())
    bottom.set_ylabel("median iterations\n(successful runs)")
    extra = set(values) - set(p.values)  # beyond Table 2 (sec. 4.2's 100,000 fakes)
    bottom.set_xticks(x)
    bottom.set_xticklabels(
        [
            _value_label(name, v)
            + ("*" if v in p.italic else "")
            + (" (4.2)" if v in extra else "")
            for v in values
        ],
        rotation=45 if len(values) > 8 else 0,
    )
    bottom.set_xlabel(p.label + (" (* second experiment)" if p.italic else ""))
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return Path(path)


def plot_trajectory(settings: SimSettings, seed, path) -> Path:
    """One run drawn like the paper's Fig. 2a: walls' features, start, goal, the path."""
    from alvimg.utils import pyplot

    plt = pyplot()

    res, path_xy = simulate_run(settings, seed, record_path=True)
    features = settings.room().sample_features(settings.n_features, np.random.default_rng(seed))
    fig, ax = plt.subplots(figsize=(5.5, 6.0), dpi=110)
    ax.scatter(features[:, 0], features[:, 1], s=2, c="k", label="features")
    ax.plot(path_xy[:, 0], path_xy[:, 1], "-", c="g", lw=0.8)
    ax.scatter(
        path_xy[:, 0],
        path_xy[:, 1],
        s=18,
        facecolors="none",
        edgecolors="g",
        label=f"path ({res.iterations[0]} steps)",
    )
    start_xy, goal_xy = settings.start_goal_xy_m()
    ax.plot(*start_xy, "bs", ms=8, label="start")
    ax.plot(*goal_xy, "r*", ms=12, label="goal")
    # Wall letters as in the paper's Fig. 2a, just inside each present wall's midpoint.
    for wall in settings.room().walls():
        mid = np.mean([wall.start_xy, wall.end_xy], axis=0) + 0.25 * np.array(wall.normal_xy)
        ax.text(*mid, wall.name, fontsize=14, fontweight="bold", ha="center", va="center")
    ax.set_aspect("equal")
    ax.set_xlabel("x, east (m)")
    ax.set_ylabel("y, north (m)")
    outcome = "arrived" if res.success[0] else f"failed ({REASONS[res.reason[0]]})"
    ax.set_title(f"world {settings.world}, {settings.n_features} features: {outcome}")
    # Below the axes: inside, it would hide the features of a wall.
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=4, fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return Path(path)


@dataclass
class StudyOutput:
    """Where a study wrote its files, and its summary rows."""

    folder: Path
    summary: list[dict]
    figures: list[Path]
    n_runs: int  # runs in the distinct cells
    n_cells: int  # distinct cells
    n_cached: int  # of which loaded from the cache


def run_study(study: StudySettings, out_dir, workers: int | None = None) -> StudyOutput:
    """Run (or resume) the study and write every output into ``out_dir``.

    Finished cells are cached under ``out_dir/cells`` keyed by their settings, so rerunning
    skips them and an interrupted study resumes.
    """
    out_dir = Path(out_dir)
    cells = study_cells(study)
    logger.info(
        "simulate: %d parameter values, %d distinct cells, %d runs each",
        len(cells),
        len({c.key for c in cells.values()}),
        study.runs * len(study.worlds),
    )
    distinct = {c.key: c for c in cells.values()}.values()
    cached = sum(_cache_path(out_dir / "cells", c, study.dtype).exists() for c in distinct)
    results = simulate_cells(study, cells.values(), out_dir / "cells", workers)
    summary = summarize(study, cells, results)
    atomic_write_text(out_dir / "runs.csv", _csv_text(run_rows(study, cells, results)))
    atomic_write_text(out_dir / "summary.csv", _csv_text(summary))
    atomic_write_json(out_dir / "summary.json", {"settings": asdict(study), "summary": summary})
    atomic_write_json(out_dir / "settings.json", asdict(study))
    figures = [
        plot_parameter(summary, name, out_dir / f"simulate_{name}.png") for name in study.parameters
    ]
    cell = _cell_for(study, "n_features", study.base.n_features)
    w = study.worlds[0]
    figures.append(
        plot_trajectory(
            replace(cell.settings, world=w),
            run_seed(study, cell, w, 0),
            out_dir / "simulate_trajectory.png",
        )
    )
    n_runs = sum(len(r) for r in results.values())
    return StudyOutput(
        folder=out_dir,
        summary=summary,
        figures=figures,
        n_runs=n_runs,
        n_cells=len(distinct),
        n_cached=cached,
    )


# ------------------------------------------------------------------------------------------
# The reproduction report
# ------------------------------------------------------------------------------------------
class _Lookup:
    """Fast access to summary rows by (parameter, value, world)."""

    def __init__(self, summary: list[dict]):
        self.rows = {(r["parameter"], _key(r["value"]), r["world"]): r for r in summary}
        self.worlds = sorted({r["world"] for r in summary})

    def has(self, parameter: str, value) -> bool:
        return all((parameter, _key(value), w) in self.rows for w in self.worlds)

    def get(self, parameter: str, value, world: int, stat: str = "success_rate"):
        return self.rows[(parameter, _key(value), world)][stat]

    def rates(self, parameter: str, value, worlds=None) -> list[float]:
        return [100 * self.get(parameter, value, w) for w in (worlds or self.worlds)]

    def values(self, parameter: str) -> list:
        return list(dict.fromkeys(v for (p, v, _) in self.rows if p == parameter))


def _key(value) -> float:
    return round(float(value), 9)


def _pct(rates) -> str:
    return "/".join(f"{r:.0f}" for r in rates) + "%"


def _verdict(ok: bool, partly: bool = False) -> str:
    return "reproduced" if ok else ("partly" if partly else "not reproduced")


def _close(ours, paper, tol=15.0) -> bool:
    return all(abs(a - b) <= tol for a, b in zip(ours, paper, strict=True))


def evaluate_claims(summary: list[dict]) -> list[dict]:
    """Each quantitative claim of the paper next to the study's figure and a verdict.

    Percentages are per world (1/2/3/4 where four are given). A percentage is "reproduced"
    within 15 points (the binomial sd of 20 runs at 50% is 11 points); "partly" when the
    direction or part of the claim holds.
    """
    look = _Lookup(summary)
    claims: list[dict] = []

    def add(section, claim, paper, ours, verdict):
        claims.append(
            {"section": section, "claim": claim, "paper": paper, "ours": ours, "verdict": verdict}
        )

    if look.worlds != list(WORLDS):
        return claims
    if look.has("noise", 0.001) and look.has("noise", 0.5) and look.has("noise", 1.0):
        r = look.rates("noise", 0.001)
        add(
            "4.1",
            "noise sd <= 0.001: almost all runs succeed, except world 4 (40% fail)",
            "~100/100/100/60%",
            _pct(r),
            _verdict(_close(r, [100, 100, 100, 60]), partly=min(r[:3]) >= 85),
        )
        r = look.rates("noise", 0.5) + look.rates("noise", 1.0)
        add(
            "4.1",
            "noise sd >= 0.5: all runs fail",
            "0%",
            f"sd 0.5: {_pct(r[:4])}; sd 1: {_pct(r[4:])}",
            _verdict(max(r) <= 10),
        )
    if look.has("removed", 500):
        upto = [v for v in look.values("removed") if 0 < v <= 500]
        sig = [
            (v, w)
            for v in upto
            for w in (1, 2, 3)
            if look.get("removed", v, w, "significant_success")
            and look.get("removed", v, w) < look.get("removed", 0, w)
        ]
        add(
            "4.2",
            "removing up to 500 of 1000 features: no significant effect in worlds 1-3",
            "no significant drop",
            f"{len(sig)} of {3 * len(upto)} cells drop significantly"
            + (
                " (at " + ", ".join(f"{v:g}" for v in sorted({v for v, _ in sig})) + ")"
                if sig
                else ""
            )
            + f"; 500 removed: {_pct(look.rates('removed', 500, [1, 2, 3]))}",
            _verdict(not sig, partly=len(sig) <= 3),
        )
        r = look.rates("removed", 500, [4])
        add(
            "4.2",
            "500 removed: world 4 drops to about 50%",
            "50%",
            _pct(r),
            _verdict(_close(r, [50])),
        )
        r = look.rates("removed", 500)
        add(
            "5",
            "removing 50% of the features: mean success 85% over the worlds "
            "(the claim the arrival radius is calibrated on)",
            "85%",
            f"{np.mean(r):.0f}%",
            "calibrated" if abs(np.mean(r) - 85) <= 10 else "not reproduced",
        )
    for value, paper in ((950, [60, 35, 40, 15]), (990, [0, 15, 10, 0]), (995, [0, 0, 0, 0])):
        if look.has("removed", value):
            r = look.rates("removed", value)
            add(
                "4.2",
                f"{value / 10:g}% of the features removed",
                _pct(paper),
                _pct(r) + f" (mean {np.mean(r):.0f}% vs {np.mean(paper):.0f}%)",
                _verdict(_close(r, paper), partly=abs(np.mean(r) - np.mean(paper)) <= 10),
            )
    if look.has("fake", 0):
        fakes = [v for v in look.values("fake") if v > 0]
        drops = [
            (v, w)
            for v in fakes
            for w in WORLDS
            if look.get("fake", v, w, "significant_success")
            and look.get("fake", v, w) < look.get("fake", 0, w)
        ]
        big = max(fakes)
        add(
            "4.2",
            f"fake features (1 to {big:g}) cause no significant drop",
            "no drop",
            f"{len(drops)} of {len(fakes) * 4} cells drop significantly; {big:g} fakes: "
            + _pct(look.rates("fake", big)),
            _verdict(not drops, partly=len(drops) <= 4),
        )
    if look.has("features", 20):
        ns = look.values("features")
        first = []
        for w in WORLDS:
            full = [n for n in ns if all(look.get("features", m, w) == 1.0 for m in ns if m >= n)]
            first.append(min(full) if full else None)
        add(
            "4.3",
            "100% success from 100 features (world 1), 500 (worlds 2, 3), 1000 (world 4)",
            "100/500/500/1000",
            "from " + "/".join("never" if f is None else f"{f:g}" for f in first),
            _verdict(
                first == [100, 500, 500, 1000],
                partly=all(
                    f is not None and f <= p
                    for f, p in zip(first, [100, 500, 500, 1000], strict=True)
                ),
            ),
        )
        r = look.rates("features", 20)
        add(
            "4.3",
            "20 features: success from 80% (world 1) down to 50% (world 4)",
            "80 ... 50%",
            _pct(r),
            _verdict(_close([r[0], r[3]], [80, 50]), partly=r[0] > r[3]),
        )
        big = [n for n in ns if n >= 1000]
        r = [min(look.rates("features", n)) for n in big]
        add(
            "5",
            "1000 features and more: always successful",
            "100%",
            f"lowest {min(r):.0f}%",
            _verdict(min(r) == 100),
        )
    if look.has("wall_length", 10) and look.has("wall_length", 30):
        r = look.rates("wall_length", 5) + look.rates("wall_length", 10)
        add(
            "4.4",
            "wall length 5 and 10 m: all runs succeed in all worlds",
            "100%",
            f"5 m: {_pct(r[:4])}; 10 m: {_pct(r[4:])}",
            _verdict(min(r) == 100),
        )
        r = look.rates("wall_length", 30)
        add(
            "4.4",
            "wall length 30 m: about 60% of the runs succeed",
            "~60%",
            f"{_pct(r)} (mean {np.mean(r):.0f}%)",
            _verdict(abs(np.mean(r) - 60) <= 15),
        )
        hv5 = [look.get("wall_length", 5, w, "mean_hv_m") for w in WORLDS]
        sd5 = [look.get("wall_length", 5, w, "sd_hv_m") for w in WORLDS]
        add(
            "4.4",
            "mean homing-vector length in the 5 x 5 m room",
            "0.025 m (sd 0.007)",
            ", ".join(
                f"w{w} {m:.3f} (sd {s:.3f})" for w, m, s in zip(WORLDS, hv5, sd5, strict=True)
            ),
            _verdict(
                all(0.5 <= m / 0.025 <= 2 for m in hv5),
                partly=any(0.5 <= m / 0.025 <= 2 for m in hv5),
            ),
        )
        if look.has("wall_length", 50):
            hv50 = [look.get("wall_length", 50, w, "mean_hv_m") for w in WORLDS]
            add(
                "4.4",
                "mean homing-vector length in the 50 x 5 m room",
                "~1e-6 m",
                ", ".join(f"w{w} {m:.1e}" for w, m in zip(WORLDS, hv50, strict=True)),
                _verdict(
                    all(m < 1e-5 for m in hv50),
                    partly=all(a < b for a, b in zip(hv50, hv5, strict=True)),
                ),
            )
            it5 = [look.get("wall_length", 5, w, "median_iterations") for w in WORLDS]
            it50 = [look.get("wall_length", 50, w, "median_iterations") for w in WORLDS]
            grows = [b > a for a, b in zip(it5, it50, strict=True) if np.isfinite(b)]
            add(
                "4.4",
                "iterations increase with wall length",
                "increase",
                "median 5 m -> 50 m: "
                + ", ".join(f"{a:.0f}->{b:.0f}" for a, b in zip(it5, it50, strict=True)),
                _verdict(all(grows) and len(grows) == 4, partly=any(grows)),
            )
    for name, section, claim in (
        ("noise", "4.1", "more noise: more iterations"),
        ("removed", "4.2", "more removed features: more iterations"),
        ("features", "4.3", "fewer features: more iterations"),
    ):
        vals = look.values(name)
        if len(vals) < 2:
            continue
        # From the default (noise, removals) or the most features, to the largest disturbance
        # (or fewest features) at which every world still has successful runs.
        start = max(vals) if name == "features" else min(vals)
        ends = [
            v
            for v in vals
            if v != start
            and all(np.isfinite(look.get(name, v, w, "median_iterations")) for w in WORLDS)
        ]
        if not ends or not np.isfinite(look.get(name, start, 1, "median_iterations")):
            continue
        end = min(ends) if name == "features" else max(ends)
        before = [look.get(name, start, w, "median_iterations") for w in WORLDS]
        after = [look.get(name, end, w, "median_iterations") for w in WORLDS]
        up = [b > a for a, b in zip(before, after, strict=True)]
        add(
            section,
            claim,
            "yes",
            f"median iterations at {_value_label(name, start)} -> "
            f"{_value_label(name, end)}: "
            + ", ".join(f"{a:.0f}->{b:.0f}" for a, b in zip(before, after, strict=True)),
            _verdict(all(up), partly=any(up)),
        )
    if look.has("rotation", math.pi):
        vals = [v for v in look.values("rotation") if v > 0]
        r = [np.mean(look.rates("rotation", v)) for v in vals]
        add(
            "4.5",
            "random rotation of the panorama breaks homing",
            "fails",
            f"mean success {r[0]:.0f}% at pi/10, {r[2]:.0f}% at 3pi/10, {r[-1]:.0f}% at pi",
            _verdict(max(r[2:]) <= 20, partly=r[-1] < 50),
        )
    mean_by_world = [
        np.mean([r["success_rate"] for r in summary if r["world"] == w]) * 100 for w in WORLDS
    ]
    best, worst = 1 + int(np.argmax(mean_by_world)), 1 + int(np.argmin(mean_by_world))
    add(
        "4.6",
        "world 1 performs best, world 4 worst",
        "best 1, worst 4",
        f"best {best}, worst {worst} (mean success over all cells {_pct(mean_by_world)})",
        _verdict(best == 1 and worst == 4, partly=best == 1 or worst == 4),
    )
    return claims


def _markdown_table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def write_report(
    study: StudySettings,
    summary: list[dict],
    path,
    figures: dict[str, str],
    discussion: str = "",
    timing: str = "",
) -> Path:
    """Write the reproduction report (markdown) from a study's summary.

    ``figures`` maps a figure name (``"trajectory"`` or a parameter name) to its path relative
    to the report; ``discussion`` is the explanation of the differences, appended verbatim.
    """
    claims = evaluate_claims(summary)
    look = _Lookup(summary)
    out = [
        "# Reproduction of Goldhoorn et al. (2007), the ALV homing simulation study",
        "",
        "Generated by `alvimg simulate --paper` from the study's own results "
        f"({study.runs} runs per parameter value and world, worlds "
        f"{', '.join(map(str, study.worlds))}, seed {study.seed}). {timing}".rstrip(),
        "",
        "## The paper's claims, ours, and a verdict",
        "",
        "Percentages are success rates, per world 1/2/3/4 where four are given. A percentage "
        "counts as reproduced within 15 points (20 runs at 50% have a binomial sd of 11 points).",
        "",
        _markdown_table(
            ["sec.", "claim", "paper", "ours", "verdict"],
            [[c["section"], c["claim"], c["paper"], c["ours"], c["verdict"]] for c in claims],
        ),
        "",
    ]
    counts = {
        v: sum(c["verdict"] == v for c in claims)
        for v in ("reproduced", "partly", "not reproduced", "calibrated")
    }
    out += [", ".join(f"{n} {v}" for v, n in counts.items()) + ".", ""]
    if discussion:
        out += ["## Why ours differs", "", discussion.strip(), ""]
    out += [
        "## Model choices",
        "",
        "Every choice the paper leaves open is a field of `alvimg.simulate.SimSettings`; its "
        "docstring (reproduced here) gives each default and the reason for it.",
        "",
        "```text",
        _dedent(SimSettings.__doc__ or ""),
        "```",
        "",
        "Effective settings of this study (`base` is every run's `SimSettings` before the "
        "parameter under test is set):",
        "",
        "```json",
        to_json(asdict(study)),
        "```",
        "",
        "Speed: `python tools/bench_simulate.py` times this study (without the 100,000 "
        "fakes) against a plain one-run-at-a-time loop.",
        "",
    ]
    if "trajectory" in figures:
        out += ["## One run (like Fig. 2a)", "", f"![trajectory]({figures['trajectory']})", ""]
    out += ["## Success rate per parameter", ""]
    for name in study.parameters:
        p = PARAMETER_BY_NAME[name]
        out += [f"### {p.label}", ""]
        if name in figures:
            out += [f"![{name}]({figures[name]})", ""]
        rows = []
        for v in look.values(name):
            cells = [look.rows[(name, v, w)] for w in look.worlds]
            rows.append(
                [_value_label(name, v) + (" *(2nd)*" if v in p.italic else "")]
                + [
                    f"{100 * c['success_rate']:.0f}%" + ("†" if c["significant_success"] else "")
                    for c in cells
                ]
                + [
                    " / ".join(
                        "-"
                        if not np.isfinite(c["median_iterations"])
                        else f"{c['median_iterations']:.0f}"
                        for c in cells
                    )
                ]
            )
        out += [
            _markdown_table(
                ["value"]
                + [f"world {w}" for w in look.worlds]
                + ["median iterations (successful runs)"],
                rows,
            ),
            "",
        ]
    out += [
        "† success differs significantly from the default value (two-sided Wilcoxon "
        f"rank-sum on 0/1 outcomes, alpha = {study.alpha}).",
        "",
    ]
    return atomic_write_text(path, "\n".join(out))


def _dedent(text: str) -> str:
    import textwrap

    lines = text.splitlines()
    return (lines[0] + "\n" + textwrap.dedent("\n".join(lines[1:]))).strip()
