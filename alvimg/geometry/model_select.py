"""Rotation-only or essential model: Torr's GRIC on the matches that fit either.

Counting inliers cannot tell the two apart where the landmarks are distant: over a 1-3 m step,
a facade 20 m away moves by a few degrees at most, so at a 1 degree threshold most matches fit
a pure rotation as well as the essential matrix, and "rotation wins at 0.8 x the essential
inliers" picks the rotation on a forward walk down a street (the translation is then lost).
The Geometric Robust Information Criterion (P. H. S. Torr, "Bayesian model estimation and
selection for epipolar geometry and generic manifold fitting", IJCV 50(1), 2002) asks instead
which model explains the matches at the noise level for the fewest parameters:

``GRIC = sum_i min(e_i^2 / sigma^2, lambda3 (r - d)) + lambda1 d n + lambda2 k``

with ``r = 4`` (a match is two bearing directions, 2 + 2 degrees of freedom), ``d`` the
dimension of the model's manifold (rotation 2, essential 3), ``k`` its parameters (rotation 3,
essential 5), ``lambda1 = log r``, ``lambda2 = log(r n)`` and ``lambda3 = 2``. The residuals are
first-order geometric distances in that joint space (radians): ``|R a - b|^2 / 2`` for the
rotation (the displacement shared between the two bearings), the Sampson distance
``(b^T E a)^2 / (|E a|^2 + |E^T b|^2)`` for the essential matrix. A pure rotation's matches cost
it about 2 each (chi-square with 2 degrees of freedom) against the essential's 1 + log 4, so
the rotation wins; a match with parallax of a few sigma costs the rotation its cap of 4 and
the essential still 1 + log 4, so the essential wins once about a fifth of the matches show
parallax, however many of the rest are distant.

The matches compared are the essential model's inliers and the rotation's (the essential
model holds for a pure rotation too, so these are every match that either explains); matches
that fit neither would add nearly the same cost to both and only blur the comparison. sigma is
estimated from the essential inliers' Sampson distances, as their root mean square (the
maximum-likelihood sigma), floored at ``min_sigma_rad``. Not their median: real SIFT errors
are heavy-tailed (panoramas turned by a known rotation: median 0.07 deg, 90th percentile 0.2
deg), and at a median-based sigma their tail costs a pure rotation its cap where it costs the
essential model less, which chose the essential model for 4 of 9 pure rotations of real
panoramas (tests/test_align.py); at the RMS none, with margins of -0.36 to -0.88 per match
against +1.4 to +1.8 for forward steps past landmarks 20-100 m away.

An 8-point sample of matches whose parallax is a few noise levels fixes the essential matrix
poorly, so where the landmarks are distant the essential RANSAC can find far fewer inliers than
the rotation (a 1 m step past landmarks 40-100 m away: 78 against 220), which would hand the
comparison to the rotation. :func:`essential_from_rotation` gives the essential model the
rotation's start: the translation that best fits the rotation's inliers under that rotation,
then least-squares 8-point refits on the inliers; the essential model with more inliers is
compared.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from alvimg.geometry.essential import epipolar_inliers, essential_from_rows
from alvimg.geometry.ransac import Matches
from alvimg.geometry.rotation import cross3

R_DIM = 4  # a match: two bearing directions, 2 + 2 degrees of freedom
MODELS = {"rotation": (2, 3), "essential": (3, 5)}  # manifold dimension d, parameters k


@dataclass(frozen=True)
class ModelChoice:
    """GRIC of both models on one pair's matches, and the choice (the lower GRIC)."""

    model: str  # "rotation" or "essential"
    gric_rotation: float
    gric_essential: float
    sigma_rad: float  # the noise level both GRICs were computed at
    n: int  # matches compared

    @property
    def margin(self) -> float:
        """``gric_rotation - gric_essential`` per match: > 0 favours the essential model."""
        return (self.gric_rotation - self.gric_essential) / max(self.n, 1)


