"""``epipolar``: the direction of translation from matched bearings, given the rotation.

With the rotation known (the alignment's), a match of home bearing ``h`` and current bearing
``c`` (rotated into the home frame) sees one landmark from two places, so the translation
``t`` between them lies in the plane of ``h`` and ``c``: ``t . (h x c) = 0``. Two matches
give ``t`` up to sign; RANSAC over pairs of matches (or single matches with the planar-motion
prior ``t_z = 0``) finds the inliers, the refit on them is the smallest singular vector of
their weighted constraint rows, and the sign puts the landmarks in front of both views
(positive depths). The refit is iteratively reweighted: each row by 1 / the first-order
variance of its residual (Sampson's error model, :func:`_variance`) under angular bearing
noise proportional to the keypoint's SIFT size, times a Cauchy factor of its normalised
residual (a robust loss instead of the hard inlier set alone). On office_grid with
``--align features`` that took the AAE from 0.20 to 0.10 deg (the unweighted fit: 0.20;
Sampson with equal noise 0.15; with the keypoint sizes 0.12; with the Cauchy loss 0.10). When ``--align features`` estimated an essential model, its rotation
replaces the yaw-only one and its translation joins the hypotheses. A yaw-only rotation (a
compass, a degree or two off, which no match would then fit) is first corrected within
``refine_yaw_deg``: the yaw minimising the least-squares epipolar residual of the loosely
fitting matches. An essential model's full rotation (a fraction of a degree off, mostly in
tilt) is corrected on all three axes within ``refine_rotation_deg``: Gauss-Newton on the
rotation and the translation together over the first fit's inliers, with the refit's
weights. On office_grid with ``--align features`` this took epipolar's (then unweighted)
AAE from 0.33 to 0.20 deg (0.15 with the true rotation), at 0.2 s more per 1190 pairs.

A pair gets no direction when the evidence is weak: fewer than ``min_inliers`` inliers or
less than ``min_inlier_fraction`` of its matches (with a wrong rotation few fit), no
parallax (the constraint rows' second singular value not clearly above the residual one: a
pure rotation or landmarks far away), or no clear majority of positive depths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from alvimg.conventions import rotate_bearings_yaw
from alvimg.geometry.cheirality import depths
from alvimg.geometry.two_point import two_point_translations, unit_rows
from alvimg.homing.base import HomingResult, PairSet, gather
from alvimg.utils import progress_bar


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
    refine_yaw_deg: float = 4.0  # yaw-only rotations (compass): correction searched within +-
    refine_rotation_deg: float = 2.0  # full rotations (essential model): 3-D correction up to
    refine_iterations: int = 5  # Gauss-Newton steps of that correction
    refine_yaw_gn: bool = True  # a searched yaw is then refined by the same Gauss-Newton
    weighting: str = "sampson"  # refit rows weighted by 1 / their residual's variance, or "none"
    scale_noise: bool = True  # bearing noise from each keypoint's SIFT size (else equal)
    noise_floor_px: float = 0.0  # keypoint sizes below this count as this (pixels)
    epipole_floor_deg: float = 2.0  # Sampson variance floor: as a bearing this far from t
    robust: str = "cauchy"  # refit loss on the normalised residuals: "none" or "cauchy"
    robust_scale: float = 1.5  # Cauchy scale, in robust standard deviations of those residuals
    refit_iterations: int = 3  # reweighted refits after RANSAC
    seed: int = 0  # sampling seed (results reproducible per pair)


def _dot(t, x) -> np.ndarray:
    """``t . x`` per row: t (G, 3), x (G, M, 3) -> (G, M) (a batched matmul: einsum is slow)."""
    return np.matmul(x, t[:, :, None])[..., 0]


def _rotate(r, x) -> np.ndarray:
    """Rotation matrices r (G, 3, 3) applied to bearings x (G, M, 3)."""
    return np.matmul(x, np.swapaxes(r, 1, 2))


def _residual(t, h, c, n) -> np.ndarray:
    """Sine of the larger angle of h and c to their epipolar planes.

    t (G, K, 3) hypotheses; h, c, n (G, M, 3) bearings and their cross products -> (G, K, M).
    """
    tn = np.abs(t @ np.swapaxes(n, 1, 2))
    th = t @ np.swapaxes(h, 1, 2)
    tc = t @ np.swapaxes(c, 1, 2)
    cos2 = np.maximum(th * th, tc * tc)
    return tn / np.sqrt(np.maximum(1.0 - cos2, 1e-12))


def _stacked(h, c, n) -> np.ndarray:
    """``n``, ``h`` and ``c`` (G, M, 3) as one (G, 3, 3M) operand of :func:`_within`."""
    return np.swapaxes(np.concatenate([n, h, c], axis=1), 1, 2)


_WITHIN_CHUNK_BYTES = 1 << 19  # pairs per block of _within: its products fit in the cache


def _within(t, nhc, thr) -> np.ndarray:
    """``_residual(t, h, c, n) < thr`` from one batched matmul and no square root:
    t (G, K, 3), nhc from :func:`_stacked` -> bool (G, K, M).

    Computed in blocks of pairs whose products stay in the cache, in place: the
    elementwise passes over (G, K, 3M) arrays in memory took ten times the matmul.
    """
    g, k, m3 = t.shape[0], t.shape[1], nhc.shape[-1]
    step = max(1, _WITHIN_CHUNK_BYTES // max(k * m3 * 8, 1))
    if step >= g:
        return _within_block(t, nhc, thr)
    out = np.empty((g, k, m3 // 3), bool)
    for s in range(0, g, step):
        out[s : s + step] = _within_block(t[s : s + step], nhc[s : s + step], thr)
    return out


def _within_block(t, nhc, thr) -> np.ndarray:
    """:func:`_within` of one block: ``tn^2 < thr^2 max(1 - max(th^2, tc^2), 1e-12)``."""
    d = t @ nhc
    m = d.shape[-1] // 3
    tn, th, tc = d[..., :m], d[..., m : 2 * m], d[..., 2 * m :]
    np.multiply(th, th, out=th)
    np.multiply(tc, tc, out=tc)
    sin2 = np.maximum(th, tc, out=th)
    np.subtract(1.0, sin2, out=sin2)
    np.maximum(sin2, 1e-12, out=sin2)
    sin2 *= thr * thr
    np.multiply(tn, tn, out=tn)
    return tn < sin2


def _refit(n, weights, planar: bool) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares ``t`` (G, 3) of the rows of ``n`` (G, M, 3) (weights (G, M), 0
    off the inliers) and the rows' singular values (G, 3 or 2), descending:
    eigen-decomposition of ``sum w n n^T``."""
    rows = n[..., :2] if planar else n
    normal = np.matmul(np.swapaxes(rows * weights[..., None], 1, 2), rows)
    val, vec = np.linalg.eigh(normal)  # ascending
    t = vec[..., :, 0]
    if planar:
        t = np.concatenate([t, np.zeros((len(t), 1))], axis=1)
    return t, np.sqrt(np.maximum(val[..., ::-1], 0.0))


