"""Stage 4, homing: homing vectors from aligned bearings, for many (home, current) pairs at once.

A homing method takes a :class:`PairSet` (which captures, the relative yaw that aligns the
current view to the home's camera frame, and the verified matches) and returns one homing
vector per pair in the HOME camera frame; :func:`homing_directions` turns those into world
compass bearings with the home's heading. Methods (``METHODS``):

- ``alv``: the plain Average Landmark Vector over every keypoint (Lambrinos et al. 2000;
  Goldhoorn et al. 2007, eqs. 1-2): ``ALV(current) - ALV(home)``. Keypoint density follows the
  image (a near, textured wall yields many more detections), which biases it.
- ``alv_matched``: the same difference over the landmarks matched between the two views only,
  so both ALVs average the same landmarks, as the ALV's derivation assumes.
- ``hiss``: Homing in Scale Space (Churchill and Vardy 2008): move towards landmarks whose
  keypoints are smaller now than at home (contracted: farther now) and away from those that
  are larger (expanded): ``sum sign(size_home - size_current) * bearing_current``.

New methods register in ``METHODS`` with the same signature.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from alvimg.alv import alv_ragged, homing_direction, homing_vector
from alvimg.conventions import rotate_bearings_yaw, wrap_2pi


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
    """

    home: np.ndarray
    current: np.ndarray
    delta_rad: np.ndarray
    features: list
    match_pair: np.ndarray
    match_home: np.ndarray
    match_current: np.ndarray

    def __len__(self) -> int:
        return len(self.home)

    @property
    def matches_per_pair(self) -> np.ndarray:
        return np.bincount(self.match_pair, minlength=len(self))

    def matched_bearings(self) -> tuple[np.ndarray, np.ndarray]:
        """Matched bearings ``(M, 3)``: home camera frame, and current aligned to it."""
        home_b = _gather(self.features, self.home[self.match_pair], self.match_home, "bearings_cam")
        cur_b = _gather(
            self.features, self.current[self.match_pair], self.match_current, "bearings_cam"
        )
        return home_b, rotate_bearings_yaw(cur_b, self.delta_rad[self.match_pair])


def _gather(features, capture, keypoint, attr: str) -> np.ndarray:
    """``features[capture[m]].<attr>[keypoint[m]]`` for every m, without a loop over m."""
    sizes = np.array([0 if f is None else len(f) for f in features], dtype=np.intp)
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    stacked = np.concatenate([getattr(f, attr) for f in features if f is not None])
    return stacked[offsets[np.asarray(capture, dtype=np.intp)] + np.asarray(keypoint, np.intp)]


# --------------------------------------------------------------------------------------------
# Methods: PairSet -> homing vectors (P, 3) in the home camera frame, and landmarks used (P,)
# --------------------------------------------------------------------------------------------
def homing_alv(pairs: PairSet) -> tuple[np.ndarray, np.ndarray]:
    """Plain ALV over all keypoints: ``R(delta) ALV(current) - ALV(home)``.

    Rotation commutes with averaging, so each capture's ALV is computed once in its own frame.

    Parameters
    ----------
    pairs : PairSet
        P (home, current) pairs with their features and verified matches.

    Returns
    -------
    vectors : ndarray of shape (P, 3)
        Homing vectors in the home camera frame (unit-sphere bearings, so unitless).
    used : ndarray of shape (P,)
        Landmarks each vector rests on (the smaller of the two keypoint counts).
    """
    n = len(pairs.features)
    alv = np.zeros((n, 3))
    count = np.zeros(n)
    for i, f in enumerate(pairs.features):
        if f is not None and len(f):
            alv[i] = f.bearings_cam.mean(axis=0)
            count[i] = len(f)
    cur = rotate_bearings_yaw(alv[pairs.current], pairs.delta_rad)
    return homing_vector(cur, alv[pairs.home]), np.minimum(count[pairs.home], count[pairs.current])


def homing_alv_matched(pairs: PairSet) -> tuple[np.ndarray, np.ndarray]:
    """ALV over the landmarks matched between the two views (same landmarks on both sides).

    Parameters
    ----------
    pairs : PairSet
        P (home, current) pairs with their features and verified matches.

    Returns
    -------
    vectors : ndarray of shape (P, 3)
        Homing vectors in the home camera frame (unit-sphere bearings, so unitless).
    used : ndarray of shape (P,)
        Landmarks each vector rests on (verified matches).
    """
    home_b, cur_b = pairs.matched_bearings()
    alv_home, count = alv_ragged(home_b, pairs.match_pair, len(pairs))
    alv_cur, _ = alv_ragged(cur_b, pairs.match_pair, len(pairs))
    return homing_vector(alv_cur, alv_home), count


def homing_hiss(pairs: PairSet) -> tuple[np.ndarray, np.ndarray]:
    """Homing in Scale Space: towards contracted keypoints, away from expanded ones.

    Parameters
    ----------
    pairs : PairSet
        P (home, current) pairs with their features and verified matches.

    Returns
    -------
    vectors : ndarray of shape (P, 3)
        Homing vectors in the home camera frame (unit-sphere bearings, so unitless).
    used : ndarray of shape (P,)
        Landmarks each vector rests on (matches whose keypoint size changed).
    """
    _, cur_b = pairs.matched_bearings()
    size_home = _gather(pairs.features, pairs.home[pairs.match_pair], pairs.match_home, "size")
    size_cur = _gather(pairs.features, pairs.current[pairs.match_pair], pairs.match_current, "size")
    sign = np.sign(size_home.astype(float) - size_cur.astype(float))
    vec = np.stack(
        [
            np.bincount(pairs.match_pair, weights=sign * cur_b[:, k], minlength=len(pairs))
            for k in range(3)
        ],
        axis=-1,
    )
    used = np.bincount(pairs.match_pair, weights=np.abs(sign), minlength=len(pairs))
    return vec / np.maximum(used, 1.0)[:, None], used


METHODS: dict[str, Callable[[PairSet], tuple[np.ndarray, np.ndarray]]] = {
    "alv": homing_alv,
    "alv_matched": homing_alv_matched,
    "hiss": homing_hiss,
}
MATCH_METHODS = ("alv_matched", "hiss")  # methods that need descriptor matches


def homing_directions(vectors_home_frame, home_heading_rad) -> tuple[np.ndarray, np.ndarray]:
    """World compass bearings (rad, [0, 2 pi)) and floor lengths of home-frame homing vectors.

    Parameters
    ----------
    vectors_home_frame : ndarray of shape (P, 3)
    home_heading_rad : ndarray of shape (P,)
        The home capture's heading (compass, or the one recovered by the pose source).
    """
    bearing_home_frame, length = homing_direction(vectors_home_frame)
    return wrap_2pi(bearing_home_frame + np.asarray(home_heading_rad)), length
