"""The compass-guided rotation estimate: a yaw search, each yaw scored by a two-point
translation RANSAC (:func:`alvimg.geometry.two_point.two_point_translations`)."""

from __future__ import annotations

import numpy as np

from alvimg.conventions import world_from_cam_yaw, wrap_pi
from alvimg.geometry.cheirality import front_facing_sign
from alvimg.geometry.estimate import RotationEstimate, prepared_matches
from alvimg.geometry.ransac import hypotheses_needed, samples
from alvimg.geometry.rotation import yaw_from_rotation
from alvimg.geometry.settings import AlignSettings
from alvimg.geometry.two_point import two_point_translations


def estimate_guided(
    bearings_a,
    bearings_b,
    b_from_a_prior,
    settings: AlignSettings = AlignSettings(),
    rng=None,
    near_yaw_rad: float | None = None,
) -> RotationEstimate:
    """The rotation between two level views, given an approximate yaw (a compass).

    With the rotation known, only the direction of the translation is unknown (2 DoF): two
    matches make a hypothesis, so far fewer inliers suffice than for an unguided essential
    matrix, whose 8-point samples are also degenerate when the matched points lie on one
    plane (a wall: the usual case across a sparse room). The compass's error is absorbed by
    a search over the yaw within ``compass_tolerance_deg`` of the prior (coarse steps at
    ``guided_threshold_deg``, then fine steps at ``epipolar_threshold_deg``), each yaw
    scored by a two-point translation RANSAC; the yaw with the most inliers is the
    features' own estimate.

    Parameters
    ----------
    bearings_a, bearings_b : ndarray of shape (M, 3)
        Unit bearings of the matches in view a's and view b's camera frames.
    b_from_a_prior : ndarray of shape (3, 3)
        The prior rotation (``b ~ R a``), e.g. ``world_from_cam_yaw(heading_a - heading_b)``
        from a compass (level views, as a robot's or a tripod's are). The yaw is searched;
        the rest of the prior, its tilt ``T`` in ``R = world_from_cam_yaw(yaw) T``, is kept:
        a rotation chained through the pair graph carries the tilt of a hand-held camera
        (5-7 deg between garden walk frames), which no yaw alone fits.
    near_yaw_rad : float, optional
        A yaw already estimated (within the compass tolerance of the prior): the coarse
        stage is skipped and the fine one searches within half of ``guided_threshold_deg``
        of it. A re-verification of a weak estimate uses it, as only a guided yaw that
        agrees with the estimate's can replace it (measured on night x grid and the
        wide-baseline office: alv_matched as good as with the whole search or better, at a
        third of its CPU).

    Returns
    -------
    RotationEstimate
        ``model == "guided"`` (the yaw found with the prior's tilt, the translation and the
        inliers), or
        ``"failed"`` with fewer than ``min_inliers`` inliers.
    """
    prepared = prepared_matches(bearings_a, bearings_b, settings, rng, 2)
    if prepared is None:
        return RotationEstimate.failed(len(bearings_a))
    a, b, rng, sub = prepared
    m = len(a)
    prior = float(yaw_from_rotation(b_from_a_prior))
    tilt = world_from_cam_yaw(prior).T @ np.asarray(b_from_a_prior, dtype=float)
    level = np.allclose(tilt, np.eye(3), rtol=0, atol=1e-12)  # a compass: bit for bit as yaw
    if not level:
        a = a @ tilt.T
    tol = np.deg2rad(settings.compass_tolerance_deg)
    coarse = np.deg2rad(settings.guided_threshold_deg)
    # Every yaw of a stage is scored at once, on the same two-point samples.
    if near_yaw_rad is None:
        yaws = prior + np.arange(-tol, tol + 1e-9, coarse)
        counts = guided_fits(yaws, a, b, sub, coarse, settings.ransac_iterations, rng)[0]
        best = yaws[int(np.argmax(counts))]
    else:
        best = prior + float(wrap_pi(near_yaw_rad - prior))
    fine = np.deg2rad(settings.epipolar_threshold_deg)
    span = coarse if near_yaw_rad is None else coarse / 2
    yaws = best + np.arange(-span, span + 1e-9, fine / 2)
    counts, ts, inls = guided_fits(yaws, a, b, sub, fine, settings.ransac_iterations, rng)
    k = int(np.argmax(counts))
    n_in = int(counts[k])
    # A best yaw at the edge of the search is a fit of the search range, not of the views.
    if n_in < settings.min_inliers or abs(wrap_pi(yaws[k] - prior)) > tol - coarse:
        return RotationEstimate.failed(m)
    yaw = float(wrap_pi(yaws[k]))
    if level:
        return RotationEstimate(world_from_cam_yaw(yaw), yaw, "guided", m, n_in, inls[k], ts[k])
    b_from_a = world_from_cam_yaw(yaw) @ tilt
    return RotationEstimate(
        b_from_a, float(yaw_from_rotation(b_from_a)), "guided", m, n_in, inls[k], ts[k]
    )


