"""A homing method over a large :class:`~alvimg.homing.PairSet`, cut into chunks of pairs
solved on an executor (a process pool or a Dask cluster).

Every registered method answers each pair from that pair's own data (its two captures'
features, its matches, its rotation), so the answers do not depend on how the pairs are cut:
:func:`homing_in_chunks` gives exactly what the method gives on the whole set. A chunk
carries only its own pairs' matches and its own captures' features (keypoints, no
descriptors), so what travels to a worker grows with the chunk, not with the dataset.
"""

from __future__ import annotations

import numpy as np

from alvimg.homing.base import HomingResult, PairSet

CHUNK_PAIRS = 4096  # pairs per job; a set of fewer is solved where it is (no transfer)

__all__ = ["CHUNK_PAIRS", "homing_in_chunks", "pair_subset"]


def pair_subset(pairs: PairSet, lo: int, hi: int) -> PairSet:
    """Pairs ``lo .. hi - 1`` of ``pairs`` as a PairSet of their own (the other captures'
    features left out: None)."""
    m = (pairs.match_pair >= lo) & (pairs.match_pair < hi)
    home, current = pairs.home[lo:hi], pairs.current[lo:hi]
    used = set(home.tolist()) | set(current.tolist())
    features = [f if i in used else None for i, f in enumerate(pairs.features)]

    def part(a):
        return None if a is None else a[lo:hi]

    return PairSet(
        home,
        current,
        pairs.delta_rad[lo:hi],
        features,
        pairs.match_pair[m] - lo,
        pairs.match_home[m],
        pairs.match_current[m],
        aligned=part(pairs.aligned),
        home_from_current=part(pairs.home_from_current),
        translation_home=part(pairs.translation_home),
        panoramas=pairs.panoramas,
    )


def _solve(name: str, chunk: PairSet) -> HomingResult:
    """Worker: method ``name`` on one chunk."""
    from alvimg.homing import METHODS

    return METHODS[name](chunk)


def homing_in_chunks(name: str, pairs: PairSet, executor, size: int = CHUNK_PAIRS):
    """Method ``name``'s :class:`HomingResult` for ``pairs``, its chunks of ``size`` pairs
    solved on ``executor`` (``concurrent.futures``-style) and joined in order."""
    bounds = [(lo, min(lo + size, len(pairs))) for lo in range(0, len(pairs), size)]
    jobs = [executor.submit(_solve, name, pair_subset(pairs, lo, hi)) for lo, hi in bounds]
    parts = [job.result() for job in jobs]

    def joined(get):
        values = [get(p) for p in parts]
        return None if values[0] is None else np.concatenate(values)

    extra_keys = parts[0].extra.keys() if parts else ()
    return HomingResult(
        joined(lambda p: p.vectors),
        joined(lambda p: p.n_used),
        joined(lambda p: p.confidence),
        joined(lambda p: p.answered),
        vectors_current=joined(lambda p: p.vectors_current),
        extra={k: joined(lambda p, k=k: p.extra[k]) for k in extra_keys},
    )
