"""The Average Landmark Vector methods: ``alv`` (every keypoint) and ``alv_matched``."""

from __future__ import annotations

import numpy as np

from alvimg.alv import alv_ragged, homing_vector
from alvimg.conventions import rotate_bearings_yaw
from alvimg.homing.base import HomingResult, PairSet

MIN_MATCHES = 8  # fewer verified matches: no direction (a chance match or two is no evidence)


def homing_alv(pairs: PairSet) -> HomingResult:
    """Plain ALV over all keypoints: ``R(delta) ALV(current) - ALV(home)``.

    Rotation commutes with averaging, so each capture's ALV is computed once in its own frame.
    Needs the alignment: pairs that are not aligned get no direction.

    Parameters
    ----------
    pairs : PairSet
        P (home, current) pairs with their features and verified matches.

    Returns
    -------
    HomingResult
        Vectors in the home camera frame (unit-sphere bearings, so unitless); ``n_used`` is
        the smaller of the two keypoint counts.
    """
    n = len(pairs.features)
    alv = np.zeros((n, 3))
    count = np.zeros(n)
    for i, f in enumerate(pairs.features):
        if f is not None and len(f):
            alv[i] = f.bearings_cam.mean(axis=0)
            count[i] = len(f)
    cur = rotate_bearings_yaw(alv[pairs.current], pairs.delta_rad)
    used = np.minimum(count[pairs.home], count[pairs.current])
    return HomingResult.from_home_frame(
        homing_vector(cur, alv[pairs.home]), used, answered=(used > 0) & pairs.is_aligned
    )


def homing_alv_matched(pairs: PairSet) -> HomingResult:
    """ALV over the landmarks matched between the two views (same landmarks on both sides).

    Parameters
    ----------
    pairs : PairSet
        P (home, current) pairs with their features and verified matches.

    Returns
    -------
    HomingResult
        Vectors in the home camera frame (unit-sphere bearings, so unitless); ``n_used`` is
        the number of verified matches; no direction with fewer than ``MIN_MATCHES`` or
        without alignment.
    """
    home_b, cur_b = pairs.matched_bearings()
    alv_home, count = alv_ragged(home_b, pairs.match_pair, len(pairs))
    alv_cur, _ = alv_ragged(cur_b, pairs.match_pair, len(pairs))
    return HomingResult.from_home_frame(
        homing_vector(alv_cur, alv_home),
        count,
        answered=(count >= MIN_MATCHES) & pairs.is_aligned,
    )
