"""``epipolar``: the direction of translation from matched bearings, given the rotation.

With the rotation known (the alignment's), a match of home bearing ``h`` and current bearing
``c`` (rotated into the home frame) sees one landmark from two places, so the translation
``t`` between them lies in the plane of ``h`` and ``c``: ``t . (h x c) = 0``. Two matches
give ``t`` up to sign; RANSAC over pairs of matches (or single matches with the planar-motion
prior ``t_z = 0``) finds the inliers, the least-squares refit on them is the smallest singular
vector of their constraint rows, and the sign puts the landmarks in front of both views
(positive depths). When ``--align features`` estimated an essential model, its rotation
replaces the yaw-only one and its translation joins the hypotheses.

A pair gets no direction when the evidence is weak: fewer than ``min_inliers`` inliers or
less than ``min_inlier_fraction`` of its matches (with a wrong rotation few fit), no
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
    hypotheses: int = 32  # RANSAC samples per pair (verified matches: mostly inliers)
    min_inliers: int = 12  # fewer inliers: no direction (the alignment's own minimum)
    min_inlier_fraction: float = 0.5  # of the pair's matches; below: the rotation is suspect
    min_parallax_ratio: float = 3.0  # 2nd / 3rd singular value of the rows; below: degenerate
    min_sign_margin: float = 0.7  # fraction of inliers in front of both views for the sign
    planar: bool = False  # planar-motion prior t_z = 0 (1-match samples)
    seed: int = 0  # sampling seed (results reproducible per pair)


def _residual(t, h, c, n) -> np.ndarray:
    """Sine of the larger angle of h and c to their epipolar planes.

    t (G, K, 3) hypotheses; h, c, n (G, M, 3) bearings and their cross products -> (G, K, M).
    """
    tn = np.abs(t @ np.swapaxes(n, 1, 2))
    th = t @ np.swapaxes(h, 1, 2)
    tc = t @ np.swapaxes(c, 1, 2)
    cos2 = np.maximum(th * th, tc * tc)
    return tn / np.sqrt(np.maximum(1.0 - cos2, 1e-12))


def _refit(n, inliers, planar: bool) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares ``t`` (G, 3) of the inlier rows of ``n`` (G, M, 3) and the rows'
    singular values (G, 3 or 2), descending: eigen-decomposition of ``sum n n^T``."""
    w = inliers.astype(float)
    rows = n[..., :2] if planar else n
    normal = np.einsum("gm,gmi,gmj->gij", w, rows, rows)
    val, vec = np.linalg.eigh(normal)  # ascending
    t = vec[..., :, 0]
    if planar:
        t = np.concatenate([t, np.zeros((len(t), 1))], axis=1)
    return t, np.sqrt(np.maximum(val[..., ::-1], 0.0))


def _depth_sign(t, h, c, inliers) -> tuple[np.ndarray, np.ndarray]:
    """+1 or -1 per pair for ``t`` (G, 3) and the fraction of inliers in front of both views."""
    k = np.einsum("gmi,gmi->gm", h, c)
    ct, ht = np.einsum("gmi,gi->gm", c, t), np.einsum("gmi,gi->gm", h, t)
    det = np.maximum(1.0 - k * k, 1e-12)
    lam_c = (ct - k * ht) / det  # lam_c c - lam_h h = t, least squares per match
    lam_h = (k * ct - ht) / det
    pos = np.count_nonzero(inliers & (lam_c > 0) & (lam_h > 0), axis=1)
    neg = np.count_nonzero(inliers & (lam_c < 0) & (lam_h < 0), axis=1)
    total = np.maximum(pos + neg, 1)
    return np.where(pos >= neg, 1.0, -1.0), np.maximum(pos, neg) / total


