"""Running a sweep: features once per (dataset, setting), groups of cells as Dask tasks.

A group is the cells sharing a dataset, a feature setting and the keypoint part of a
disturbance. The undisturbed features of each dataset are extracted once (one task per
image, every dataset's at once), cached under ``OUT/features/<settings hash>/<image
sha>.npz`` (keyed by the image's content, so a changed image is redone), and scattered to
every worker once. The matching is planned as families of tasks over slices of the pairs: a
keypoint-changing group matches its own pairs (``match_chunk``); the undisturbed group and
every bearings-only one (noise, rotation) share one fused family (``match_verify_chunk``:
each task matches its pairs once and verifies them for each of those groups, so no task
waits for another's matches). :func:`plan_chunks` sizes the tasks (largest first, shrinking
towards the end, so that the workers finish together) and Dask runs them in that order
(``priority``); a group's ``score_group`` task (every alignment and method of the group)
outranks them and runs as soon as its family is done. Each finished cell is written at once
to ``OUT/cells/<cell key>.json``; a rerun skips the cells on disk, and a task lost with a
killed worker is rerun by Dask.

Backends (:mod:`alvimg.parallel`): :class:`~alvimg.parallel.SerialBackend` (this process,
in order) and :class:`~alvimg.parallel.DaskBackend` (``LocalCluster`` with one
single-threaded worker process per core, or the scheduler at a ``tcp://`` address; workers
then need the datasets at the same paths).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from alvimg import store
from alvimg.errors import AlvimgError
from alvimg.features import FEATURES_VERSION, Features
from alvimg.parallel import make_backend
from alvimg.sweep import cells as cellwork
from alvimg.sweep.perturb import Perturbation
from alvimg.sweep.spec import CELL_VERSION, Cell, SweepSpec, cell_axes, expand_cells
from alvimg.utils import atomic_write_json, file_digest, logger, progress, settings_hash
from alvimg.validate import MIN_KEYPOINTS


# --------------------------------------------------------------------------------------------
# Features, once per (dataset, setting), keyed by content
# --------------------------------------------------------------------------------------------
def file_sha(path: Path) -> str:
    """The content key of an image (:func:`alvimg.utils.file_digest`, the one file hasher)."""
    return file_digest(path, length=20)


def dataset_key(prep: cellwork.Prepared, shas: list[str]) -> str:
    """The content key of a prepared dataset entry: its captures, truth and images."""
    d = prep.combined
    table = {
        "ids": d.ids,
        "xy": np.round(prep.poses.xy, 9),
        "heading": np.round(d.heading_deg, 9),
        "extra": d.extra,
        "projection": prep.projection.to_json(),
        "images": shas,
    }
    return settings_hash(table, length=20)


def _load_cached(path: Path) -> Features | None:
    try:
        f = Features.load(path)
    except Exception:  # a damaged cache file is redone
        return None
    return f if f.meta.get("version") == FEATURES_VERSION else None


def submit_features(backend, prep, shas, settings, out_dir: Path):
    """Start the extraction of the 2N combined views' features that are not cached:
    ``(features, pending)`` for :func:`collect_features` (None where still to come)."""
    # The folder is keyed by everything but the image: the settings, the projection (it maps
    # pixels to bearings) and the mask's content; the file by the image's content.
    mask = file_sha(Path(settings.mask)) if settings.mask else ""
    inputs = [prep.projection.to_json(), mask]
    cache = (
        out_dir
        / "features"
        / store.key("sweep-features", FEATURES_VERSION, asdict(settings), inputs)
    )
    feats: list = [None] * len(shas)
    todo: dict[str, list[int]] = {}
    loaded: dict = {}  # a home and a current view of one image are loaded once
    for i, sha in enumerate(shas):
        if sha not in loaded:
            loaded[sha] = _load_cached(cache / f"{sha}.npz")
        if loaded[sha] is not None:
            feats[i] = loaded[sha]
        else:
            todo.setdefault(sha, []).append(i)
    pending = {
        backend.submit(
            cellwork.extract_view,
            str(prep.combined.image_path(idx[0])),
            prep.projection,
            settings,
            priority=2,  # before any matching: every later task needs them
        ): (feats, cache, sha, idx)
        for sha, idx in todo.items()
    }
    return feats, pending


def collect_features(backend, pending: dict) -> None:
    """Wait for the extractions of :func:`submit_features` (of any number of datasets and
    settings at once): each is cached and put in its features list (kept None if unusable)."""
    for future, result in progress(
        backend.as_completed(list(pending)), total=len(pending), desc="features"
    ):
        feats, cache, sha, idx = pending[future]
        if isinstance(result, str):
            logger.warning("skipped %s", result)
            continue
        result.save(cache / f"{sha}.npz")
        for i in idx:
            feats[i] = result


def extract_features_cached(backend, prep, shas, settings, out_dir: Path):
    """Features of the 2N combined views (None where unusable), extracted once and cached."""
    feats, pending = submit_features(backend, prep, shas, settings, out_dir)
    collect_features(backend, pending)
    return feats


# --------------------------------------------------------------------------------------------
# Cells on disk
# --------------------------------------------------------------------------------------------
def cell_path(out_dir: Path, cell: Cell) -> Path:
    return Path(out_dir) / "cells" / f"{cell.key}.json"


def read_cell(out_dir: Path, cell: Cell) -> dict | None:
    """A finished cell's record, or None if absent or unusable (then it is redone)."""
    try:
        rec = json.loads(cell_path(out_dir, cell).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if (
        not isinstance(rec, dict)
        or rec.get("key") != cell.key
        or rec.get("version") != CELL_VERSION
    ):
        return None
    return rec


@dataclass
class SweepRun:
    """What :func:`run_cells` did."""

    records: list[dict]  # one per cell, in spec order
    computed: int  # cells computed in this run
    skipped: int  # cells found on disk
    seconds: float  # wall time of the run
    workers: int
    dashboard_link: str = ""
    timings: dict = field(default_factory=dict)


@dataclass
class _Family:
    """The matching tasks over one list of pairs: a group's own matching (``perts`` one
    keypoint-changing disturbance) or, ``fused``, the undisturbed matching of a (dataset,
    features) verified for the undisturbed group and every bearings-only one."""

    di: int
    fi: int
    pairs: list
    perts: tuple
    fused: bool
    mirror: bool  # fused over unordered pairs k < j (no homes_from)
    units: float  # estimated cost per pair: one match or one verification = 1
    futures: list = field(default_factory=list)


TASKS_PER_WORKER = 8  # the largest task is 1 / (8 workers) of the sweep's matching
GUIDED = 4  # then each task is at most the remaining work / (4 workers): the tail is fine
MIN_TASK_UNITS = 64  # ... and at least 64 pair-verifications (a few tenths of a second)


def plan_chunks(families: list, workers: int, chunk_pairs: int = 0) -> list[tuple]:
    """``[(family, pairs)]``: the matching tasks, in the order they should run.

    One task per family on one worker (chunks would only add overhead) or with
    ``chunk_pairs`` fixed. Otherwise guided self-scheduling over the whole sweep: families
    from the costliest per pair; a task is at most ``1 / (TASKS_PER_WORKER * workers)`` of
    the total and at most the work left / ``(GUIDED * workers)``, so tasks shrink towards the
    end and the workers finish together; but at least ``MIN_TASK_UNITS`` (the last tasks are
    a few tenths of a second).
    """
    order = sorted(families, key=lambda f: -f.units)  # stable: spec order among equals
    if chunk_pairs or workers <= 1:
        size = chunk_pairs or None
        return [
            (f, part) for f in order for part in cellwork.chunked(f.pairs, size or len(f.pairs))
        ]
    total = sum(len(f.pairs) * f.units for f in order)
    cap = total / (TASKS_PER_WORKER * workers)
    left, tasks = total, []
    for f in order:
        i = 0
        while i < len(f.pairs):
            units = max(MIN_TASK_UNITS, min(cap, left / (GUIDED * workers)))
            part = f.pairs[i : i + max(1, round(units / f.units))]
            tasks.append((f, part))
            i += len(part)
            left -= len(part) * f.units
    return tasks


def run_cells(
    spec: SweepSpec,
    out_dir: str | Path,
    backend=None,
    only_missing: bool = True,
    on_start=None,
) -> SweepRun:
    """Compute every cell of ``spec`` that is not on disk under ``out_dir/cells``.

    Parameters
    ----------
    spec : a validated spec (:func:`alvimg.sweep.spec.load_spec`).
    out_dir : the sweep's output folder.
    backend : :class:`SerialBackend`, :class:`DaskBackend` (default: a LocalCluster).
    on_start : called with the backend once it runs (the CLI prints the dashboard link).
    """
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    own_backend = backend is None
    backend = backend or make_backend("local")
    try:
        return _run(spec, out_dir, backend, only_missing, on_start, t0)
    finally:
        if own_backend:
            backend.close()


def _plan(spec, out_dir: Path, only_missing: bool):
    """The spec's datasets, their images' content keys, its cells, those on disk and the
    groups of the missing ones."""
    preps, shas = [], []
    for d in spec.datasets:
        prep = cellwork.prepare(d.path, d.homes_from, d.poses, out_dir / "cache")
        preps.append(prep)
        shas.append([file_sha(prep.combined.image_path(i)) for i in range(2 * prep.n)])
    keys = [dataset_key(p, s) for p, s in zip(preps, shas, strict=True)]
    cells = expand_cells(spec, keys)
    done = {c.key: rec for c in cells if only_missing and (rec := read_cell(out_dir, c))}
    missing = [c for c in cells if c.key not in done]
    groups: dict[tuple, list[Cell]] = {}
    for c in missing:
        groups.setdefault(c.group, []).append(c)
    return preps, shas, keys, cells, done, missing, groups


def _base_features(spec, backend, preps, shas, groups, out_dir: Path) -> dict:
    """``(dataset, features) -> (homes handle, currents handle, ordered pairs)`` of every
    group's undisturbed views, extracted at once (no worker waits between datasets)."""
    base = {}
    started, pending = {}, {}
    for di, fi in dict.fromkeys((g[0], g[1]) for g in groups):
        settings = spec.features[fi].settings
        started[(di, fi)], more = submit_features(backend, preps[di], shas[di], settings, out_dir)
        pending.update(more)
    collect_features(backend, pending)
    for (di, fi), feats in started.items():
        n = preps[di].n
        homes, currents = feats[:n], feats[n:]
        cap = np.flatnonzero(cellwork.usable(preps[di], homes, currents))
        if len(cap) < 2:
            raise AlvimgError(
                f"{spec.source}: dataset {spec.datasets[di].name!r} with features "
                f"{spec.features[fi].name!r}: {len(cap)} usable capture(s) (at least "
                f"{MIN_KEYPOINTS} SIFT keypoints and a known position); a sweep needs at least "
                "two (a lower contrast_threshold or a larger max_features finds more)"
            )
        h = backend.put(homes)
        base[(di, fi)] = (
            h,
            h if not spec.datasets[di].homes_from else backend.put(currents),
            cellwork.group_pairs(preps[di], cap),
        )
    return base


def _matching_families(spec, groups, base) -> tuple[list, dict]:
    """Which matching each group scores: its own (keypoints changed), the fused undisturbed
    matching of its dataset and features (undisturbed, or bearings moved only) or none.
    Returns the families and ``group -> family or None``."""
    families, fused, source = [], {}, {}
    for g, group_cells in groups.items():
        di, fi, p = g
        if not cellwork.needs_matches([(c_.align, c_.method) for c_ in group_cells]):
            source[g] = None
        elif p == Perturbation() or cellwork.reuses_matches(p):
            if (di, fi) not in fused:
                mirror = not spec.datasets[di].homes_from
                pairs = base[(di, fi)][2]
                part = [(k, j) for k, j in pairs if k < j] if mirror else pairs
                fused[(di, fi)] = _Family(di, fi, part, (), True, mirror, 1.0)
                families.append(fused[(di, fi)])
            f = fused[(di, fi)]
            f.perts += (p,)
            f.units += 1.0 if p == Perturbation() or not f.mirror else 2.0
            source[g] = f
        else:
            source[g] = _Family(di, fi, base[(di, fi)][2], (p,), False, False, 2.0)
            families.append(source[g])
    return families, source


def _cell_record(spec, cell: Cell, metrics: dict) -> dict:
    """What ``OUT/cells/<key>.json`` holds for a finished cell."""
    return {
        "version": CELL_VERSION,
        "key": cell.key,
        "axes": cell_axes(spec, cell),
        "metrics": {k: v for k, v in metrics.items() if k not in ("seconds", "cpu_seconds")},
        "seconds": metrics["seconds"],
        "cpu_seconds": metrics["cpu_seconds"],
        "settings": {
            "features": asdict(spec.features[cell.features].settings),
            "matching": asdict(spec.matching),
            "alignment": asdict(spec.alignment),
            "score": asdict(spec.score),
            "seed": spec.seed,
            "dataset": spec.datasets[cell.dataset].path,
            "homes_from": spec.datasets[cell.dataset].homes_from,
        },
    }


def _run(spec, out_dir, backend, only_missing, on_start, t0) -> SweepRun:
    timings = {}
    preps, shas, keys, cells, done, missing, groups = _plan(spec, out_dir, only_missing)
    if on_start is not None:
        on_start(backend)
    logger.info(
        "sweep: %d cells, %d on disk, %d to compute in %d groups on %d worker(s)",
        len(cells),
        len(done),
        len(missing),
        len(groups),
        backend.workers,
    )
    t = time.perf_counter()
    base = _base_features(spec, backend, preps, shas, groups, out_dir)
    prep_handles = {di: backend.put(preps[di]) for di in {g[0] for g in groups}}
    timings["features_s"] = time.perf_counter() - t

    t = time.perf_counter()

    def memo_key(di, fi):
        """The content key of a (dataset, features) pair's views and matches in the workers'
        memos: the dataset's content and every setting they depend on (so another spec in
        the same worker process never reads this one's)."""
        settings = (spec.features[fi].settings, spec.matching, spec.alignment)
        return settings_hash((keys[di], spec.seed, *(asdict(x) for x in settings)), length=20)

    families, source = _matching_families(spec, groups, base)

    def submit_scores(g, priority):
        di, fi, p = g
        h, c, _ = base[(di, fi)]
        f = source[g]
        by_pert: dict = {}  # compass errors keep keypoints: they share the group's matches
        for c_ in groups[g]:
            by_pert.setdefault(c_.perturbation, []).append(c_)
        for pert, pcells in by_pert.items():
            future = backend.submit(
                cellwork.score_group,
                f.futures if f else [],
                h,
                c,
                pert,
                spec.seed,
                prep_handles[di],
                spec.features[fi].settings.lat_band_deg,
                memo_key(di, fi),
                [(c_.align, c_.method) for c_ in pcells],
                spec.alignment,
                spec.score,
                len(groups[g]),
                bool(f and f.mirror and p == Perturbation()),
                p if f and f.fused else None,
                priority=priority,
            )
            futures[future] = pcells

    # Priorities: a group is scored as soon as its matching is done (its chunks can then go),
    # and the matching tasks run in plan order, the largest first. A cluster gets a few more
    # matching tasks than it has workers at a time, the next one as one finishes, so every
    # worker that frees takes the next task of the plan: Dask assigns a task that has
    # dependencies to a worker when it is submitted, and assigned all at once, the tasks
    # would be split between the workers by count, not by size.
    futures = {}
    for g in groups:
        if source[g] is None:
            submit_scores(g, 1)
    tasks = plan_chunks(families, backend.workers, spec.chunk_pairs)
    last = {id(f): i for i, (f, _) in enumerate(tasks)}
    todo = iter(enumerate(tasks))
    matching = set()

    def submit_next() -> list:
        """The next matching task of the plan, and the scores it completes; [] at the end."""
        step = next(todo, None)
        if step is None:
            return []
        i, (f, part) = step
        h, c, _ = base[(f.di, f.fi)]
        common = (spec.seed, prep_handles[f.di], spec.features[f.fi].settings.lat_band_deg)
        common += (memo_key(f.di, f.fi), spec.matching, spec.alignment)
        if f.fused:
            args = (cellwork.match_verify_chunk, part, h, c, f.perts, *common, f.mirror)
        else:
            args = (cellwork.match_chunk, part, h, c, f.perts[0], *common)
        future = backend.submit(*args, priority=-i)
        f.futures.append(future)
        matching.add(future)
        new = [future]
        if last[id(f)] == i:  # the family's last chunk: its groups can be scored
            before = set(futures)
            for g in groups:
                if source[g] is f:
                    submit_scores(g, 1)
            f.futures = []  # the scores hold them now
            new += [x for x in futures if x not in before]
        return new

    first = list(futures)
    for _ in range(2 * backend.workers + 1):
        first += submit_next()
    records = dict(done)
    bar = iter(progress(range(len(missing)), total=len(missing), desc="cells"))
    running = backend.completions(first)
    for future in running:
        if future in matching:  # its results stay on the workers for the scores
            matching.discard(future)
            for new in submit_next():
                running.add(new)
            continue
        result = backend.result(future)
        for c_ in futures.pop(future):
            next(bar, None)
            rec = _cell_record(spec, c_, result[(c_.align, c_.method)])
            atomic_write_json(cell_path(out_dir, c_), rec)
            records[c_.key] = rec
    timings["cells_s"] = time.perf_counter() - t
    return SweepRun(
        [records[c.key] for c in cells],
        computed=len(missing),
        skipped=len(done),
        seconds=time.perf_counter() - t0,
        workers=backend.workers,
        dashboard_link=backend.dashboard_link,
        timings=timings,
    )


def list_cells(spec: SweepSpec, out_dir: str | Path) -> list[tuple[dict, bool]]:
    """Every cell's axis values and whether it is already on disk (``--dry-run``)."""
    out_dir = Path(out_dir)
    rows = []
    for d_i, d in enumerate(spec.datasets):
        prep = cellwork.prepare(d.path, d.homes_from, d.poses, out_dir / "cache")
        shas = [file_sha(prep.combined.image_path(i)) for i in range(2 * prep.n)]
        key = dataset_key(prep, shas)
        for c in expand_cells(spec, [key] * len(spec.datasets)):
            if c.dataset == d_i:
                rows.append((cell_axes(spec, c), read_cell(out_dir, c) is not None))
    return rows
