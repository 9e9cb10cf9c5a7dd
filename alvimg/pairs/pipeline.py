"""Stage 2-3, features and verified matches of every pair, pipelined on one worker pool.

:func:`features_and_pairs` extracts SIFT features (:mod:`alvimg.features`) and matches and
verifies every pair of usable captures (:mod:`alvimg.pairs.verify`) as soon as both of its
images have features, with both stages' content-keyed caches (:mod:`alvimg.pairs.cache`);
:func:`match_arrays` and :func:`pair_models` turn the verified pairs, read home-first
(:meth:`~alvimg.pairs.cache.PairStore.oriented`), into the arrays a
:class:`~alvimg.homing.PairSet` holds for ordered (home, current) pairs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alvimg.pairs.cache import FLUSH_S, PairCache, PairStore, pairs_dir
from alvimg.pairs.verify import match_and_verify
from alvimg.utils import StageTimer

MIN_KEYPOINTS = 8  # a capture with fewer SIFT keypoints is skipped (blank panorama)


def pair_prior(dataset, settings) -> np.ndarray | None:
    """Compass headings (rad, per capture) that guide pair verification, or None."""
    if not settings.alignment.guided or not np.isfinite(dataset.heading_deg).any():
        return None
    return np.deg2rad(dataset.heading_deg)


def pair_cache_dir(dataset, settings, cache_dir) -> Path:
    """The ``pairs-<hash>`` folder of a dataset under ``settings`` (the guiding headings too)."""
    return pairs_dir(
        cache_dir,
        settings.features,
        settings.matching,
        settings.alignment,
        pair_prior(dataset, settings),
    )


def normalise_feature_scales(dataset, features) -> list[str]:
    """Bring keypoint sizes of panoramas of another width to the dataset's common width.

    Bearings do not depend on the image size, but keypoint diameters are in pixels and HiSS
    compares them across the two views: one 1024-wide image among 512-wide ones would look
    twice as close to everything. Sizes are rescaled in place to the most common width
    (pixels per radian of longitude are ``W / 2 pi`` in every projection). Returns the
    warnings (one line naming the odd images).
    """
    widths = np.array([f.width if f is not None else 0 for f in features])
    present = widths[widths > 0]
    if len(np.unique(present)) <= 1:
        return []
    values, counts = np.unique(present, return_counts=True)
    ref = int(values[np.argmax(counts)])
    odd = [i for i, w in enumerate(widths) if w and w != ref]
    for i in odd:
        features[i].size = features[i].size * np.float32(ref / widths[i])
    names = ", ".join(
        f"{dataset.ids[i]} ({features[i].width}x{features[i].height})" for i in odd[:5]
    )
    return [
        f"{len(odd)} panorama(s) differ in size from the others' width {ref}: {names}"
        + (" ..." if len(odd) > 5 else "")
        + f"; their keypoint scales are normalised to width {ref}"
    ]


@dataclass(frozen=True)
class FeaturesAndPairs:
    """What :func:`features_and_pairs` found."""

    features: list  # alvimg.features.Features or None, per capture
    problems: dict  # capture index -> message, for images that failed to load
    pair_data: PairStore  # every verified pair of usable captures
    feature_keys: dict  # capture index -> content key of its feature file
    t_features: float  # seconds until the last feature file was ready
    t_match: float  # seconds from then until the last pair


def features_and_pairs(
    dataset,
    settings,
    cache_dir,
    workers=None,
    pair_ok=None,
    home=None,
    started=None,
    allowed=None,
    executor=None,
    indices=None,
    pairs=None,
):
    """Features of every capture and the verified pairs between them, on one worker pool.

    Matching a pair starts as soon as both of its images have features, so the pool never
    drains between the two stages; extraction jobs are queued first and keep their order.
    Both stages use their usual caches (a rerun skips finished work; an interrupted run
    resumes).

    Parameters
    ----------
    dataset : alvimg.dataset.Dataset
    settings : EvaluateSettings (features, matching and alignment settings)
    cache_dir : the stage cache root
    workers : processes (default: every core)
    pair_ok : ndarray of bool (N,), optional
        Captures that take part in pairs (known position); None = no matching at all.
    home : int, optional
        Only pairs with this capture (``--home``); None = every pair.
    allowed : callable (i, j) -> bool, optional
        Only pairs i < j it accepts (e.g. cross-condition: a home with a current view).
    started : callable, optional
        Called once the workers are running (no process is forked after it) if they have any
        work, so it may start threads, e.g. to preload the report's imports meanwhile.
    indices : iterable of int, optional
        Only these captures are read and take part (e.g. one cross-condition ``--home`` and
        the current views); the others get no features. None = every capture.
    pairs : tuple of two int arrays (home, current), optional
        Only these pairs (either way round) are matched, e.g. a
        :func:`~alvimg.pairs.select.select_pairs` selection; the work is then in the pairs,
        not the square of the captures. None = every pair (narrowed by ``home`` and
        ``allowed``).

    The features returned hold no descriptors (an ``(N, 0)`` placeholder, see
    :meth:`~alvimg.features.Features.load`): the workers read them from the feature files.
    executor : a ``concurrent.futures``-style executor to run on instead of a process pool
        of ``workers`` (:class:`alvimg.parallel.LazyPool`, or ``alvimg.sweep.runner.DaskBackend.executor()``:
        a Dask cluster); the caller shuts it down (this function does only on an error).

    Returns
    -------
    FeaturesAndPairs
    """
    from concurrent.futures import FIRST_COMPLETED, wait
    from functools import partial

    from alvimg.features import Features, extract_to_cache, plan_dataset_features
    from alvimg.parallel import worker_pool
    from alvimg.utils import progress

    clock = StageTimer()
    plan = plan_dataset_features(dataset, settings.features, cache_dir, indices)
    problems = dict(plan.problems)
    features: list = [None] * len(dataset)
    pair_data = PairStore()
    cache = None
    prior_rad = pair_prior(dataset, settings)
    if pair_ok is not None:
        cache = PairCache(dataset, pair_cache_dir(dataset, settings, cache_dir), plan.keys)
    ready: dict[int, None] = {}  # captures with features that take part in pairs, in order
    partners = None if pairs is None else _partners(*pairs)

    def new_pairs(i: int) -> list[tuple[int, int]]:
        """Load capture i's features; the uncached pairs it completes with earlier ones."""
        f = features[i] = Features.load(plan.files[i], descriptors=False)
        if cache is None or len(f) < MIN_KEYPOINTS or not pair_ok[i]:
            return []
        todo = []
        others = ready if partners is None else [j for j in partners.get(i, ()) if j in ready]
        for j in others:
            pair = (min(i, j), max(i, j))
            if (home is not None and home not in pair) or (allowed and not allowed(*pair)):
                continue
            pm = cache.get(*pair, len(features[pair[0]]), len(features[pair[1]]))
            if pm is None:
                todo.append(pair)
            else:
                pair_data.add(*pair, pm)
        ready[i] = None
        return todo

    extract = partial(extract_to_cache, projection=dataset.projection, settings=settings.features)
    match = partial(
        match_pairs_job, match_settings=settings.matching, align_settings=settings.alignment
    )
    feature_file = {i: str(path) for i, path in plan.files.items()}
    pending: dict = {}
    t_features = 0.0
    own_pool = executor is None
    pool = worker_pool(workers) if own_pool else executor  # worker_pool imports cv2

    def submit_pairs(pairs):
        prior = None if prior_rad is None else (lambda i, j: prior_rad[i] - prior_rad[j])
        for job in pair_jobs(pairs, feature_file.__getitem__, prior=prior):
            pending[pool.submit(match, job)] = ("pairs", None)

    def completions():
        nonlocal t_features
        while pending:
            done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for future in done:
                kind, i = pending.pop(future)
                if kind == "features":
                    err = future.result()
                    if err is not None:
                        problems[i] = err
                    else:
                        submit_pairs(new_pairs(i))
                    if not any(k == "features" for k, _ in pending.values()):
                        t_features = clock.elapsed()
                else:
                    absorb(future)
                    cache.flush_every(FLUSH_S)
                yield kind

    def absorb(future):
        for a, b, pm in future.result():
            cache.add(a, b, pm)
            pair_data.add(a, b, pm)

    try:
        for i in plan.todo:
            pending[pool.submit(extract, plan.job(dataset, i))] = ("features", i)
        for i in sorted(plan.files):
            if i not in plan.todo and i not in problems:
                submit_pairs(new_pairs(i))
        if not plan.todo:  # every feature file was cached
            t_features = clock.elapsed()
        if started is not None and pending:  # only while the workers have work to overlap
            started()
        for _ in progress(completions(), desc="features + match"):
            pass
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        # Keep the pairs that finished but were not collected yet (an interrupt loses only
        # the jobs in flight).
        for future, (kind, _) in pending.items():
            if kind == "pairs" and future.done() and not future.cancelled():
                if future.exception() is None:
                    absorb(future)
        raise
    finally:
        if cache is not None:
            cache.flush()
    if own_pool:
        pool.shutdown()
    return FeaturesAndPairs(
        features,
        problems,
        pair_data,
        dict(plan.keys),
        t_features,
        clock.elapsed() - t_features,
    )


