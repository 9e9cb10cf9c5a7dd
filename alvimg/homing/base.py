"""What every homing method takes and returns: :class:`PairSet` in, :class:`HomingResult` out."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from alvimg.conventions import rotate_bearings_yaw
from alvimg.geometry.ransac import count_confidence

EVIDENCE_HALF = 20.0  # supporting landmarks at which a method's default confidence is 0.5


@dataclass
class PairSet:
    """Many (home, current) pairs over one set of captures' features.

    Attributes
    ----------
    home, current : ndarray of int, shape (P,)
        Capture indices into ``features``.
    delta_rad : ndarray of shape (P,)
        ``heading_current - heading_home``: current camera-frame bearings map to the home's
        camera frame by ``rotate_bearings_yaw(b, delta)``.
    features : list of alvimg.features.Features
        Per capture (None for captures not used).
    match_pair : ndarray of int, shape (M,)
        Pair index (0 .. P-1) of each verified match, all pairs' matches concatenated.
    match_home, match_current : ndarray of int, shape (M,)
        Keypoint index of each match in the home's and the current's features.
    aligned : ndarray of bool, shape (P,), optional
        Pairs whose ``delta_rad`` rests on enough evidence; methods that need the alignment
        abstain on the others. None = every pair is aligned.
    home_from_current : ndarray of shape (P, 3, 3), optional
        A full 3-D rotation per pair (from the essential model of ``--align features``),
        NaN where there is none; methods that can use it prefer it to the yaw ``delta_rad``.
    translation_home : ndarray of shape (P, 3), optional
        The alignment model's unit translation towards home in the home camera frame (the
        essential model's), zeros where there is none.
    panoramas : PanoramaStore, optional
        The captures' images, for holistic methods (None: such methods abstain).
    """

    home: np.ndarray
    current: np.ndarray
    delta_rad: np.ndarray
    features: list
    match_pair: np.ndarray
    match_home: np.ndarray
    match_current: np.ndarray
    aligned: np.ndarray | None = None
    home_from_current: np.ndarray | None = None
    translation_home: np.ndarray | None = None
    panoramas: PanoramaStore | None = None

    def __len__(self) -> int:
        return len(self.home)

    @property
    def matches_per_pair(self) -> np.ndarray:
        return np.bincount(self.match_pair, minlength=len(self))

    @property
    def is_aligned(self) -> np.ndarray:
        """``aligned`` as a (P,) bool array (all True when not given)."""
        if self.aligned is None:
            return np.ones(len(self), bool)
        return np.asarray(self.aligned, dtype=bool)

    def matched_bearings(self, aligned: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Matched bearings ``(M, 3)``: home camera frame, and current aligned to it.

        With ``aligned=False`` the current bearings stay in the current camera frame.
        """
        home_b = gather(self.features, self.home[self.match_pair], self.match_home, "bearings_cam")
        cur_b = gather(
            self.features, self.current[self.match_pair], self.match_current, "bearings_cam"
        )
        if not aligned:
            return home_b, cur_b
        return home_b, rotate_bearings_yaw(cur_b, self.delta_rad[self.match_pair])


class PanoramaStore:
    """Per-capture images and what holistic methods derive from them, computed once each.

    Parameters
    ----------
    load : callable int -> ndarray (H, W) uint8
        Reads capture i's grey panorama.
    projection : alvimg.conventions.Projection
        The panoramas' projection.
    """

    def __init__(self, load: Callable[[int], np.ndarray], projection) -> None:
        self._load = load
        self.projection = projection
        self._derived: dict = {}

    def derived(self, key, i: int, make: Callable[[np.ndarray], object]):
        """``make(image_i)`` memoised under ``(key, i)`` (key names the product and settings)."""
        k = (key, int(i))
        if k not in self._derived:
            self._derived[k] = make(self._load(int(i)))
        return self._derived[k]


@dataclass
class HomingResult:
    """One method's answer for every pair of a :class:`PairSet`.

    Unpacks as ``vectors, n_used = result`` (the form methods returned before).

    Attributes
    ----------
    vectors : ndarray of shape (P, 3)
        Homing vectors in the HOME camera frame (zeros where not answered).
    n_used : ndarray of shape (P,)
        Landmarks (or image columns) each vector rests on.
    confidence : ndarray of shape (P,)
        Evidence for the direction, in [0, 1] (0 where not answered); comparable within a
        method, not across methods.
    answered : ndarray of bool, shape (P,)
        False where the method gives no direction (too little evidence).
    vectors_current : ndarray of shape (P, 3), optional
        The same vectors in the CURRENT camera frame, given by methods that find the
        direction without an alignment (orientation-invariant); their direction in the world
        follows from the current heading alone, so alignment errors cannot enter.
    extra : dict
        Per-pair arrays a method also estimates (e.g. ``psi_rad``, its own compass).
    """

    vectors: np.ndarray
    n_used: np.ndarray
    confidence: np.ndarray
    answered: np.ndarray
    vectors_current: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    def __iter__(self):
        yield self.vectors
        yield self.n_used

    @classmethod
    def from_home_frame(cls, vectors, n_used, confidence=None, answered=None, **kw):
        """A result from home-frame vectors; answered defaults to ``n_used > 0``."""
        vectors = np.asarray(vectors, dtype=float)
        n_used = np.asarray(n_used, dtype=float)
        if answered is None:
            answered = n_used > 0
        answered = np.asarray(answered, bool) & np.isfinite(vectors).all(axis=1)
        if confidence is None:
            confidence = count_confidence(n_used, EVIDENCE_HALF)
        vectors = np.where(answered[:, None], vectors, 0.0)
        confidence = np.where(answered, confidence, 0.0)
        return cls(vectors, n_used, confidence, answered, **kw)

    @classmethod
    def from_current_frame(cls, vectors_current, delta_rad, n_used, confidence, answered, **kw):
        """A result of an orientation-invariant method (vectors in the current camera frame).

        ``vectors`` (home frame) are the same vectors turned by the pairs' ``delta_rad``, for
        callers that work in the home frame.
        """
        answered = np.asarray(answered, bool) & np.isfinite(vectors_current).all(axis=1)
        cur = np.where(answered[:, None], vectors_current, 0.0)
        home = rotate_bearings_yaw(cur, np.asarray(delta_rad, dtype=float))
        conf = np.where(answered, confidence, 0.0)
        return cls(home, np.asarray(n_used, float), conf, answered, vectors_current=cur, **kw)


def gather(features, capture, keypoint, attr: str) -> np.ndarray:
    """``features[capture[m]].<attr>[keypoint[m]]`` for every m, without a loop over m."""
    sizes = np.array([0 if f is None else len(f) for f in features], dtype=np.intp)
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    stacked = [getattr(f, attr) for f in features if f is not None]
    if not stacked or len(np.asarray(capture)) == 0:
        return np.zeros((0,) + (stacked[0].shape[1:] if stacked else ()))
    stacked = np.concatenate(stacked)
    return stacked[offsets[np.asarray(capture, dtype=np.intp)] + np.asarray(keypoint, np.intp)]
