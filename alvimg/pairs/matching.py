"""Descriptor matching: nearest neighbours, Lowe's ratio test and the mutual check."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from alvimg.validate import KEYPOINT_BUDGET, Number, check_numbers, number_rules

if TYPE_CHECKING:
    from alvimg.features import Features


@number_rules(max_features=KEYPOINT_BUDGET, ratio=Number(lo=0, lo_open=True, hi=1))
@dataclass(frozen=True)
class MatchSettings:
    """Descriptor matching settings (nearest neighbour, ratio test, mutual check)."""

    max_features: int = 1500  # match only the strongest N keypoints of each image (0 = all)
    ratio: float = 0.8  # Lowe's ratio test on descriptor distances
    mutual: bool = True  # keep a match only if each side is the other's nearest neighbour

    def __post_init__(self) -> None:
        check_numbers(self, self.number_rules)


def match_features(
    a: Features, b: Features, settings: MatchSettings = MatchSettings()
) -> np.ndarray:
    """Nearest-neighbour descriptor matches from ``a`` to ``b``.

    Descriptors are unit-L2, so squared distances are ``2 - 2 a @ b.T``; one matrix product
    gives both directions (ratio test a -> b, mutual check b -> a).

    Returns
    -------
    matches : ndarray of shape (M, 2), int
        Keypoint indices ``(index in a, index in b)``.
    """
    return NearestNeighbours(a, b, settings).matches(settings.ratio)


class NearestNeighbours:
    """Each keypoint of ``a``'s nearest and second-nearest neighbour in ``b``, computed once.

    :meth:`matches` applies a ratio test to them, so passes with several ratios (a strict
    one, then looser ones verified by a stronger model) share one descriptor product.
    """

    def __init__(self, a: Features, b: Features, settings: MatchSettings = MatchSettings()):
        k = settings.max_features or None
        da, db = a.descriptors[:k], b.descriptors[:k]
        self.mutual = settings.mutual
        if len(da) < 2 or len(db) < 2:
            self.rows = np.zeros(0, np.intp)
            self.best = self.ratio = np.zeros(0)
            self.is_mutual = np.zeros(0, bool)
            return
        sim = da @ db.T
        rows = np.arange(len(da))
        best = sim.argmax(axis=1)
        s1 = sim[rows, best]
        # Column maxima before masking the row bests: the mutual check needs them, and a
        # max along axis 0 is much faster than an argmax along it.
        col_max = sim.max(axis=0) if settings.mutual else None
        sim[rows, best] = -np.inf
        s2 = sim.max(axis=1)
        d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
        d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0))
        self.rows, self.best, self._d1, self._d2 = rows, best, d1, d2
        # Row i is column best[i]'s nearest neighbour iff it attains that column's maximum.
        self.is_mutual = s1 >= col_max[best] if settings.mutual else np.ones(len(rows), bool)

    def matches(self, ratio: float) -> np.ndarray:
        """Matches ``(M, 2)`` passing Lowe's ratio test at ``ratio`` (and the mutual check)."""
        if not len(self.rows):
            return np.zeros((0, 2), dtype=np.intp)
        ok = (self._d1 < ratio * self._d2) & self.is_mutual
        return np.stack([self.rows[ok], self.best[ok]], axis=-1)
