"""The work of one cell group, as pure functions that run on any worker.

:func:`score_group` scores a group by evaluate's own recipe (:mod:`alvimg.recipe`: the
alignment, the PairSet and the scoring that ``run_evaluate`` calls), so a cell with no
disturbance gives evaluate's numbers by construction.

Views are laid out twice: indices ``0..N-1`` are the home snapshots (from ``homes_from``, or
the dataset itself) and ``N..2N-1`` the current views (disturbed). A pair (home k, current
j) is then the capture pair ``(k, N + j)`` of a combined dataset, so evaluate's functions
(which key pairs by ``(min, max)``) see every ordered pair as its own pair, home first.
Matching keeps evaluate's orientation and seed (capture ``min(k, j)`` first), and the pair
store records which view came first (:class:`~alvimg.pairs.cache.PairStore`), so the
methods read each pair home-first through the one accessor evaluate uses: undisturbed, a
pair's matches and rotation are evaluate's.
"""

from __future__ import annotations

import contextlib
import functools
import time
from dataclasses import dataclass, replace

import numpy as np

from alvimg.dataset import Dataset
from alvimg.evaluate import EvaluateSettings, load_poses
from alvimg.features import Features
from alvimg.geometry.estimate import RotationEstimate, estimate_rotation
from alvimg.homes_from import paired_datasets
from alvimg.homing import IMAGE_METHODS, MATCH_METHODS, METHODS, PanoramaStore
from alvimg.pairs.cache import PairStore
from alvimg.pairs.matching import match_features
from alvimg.pairs.verify import PairMatches
from alvimg.recipe import (
    ScoringTruth,
    WalkGrid,
    align_scored_pairs,
    build_pairset,
    current_headings,
    score_methods,
)
from alvimg.sweep.perturb import (
    Perturbation,
    budget,
    compass_error_rad,
    perturb_current,
    roll_columns,
    rotation_rad,
)
from alvimg.truth import Poses
from alvimg.validate import MIN_KEYPOINTS


@dataclass
class Prepared:
    """One dataset entry's captures, poses and the combined (homes + currents) dataset."""

    combined: Dataset  # 2N captures: home snapshots, then current views
    poses: Poses  # (2N) scoring truth of the combined dataset
    n: int  # captures per half
    grid_xy: np.ndarray  # (N, 2) current positions: the grid the return-ratio agent walks
    projection: object  # the panoramas' Projection


def _combine(home: Dataset, current: Dataset) -> Dataset:
    """Homes then currents in one Dataset (image paths absolute, columns concatenated)."""
    both = (home, current)
    extra = {
        k: home.extra.get(k, [""] * len(home)) + current.extra.get(k, [""] * len(current))
        for k in dict.fromkeys([*home.extra, *current.extra])
    }
    return Dataset(
        root=current.root,
        ids=[f"home:{i}" for i in home.ids] + list(current.ids),
        images=[str(d.image_path(i)) for d in both for i in range(len(d))],
        x=np.concatenate([home.x, current.x]),
        y=np.concatenate([home.y, current.y]),
        z=np.concatenate([home.z, current.z]),
        heading_deg=np.concatenate([home.heading_deg, current.heading_deg]),
        t=np.concatenate([home.t, current.t]),
        extra=extra,
        meta=current.meta,
    )


def prepare(path: str, homes_from: str = "", poses: str = "given", cache_dir=None) -> Prepared:
    """Load a dataset entry: current views from ``path``, homes from ``homes_from``.

    Homes pair with current views as in ``evaluate --homes-from``
    (:func:`alvimg.homes_from.match_captures`: by id, else by position); only captures with a
    counterpart are used, in ``path``'s order.
    """
    from alvimg.dataset import load_dataset

    current = load_dataset(path)
    home = load_dataset(homes_from) if homes_from else current
    if homes_from:
        current, home = paired_datasets(current, home, EvaluateSettings().same_spot_m)
    p_home = load_poses(home, "given", cache_dir)
    p_cur = load_poses(current, poses, cache_dir)
    combined = _combine(home, current)
    both = Poses(
        np.concatenate([p_home.xy, p_cur.xy]),
        np.concatenate([p_home.heading_rad, p_cur.heading_rad]),
        np.concatenate([p_home.ok, p_cur.ok]),
        p_cur.source,
    )
    return Prepared(combined, both, len(current), p_cur.xy.copy(), current.projection)