def _partners(home, current) -> dict[int, list[int]]:
    """Capture -> the captures it is paired with (either way round), in capture order."""
    a = np.concatenate([home, current]).tolist()
    b = np.concatenate([current, home]).tolist()
    out: dict[int, set[int]] = {}
    for i, j in zip(a, b, strict=True):
        out.setdefault(i, set()).add(j)
    return {i: sorted(js) for i, js in out.items()}


def match_arrays(home, current, pair_data: PairStore):
    """Concatenated verified matches of every ordered pair: (pair, kp in home, kp in current)."""
    pair_idx, kh, kc = [], [], []
    for k, (h_i, c_i) in enumerate(zip(home, current, strict=True)):
        m = pair_data.oriented(h_i, c_i).verified_matches()
        pair_idx.append(np.full(len(m), k, dtype=np.intp))
        kh.append(m[:, 0])
        kc.append(m[:, 1])
    if not pair_idx:
        return (np.zeros(0, np.intp),) * 3
    return np.concatenate(pair_idx), np.concatenate(kh), np.concatenate(kc)


def pair_models(home, current, pair_data: PairStore) -> tuple[np.ndarray, np.ndarray]:
    """Per ordered pair, the alignment model's ``home_from_current`` (P, 3, 3; NaN where none)
    and its unit translation towards home in the home frame (P, 3; zeros where none)."""
    p = len(home)
    rot = np.full((p, 3, 3), np.nan)
    trans = np.zeros((p, 3))
    for k, (h_i, c_i) in enumerate(zip(home, current, strict=True)):
        rot[k], trans[k] = pair_data.oriented(h_i, c_i).home_from_current()
    return rot, trans