def gric(residual_sq: np.ndarray, sigma_rad: float, d: int, k: int) -> float:
    """Torr's GRIC of a model with manifold dimension ``d`` and ``k`` parameters.

    ``residual_sq`` (n,) holds squared geometric distances (rad^2) in the 4-D space of a
    match's two bearing directions.
    """
    n = len(residual_sq)
    rho = np.minimum(residual_sq / sigma_rad**2, 2.0 * (R_DIM - d))
    return float(rho.sum() + np.log(R_DIM) * d * n + np.log(R_DIM * max(n, 1)) * k)


def rotation_distance_sq(r, a, b) -> np.ndarray:
    """``|R a - b|^2 / 2`` (rad^2, first order): the pure rotation's distance of each match."""
    diff = a @ np.asarray(r).T - b
    return 0.5 * np.sum(diff * diff, axis=1)


def sampson_distance_sq(e, a, b) -> np.ndarray:
    """``(b^T E a)^2 / (|E a|^2 + |E^T b|^2)`` (rad^2): the essential model's distance."""
    e = np.asarray(e)
    ea, etb = a @ e.T, b @ e
    alg = np.sum(b * ea, axis=1)
    return alg * alg / (np.sum(ea * ea, axis=1) + np.sum(etb * etb, axis=1) + 1e-30)


def choose_model(
    a, b, rotation, essential, compared, essential_inliers, min_sigma_rad: float
) -> ModelChoice:
    """The model of lower GRIC for matched bearings ``a``, ``b`` (M, 3).

    Parameters
    ----------
    rotation, essential : ndarray (3, 3)
        The two fitted models (``b ~ R a``; ``b^T E a = 0``).
    compared : ndarray of bool (M,)
        The matches both GRICs sum over (the union of both models' inliers).
    essential_inliers : ndarray of bool (M,)
        The matches sigma is estimated from.
    min_sigma_rad : float
        The lowest noise level assumed (a render's matches can be nearly exact).
    """
    a_c, b_c = a[compared], b[compared]
    e_sq = sampson_distance_sq(essential, a, b)
    sigma = max(
        float(np.sqrt(np.mean(e_sq[essential_inliers]))) if essential_inliers.any() else 0.0,
        min_sigma_rad,
    )
    g_rot = gric(rotation_distance_sq(rotation, a_c, b_c), sigma, *MODELS["rotation"])
    g_ess = gric(e_sq[compared], sigma, *MODELS["essential"])
    model = "rotation" if g_rot <= g_ess else "essential"
    return ModelChoice(model, g_rot, g_ess, sigma, int(compared.sum()))


def essential_from_rotation(
    r, matches: Matches, rotation_inliers: np.ndarray, threshold: float
) -> tuple[np.ndarray, np.ndarray]:
    """An essential matrix started from a rotation ``r`` and refit on its inliers.

    Under ``r`` each match constrains the translation by ``t . ((R a) x b) = 0``; the
    least-squares ``t`` over ``rotation_inliers`` makes ``E = [t]x R``, which is then refit by
    the 8-point least squares on its epipolar inliers (at ``threshold`` rad) up to three
    times, as :func:`alvimg.geometry.ransac.ransac` refits its winner.

    Returns
    -------
    e : ndarray (3, 3); inliers : ndarray of bool (M,)
    """
    n = cross3(matches.a @ np.asarray(r).T, matches.b)[rotation_inliers]
    t = np.linalg.eigh(n.T @ n)[1][:, 0]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    e = tx @ r
    inliers = epipolar_inliers(e, matches, threshold)
    for _ in range(3):
        if inliers.sum() < 8:
            break
        refit = essential_from_rows(matches.ba[inliers])
        refit_inliers = epipolar_inliers(refit, matches, threshold)
        if refit_inliers.sum() < inliers.sum():
            break
        e, converged = refit, np.array_equal(refit_inliers, inliers)
        inliers = refit_inliers
        if converged:
            break
    return e, inliers
