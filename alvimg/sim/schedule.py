"""A study as cells: seeds, the on-disk cache, and their spread over worker processes.

A cell is one parameter value, all worlds and runs; it is one job for
:func:`alvimg.sim.simulate.simulate_runs`, cached under its settings' digest so an interrupted
study resumes. The default value is one cell shared by every parameter.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from alvimg.errors import AlvimgError
from alvimg.parallel import default_workers, parallel_map
from alvimg.sim.parameters import PARAMETER_BY_NAME, StudySettings, parameter_values
from alvimg.sim.simulate import (
    LEGACY_PROJECTIONS,
    RunResults,
    SimSettings,
    shared_key,
    simulate_runs,
)
from alvimg.utils import atomic_path, settings_hash


@dataclass(frozen=True)
class Cell:
    """One simulated parameter value (all worlds and runs)."""

    key: str  # file name of its cache, unique per settings
    settings: SimSettings  # world 1's settings; other worlds differ only in ``world``


def cell_for(study: StudySettings, field_name: str, value) -> Cell:
    """The cell that sets ``field_name`` to ``value`` on the study's base settings."""
    kind = type(getattr(study.base, field_name))
    if kind is int and float(value) != int(value):
        raise AlvimgError(f"{field_name}={value} must be a whole number")
    settings = replace(study.base, world=1, **{field_name: kind(value)})
    key = "default" if settings == replace(study.base, world=1) else f"{field_name}={value:g}"
    digest = settings_hash(
        {"settings": _seed_fields(settings), "runs": study.runs, "seed": study.seed}
    )
    return Cell(key=f"{key}-{digest}", settings=settings)


_LATER_FIELDS = ("projection_radius_m", "scale_start_goal", "stop_hv_m")
_SEED_PROJECTION = {new: old for old, new in LEGACY_PROJECTIONS.items()}


def _seed_fields(settings: SimSettings) -> dict:
    """The settings that key a cell's seeds: the later alternative-reading fields count only
    when set, and projections under their first spelling, so the default study keeps the seeds
    (and figures) it had before they existed."""
    later = {f.name: f.default for f in fields(SimSettings) if f.name in _LATER_FIELDS}
    out = {k: v for k, v in asdict(settings).items() if not (k in later and v == later[k])}
    out["projection"] = _SEED_PROJECTION[out["projection"]]
    return out


def study_cells(study: StudySettings) -> dict[tuple[str, float], Cell]:
    """Map (parameter name, value) to its cell; the default value maps to one shared cell."""
    return {
        (name, value): cell_for(study, PARAMETER_BY_NAME[name].field, value)
        for name in study.parameters
        for value in parameter_values(study, name)
    }


def run_seed(study: StudySettings, cell: Cell, world: int, run: int) -> tuple[int, ...]:
    """The seed of one run: independent of batching and workers, stable across reruns."""
    return (study.seed, int(cell.key.rsplit("-", 1)[1], 16), world, run)


def cell_runs(study: StudySettings, cell: Cell):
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


RESULT_FIELDS = (
    "success",
    "reason",
    "iterations",
    "driven_m",
    "ideal_m",
    "mean_hv_m",
    "final_xy_m",
)


def cache_path(cache_dir, cell: Cell, dtype: str) -> Path | None:
    """The cache file of a cell's results, or None without a cache folder."""
    return None if cache_dir is None else Path(cache_dir) / f"{cell.key}-{dtype}.npz"


def _load_cell(path: Path) -> RunResults:
    with np.load(path) as data:
        return RunResults(**{name: data[name] for name in RESULT_FIELDS})


def _simulate_job(job) -> list[RunResults]:
    """Worker job: simulate several cells' runs as one lockstep batch, cache each cell.

    Batching cells together keeps the batch full when one cell's runs finish early.
    """
    study, cells, cache_dir = job
    runs = [r for cell in cells for r in cell_runs(study, cell)]
    result = simulate_runs(
        [r[0] for r in runs], [r[1] for r in runs], study.chunk_points, study.dtype
    )
    per_cell = len(study.worlds) * study.runs
    out = []
    for k, cell in enumerate(cells):
        sl = slice(k * per_cell, (k + 1) * per_cell)
        part = RunResults(**{name: getattr(result, name)[sl] for name in RESULT_FIELDS})
        path = cache_path(cache_dir, cell, study.dtype)
        if path is not None:
            with atomic_path(path) as tmp, open(tmp, "wb") as f:
                np.savez(f, **{name: getattr(part, name) for name in RESULT_FIELDS})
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
        path = cache_path(cache_dir, cell, study.dtype)
        if path is not None and path.exists():
            results[cell.key] = _load_cell(path)
        else:
            todo.setdefault(shared_key(cell.settings), []).append(cell)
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
