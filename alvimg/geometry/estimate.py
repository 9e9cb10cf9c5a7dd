"""The rotation between two views from matched bearings: pure rotation or essential model."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from alvimg.geometry.essential import decompose_essential, epipolar_inliers, essential_from_rows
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
    """

    b_from_a: np.ndarray
    yaw_rad: float
    model: str
    n_matches: int
    n_inliers: int
    inliers: np.ndarray
    translation: np.ndarray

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

    The rotation model wins only with ``rotation_preference`` x the essential inliers, so
    then nearly that fraction of the pool fits it; a 3-point sample is all rotation inliers
    with probability ``w^3``, taken with 0.1 less than that fraction for rotation inliers
    outside the pool (0.7^3 = 0.34 at the default 0.8), and ``k`` samples all miss with
    probability ``(1 - w^3)^k < 1 - confidence``: 17 hypotheses at the defaults (there were
    50, three times the cost, for a miss rate below 1e-9 instead of 1e-3).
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
    # when a few hypotheses find it almost surely (:func:`rotation_hypotheses`).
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
    n_rot, n_epi = int(rot_inliers.sum()), int(epi_inliers.sum())

    if (
        n_rot >= max(settings.min_inliers, settings.rotation_min_inliers)
        and n_rot >= settings.rotation_preference * n_epi
    ):
        return RotationEstimate(
            r, float(yaw_from_rotation(r)), "rotation", m, n_rot, rot_inliers, np.zeros(3)
        )
    if n_epi >= settings.min_inliers:
        r_e, t = decompose_essential(e, a[epi_inliers], b[epi_inliers])
        return RotationEstimate(
            r_e, float(yaw_from_rotation(r_e)), "essential", m, n_epi, epi_inliers, t
        )
    return RotationEstimate.failed(m)
