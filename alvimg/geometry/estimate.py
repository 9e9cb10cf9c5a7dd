"""The rotation between two views from matched bearings: pure rotation or essential model."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from alvimg.geometry.essential import decompose_essential, epipolar_inliers, essential_from_rows
from alvimg.geometry.model_select import choose_model, essential_from_rotation
from alvimg.geometry.ransac import Matches, hypotheses_needed, ransac
from alvimg.geometry.rotation import kabsch_from_rows, rotation_inliers, yaw_from_rotation
from alvimg.geometry.settings import AlignSettings


@dataclass
class RotationEstimate:
    """The rotation taking bearings of view ``a`` to view ``b`` (``b ~ R a``).

    Attributes
    ----------
    b_from_a : ndarray of shape (3, 3)
    yaw_rad : float
        Yaw part of ``b_from_a`` as a heading difference: ``heading_a - heading_b``.
    model : "rotation", "essential", "guided"
        (:func:`alvimg.geometry.translation.estimate_guided`) or "failed"
    n_matches, n_inliers : int
    inliers : ndarray of bool, shape (M,)
    translation : ndarray of shape (3,)
        Unit direction of view a's centre seen from view b (b's frame); zeros for rotation.
    gric_margin : float
        Where both models were fitted, ``(GRIC_rotation - GRIC_essential) / n`` over the
        matches compared (:mod:`alvimg.geometry.model_select`): > 0 chose the essential
        model; NaN where only one model was in question.
    """

    b_from_a: np.ndarray
    yaw_rad: float
    model: str
    n_matches: int
    n_inliers: int
    inliers: np.ndarray
    translation: np.ndarray
    gric_margin: float = float("nan")

    @property
    def ok(self) -> bool:
        return self.model != "failed"

    @classmethod
    def failed(cls, n_matches: int) -> RotationEstimate:
        """No estimate for ``n_matches`` matches (identity rotation, no inliers)."""
        return cls(np.eye(3), 0.0, "failed", n_matches, 0, np.zeros(n_matches, bool), np.zeros(3))


def prepared_matches(bearings_a, bearings_b, settings: AlignSettings, rng, sample_size: int):
    """``(a, b, rng, sub)`` for a RANSAC over matched bearings, or None with fewer than
    ``min_inliers`` (or ``sample_size``) matches: the bearings as float arrays, the
    generator (default: seeded from ``settings.seed``) and the random subset of at most
    ``score_subset`` matches that ranks hypotheses (the winner is refined on every match)."""
    a = np.asarray(bearings_a, dtype=float)
    b = np.asarray(bearings_b, dtype=float)
    m = len(a)
    if m < max(settings.min_inliers, sample_size):
        return None
    rng = np.random.default_rng(settings.seed) if rng is None else rng
    sub = rng.permutation(m)[: settings.score_subset] if m > settings.score_subset else slice(None)
    return a, b, rng, sub


def rotation_hypotheses(settings: AlignSettings, confidence: float = 0.999) -> int:
    """Rotation hypotheses drawn from the essential inliers (the pool), in one batch.

    The rotation model wins (lower GRIC) only where about ``rotation_preference`` of the
    essential inliers fit it, so then nearly that fraction of the pool fits it; a 3-point
    sample is all rotation inliers with probability ``w^3``, taken with 0.1 less than that
    fraction for rotation inliers outside the pool (0.7^3 = 0.34 at the default 0.8), and
    ``k`` samples all miss with probability ``(1 - w^3)^k < 1 - confidence``: 17 hypotheses
    at the defaults (there were 50, three times the cost, for a miss rate below 1e-9
    instead of 1e-3).
    """
    w = min(max(settings.rotation_preference - 0.1, 0.05), 0.99)
    return int(np.ceil(hypotheses_needed(w, 3, confidence)))


def estimate_rotation(
    bearings_a, bearings_b, settings: AlignSettings = AlignSettings(), rng=None
) -> RotationEstimate:
    """The rotation between two views from matched bearing pairs, robust to outliers.

    Parameters
    ----------
    bearings_a, bearings_b : ndarray of shape (M, 3)
        Unit bearings of the same M landmarks in view a's and view b's camera frames.
    settings : RANSAC thresholds and iterations.
    rng : numpy Generator (default: seeded from ``settings.seed``).

    Returns
    -------
    RotationEstimate
        ``model == "failed"`` (identity rotation) when fewer than ``settings.min_inliers``
        matches fit either model.
    """
    prepared = prepared_matches(bearings_a, bearings_b, settings, rng, 8)
    if prepared is None:
        return RotationEstimate.failed(len(bearings_a))
    a, b, rng, sub = prepared
    m = len(a)
    thr_rot = np.deg2rad(settings.rotation_threshold_deg)
    thr_epi = np.deg2rad(settings.epipolar_threshold_deg)
    matches = Matches(a, b)
    data = (matches, matches[sub])
    # Rotation + translation from the 8-point essential matrix, then a pure rotation from
    # 3-point Kabsch (2 would do; 3 is better conditioned). Matches that fit a pure rotation
    # also fit every essential matrix [t]x R, so rotation hypotheses are drawn from the
    # essential inliers; and the rotation model only wins when it explains most of them,
    # when a few hypotheses find it almost surely (:func:`rotation_hypotheses`). Which model
    # the matches support is Torr's GRIC's choice (:mod:`alvimg.geometry.model_select`), not
    # the inlier counts': distant landmarks fit a rotation within its threshold on a forward
    # walk, and only the residuals at the noise level show the parallax.
    iterations = settings.ransac_iterations
    e, epi_inliers = ransac(
        essential_from_rows, epipolar_inliers, 8, thr_epi, data, iterations, rng
    )
    pool = np.flatnonzero(epi_inliers) if epi_inliers.sum() >= 8 else None
    r, rot_inliers = ransac(
        kabsch_from_rows,
        rotation_inliers,
        3,
        thr_rot,
        data,
        iterations,
        rng,
        pool=pool,
        max_hypotheses=rotation_hypotheses(settings) if pool is not None else None,
    )
    if rot_inliers.sum() >= 8:
        e_r, epi_r = essential_from_rotation(r, matches, rot_inliers, thr_epi)
        if epi_r.sum() > epi_inliers.sum():
            e, epi_inliers = e_r, epi_r
    n_rot, n_epi = int(rot_inliers.sum()), int(epi_inliers.sum())
    rotation_ok = n_rot >= max(settings.min_inliers, settings.rotation_min_inliers)
    essential_ok = n_epi >= settings.min_inliers
    margin = float("nan")
    if rotation_ok and essential_ok:
        choice = choose_model(
            a,
            b,
            r,
            e,
            rot_inliers | epi_inliers,
            epi_inliers,
            np.deg2rad(settings.gric_min_sigma_deg),
        )
        margin = choice.margin
        rotation_ok = choice.model == "rotation"
    if rotation_ok:
        return RotationEstimate(
            r, float(yaw_from_rotation(r)), "rotation", m, n_rot, rot_inliers, np.zeros(3), margin
        )
    if essential_ok:
        r_e, t = decompose_essential(e, a[epi_inliers], b[epi_inliers])
        return RotationEstimate(
            r_e, float(yaw_from_rotation(r_e)), "essential", m, n_epi, epi_inliers, t, margin
        )
    return RotationEstimate.failed(m)