def match_pairs_job(job, match_settings, align_settings) -> list[tuple[int, int, object]]:
    """Worker: match and verify pairs ``(i, j)``, i < j, from their feature files.

    ``job`` is a list of ``(i, file_i, j, file_j)`` or ``(i, file_i, j, file_j, prior_yaw)``
    with ``prior_yaw = heading_i - heading_j`` (rad; NaN = none), see
    :func:`~alvimg.pairs.verify.match_and_verify`. Feature files go through a per-process
    memo, so a worker reads each image once however many pairs it appears in.
    """
    from alvimg.features import load_features_memo
    from alvimg.parallel import single_threaded_worker

    single_threaded_worker()
    out = []
    for i, file_i, j, file_j, *rest in job:
        fi, fj = load_features_memo(file_i), load_features_memo(file_j)
        # The seed depends on the pair only, so results do not depend on the work split.
        rng = np.random.default_rng((align_settings.seed, i, j))
        prior = rest[0] if rest else np.nan
        out.append((i, j, match_and_verify(fi, fj, match_settings, align_settings, prior, rng)))
    return out


def pair_jobs(pairs, feature_file, size: int = 8, prior=None) -> list[list[tuple]]:
    """Pairs ``(i, j)`` cut into jobs of at most ``size``, grouped by image for the memo.

    ``prior(i, j)``, if given, is the prior yaw ``heading_i - heading_j`` (rad) of a pair.
    """
    pairs = sorted(pairs)
    extra = (lambda i, j: ()) if prior is None else (lambda i, j: (prior(i, j),))
    return [
        [(i, feature_file(i), j, feature_file(j), *extra(i, j)) for i, j in pairs[k : k + size]]
        for k in range(0, len(pairs), size)
    ]