# --------------------------------------------------------------------------------------------
# Disturbed views
# --------------------------------------------------------------------------------------------
_VIEWS: dict = {}  # per-worker memo: a group's chunks on one worker disturb the views once
VIEWS_MEMO = 6  # disturbed view sets kept per process (least recently used dropped)


def views(base_home, base_current, p: Perturbation, seed: int, prep: Prepared, lat_band, key):
    """Home snapshots (budget only) and disturbed current views, lists of N (None = unusable).

    ``key`` names the content of ``base_home`` / ``base_current`` and the settings (the runner
    hashes the dataset, feature, matching and alignment settings and the seed); the views
    are memoised per process under it, so every chunk of a group on one worker disturbs them
    once (a fused chunk, :func:`match_verify_chunk`, needs one set per disturbance it
    verifies, hence a few sets).
    """
    memo_key = (key, p.keypoint_part, seed, None if lat_band is None else tuple(lat_band))
    if memo_key in _VIEWS:
        _VIEWS[memo_key] = _VIEWS.pop(memo_key)  # most recently used last
        return _VIEWS[memo_key]
    homes = [None if f is None else budget(f, p.max_keypoints) for f in base_home]
    currents = [
        None if f is None else perturb_current(f, p, seed, j, prep.projection, lat_band)
        for j, f in enumerate(base_current)
    ]
    while len(_VIEWS) >= VIEWS_MEMO:
        _VIEWS.pop(next(iter(_VIEWS)))
    _VIEWS[memo_key] = homes, currents
    return homes, currents


def usable(prep: Prepared, base_home, base_current) -> np.ndarray:
    """Captures (of N) that take part: features in both roles and known positions (evaluate's
    rule, on the undisturbed views: a disturbance never removes a capture from the grid)."""
    n = prep.n
    ok = np.array(
        [
            h is not None and c is not None and len(h) >= MIN_KEYPOINTS and len(c) >= MIN_KEYPOINTS
            for h, c in zip(base_home, base_current, strict=True)
        ]
    )
    return ok & prep.poses.ok[:n] & prep.poses.ok[n:]


def group_pairs(prep: Prepared, cap: np.ndarray) -> list[tuple[int, int]]:
    """Every ordered (home k, current j) pair of usable captures, k != j, home-major."""
    return [(int(k), int(j)) for k in cap for j in cap if k != j]


# --------------------------------------------------------------------------------------------
# Matching (one chunk of a group's pairs)
# --------------------------------------------------------------------------------------------
def _clock() -> np.ndarray:
    """(wall, this process's CPU) seconds: a cell's cost in CPU time does not depend on how
    busy the machine is, its wall time does."""
    return np.array([time.perf_counter(), time.process_time()])


def worker_setup() -> None:
    """Once per worker process: one thread for OpenCV / OpenBLAS, and freed memory kept for
    the next job (:func:`alvimg.parallel.single_threaded_worker`, as evaluate's pool).

    That also undoes a Dask nanny's default ``MALLOC_TRIM_THRESHOLD_`` (``dask worker`` on a
    cluster), which pins glibc's mmap threshold at 128 KiB: each large array is then a fresh
    mmap that faults its pages in (profiled: about 750 page faults per matched pair, 25-40%
    more CPU per cell). A no-op in the caller's own process (the serial backend).
    """
    from alvimg.parallel import single_threaded_worker

    single_threaded_worker()


