"""Homing in Scale Space (Churchill and Vardy 2008; orientation-invariant form 2012).

Matched SIFT keypoints whose scale shrank from home to now (contracted: the landmark is
farther now) pull towards themselves; those that grew (expanded) push away.

- ``hiss``: the reference form. Azimuths only, weight 1 per feature, in the CURRENT camera
  frame: the mean azimuth direction of each group as a unit vector, and
  ``n_con u_con - n_exp u_exp``. Needs no alignment (the matches alone), so alignment errors
  cannot enter and unaligned pairs are still answered.
- ``hiss_3d``: alvimg's earlier form, ``sum sign(size_home - size_cur) b_cur`` over the raw
  3-D bearings after rotating them into the home frame by the alignment.
"""

from __future__ import annotations

import numpy as np

from alvimg.homing.alv import MIN_MATCHES
from alvimg.homing.base import HomingResult, PairSet, gather


def _size_sign(pairs: PairSet) -> np.ndarray:
    """+1 contracted (smaller now), -1 expanded, 0 unchanged; one per match (M,)."""
    size_home = gather(pairs.features, pairs.home[pairs.match_pair], pairs.match_home, "size")
    size_cur = gather(pairs.features, pairs.current[pairs.match_pair], pairs.match_current, "size")
    return np.sign(np.asarray(size_home, float) - np.asarray(size_cur, float))


def _sum_per_pair(weights, values, group, n) -> np.ndarray:
    """``sum_m weights[m] * values[m, :]`` per group: (n, values.shape[1])."""
    return np.stack(
        [np.bincount(group, weights=weights * values[:, k], minlength=n) for k in range(3)],
        axis=-1,
    )


def homing_hiss(pairs: PairSet) -> HomingResult:
    """HiSS as Churchill and Vardy define it: counts times unit mean azimuths, current frame.

    Parameters
    ----------
    pairs : PairSet
        P pairs with their verified matches (the alignment is not used).

    Returns
    -------
    HomingResult
        ``vectors_current`` in the current camera frame (floor plane, z = 0); ``n_used`` the
        matches whose scale changed; ``confidence`` the resultant length over ``n_used`` (1
        when every group member agrees); no direction with fewer than ``MIN_MATCHES``
        scale-changed matches.
    """
    _, cur_b = pairs.matched_bearings(aligned=False)
    sign = _size_sign(pairs)
    # Azimuth only, weight 1 per feature: the floor-plane unit direction of each keypoint.
    az = cur_b.copy()
    az[:, 2] = 0.0
    az /= np.maximum(np.linalg.norm(az, axis=1, keepdims=True), 1e-12)
    n = len(pairs)
    vec = np.zeros((n, 3))
    used = np.zeros(n)
    for s in (1.0, -1.0):  # contracted: towards; expanded: away
        member = (sign == s).astype(float)
        count = np.bincount(pairs.match_pair, weights=member, minlength=n)
        mean = _sum_per_pair(member, az, pairs.match_pair, n)
        norm = np.linalg.norm(mean, axis=1, keepdims=True)
        unit = np.where(norm > 1e-12, mean / np.maximum(norm, 1e-12), 0.0)
        vec += s * count[:, None] * unit
        used += count
    length = np.linalg.norm(vec, axis=1)
    return HomingResult.from_current_frame(
        vec,
        pairs.delta_rad,
        used,
        confidence=length / np.maximum(used, 1.0),
        answered=(used >= MIN_MATCHES) & (length > 1e-9),
    )


def homing_hiss_3d(pairs: PairSet) -> HomingResult:
    """alvimg's earlier HiSS: ``sum sign * bearing_current`` (3-D, aligned to the home frame).

    Parameters
    ----------
    pairs : PairSet
        P pairs with their features and verified matches.

    Returns
    -------
    HomingResult
        Vectors in the home camera frame; ``n_used`` the matches whose scale changed.
    """
    _, cur_b = pairs.matched_bearings()
    sign = _size_sign(pairs)
    n = len(pairs)
    vec = _sum_per_pair(sign, cur_b, pairs.match_pair, n)
    used = np.bincount(pairs.match_pair, weights=np.abs(sign), minlength=n)
    return HomingResult.from_home_frame(
        vec / np.maximum(used, 1.0)[:, None],
        used,
        answered=(used >= MIN_MATCHES) & pairs.is_aligned,
    )
