"""``epipolar``: the direction of translation from matched bearings, given the rotation.

With the rotation known (the alignment's), a match of home bearing ``h`` and current bearing
``c`` (rotated into the home frame) sees one landmark from two places, so the translation
``t`` between them lies in the plane of ``h`` and ``c``: ``t . (h x c) = 0``. Two matches
give ``t`` up to sign; RANSAC over pairs of matches (or single matches with the planar-motion
prior ``t_z = 0``) finds the inliers, the least-squares refit on them is the smallest singular
vector of their constraint rows, and the sign puts the landmarks in front of both views
(positive depths). When ``--align features`` estimated an essential model, its rotation
replaces the yaw-only one and its translation joins the hypotheses.

A pair gets no direction when the evidence is weak: fewer than ``min_inliers`` inliers, no
parallax (the constraint rows' second singular value not clearly above the residual one: a
pure rotation or landmarks far away), or no clear majority of positive depths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from alvimg.conventions import rotate_bearings_yaw
from alvimg.homing.base import HomingResult, PairSet


@dataclass(frozen=True)
class EpipolarSettings:
    """Robust translation-direction estimation from verified matches."""

    threshold_deg: float = 1.0  # inlier: angle of a bearing to its epipolar plane
    hypotheses: int = 100  # RANSAC samples per pair
    min_inliers: int = 8  # fewer inliers: no direction
    min_parallax_ratio: float = 3.0  # 2nd / 3rd singular value of the rows; below: degenerate
    min_sign_margin: float = 0.7  # fraction of inliers in front of both views for the sign
    planar: bool = False  # planar-motion prior t_z = 0 (1-match samples)
    seed: int = 0  # sampling seed (results reproducible per pair)


def _residual(t, h, c, n) -> np.ndarray:
    """Larger angle (rad) of h and c to their epipolar planes; t (K, 3) -> (K, M)."""
    tn = np.abs(t @ n.T)
    th, tc = t @ h.T, t @ c.T
    sin_far = np.sqrt(np.maximum(1.0 - np.maximum(th * th, tc * tc), 1e-12))
    return np.arcsin(np.clip(tn / sin_far, 0.0, 1.0))


def _refit(n, planar: bool) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares ``t`` (3,) of rows ``n`` (M, 3) and their singular values (descending)."""
    if planar:
        _, s, vt = np.linalg.svd(n[:, :2], full_matrices=False)
        return np.r_[vt[-1], 0.0], s
    _, s, vt = np.linalg.svd(n, full_matrices=False)
    return vt[-1], s


def _depth_sign(t, h, c) -> tuple[float, float]:
    """+1 or -1 for ``t`` and the fraction of matches in front of both views with it."""
    k = np.einsum("mi,mi->m", h, c)
    ct, ht = c @ t, h @ t
    det = np.maximum(1.0 - k * k, 1e-12)
    lam_c = (ct - k * ht) / det  # lam_c c - lam_h h = t, least squares per match
    lam_h = (k * ct - ht) / det
    pos = np.count_nonzero((lam_c > 0) & (lam_h > 0))
    neg = np.count_nonzero((lam_c < 0) & (lam_h < 0))
    total = max(pos + neg, 1)
    return (1.0, pos / total) if pos >= neg else (-1.0, neg / total)