def match_chunk(
    pairs, base_home, base_current, p, seed, prep, lat_band, key, match_settings, align_settings
):
    """Match and verify ordered pairs: ``([(k, j, PairMatches)], (wall, cpu) s)``.

    Like evaluate, each pair is matched with capture ``a = min(k, j)`` first (the
    PairMatches keep that order: :func:`add_chunk` records it) and RANSAC is seeded by
    ``(seed, a, b)``, so the result does not depend on the work split.
    """
    worker_setup()
    t0 = _clock()
    homes, currents = views(base_home, base_current, p, seed, prep, lat_band, key)
    out = MatchChunk()
    for k, j in pairs:
        fa, fb = _canonical_views(homes, currents, k, j)
        out.append(_verified(k, j, fa, fb, match_features(fa, fb, match_settings), align_settings))
    return out, _clock() - t0


class MatchChunk(list):
    """A chunk's ``[(k, j, PairMatches)]`` (see :func:`match_chunk`), pickled as a few concatenated arrays.

    The chunks travel from the worker that matched them to the ones that score or re-verify
    their group. Pickled as a list, a 149-pair chunk is about 900 small objects and took
    25 ms to load (profiled on office_grid); as one array per field it loads in about 1 ms.
    Lossless: every array keeps its dtype and every number its value.
    """

    def __reduce__(self):
        return _unpack_chunk, (_pack_chunk(self),)


def _pack_chunk(items) -> dict:
    pms = [pm for _, _, pm in items]
    ests = [pm.estimate for pm in pms]

    def cat(arrays, empty):
        return np.concatenate(arrays) if arrays else empty

    return {
        "k": np.array([k for k, _, _ in items], np.int64),
        "j": np.array([j for _, j, _ in items], np.int64),
        "n_match": np.array([len(pm.matches) for pm in pms], np.int64),
        "matches": cat([pm.matches for pm in pms], np.zeros((0, 2), np.intp)),
        "n_inl": np.array([len(pm.inliers) for pm in pms], np.int64),
        "inliers": cat([pm.inliers for pm in pms], np.zeros(0, bool)),
        "same_inliers": np.array([a.inliers is e.inliers for a, e in zip(pms, ests, strict=True)]),
        "n_est_inl": np.array([len(e.inliers) for e in ests], np.int64),
        "est_inliers": cat([e.inliers for e in ests], np.zeros(0, bool)),
        "b_from_a": np.array([e.b_from_a for e in ests], np.float64).reshape(-1, 3, 3),
        "translation": np.array([e.translation for e in ests], np.float64).reshape(-1, 3),
        "yaw": [e.yaw_rad for e in ests],
        "model": [e.model for e in ests],
        "counts": [(e.n_matches, e.n_inliers) for e in ests],
    }


def _unpack_chunk(d: dict) -> MatchChunk:
    def split(flat, counts):
        return np.split(flat, np.cumsum(counts)[:-1]) if len(counts) else []

    matches = split(d["matches"], d["n_match"])
    inliers = split(d["inliers"], d["n_inl"])
    est_inliers = split(d["est_inliers"], d["n_est_inl"])
    out = MatchChunk()
    for i in range(len(d["k"])):
        e_inl = inliers[i] if d["same_inliers"][i] else est_inliers[i]
        est = RotationEstimate(
            d["b_from_a"][i],
            d["yaw"][i],
            d["model"][i],
            d["counts"][i][0],
            d["counts"][i][1],
            e_inl,
            d["translation"][i],
        )
        out.append((int(d["k"][i]), int(d["j"][i]), PairMatches(matches[i], inliers[i], est)))
    return out


def _canonical_views(homes, currents, k, j):
    """Home k's and current j's views in matching's canonical order (lower index first)."""
    return (homes[k], currents[j]) if min(k, j) == k else (currents[j], homes[k])


def _verified(k, j, fa, fb, m, align_settings) -> tuple:
    """``(k, j, PairMatches)``: matches ``m`` of the canonical views ``fa, fb`` verified by
    RANSAC (seeded by the unordered pair), in the canonical order."""
    a, b = min(k, j), max(k, j)
    est = estimate_rotation(
        fa.bearings_cam[m[:, 0]],
        fb.bearings_cam[m[:, 1]],
        align_settings,
        rng=np.random.default_rng((align_settings.seed, a, b)),
    )
    return k, j, PairMatches(m, est.inliers, est)