def guided_fits(yaws, a, b, sub, threshold, iterations, rng):
    """Two-point translation RANSAC at each of Y yaws at once, on shared samples.

    Parameters
    ----------
    yaws : ndarray (Y,), radians (``heading_a - heading_b`` candidates)
    a, b : ndarray (M, 3), matched bearings in views a and b
    sub : index of the matches that rank hypotheses
    threshold : inlier angle (rad) of a bearing to its epipolar plane
    iterations : the most samples drawn (at least a third of it are)

    Returns
    -------
    counts : ndarray (Y,) of int
        Each yaw's winner is refit on its inliers (least squares, up to three times) and
        only the inliers in front of both views count
        (:func:`alvimg.geometry.cheirality.front_facing_sign`).
    ts : ndarray (Y, 3), unit translations; inliers : ndarray (Y, M) of bool
    """
    a_rot = a @ np.swapaxes(world_from_cam_yaw(yaws), -1, -2)  # (Y, M, 3)
    n = np.cross(a_rot, b[None])  # each match's epipolar constraint: t . n = 0
    # Transposed (Y, 3, M) for batched matrix products with hypotheses (Y, K, 3).
    n_t, a_t = np.swapaxes(n, -1, -2), np.swapaxes(a_rot, -1, -2)
    n_sub_t, a_sub_t = n_t[..., sub], a_t[..., sub]
    sin2 = np.sin(threshold) ** 2

    def inliers_of(t, nn_t, aa_t):  # t (Y, K, 3) against matches (Y, 3, S) -> (Y, K, S)
        # |t . n| < sin(thr) |t x a| with |t x a|^2 = 1 - (t . a)^2 for unit t and a.
        alg, along = t @ nn_t, t @ aa_t
        return alg * alg < sin2 * (1.0 - along * along)

    m, s = len(a), n_sub_t.shape[-1]
    best_t = np.zeros((len(yaws), 3))
    best_count = np.full(len(yaws), -1)
    # Shared samples: at least a third of the cap, as each yaw of its own would draw.
    drawn, needed, cap = 0, iterations, iterations
    floor = cap // 3
    while drawn < min(max(needed, floor), cap):
        sample = samples(rng, m, 50, 2)
        drawn += 50
        t, norm = two_point_translations(n[:, sample[:, 0]], n[:, sample[:, 1]])  # (Y, K, 3)
        counts = inliers_of(t, n_sub_t, a_sub_t).sum(axis=-1)  # (Y, K)
        # Two matches on one epipolar plane (or one without parallax) fix no direction; a
        # zero t would count every match as an inlier.
        counts[norm < 1e-9] = -1
        k = counts.argmax(axis=1)
        top = counts[np.arange(len(yaws)), k]
        better = top > best_count
        best_t[better] = t[better, k[better]]
        best_count = np.where(better, top, best_count)
        needed = hypotheses_needed(max(int(best_count.max()) / max(s, 1), 1e-9), 2)
    inl = inliers_of(best_t[:, None], n_t, a_t)[:, 0]  # (Y, M)
    t = best_t
    for _ in range(3):
        normal = np.einsum("ym,ymi,ymj->yij", inl.astype(float), n, n)
        t_new = np.linalg.eigh(normal)[1][..., :, 0]
        t_new *= np.where(np.sum(t_new * t, axis=-1) < 0, -1.0, 1.0)[:, None]
        usable = inl.sum(axis=1) >= 2
        t = np.where(usable[:, None], t_new, t)
        refit_inl = inliers_of(t[:, None], n_t, a_t)[:, 0]
        if np.array_equal(refit_inl, inl):
            break
        inl = refit_inl
    counts = np.zeros(len(yaws), np.intp)
    ts = np.zeros((len(yaws), 3))
    keep = np.zeros_like(inl)
    for y in range(len(yaws)):
        # The epipolar constraint holds for t and -t: keep the sign that puts the inliers
        # in front of both views, and only those (a wrong yaw rarely satisfies both).
        ts[y], front = front_facing_sign(a_rot[y], b, t[y])
        keep[y] = inl[y] & front
        counts[y] = keep[y].sum()
    return counts, ts, keep