def translation_direction(h, c, settings=EpipolarSettings(), prior=None, rng=None):
    """Translation towards home from matched bearings in the home frame.

    Parameters
    ----------
    h, c : ndarray of shape (M, 3)
        Unit bearings of M matched landmarks: seen from home (home camera frame) and from the
        current place (rotated into the home camera frame).
    settings : EpipolarSettings
    prior : ndarray of shape (3,), optional
        A candidate direction (e.g. an essential model's), tried with the samples.
    rng : numpy Generator

    Returns
    -------
    t : ndarray of shape (3,)
        Unit direction from the current place to home (home camera frame); NaN if none.
    n_inliers : int
    sigma_rad : float
        Estimated angular standard error of ``t`` (inf where degenerate).
    answered : bool
    """
    rng = np.random.default_rng(settings.seed) if rng is None else rng
    m = len(h)
    none = np.full(3, np.nan), 0, np.inf, False
    if m < max(settings.min_inliers, 2):
        return none
    n = np.cross(h, c)
    thr = np.deg2rad(settings.threshold_deg)
    if settings.planar:
        pick = rng.integers(0, m, settings.hypotheses)
        hyp = np.cross(n[pick], [0.0, 0.0, 1.0])
    else:
        pick = rng.integers(0, m, (settings.hypotheses, 2))
        hyp = np.cross(n[pick[:, 0]], n[pick[:, 1]])
    if prior is not None and np.all(np.isfinite(prior)) and np.linalg.norm(prior) > 0:
        hyp = np.vstack([hyp, prior])
    norm = np.linalg.norm(hyp, axis=1)
    hyp = hyp[norm > 1e-12] / norm[norm > 1e-12, None]
    if not len(hyp):
        return none
    counts = (_residual(hyp, h, c, n) < thr).sum(axis=1)
    t = hyp[int(counts.argmax())]
    inliers = _residual(t[None], h, c, n)[0] < thr
    s = np.zeros(3)
    for _ in range(3):
        if inliers.sum() < settings.min_inliers:
            return none
        t, s = _refit(n[inliers], settings.planar)
        refit = _residual(t[None], h, c, n)[0] < thr
        if np.array_equal(refit, inliers):
            break
        inliers = refit
    k = int(inliers.sum())
    if k < settings.min_inliers:
        return none
    info, resid = s[-2], s[-1]
    sigma = resid / np.sqrt(max(k - 2, 1)) / max(info, 1e-300)
    degenerate = info < 1e-9 or info < settings.min_parallax_ratio * resid
    sign, margin = _depth_sign(t, h[inliers], c[inliers])
    answered = not degenerate and margin >= settings.min_sign_margin
    return sign * t, k, float(sigma) if not degenerate else np.inf, answered


def homing_epipolar(
    pairs: PairSet, settings: EpipolarSettings = EpipolarSettings()
) -> HomingResult:
    """The translation direction of every pair from its verified matches and rotation.

    Parameters
    ----------
    pairs : PairSet
        P pairs with verified matches and a rotation (``delta_rad``, or ``home_from_current``
        where an essential model gave one); unaligned pairs get no direction.
    settings : EpipolarSettings

    Returns
    -------
    HomingResult
        Unit vectors in the home camera frame; ``n_used`` the inliers; ``confidence``
        ``1 / (1 + sigma_deg)`` from the estimated angular standard error;
        ``extra["sigma_deg"]`` that error.
    """
    p = len(pairs)
    home_b, cur_cam = pairs.matched_bearings(aligned=False)
    order = np.argsort(pairs.match_pair, kind="stable")
    bounds = np.searchsorted(pairs.match_pair[order], np.arange(p + 1))
    vec = np.full((p, 3), np.nan)
    used = np.zeros(p)
    sigma = np.full(p, np.inf)
    answered = np.zeros(p, bool)
    aligned = pairs.is_aligned
    for k in range(p):
        if not aligned[k]:
            continue
        sel = order[bounds[k] : bounds[k + 1]]
        if len(sel) < settings.min_inliers:
            continue
        h = home_b[sel]
        r = None if pairs.home_from_current is None else pairs.home_from_current[k]
        if r is not None and np.all(np.isfinite(r)):
            c = cur_cam[sel] @ r.T
        else:
            c = rotate_bearings_yaw(cur_cam[sel], pairs.delta_rad[k])
        prior = None if pairs.translation_home is None else pairs.translation_home[k]
        rng = np.random.default_rng((settings.seed, int(pairs.home[k]), int(pairs.current[k])))
        t, n_in, sig, ok = translation_direction(h, c, settings, prior, rng)
        vec[k], used[k], sigma[k], answered[k] = t, n_in, sig, ok
    sigma_deg = np.rad2deg(sigma)
    return HomingResult.from_home_frame(
        np.nan_to_num(vec),
        used,
        confidence=1.0 / (1.0 + sigma_deg),
        answered=answered,
        extra={"sigma_deg": sigma_deg},
    )