def add_chunk(store: PairStore, n: int, chunk, mirror: bool = False) -> None:
    """Put a chunk's pairs into the combined dataset's store (home k is capture k, current j
    is capture ``n + j``), each under the view it was matched with first (the lower of k
    and j). ``mirror``: each pair k < j of one undisturbed view set also serves (j, k)."""
    for k, j, pm in chunk:
        store.add(*((k, n + j) if k < j else (n + j, k)), pm)
        if mirror:  # home j, current k: matched as (view k, view j), view k the current one
            store.add(n + k, j, pm)


def reuses_matches(p: Perturbation) -> bool:
    """Whether the disturbance moves bearings only (noise, rotation): descriptors, and so the
    descriptor matches, are the undisturbed ones; only the verification is redone."""
    return p.occlusion == 0.0 and p.fake == 0 and p.max_keypoints == 0


def match_verify_chunk(
    pairs,
    base_home,
    base_current,
    perts,
    seed,
    prep,
    lat_band,
    key,
    match_settings,
    align_settings,
    mirror,
):
    """Match the undisturbed views of each pair once and verify the matches on the views of
    every disturbance in ``perts``: ``{p: (MatchChunk, (wall, cpu) s)}``.

    ``perts`` holds the undisturbed setting and / or bearings-only disturbances
    (:func:`reuses_matches`), whose descriptors, and so matches, are the undisturbed ones:
    each chunk equals :func:`match_chunk` on that disturbance (matching reads only the
    descriptors). With ``mirror`` (home and current views are one undisturbed set: no
    homes_from) ``pairs`` are unordered (k < j) and the matches of (k, j) serve the reverse
    pair too: the undisturbed chunk holds (k, j) only (the scorer turns it around), a
    disturbed one verifies both orders on its own views. One task per chunk does all of it,
    so no task waits for another's matches. The time of matching is shared equally.
    """
    worker_setup()
    t0 = _clock()
    base = Perturbation()
    homes0, currents0 = views(base_home, base_current, base, seed, prep, lat_band, key)
    seen = {p: views(base_home, base_current, p, seed, prep, lat_band, key) for p in perts}
    out = {p: MatchChunk() for p in perts}
    spent = {p: np.zeros(2) for p in perts}
    shared = _clock() - t0
    for k, j in pairs:
        t = _clock()
        fa, fb = _canonical_views(homes0, currents0, k, j)
        m = match_features(fa, fb, match_settings)
        shared += _clock() - t
        for p in perts:
            t = _clock()
            homes, currents = seen[p]
            for kk, jj in ((k, j), (j, k)) if mirror and p != base else ((k, j),):
                ga, gb = _canonical_views(homes, currents, kk, jj)
                out[p].append(_verified(kk, jj, ga, gb, m, align_settings))
            spent[p] += _clock() - t
    return {p: (out[p], shared / len(perts) + spent[p]) for p in perts}


# --------------------------------------------------------------------------------------------
# Scoring (every alignment and method of one group)
# --------------------------------------------------------------------------------------------
def _disturbed(prep: Prepared, p: Perturbation, seed: int, width: int):
    """The combined dataset and poses as the disturbed current views see them.

    The compass error goes into the current views' heading column (what ``--align compass``
    reads); a rotation turns the camera for real, so it goes into their true heading
    (``heading_true`` and the poses' reference heading) and not into the compass.
    """
    d, poses, n = prep.combined, prep.poses, prep.n
    heading = d.heading_deg.copy()
    heading[n:] += np.rad2deg([compass_error_rad(p, seed, j) for j in range(n)])
    turn = np.array([rotation_rad(p, seed, j, width) for j in range(n)])
    extra = dict(d.extra)
    ref = poses.heading_rad.copy()
    if turn.any():
        ref[n:] += turn
        if "heading_true" in extra:
            col = list(extra["heading_true"])
            for j in np.flatnonzero(turn):
                if col[n + j].strip():
                    col[n + j] = repr(float(col[n + j]) + float(np.rad2deg(turn[j])))
            extra["heading_true"] = col
    return (
        replace(d, heading_deg=heading, extra=extra),
        Poses(poses.xy, ref, poses.ok, poses.source),
    )


