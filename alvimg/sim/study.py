"""The paper's simulation study (Goldhoorn et al. 2007, Table 2 and section 4), end to end.

:func:`run_study` runs every Table 2 parameter at every value (the italic second-experiment
values included) in worlds 1-4, 20 runs each, the other parameters at their bold defaults, plus
the 100,000 fake features of section 4.2. Each cell (one parameter value, all worlds and runs) is
one job for :func:`alvimg.sim.simulate.simulate_runs`, cached on disk so an interrupted study
resumes; jobs are spread over worker processes. The default cell is shared by every parameter
(the same runs, simulated once).

The study's parts, one module each: :mod:`~alvimg.sim.parameters` (Table 2 and
:class:`StudySettings`), :mod:`~alvimg.sim.schedule` (cells, seeds, cache, workers),
:mod:`~alvimg.sim.stats` (rank-sum tests and the summary), :mod:`~alvimg.sim.plots`,
:mod:`~alvimg.sim.claims` (the paper's claims as a table) and :mod:`~alvimg.sim.reproduction`
(the report, with the prose of ``discussion.md``).

Outputs, all in one folder: ``runs.csv`` (one row per run), ``summary.csv`` and
``summary.json`` (per parameter, value and world: success rate, medians, Wilcoxon rank-sum
tests against the default value), ``simulate_<parameter>.png`` (success rate against value, a
line per world), ``simulate_trajectory.png`` (one run, like the paper's Fig. 2a) and
``settings.json``. :func:`alvimg.sim.reproduction.write_report` turns a summary into ``docs/reproduction.md``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

from alvimg.sim.parameters import PARAMETERS, StudySettings
from alvimg.sim.plots import plot_parameter, plot_trajectory
from alvimg.sim.schedule import (
    cache_path,
    cell_for,
    cell_runs,
    run_seed,
    simulate_cells,
    study_cells,
)
from alvimg.sim.simulate import REASONS
from alvimg.sim.stats import summarize
from alvimg.utils import atomic_write_json, atomic_write_text, logger, rows_csv_text

__all__ = ["PARAMETERS", "StudyOutput", "StudySettings", "run_rows", "run_study"]


def run_rows(study: StudySettings, cells: dict, results: dict) -> list[dict]:
    """One row per run per (parameter, value): the default cell appears under each parameter."""
    rows = []
    for (name, value), cell in cells.items():
        res = results[cell.key]
        for i, (_, seed, w, r) in enumerate(cell_runs(study, cell)):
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


@dataclass
class StudyOutput:
    """Where a study wrote its files, and its summary rows."""

    folder: Path
    summary: list[dict]
    figures: list[Path]
    n_runs: int  # runs in the distinct cells
    n_cells: int  # distinct cells
    n_cached: int  # of which loaded from the cache


def _plot(study: StudySettings, summary, out_dir: Path) -> list[Path]:
    """One figure per parameter, and a trajectory of the default cell in the first world."""
    paths = [
        plot_parameter(summary, name, out_dir / f"simulate_{name}.png") for name in study.parameters
    ]
    cell = cell_for(study, "n_features", study.base.n_features)
    w = study.worlds[0]
    trajectory = out_dir / "simulate_trajectory.png"
    paths.append(
        plot_trajectory(replace(cell.settings, world=w), run_seed(study, cell, w, 0), trajectory)
    )
    return paths


def run_study(
    study: StudySettings, out_dir, workers: int | None = None, figures: bool = True
) -> StudyOutput:
    """Run (or resume) the study and write every output into ``out_dir``.

    Finished cells are cached under ``out_dir/cells`` keyed by their settings, so rerunning
    skips them and an interrupted study resumes. ``figures=False`` skips the plots.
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
    cached = sum(cache_path(out_dir / "cells", c, study.dtype).exists() for c in distinct)
    results = simulate_cells(study, cells.values(), out_dir / "cells", workers)
    summary = summarize(study, cells, results)
    atomic_write_text(out_dir / "runs.csv", rows_csv_text(run_rows(study, cells, results)))
    atomic_write_text(out_dir / "summary.csv", rows_csv_text(summary))
    atomic_write_json(out_dir / "summary.json", {"settings": asdict(study), "summary": summary})
    atomic_write_json(out_dir / "settings.json", asdict(study))
    n_runs = sum(len(r) for r in results.values())
    return StudyOutput(
        folder=out_dir,
        summary=summary,
        figures=_plot(study, summary, out_dir) if figures else [],
        n_runs=n_runs,
        n_cells=len(distinct),
        n_cached=cached,
    )