def _variance(t, h, c, n, noise, settings) -> np.ndarray:
    """First-order variance (G, M) of the residual ``r = t . n``, ``n = h x c`` (G, M, 3),
    for unit ``t`` (G, 3) and unit bearings.

    A tangent perturbation ``dh`` of ``h`` changes the residual by ``dh . (c x t)`` and one
    of ``c`` by ``dc . (t x h)``, so with isotropic angular noise ``sigma_h``, ``sigma_c``
    (``noise``, (G, M) each, or None for 1) the variance is ``sigma_h^2 |P_h (c x t)|^2 +
    sigma_c^2 |P_c (t x h)|^2`` (``P_x`` the projection onto the tangent plane at ``x``),
    that is ``sigma_h^2 (1 - (c . t)^2 - r^2) + sigma_c^2 (1 - (h . t)^2 - r^2)``. It
    vanishes where both bearings point at the epipole ``+-t``; it is floored at the value
    of bearings ``epipole_floor_deg`` from it.
    """
    r2 = _dot(t, n) ** 2
    ct, ht = _dot(t, c), _dot(t, h)
    sh2, sc2 = (1.0, 1.0) if noise is None else (noise[0] ** 2, noise[1] ** 2)
    var = sh2 * (1.0 - ct * ct - r2) + sc2 * (1.0 - ht * ht - r2)
    floor = np.sin(np.deg2rad(settings.epipole_floor_deg)) ** 2 * (sh2 + sc2)
    return np.maximum(var, np.maximum(floor, 1e-300))