def _panorama_reader(prep: Prepared, p: Perturbation, seed: int):
    """Grey panorama of combined view i; current views rolled by the disturbance's rotation
    (whole columns: exactly what a turned camera records)."""
    from alvimg.loading import read_image

    def read(i: int) -> np.ndarray:
        image = read_image(prep.combined.image_path(i))
        if i >= prep.n:
            image = roll_columns(image, rotation_rad(p, seed, i - prep.n, image.shape[1]))
        return image

    return read


def _spectra_fn(read, n_views: int, projection, alignment):
    """Visual-compass spectra of the views evaluate asks for (as run_evaluate's ``spectra``)."""
    from alvimg.align import visual_compass_spectra

    def spectra(needed):
        images = [read(i) if i in needed else None for i in range(n_views)]
        blank = np.zeros_like(next(im for im in images if im is not None))
        return visual_compass_spectra(
            [blank if im is None else im for im in images], projection, alignment
        )

    return spectra


def score_group(
    chunks,
    base_home,
    base_current,
    p,
    seed,
    prep: Prepared,
    lat_band,
    key,
    cells,
    alignment,
    score_settings,
    n_group_cells,
    mirror=False,
    pick=None,
):
    """The metrics of every (align, method) cell of one group, by evaluate's recipe
    (:mod:`alvimg.recipe`: the same alignment, PairSet and scoring as ``run_evaluate``).

    Parameters
    ----------
    chunks : list of match_chunk results (empty when no cell needs matches)
    cells : list of (align, method)
    n_group_cells : cells sharing ``chunks`` (this task's and the other compass errors'),
        over which the matching time is shared
    mirror : ``chunks`` hold only pairs k < j, whose reverse (j, k) is the same work (home
        and current views are one undisturbed set): each serves the other too
    pick : ``chunks`` are :func:`match_verify_chunk` results; this group's is ``chunk[pick]``

    Returns
    -------
    dict (align, method) -> metrics dict: evaluate's ``abstention_metrics`` plus ``rr`` and
    ``ca`` (the return-ratio walk), and ``seconds`` / ``cpu_seconds`` (the cell's share of
    the work, wall and CPU)
    """
    worker_setup()
    t0 = _clock()
    if pick is not None:
        chunks = [chunk[pick] for chunk in chunks]
    group = _group_inputs(chunks, base_home, base_current, p, seed, prep, lat_band, key, mirror)
    shared = _clock() - t0
    out = {}
    for align in dict.fromkeys(a for a, _ in cells):
        methods = tuple(m for a, m in cells if a == align)
        for method, metrics in _score_alignment(group, align, methods, alignment, score_settings):
            share = (
                group.match_seconds / n_group_cells
                + shared / len(cells)
                + metrics.pop("_align_seconds") / len(methods)
                + metrics.pop("_own_seconds")
            )
            metrics["seconds"], metrics["cpu_seconds"] = float(share[0]), float(share[1])
            out[(align, method)] = metrics
    return out


@dataclass
class _Group:
    """What every alignment of one group scores: the combined dataset's pairs and truth."""

    dataset: Dataset
    poses: Poses
    home: np.ndarray  # (P,) combined index of each pair's home
    current: np.ndarray  # (P,) combined index of each pair's current view
    features: list
    pair_data: PairStore | None
    truth: ScoringTruth
    walk: WalkGrid | None
    read: object  # panorama reader of the combined views
    projection: object
    match_seconds: np.ndarray


