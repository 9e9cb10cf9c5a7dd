"""The Average Landmark Vector methods: ``alv`` (every keypoint), ``alv_matched`` (the
matched landmarks) and ``alv_balanced`` (the matched landmarks balanced in azimuth)."""

from __future__ import annotations

import numpy as np

from alvimg.alv import alv_ragged, homing_vector
from alvimg.conventions import rotate_bearings_yaw
from alvimg.homing.base import HomingResult, PairSet

MIN_MATCHES = 8  # fewer verified matches: no direction (a chance match or two is no evidence)
# alv_balanced weighs each matched landmark by the inverse of the home view's landmark density
# around its azimuth (a von Mises kernel of this concentration, about 20 deg wide).
# Matched landmarks crowd on the textured walls; unweighted (alv_matched, the paper's ALV),
# their mean is far from zero, and any rotation error turns that large mean into a large
# error of the small homing vector (error ~ rotation error x |ALV| / |homing vector|). With
# the home's azimuths balanced the weighted ALV is small and a compass error of e turns the
# direction by about e. Measured on every third pair (AAE, compass alignment; alv_matched ->
# alv_balanced): office_grid 4.60 -> 3.56 deg, night views x office_grid homes 7.38 ->
# 5.34, wide-baseline sparse office 7.92 -> 6.86, furnished 8.16 -> 7.39 (kappa 4, 8, 16
# all helped; with exact headings night x grid 6.86 -> 4.58).
BALANCE_KAPPA = 8.0
BALANCE_BINS = 72  # the density is evaluated on 5 deg azimuth bins (vectorised over pairs)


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
    return _alv_of_matches(pairs, kappa=0.0)


def homing_alv_balanced(pairs: PairSet) -> HomingResult:
    """:func:`homing_alv_matched` with the landmarks balanced in azimuth.

    Each matched landmark weighs :func:`azimuth_balance_weights` of the home view's bearings
    (``BALANCE_KAPPA``), in both ALVs, so that a crowded wall does not make the ALVs long
    and the homing direction sensitive to the rotation's error. Same ``n_used``, abstention
    and frames as ``alv_matched``.
    """
    return _alv_of_matches(pairs, kappa=BALANCE_KAPPA)


def _alv_of_matches(pairs: PairSet, kappa: float) -> HomingResult:
    home_b, cur_b = pairs.matched_bearings()
    w = azimuth_balance_weights(home_b, pairs.match_pair, len(pairs), kappa)
    alv_home, _ = alv_ragged(home_b, pairs.match_pair, len(pairs), weights=w)
    alv_cur, _ = alv_ragged(cur_b, pairs.match_pair, len(pairs), weights=w)
    count = np.bincount(pairs.match_pair, minlength=len(pairs))
    return HomingResult.from_home_frame(
        homing_vector(alv_cur, alv_home),
        count,
        answered=(count >= MIN_MATCHES) & pairs.is_aligned,
    )


def azimuth_balance_weights(bearings, group, n_groups: int, kappa: float = BALANCE_KAPPA):
    """Weights ``(M,)`` that balance each group's landmarks in azimuth.

    Each bearing weighs ``1 / sum_j exp(kappa (cos(az_i - az_j) - 1))`` over the bearings
    of its group (itself included): the inverse of a von Mises kernel density, evaluated on
    ``BALANCE_BINS`` azimuth bins so that all groups take one histogram and one product. It
    depends on azimuth differences only, so on no camera heading.

    Parameters
    ----------
    bearings : ndarray of shape (M, 3), camera-frame unit bearings
    group : ndarray of int, shape (M,), the group (pair) of each bearing
    kappa : concentration; 0 gives every bearing weight 1.
    """
    group = np.asarray(group, dtype=np.intp)
    if kappa <= 0 or not len(group):
        return np.ones(len(group))
    b = np.asarray(bearings, dtype=float)
    az = np.arctan2(b[:, 0], b[:, 1])
    k = np.floor((az + np.pi) / (2 * np.pi) * BALANCE_BINS).astype(np.intp) % BALANCE_BINS
    hist = np.zeros((n_groups, BALANCE_BINS))
    np.add.at(hist, (group, k), 1.0)
    lag = 2 * np.pi * np.arange(BALANCE_BINS) / BALANCE_BINS
    kernel = np.exp(kappa * (np.cos(lag[:, None] - lag[None, :]) - 1.0))  # circulant
    density = hist @ kernel
    return 1.0 / density[group, k]
