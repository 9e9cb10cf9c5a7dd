"""The Average Landmark Vector methods: ``alv`` (every keypoint), ``alv_matched`` (the
matched landmarks), ``alv_balanced`` (the matched landmarks balanced in azimuth) and
``alv_layout`` (the matched ALV with its landmark layout's bias undone)."""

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
# alv_layout: to first order in the displacement c of the current view from home, a landmark
# at distance r and bearing u moves by -(I - u u^T) c / r, so the matched ALV difference is
# M (-c) with M = mean((I - u u^T) / r): the home direction turned away from the axis along
# which the landmarks lie (a landmark straight ahead or behind does not move). Under the ALV's
# own equal-distance assumption M is the landmarks' mean projector, known from the bearings,
# and M^-1 (ALV(current) - ALV(home)) undoes the turn. On the garden walk (real, forward along
# a path, alvimg poses, --align features), eigenvalues of M's floor block 0.24-0.35 and
# 0.78-0.88 on the far pairs; alv_matched AAE 12.3 -> 2.7 deg, far pairs (frame_09/10 x
# 04-06) 30.8 -> 5.8 (the true yaw in place of the alignment's: 12.2, so not the rotation).
# Floor blocks with a smaller eigenvalue than this (landmarks on one line through the camera)
# cannot tell motion along that line: no direction.
LAYOUT_MIN_EIGENVALUE = 0.02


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


def homing_alv_layout(pairs: PairSet) -> HomingResult:
    """:func:`homing_alv_matched` with the bias of its landmark layout undone.

    The matched ALV difference is, to first order, ``M (home - current)`` with ``M`` the
    mean of ``(I - u u^T) / r`` over the landmarks (bearing ``u``, distance ``r``): landmarks
    crowded ahead and behind (a walk along a path) shorten its component along the walk and
    turn it sideways. Under the ALV's equal-distance assumption ``M``'s floor block is the
    mean of ``I - u_xy u_xy^T`` over both views' matched bearings
    (:func:`layout_tensors`), and the floor part of the homing vector is ``M^-1`` times the
    ALV difference's. Same ``n_used`` and frames as ``alv_matched``; no direction where
    ``M``'s smaller eigenvalue is under ``LAYOUT_MIN_EIGENVALUE`` either.
    """
    home_b, cur_b = pairs.matched_bearings()
    n = len(pairs)
    alv_home, count = alv_ragged(home_b, pairs.match_pair, n)
    alv_cur, _ = alv_ragged(cur_b, pairs.match_pair, n)
    diff = homing_vector(alv_cur, alv_home)
    m = 0.5 * (
        layout_tensors(home_b, pairs.match_pair, n) + layout_tensors(cur_b, pairs.match_pair, n)
    )
    smallest = np.linalg.eigvalsh(m)[:, 0]
    solvable = smallest >= LAYOUT_MIN_EIGENVALUE
    m = np.where(solvable[:, None, None], m, np.eye(2))
    floor = np.linalg.solve(m, diff[:, :2, None])[..., 0]
    vectors = np.concatenate([floor, diff[:, 2:]], axis=1)
    return HomingResult.from_home_frame(
        vectors, count, answered=(count >= MIN_MATCHES) & pairs.is_aligned & solvable
    )


def layout_tensors(bearings, group, n_groups: int) -> np.ndarray:
    """Per group the mean floor projector ``I - b_xy b_xy^T`` of its bearings, ``(n_groups, 2, 2)``.

    Its eigenvalues lie in [0, 1]: 1 - cos^2(elevation) along a lone landmark's azimuth, 1
    across it; identity where a group has no bearing.

    Parameters
    ----------
    bearings : ndarray of shape (M, 3), unit bearings (x right, y forward, z up)
    group : ndarray of int, shape (M,), the group (pair) of each bearing
    """
    b = np.asarray(bearings, dtype=float)
    group = np.asarray(group, dtype=np.intp)
    outer = np.stack([b[:, 0] * b[:, 0], b[:, 0] * b[:, 1], b[:, 1] * b[:, 1]], axis=-1)
    mean, count = alv_ragged(outer, group, n_groups)
    xx, xy, yy = (np.where(count > 0, c, 0.0) for c in mean.T)
    return np.stack([np.stack([1 - xx, -xy], -1), np.stack([-xy, 1 - yy], -1)], -2)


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