def _weights(t, h, c, n, inliers, noise, settings) -> np.ndarray:
    """Refit weights (G, M) of the inlier rows for the current ``t`` (G, 3): 1 / the
    residual's variance (``weighting="sampson"``), times a Cauchy factor of the normalised
    residual (``robust="cauchy"``, scale ``robust_scale`` times the residuals' robust sd
    from their median); scaled to mean 1 over each pair's inliers."""
    w = inliers.astype(float)
    if settings.weighting == "sampson" or settings.robust == "cauchy":
        t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
        var = _variance(t, h, c, n, noise, settings)
        if settings.weighting == "sampson":
            w = w / var
        if settings.robust == "cauchy":
            e2 = _dot(t, n) ** 2 / var
            n_in = inliers.sum(axis=1)
            ranked = np.sort(np.where(inliers, e2, np.inf), axis=1)
            med = ranked[np.arange(len(e2)), np.maximum(n_in - 1, 0) // 2]
            med = np.where(n_in > 0, med, 1.0)
            scale2 = settings.robust_scale**2 * np.maximum(med, 1e-300) / 0.455  # chi2(1) median
            w = w / (1.0 + e2 / scale2[:, None])
    total = w.sum(axis=1, keepdims=True)
    return w * (np.maximum(inliers.sum(axis=1, keepdims=True), 1) / np.maximum(total, 1e-300))


def _depth_sign(t, h, c, inliers) -> tuple[np.ndarray, np.ndarray]:
    """+1 or -1 per pair for ``t`` (G, 3) and the fraction of inliers in front of both views."""
    lam_h, lam_c = depths(h, c, t)  # lam_c c - lam_h h = t, least squares per match
    pos = np.count_nonzero(inliers & (lam_c > 0) & (lam_h > 0), axis=1)
    neg = np.count_nonzero(inliers & (lam_c < 0) & (lam_h < 0), axis=1)
    total = np.maximum(pos + neg, 1)
    return np.where(pos >= neg, 1.0, -1.0), np.maximum(pos, neg) / total


def _fit(h, c, valid, thr, settings, prior, rng, noise=None):
    """RANSAC over match pairs and reweighted least-squares refit: ``t`` (G, 3), inliers,
    singular values.

    ``thr`` is the sine of the inlier angle; ``noise`` the bearings' angular noise (see
    :func:`_variance`).
    """
    g = len(h)
    m = valid.sum(axis=1)
    n = np.cross(h, c)
    pick = np.floor(_uniforms(rng, g, settings) * np.maximum(m, 1)[:, None, None]).astype(np.intp)
    rows = np.arange(g)[:, None]
    if settings.planar:
        hyp, norm = unit_rows(np.cross(n[rows, pick[..., 0]], [0.0, 0.0, 1.0]))
    else:
        hyp, norm = two_point_translations(n[rows, pick[..., 0]], n[rows, pick[..., 1]])
    if prior is not None:
        p_hyp, p_norm = unit_rows(np.asarray(prior, float)[:, None, :])
        hyp, norm = np.concatenate([hyp, p_hyp], axis=1), np.concatenate([norm, p_norm], axis=1)
    good = norm > 1e-12
    nhc = _stacked(h, c, n)
    fits = _within(hyp, nhc, thr)
    fits &= valid[:, None, :]
    counts = np.count_nonzero(fits, axis=-1)
    counts = np.where(good, counts, -1)
    t = hyp[np.arange(g), counts.argmax(axis=1)]
    return _refit_from(t, h, c, n, valid, thr, settings, noise, nhc)


def _refit_from(t, h, c, n, valid, thr, settings, noise, nhc=None):
    """:func:`_fit`'s reweighted refits from a direction ``t`` (G, 3): ``t``, inliers,
    singular values."""
    nhc = _stacked(h, c, n) if nhc is None else nhc
    inliers = _within(t[:, None], nhc, thr)[:, 0] & valid
    s = np.zeros((len(h), 3))
    for _ in range(settings.refit_iterations):
        t, s = _refit(n, _weights(t, h, c, n, inliers, noise, settings), settings.planar)
        inliers = _within(t[:, None], nhc, thr)[:, 0] & valid
    return t, inliers, s


def _uniforms(rng, g: int, settings) -> np.ndarray:
    """The uniform draws of one :func:`_fit` of ``g`` pairs: shape (G, hypotheses, 2)."""
    return rng.random((g, settings.hypotheses, 2))


def _refines(refine, settings) -> bool:
    """Whether :func:`translation_directions` corrects the yaw (one more :func:`_fit`)."""
    return refine is not None and settings.refine_yaw_deg > 0 and bool(np.any(refine))


def _best_yaw(h, c, weights, settings) -> np.ndarray:
    """Yaw correction (rad, G) of ``c`` minimising the epipolar least-squares residual.

    The residual is the smallest eigenvalue of ``sum w n n^T`` over the inliers (``weights``
    (G, M), 0 elsewhere), ``n = h x R(yaw) c``: a 0.5 deg grid over +-``refine_yaw_deg``, a
    0.1 deg grid around its best, and a parabola through the best three of that (refined
    after by :func:`_best_rotation` where ``refine_yaw_gn``: a coarser grid left it 0.14 deg
    off on office_grid instead of 0.12).
    """
    cols = np.arange(len(h))
    # R(yaw) c = cos(yaw) c_xy + sin(yaw) q_xy + c_z z (q: c turned by 90 deg), so the rows
    # n = h x R c = cos a + sin b + e are linear in (cos, sin) and their weighted normal
    # matrix a sum of six precomputed ones: no cross product per yaw.
    flat = c * [1.0, 1.0, 0.0]
    q = rotate_bearings_yaw(c, np.full((len(c), 1), np.pi / 2)) * [1.0, 1.0, 0.0]
    parts = [np.cross(h, flat), np.cross(h, q), np.cross(h, c - flat)]
    if settings.planar:
        parts = [p[..., :2] for p in parts]
    wp = [p * weights[..., None] for p in parts]

    def gram(i, j):
        m = np.matmul(np.swapaxes(wp[i], 1, 2), parts[j])
        return m if i == j else m + np.swapaxes(m, 1, 2)

    aa, bb, ee, ab, ae, be = (
        gram(i, j) for i, j in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
    )

    def residual(yaws):  # (J, G) -> (J, G)
        co, si = np.cos(yaws)[..., None, None], np.sin(yaws)[..., None, None]
        normal = co * co * aa + si * si * bb + ee + co * si * ab + co * ae + si * be
        return np.linalg.eigvalsh(normal)[..., 0]

    lim = np.deg2rad(settings.refine_yaw_deg)
    coarse = np.arange(-lim, lim + 1e-12, np.deg2rad(0.5))
    cost = residual(np.repeat(coarse[:, None], len(h), axis=1))
    centre = coarse[cost.argmin(axis=0)]
    step = np.deg2rad(0.1)
    fine = centre[None, :] + np.arange(-5, 6)[:, None] * step  # (11, G)
    cost = residual(fine)
    k = np.clip(cost.argmin(axis=0), 1, len(fine) - 2)
    y0, y1, y2 = cost[k - 1, cols], cost[k, cols], cost[k + 1, cols]
    denom = y0 - 2 * y1 + y2
    frac = np.where(denom > 0, 0.5 * (y0 - y2) / np.where(denom > 0, denom, 1.0), 0.0)
    return fine[k, cols] + np.clip(frac, -1.0, 1.0) * step


def _rotation_matrices(omega) -> np.ndarray:
    """Rotation vectors (G, 3) in rad -> matrices (G, 3, 3).

    Through the unit quaternion, with the operations of scipy's
    ``Rotation.from_rotvec(omega).as_matrix()`` in its order (the same bits, checked on 2e5
    random vectors from 1e-7 to 3 rad): importing scipy's Rotation cost each worker process
    0.4 s of CPU, half of the method's own time on office_grid.
    """
    omega = np.asarray(omega, float).reshape(-1, 3)
    angle = np.sqrt(omega[:, :1] ** 2 + omega[:, 1:2] ** 2 + omega[:, 2:] ** 2)
    small = angle <= 1e-3  # the sine's Taylor series there
    a2 = angle**2
    scale = np.where(
        small, 0.5 - a2 / 48 + a2**2 / 3840, np.sin(angle / 2) / np.where(small, 1.0, angle)
    )
    x, y, z = (omega * scale).T
    w = np.cos(angle[:, 0] / 2)
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    m = [
        x2 - y2 - z2 + w2,
        2 * (xy - zw),
        2 * (xz + yw),
        2 * (xy + zw),
        -x2 + y2 - z2 + w2,
        2 * (yz - xw),
        2 * (xz - yw),
        2 * (yz + xw),
        -x2 - y2 + z2 + w2,
    ]
    return np.stack(m, axis=-1).reshape(-1, 3, 3)


def _best_rotation(h, c, inliers, t, settings, noise=None, axes=None) -> np.ndarray:
    """Rotation correction (rotation vectors, rad, (G, 3)) of ``c`` minimising the epipolar
    least-squares residual ``sum w (t . (h x R c))^2`` of the inliers over the rotation and
    ``t`` together (``t`` (G, 3) the first fit's; ``w`` the refit's weights, recomputed each
    step): Gauss-Newton on the five unknowns with the analytic Jacobian (``d r / d omega =
    (h . v) t - (t . v) h`` for ``v = R c``), the correction capped at
    ``refine_rotation_deg``. ``axes`` (G, 3) of 0 / 1: which rotation-vector components a
    pair may change (None: all).
    """
    g = len(h)
    axes = np.ones((g, 3)) if axes is None else axes
    cap = np.deg2rad(settings.refine_rotation_deg)
    omega = np.zeros((g, 3))
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
    for _ in range(settings.refine_iterations):
        v = _rotate(_rotation_matrices(omega), c)
        n = np.cross(h, v)
        r = _dot(t, n)
        w = np.sqrt(_weights(t, h, v, n, inliers, noise, settings))
        # tangent basis of t: two unit vectors orthogonal to it
        a = np.where(np.abs(t[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        b1 = np.cross(t, a)
        b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
        b2 = np.cross(t, b1)
        hv = np.einsum("gmi,gmi->gm", h, v)
        tv = _dot(t, v)
        j_omega = (hv[..., None] * t[:, None, :] - tv[..., None] * h) * axes[:, None, :]
        j_t = np.stack([_dot(b1, n), _dot(b2, n)], -1)
        jac = np.concatenate([j_omega, j_t], axis=-1) * w[..., None]  # (G, M, 5)
        normal = np.swapaxes(jac, 1, 2) @ jac + 1e-12 * np.eye(5)
        rhs = np.matmul(np.swapaxes(jac, 1, 2), (r * w)[..., None])[..., 0]
        step = -np.linalg.solve(normal, rhs[..., None])[..., 0]
        omega = omega + step[:, :3]  # left perturbation ~ added rotation vector (small)
        norm = np.linalg.norm(omega, axis=1, keepdims=True)
        omega = omega * np.minimum(1.0, cap / np.maximum(norm, 1e-300))
        t = t + step[:, 3:4] * b1 + step[:, 4:5] * b2
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
    return omega


def translation_directions(
    h, c, valid, settings=EpipolarSettings(), prior=None, rng=None, refine=None, noise=None
):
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
    refine : ndarray of bool, shape (G,), optional
        Pairs whose rotation is a yaw from a compass: a yaw correction within
        ``settings.refine_yaw_deg`` is estimated from the matches first.
    noise : pair of ndarrays of shape (G, M), optional
        Angular noise (rad, any common scale) of each home and current bearing, for the
        refit's weights (:func:`_variance`); None: equal.

    Returns
    -------
    t : ndarray of shape (G, 3)
        Unit direction from the current place to home (home camera frame); NaN if none.
    n_inliers : ndarray of int, shape (G,)
    sigma_rad : ndarray of shape (G,)
        Estimated angular standard error of ``t`` (inf where degenerate).
    answered : ndarray of bool, shape (G,)
    yaw_rad : ndarray of shape (G,)
        The yaw correction applied to ``c`` (0 where not refined).
    """
    rng = np.random.default_rng(settings.seed) if rng is None else rng
    g = len(h)
    m = valid.sum(axis=1)
    thr = np.sin(np.deg2rad(settings.threshold_deg))
    yaw = np.zeros(g)
    if _refines(refine, settings):
        # A compass rotation a degree or two off makes no match fit: find the yaw correction
        # that best explains the (loosely fitting) matches first, then fit as usual.
        t_loose, loose, _ = _fit(h, c, valid, 3.0 * thr, settings, prior, rng, noise)
        w_loose = _weights(t_loose, h, c, np.cross(h, c), loose, noise, settings)
        yaw = np.where(refine, _best_yaw(h, c, w_loose, settings), 0.0)
        c = rotate_bearings_yaw(c, yaw[:, None])
    yaw_gn = settings.refine_yaw_gn and _refines(refine, settings)
    if refine is not None and settings.refine_rotation_deg > 0 and (yaw_gn or not np.all(refine)):
        # An essential model's rotation is a fraction of a degree off: correct it on the
        # inliers of a first fit (all three axes), then fit again; a searched yaw likewise
        # (its axis only), whose first fit starts from the loose fit's direction. Else the
        # first fit draws from its own stream, so the batch's stream makes only the draws
        # epipolar_batches counted.
        if yaw_gn and np.all(refine):
            t0, first, _ = _refit_from(t_loose, h, c, np.cross(h, c), valid, thr, settings, noise)
        else:
            first_rng = np.random.default_rng(settings.seed)
            t0, first, _ = _fit(h, c, valid, thr, settings, prior, first_rng, noise)
        axes = np.ones((g, 3))
        axes[refine] = [0.0, 0.0, 1.0] if yaw_gn else 0.0
        omega = _best_rotation(h, c, first, t0, settings, noise, axes)
        c = _rotate(_rotation_matrices(omega), c)
        yaw = yaw + np.where(refine, omega[:, 2], 0.0)
    t, inliers, s = _fit(h, c, valid, thr, settings, prior, rng, noise)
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
    return t, n_in, sigma, answered, yaw


def translation_direction(h, c, settings=EpipolarSettings(), prior=None, rng=None):
    """:func:`translation_directions` of one pair: bearings (M, 3) each; scalars back."""
    h, c = np.asarray(h, float)[None], np.asarray(c, float)[None]
    prior = None if prior is None else np.asarray(prior, float)[None]
    t, n_in, sigma, ok, _ = translation_directions(
        h, c, np.ones(h.shape[:2], bool), settings, prior, rng
    )
    return t[0], int(n_in[0]), float(sigma[0]), bool(ok[0])


@dataclass
class EpipolarBatch:
    """One batch of pairs for :func:`translation_directions`, with the random state it starts
    from, so that batches solved anywhere (a pool worker) give the serial answer exactly."""

    pairs: np.ndarray  # (G,) indices into the PairSet
    h: np.ndarray  # (G, M, 3) home bearings, home camera frame (padded)
    c: np.ndarray  # (G, M, 3) current bearings rotated into the home camera frame
    valid: np.ndarray  # (G, M) bool: rows that are matches
    prior: np.ndarray | None  # (G, 3) the alignment model's translation, or None
    refine: np.ndarray  # (G,) bool: yaw-only rotation, corrected first
    rng_state: dict  # the PCG64 state at this batch's first draw
    noise: tuple | None = None  # ((G, M), (G, M)) angular noise of h and c (rad), or None


def _bearing_noise(pairs: PairSet, settings) -> tuple:
    """Angular noise (rad) of every match's home and current bearing, (M,) each: the
    keypoint's SIFT diameter (at least ``noise_floor_px``) times the image's radians per
    pixel (``2 pi / width``); (None, None), equal noise, where ``scale_noise`` is off or the
    features carry no keypoint sizes."""
    used = [f for f in pairs.features if f is not None]
    if (
        not settings.scale_noise
        or len(pairs.match_pair) == 0
        or not all(hasattr(f, "size") and hasattr(f, "width") for f in used)
    ):
        return None, None  # (features without keypoint sizes: equal noise)
    rad_per_px = np.array(
        [2 * np.pi / f.width if f is not None else np.nan for f in pairs.features]
    )
    out = []
    for capture, keypoint in (
        (pairs.home[pairs.match_pair], pairs.match_home),
        (pairs.current[pairs.match_pair], pairs.match_current),
    ):
        size = gather(pairs.features, capture, keypoint, "size").astype(float)
        out.append(np.maximum(size, settings.noise_floor_px) * rad_per_px[capture])
    return tuple(out)


def epipolar_batches(
    pairs: PairSet, settings: EpipolarSettings = EpipolarSettings(), batch: int = 64
) -> list[EpipolarBatch]:
    """The aligned pairs with enough matches, in batches of similar match counts.

    Every batch carries the state of one random stream (seeded by the number of pairs) at
    the point where the serial loop would reach it.
    """
    p = len(pairs)
    home_b, cur_cam = pairs.matched_bearings(aligned=False)
    # Current bearings into the home frame: the full rotation where there is one, else yaw.
    cur_b = rotate_bearings_yaw(cur_cam, pairs.delta_rad[pairs.match_pair])
    full_rotation = np.zeros(p, bool)
    if pairs.home_from_current is not None:
        full_rotation = np.isfinite(pairs.home_from_current).all(axis=(1, 2))
        r = pairs.home_from_current[pairs.match_pair]
        full = full_rotation[pairs.match_pair]
        cur_b[full] = np.einsum("mij,mj->mi", r[full], cur_cam[full])
    noise_h, noise_c = _bearing_noise(pairs, settings)
    counts = np.bincount(pairs.match_pair, minlength=p)
    todo = np.flatnonzero(pairs.is_aligned & (counts >= settings.min_inliers))
    todo = todo[np.argsort(counts[todo], kind="stable")]
    order = np.argsort(pairs.match_pair, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    rng = np.random.default_rng((settings.seed, p))
    out = []
    for b0 in range(0, len(todo), batch):
        ks = todo[b0 : b0 + batch]
        m_max = int(counts[ks].max())
        col = np.arange(m_max)
        valid = col[None, :] < counts[ks][:, None]
        idx = order[np.minimum(starts[ks][:, None] + col[None, :], len(order) - 1)]
        refine = ~full_rotation[ks]
        out.append(
            EpipolarBatch(
                ks,
                np.where(valid[..., None], home_b[idx], 0.0),
                np.where(valid[..., None], cur_b[idx], 0.0),
                valid,
                None if pairs.translation_home is None else pairs.translation_home[ks],
                refine,
                rng.bit_generator.state,
                None
                if noise_h is None
                else (np.where(valid, noise_h[idx], 1.0), np.where(valid, noise_c[idx], 1.0)),
            )
        )
        for _ in range(1 + _refines(refine, settings)):  # the draws this batch will make
            _uniforms(rng, len(ks), settings)
    return out


def solve_epipolar_batches(batches, settings: EpipolarSettings = EpipolarSettings()) -> list:
    """:func:`translation_directions` of each batch, from the batch's own random state."""
    out = []
    for b in batches:
        rng = np.random.Generator(np.random.PCG64())
        rng.bit_generator.state = b.rng_state
        out.append(
            translation_directions(b.h, b.c, b.valid, settings, b.prior, rng, b.refine, b.noise)
        )
    return out


def homing_epipolar(
    pairs: PairSet, settings: EpipolarSettings = EpipolarSettings(), executor=None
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
    executor : ``concurrent.futures``-style executor, optional
        Solves the batches there (one job each); the answer is the same as here.

    Returns
    -------
    HomingResult
        Unit vectors in the home camera frame; ``n_used`` the inliers; ``confidence``
        ``1 / (1 + sigma_deg)`` from the estimated angular standard error;
        ``extra["sigma_deg"]`` that error.
    """
    p = len(pairs)
    batches = epipolar_batches(pairs, settings)
    with progress_bar(p, "epipolar", unit="pair") as bar:
        if executor is None:
            solved = []
            for b in batches:
                solved += solve_epipolar_batches([b], settings)
                bar.update(len(b.pairs))
        else:
            # The largest batches (the last: sorted by match count) are submitted first, so
            # that no worker is left with a long one at the end while the others idle.
            jobs = {
                k: executor.submit(solve_epipolar_batches, [batches[k]], settings)
                for k in reversed(range(len(batches)))
            }
            done = {}
            for k, job in jobs.items():  # in the order submitted (any executor's futures)
                done[k] = job.result()[0]
                bar.update(len(batches[k].pairs))
            solved = [done[k] for k in range(len(batches))]
    vec = np.full((p, 3), np.nan)
    used = np.zeros(p)
    sigma = np.full(p, np.inf)
    answered = np.zeros(p, bool)
    yaw = np.zeros(p)
    for b, (t, n_in, sig, ok, dy) in zip(batches, solved, strict=True):
        ks = b.pairs
        vec[ks], used[ks], sigma[ks], answered[ks], yaw[ks] = t, n_in, sig, ok, dy
    sigma_deg = np.rad2deg(sigma)
    return HomingResult.from_home_frame(
        np.nan_to_num(vec),
        used,
        confidence=1.0 / (1.0 + sigma_deg),
        answered=answered,
        extra={"sigma_deg": sigma_deg, "yaw_correction_rad": yaw},
    )
