"""Stage 2-3, features and verified matches of every pair, pipelined on one worker pool.

:func:`features_and_pairs` extracts SIFT features (:mod:`alvimg.features`) and matches and
verifies every pair of usable captures (:mod:`alvimg.pairs.verify`) as soon as both of its
images have features, with both stages' content-keyed caches (:mod:`alvimg.pairs.cache`);
:func:`match_arrays` and :func:`pair_models` turn the verified pairs, read home-first
(:meth:`~alvimg.pairs.cache.PairStore.oriented`), into the arrays a
:class:`~alvimg.homing.PairSet` holds for ordered (home, current) pairs.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alvimg.pairs.cache import FLUSH_S, PairCache, PairStore, pairs_dir
from alvimg.pairs.decide import verification_settings
from alvimg.pairs.verify import match_and_verify
from alvimg.utils import StageTimer
from alvimg.validate import MIN_KEYPOINTS


def pair_prior(dataset, settings) -> np.ndarray | None:
    """Compass headings (rad, per capture) that guide pair verification, or None."""
    if not settings.alignment.guided or not np.isfinite(dataset.heading_deg).any():
        return None
    return np.deg2rad(dataset.heading_deg)


def pair_verification(settings):
    """The alignment settings pairs are verified with (strict under ``--align compass``:
    :func:`~alvimg.pairs.decide.verification_settings`)."""
    return verification_settings(settings.align, settings.alignment)


def pair_cache_dir(dataset, settings, cache_dir) -> Path:
    """The ``pairs-<hash>`` folder of a dataset under ``settings`` (the guiding headings too)."""
    return pairs_dir(
        cache_dir,
        settings.features,
        settings.matching,
        pair_verification(settings),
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


@dataclass(frozen=True)
class PairSelection:
    """Which captures :func:`features_and_pairs` reads and which of their pairs it matches."""

    pair_ok: np.ndarray | None = None  # (N,) bool: captures in pairs; None = no matching
    home: int | None = None  # only pairs with this capture (``--home``); None = every pair
    allowed: Callable[[int, int], bool] | None = None  # only pairs i < j it accepts
    indices: list[int] | None = None  # only these captures are read; None = every capture
    # Only these pairs (home, current), either way round, e.g. an alvimg.pairs.select
    # selection: the work is then in the pairs, not the square of the captures.
    pairs: tuple[np.ndarray, np.ndarray] | None = None

    def partners(self) -> dict[int, list[int]] | None:
        """Capture -> the captures :attr:`pairs` pairs it with, in capture order (None: any)."""
        if self.pairs is None:
            return None
        out: dict[int, set[int]] = {}
        for i, j in zip(
            np.concatenate(self.pairs).tolist(),
            np.concatenate(self.pairs[::-1]).tolist(),
            strict=True,
        ):
            out.setdefault(i, set()).add(j)
        return {i: sorted(js) for i, js in out.items()}

    def wants(self, i: int, j: int) -> bool:
        """Whether the pair (i, j), i < j, is matched."""
        return (self.home is None or self.home in (i, j)) and (
            self.allowed is None or self.allowed(i, j)
        )


def features_and_pairs(
    dataset,
    settings,
    cache_dir,
    selection: PairSelection = PairSelection(),
    workers=None,
    executor=None,
    started=None,
) -> FeaturesAndPairs:
    """Features of every capture and the verified pairs between them, on one worker pool.

    Matching a pair starts as soon as both of its images have features, so the pool never
    drains between the two stages; extraction jobs are queued first and keep their order.
    Both stages use their usual caches (a rerun skips finished work; an interrupted run
    resumes; the pairs finished before an interrupt are kept).

    Parameters
    ----------
    dataset : alvimg.dataset.Dataset
    settings : EvaluateSettings (features, matching and alignment settings)
    cache_dir : the stage cache root
    selection : the captures read and the pairs matched (:class:`PairSelection`)
    workers : processes (default: every core)
    executor : a ``concurrent.futures``-style executor to run on instead of a process pool
        of ``workers`` (:class:`alvimg.parallel.LazyPool`, or
        ``alvimg.parallel.DaskBackend.executor()``: a Dask cluster); the caller shuts it
        down (this function does only on an error).
    started : callable, optional
        Called once the workers are running (no process is forked after it) if they have any
        work, so it may start threads, e.g. to preload the report's imports meanwhile.

    The features returned hold no descriptors (an ``(N, 0)`` placeholder, see
    :meth:`~alvimg.features.Features.load`): the workers read them from the feature files.
    """
    from alvimg.parallel import worker_pool

    run = _FeaturesAndPairsRun(dataset, settings, cache_dir, selection)
    own_pool = executor is None
    pool = worker_pool(workers) if own_pool else executor  # worker_pool imports cv2
    try:
        run.run(pool, started)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        run.keep_finished()  # an interrupt loses only the jobs in flight
        raise
    finally:
        run.flush()
    if own_pool:
        pool.shutdown()
    return run.result()


class _FeaturesAndPairsRun:
    """The state of one :func:`features_and_pairs`: the plan, the pair cache, the jobs."""

    def __init__(self, dataset, settings, cache_dir, selection: PairSelection):
        from alvimg.features import plan_dataset_features

        self.clock = StageTimer()
        self.dataset, self.settings, self.selection = dataset, settings, selection
        self.plan = plan_dataset_features(dataset, settings.features, cache_dir, selection.indices)
        self.problems = dict(self.plan.problems)
        self.features: list = [None] * len(dataset)
        self.pair_data = PairStore()
        self.cache = None
        if selection.pair_ok is not None:
            folder = pair_cache_dir(dataset, settings, cache_dir)
            self.cache = PairCache(dataset, folder, self.plan.keys)
        self.prior_rad = pair_prior(dataset, settings)
        self.feature_file = {i: str(path) for i, path in self.plan.files.items()}
        self.ready: dict[int, None] = {}  # captures with features that take part in pairs
        self.partners = selection.partners()
        self.pending: dict = {}  # future -> ("features", capture) or ("pairs", None)
        self.t_features = 0.0
        # The match bar's total is every pair the captures could make, lowered as pairs turn
        # out cached or a capture drops out (no features, too few keypoints).
        self.candidates = set()
        if selection.pair_ok is not None:
            self.candidates = {
                i for i in self.plan.files if selection.pair_ok[i] and i not in self.problems
            }
        self.dropped: set[int] = set()
        self.bars: dict = {}  # "features", "match": the progress bars (opened in run)

    def _others(self, i: int, among) -> list[int]:
        """The captures of ``among`` (a set or dict) that capture i may pair with: its
        selected partners where the selection lists pairs, else all of them."""
        if self.partners is None:
            return [j for j in among if j != i]
        return [j for j in self.partners.get(i, ()) if j in among]

    def _n_wanted(self, i: int, among) -> int:
        """How many of capture i's pairs with ``among`` are matched (the match bar's count)."""
        return sum(self.selection.wants(min(i, j), max(i, j)) for j in self._others(i, among))

    def drop(self, i: int) -> None:
        """Capture i takes part in no pair: its pairs leave the match bar's total."""
        if i in self.dropped or i not in self.candidates:
            return
        self.dropped.add(i)
        self.bars["match"].total -= self._n_wanted(i, self.candidates - self.dropped)
        self.bars["match"].refresh()

    def run(self, pool, started) -> None:
        """Submit every extraction, then the pairs as their features come; wait for all."""
        from functools import partial

        from alvimg.features import extract_to_cache

        s = self.settings
        self.extract = partial(
            extract_to_cache, projection=self.dataset.projection, settings=s.features
        )
        self.match = partial(
            match_pairs_job, match_settings=s.matching, align_settings=pair_verification(s)
        )
        from alvimg.utils import progress_bar

        self.pool = pool
        with contextlib.ExitStack() as stack:
            # Every pair once: each is counted from both of its captures.
            n_pairs = sum(self._n_wanted(i, self.candidates) for i in self.candidates) // 2
            self.bars["features"] = stack.enter_context(
                progress_bar(len(self.plan.todo), "features", unit="image", position=0)
            )
            self.bars["match"] = stack.enter_context(
                progress_bar(n_pairs, "match", unit="pair", position=1)
            )
            self._run(pool, started)

    def _run(self, pool, started) -> None:
        for i in self.plan.todo:
            self.pending[pool.submit(self.extract, self.plan.job(self.dataset, i))] = (
                "features",
                i,
            )
        for i in sorted(self.plan.files):
            if i not in self.plan.todo and i not in self.problems:
                self.submit_pairs(self.new_pairs(i))
        if not self.plan.todo:  # every feature file was cached
            self.t_features = self.clock.elapsed()
        if started is not None and self.pending:  # only while the workers have work to overlap
            started()
        for _ in self.completions():
            pass

    def new_pairs(self, i: int) -> list[tuple[int, int]]:
        """Load capture i's features; the uncached pairs it completes with earlier ones."""
        from alvimg.features import Features

        f = self.features[i] = Features.load(self.plan.files[i], descriptors=False)
        if self.cache is None or len(f) < MIN_KEYPOINTS or not self.selection.pair_ok[i]:
            self.drop(i)
            return []
        todo = []
        for j in self._others(i, self.ready):
            pair = (min(i, j), max(i, j))
            if not self.selection.wants(*pair):
                continue
            pm = self.cache.get(*pair, len(self.features[pair[0]]), len(self.features[pair[1]]))
            if pm is None:
                todo.append(pair)
            else:
                self.pair_data.add(*pair, pm)
        self.bars["match"].total -= self._n_wanted(i, self.ready) - len(todo)
        self.bars["match"].refresh()
        self.ready[i] = None
        return todo

    def submit_pairs(self, pairs) -> None:
        prior_rad = self.prior_rad
        prior = None if prior_rad is None else (lambda i, j: prior_rad[i] - prior_rad[j])
        for job in pair_jobs(pairs, self.feature_file.__getitem__, prior=prior):
            self.pending[self.pool.submit(self.match, job)] = ("pairs", None)

    def completions(self):
        """Each finished job as it finishes (its kind), submitting the pairs it makes ready."""
        from concurrent.futures import FIRST_COMPLETED, wait

        while self.pending:
            done, _ = wait(list(self.pending), return_when=FIRST_COMPLETED)
            for future in done:
                kind, i = self.pending.pop(future)
                if kind == "features":
                    err = future.result()
                    self.bars["features"].update()
                    if err is not None:
                        self.problems[i] = err
                        self.drop(i)
                    else:
                        self.submit_pairs(self.new_pairs(i))
                    if not any(k == "features" for k, _ in self.pending.values()):
                        self.t_features = self.clock.elapsed()
                else:
                    self.absorb(future)
                    self.cache.flush_every(FLUSH_S)
                yield kind

    def absorb(self, future) -> None:
        done = future.result()
        for a, b, pm in done:
            self.cache.add(a, b, pm)
            self.pair_data.add(a, b, pm)
        if "match" in self.bars:
            self.bars["match"].update(len(done))

    def keep_finished(self) -> None:
        """Keep the pairs that finished but were not collected yet."""
        for future, (kind, _) in self.pending.items():
            if kind == "pairs" and future.done() and not future.cancelled():
                if future.exception() is None:
                    self.absorb(future)

    def flush(self) -> None:
        if self.cache is not None:
            self.cache.flush()

    def result(self) -> FeaturesAndPairs:
        return FeaturesAndPairs(
            self.features,
            self.problems,
            self.pair_data,
            dict(self.plan.keys),
            self.t_features,
            self.clock.elapsed() - self.t_features,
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