def _group_inputs(chunks, base_home, base_current, p, seed, prep, lat_band, key, mirror):
    """The group's views, verified pairs, truth and walk, as evaluate would see them."""
    n = prep.n
    homes, currents = views(base_home, base_current, p, seed, prep, lat_band, key)
    cap = np.flatnonzero(usable(prep, base_home, base_current))
    pair_data, match_seconds = PairStore(), np.zeros(2)
    for result, seconds in chunks:
        match_seconds += seconds
        add_chunk(pair_data, n, result, mirror)
    hh, cc = np.meshgrid(cap, cap, indexing="ij")
    keep = hh != cc
    home, current = hh[keep], cc[keep] + n
    width = next(f.width for f in base_current if f is not None)
    dataset, poses = _disturbed(prep, p, seed, width)
    read = _panorama_reader(prep, p, seed)
    return _Group(
        dataset,
        poses,
        home,
        current,
        list(homes) + list(currents),
        pair_data if len(pair_data) else None,
        ScoringTruth.of(poses, cap, home, current),
        # The agents walk the current views' grid, as evaluate's on a dataset of its own.
        WalkGrid(prep.grid_xy, cap, current - n) if len(cap) >= 3 else None,
        read,
        prep.projection,
        match_seconds,
    )


def _score_alignment(group: _Group, align, methods, alignment, score_settings):
    """``(method, metrics)`` of every method under one alignment mode; each metrics dict
    carries its ``_align_seconds`` (shared by the methods) and ``_own_seconds``."""
    t = _clock()
    if group.pair_data is None and any(m in MATCH_METHODS for m in methods):
        raise AssertionError("a matching method in a group without matches")
    spectra = _spectra_fn(group.read, len(group.features), group.projection, alignment)
    aligned, home_heading = align_scored_pairs(
        align,
        alignment,
        group.dataset,
        group.poses,
        group.home,
        group.current,
        group.pair_data,
        spectra,
    )
    panoramas = (
        PanoramaStore(group.read, group.projection)
        if any(m in IMAGE_METHODS for m in methods)
        else None
    )
    pairs = build_pairset(
        align, group.home, group.current, aligned, group.features, group.pair_data, panoramas
    )
    cur_heading = current_headings(
        align,
        home_heading,
        pairs.delta_rad,
        group.poses.heading_rad[group.current],
        group.dataset.heading_deg,
    )
    t_align = _clock() - t
    own = {}

    @contextlib.contextmanager
    def clock(name):
        t = _clock()
        yield
        own[name] = own.get(name, 0.0) + (_clock() - t)

    scores, _ = score_methods(
        methods,
        lambda m: functools.partial(METHODS[m], pairs),
        home_heading,
        cur_heading,
        group.truth,
        group.walk,
        score_settings,
        clock=clock,
    )
    for method in methods:
        metrics = scores[method].metrics
        metrics.setdefault("rr", float("nan"))
        metrics.setdefault("ca", float("nan"))
        metrics["_align_seconds"], metrics["_own_seconds"] = t_align, own[method]
        yield method, metrics


def needs_matches(cells) -> bool:
    """Whether any (align, method) of a group uses descriptor matches."""
    return any(a == "features" or m in MATCH_METHODS for a, m in cells)


def chunked(pairs: list, size: int) -> list[list]:
    """``pairs`` cut into consecutive chunks of at most ``size``."""
    return [pairs[i : i + size] for i in range(0, len(pairs), max(1, size))]


def extract_view(image_path: str, projection, settings) -> Features | str:
    """Worker: one panorama's features, or the error message if it cannot be used."""
    from alvimg.errors import AlvimgError
    from alvimg.features import image_features

    worker_setup()
    try:
        return image_features(image_path, projection, settings)
    except AlvimgError as exc:
        return str(exc)


__all__ = [
    "Prepared",
    "chunked",
    "extract_view",
    "group_pairs",
    "match_chunk",
    "match_verify_chunk",
    "needs_matches",
    "prepare",
    "reuses_matches",
    "score_group",
    "usable",
    "views",
]