def translation_directions(h, c, valid, settings=EpipolarSettings(), prior=None, rng=None):
    """Translations towards home of G pairs at once, from matched bearings in the home frame.

    Parameters
    ----------
    h, c : ndarray of shape (G, M, 3)
        Unit bearings of up to M matched landmarks per pair (padded): seen from home (home
        camera frame) and from the current place (rotated into the home camera frame).
    valid : ndarray of bool, shape (G, M)
        Which rows are matches (not padding).
    settings : EpipolarSettings
    prior : ndarray of shape (G, 3), optional
        A candidate direction per pair (e.g. an essential model's; zeros for none), tried
        with the samples.
    rng : numpy Generator

    Returns
    -------
    t : ndarray of shape (G, 3)
        Unit direction from the current place to home (home camera frame); NaN if none.
    n_inliers : ndarray of int, shape (G,)
    sigma_rad : ndarray of shape (G,)
        Estimated angular standard error of ``t`` (inf where degenerate).
    answered : ndarray of bool, shape (G,)
    """
    rng = np.random.default_rng(settings.seed) if rng is None else rng
    g = len(h)
    m = valid.sum(axis=1)
    n = np.cross(h, c)
    thr = np.sin(np.deg2rad(settings.threshold_deg))
    k = settings.hypotheses
    pick = np.floor(rng.random((g, k, 2)) * np.maximum(m, 1)[:, None, None]).astype(np.intp)
    rows = np.arange(g)[:, None]
    if settings.planar:
        hyp = np.cross(n[rows, pick[..., 0]], [0.0, 0.0, 1.0])
    else:
        hyp = np.cross(n[rows, pick[..., 0]], n[rows, pick[..., 1]])
    if prior is not None:
        hyp = np.concatenate([hyp, np.asarray(prior, float)[:, None, :]], axis=1)
    norm = np.linalg.norm(hyp, axis=-1, keepdims=True)
    good = norm[..., 0] > 1e-12
    hyp = hyp / np.maximum(norm, 1e-12)
    counts = ((_residual(hyp, h, c, n) < thr) & valid[:, None, :]).sum(axis=-1)
    counts = np.where(good, counts, -1)
    t = hyp[np.arange(g), counts.argmax(axis=1)]
    inliers = (_residual(t[:, None], h, c, n)[:, 0] < thr) & valid
    s = np.zeros((g, 3))
    for _ in range(3):
        t, s = _refit(n, inliers, settings.planar)
        inliers = (_residual(t[:, None], h, c, n)[:, 0] < thr) & valid
    n_in = inliers.sum(axis=1)
    info, resid = s[:, -2], s[:, -1]
    degenerate = (info < 1e-9) | (info < settings.min_parallax_ratio * resid)
    sigma = np.where(
        degenerate, np.inf, resid / np.sqrt(np.maximum(n_in - 2, 1)) / np.maximum(info, 1e-300)
    )
    sign, margin = _depth_sign(t, h, c, inliers)
    answered = (
        (m >= settings.min_inliers)
        & (n_in >= settings.min_inliers)
        & (n_in >= settings.min_inlier_fraction * m)
        & ~degenerate
        & (margin >= settings.min_sign_margin)
    )
    t = np.where(answered[:, None], sign[:, None] * t, np.nan)
    return t, n_in, sigma, answered


def translation_direction(h, c, settings=EpipolarSettings(), prior=None, rng=None):
    """:func:`translation_directions` of one pair: bearings (M, 3) each; scalars back."""
    h, c = np.asarray(h, float)[None], np.asarray(c, float)[None]
    prior = None if prior is None else np.asarray(prior, float)[None]
    t, n_in, sigma, ok = translation_directions(
        h, c, np.ones(h.shape[:2], bool), settings, prior, rng
    )
    return t[0], int(n_in[0]), float(sigma[0]), bool(ok[0])


def homing_epipolar(
    pairs: PairSet, settings: EpipolarSettings = EpipolarSettings()
) -> HomingResult:
    """The translation direction of every pair from its verified matches and rotation.

    Pairs are processed in batches of similar match counts (padded arrays, every RANSAC
    hypothesis of a batch scored in one array operation).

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
    # Current bearings into the home frame: the full rotation where there is one, else yaw.
    cur_b = rotate_bearings_yaw(cur_cam, pairs.delta_rad[pairs.match_pair])
    if pairs.home_from_current is not None:
        r = pairs.home_from_current[pairs.match_pair]
        full = np.isfinite(r).all(axis=(1, 2))
        cur_b[full] = np.einsum("mij,mj->mi", r[full], cur_cam[full])
    counts = np.bincount(pairs.match_pair, minlength=p)
    todo = np.flatnonzero(pairs.is_aligned & (counts >= settings.min_inliers))
    todo = todo[np.argsort(counts[todo], kind="stable")]
    order = np.argsort(pairs.match_pair, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    vec = np.full((p, 3), np.nan)
    used = np.zeros(p)
    sigma = np.full(p, np.inf)
    answered = np.zeros(p, bool)
    rng = np.random.default_rng((settings.seed, p))
    batch = 64
    for b0 in range(0, len(todo), batch):
        ks = todo[b0 : b0 + batch]
        m_max = int(counts[ks].max())
        col = np.arange(m_max)
        valid = col[None, :] < counts[ks][:, None]
        idx = order[np.minimum(starts[ks][:, None] + col[None, :], len(order) - 1)]
        h = np.where(valid[..., None], home_b[idx], 0.0)
        c = np.where(valid[..., None], cur_b[idx], 0.0)
        prior = None if pairs.translation_home is None else pairs.translation_home[ks]
        t, n_in, sig, ok = translation_directions(h, c, valid, settings, prior, rng)
        vec[ks], used[ks], sigma[ks], answered[ks] = t, n_in, sig, ok
    sigma_deg = np.rad2deg(sigma)
    return HomingResult.from_home_frame(
        np.nan_to_num(vec),
        used,
        confidence=1.0 / (1.0 + sigma_deg),
        answered=answered,
        extra={"sigma_deg": sigma_deg},
    )
