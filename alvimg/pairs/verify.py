"""Match two feature sets and verify the matches with a rotation model, in named passes.

:func:`match_and_verify` runs the passes in order; each accepts its estimate by its own
rule, named here:

1. **unguided**: matches at ``MatchSettings.ratio``, verified by
   :func:`~alvimg.geometry.estimate.estimate_rotation` (no prior);
2. **guided** (a compass prior, and the unguided estimate failed, is weak or contradicts
   it, :func:`contradicts`: a disagreement the images alone do not settle): matches at ``guided_ratio`` verified under the compass
   (:func:`~alvimg.geometry.translation.estimate_guided`); accepted by
   :func:`guided_replaces`;
3. **retry** (still failed): the same at the stricter ``guided_retry_ratio``; accepted when
   it verifies;
4. **loose** (still failed): every mutual nearest neighbour up to ``loose_ratio``, accepted
   when it verifies with :func:`loose_min_inliers` inliers, well above chance.

The nearest neighbours are computed once for every pass.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from alvimg.conventions import world_from_cam_yaw, wrap_pi
from alvimg.geometry.estimate import RotationEstimate, estimate_rotation
from alvimg.geometry.rotation import yaw_from_rotation
from alvimg.geometry.settings import AlignSettings
from alvimg.geometry.translation import estimate_guided
from alvimg.pairs.decide import images_decide
from alvimg.pairs.matching import NearestNeighbours


@dataclass
class PairMatches:
    """Verified matches between views a and b, and the rotation ``b_from_a``.

    ``matches`` (M, 2) holds keypoint indices (in a, in b); ``inliers`` (M,) marks those that
    fit the estimated model; ``estimate`` is the rotation ``R`` with ``b ~ R a``. In a
    dataset's pair cache, a is the lower capture index.
    """

    matches: np.ndarray
    inliers: np.ndarray
    estimate: RotationEstimate


def contradicts(est: RotationEstimate, prior_yaw: float, settings: AlignSettings) -> bool:
    """An estimate whose yaw is more than ``compass_tolerance_deg`` from the compass's, and
    that the images alone do not determine (:func:`~alvimg.pairs.decide.images_decide`:
    there the compass is what is wrong)."""
    tol = np.deg2rad(settings.compass_tolerance_deg)
    disagrees = est.ok and abs(wrap_pi(est.yaw_rad - prior_yaw)) > tol
    return bool(disagrees and not images_decide(est.model, est.n_inliers, settings))


def needs_guided_pass(est: RotationEstimate, contradicted: bool, settings: AlignSettings) -> bool:
    """The guided pass runs for a failed, weak (``guided_below``) or contradicted estimate."""
    return not est.ok or est.n_inliers < settings.guided_below or contradicted


def guided_replaces(
    est: RotationEstimate, guided: RotationEstimate, contradicted: bool, settings: AlignSettings
) -> bool:
    """Whether the guided estimate replaces the unguided one.

    A contradicted estimate always goes (even for no estimate at all); a failed one gives
    way to any guided estimate that verifies; a weak one only to a guided estimate that
    agrees with its yaw (within ``guided_threshold_deg``) and has ``guided_gain`` x its
    inliers.
    """
    if contradicted:
        return True
    if not guided.ok:
        return False
    if not est.ok:
        return True
    agrees = abs(wrap_pi(guided.yaw_rad - est.yaw_rad)) <= np.deg2rad(settings.guided_threshold_deg)
    return agrees and guided.n_inliers >= settings.guided_gain * est.n_inliers


def loose_min_inliers(n_candidates: int, settings: AlignSettings) -> int:
    """Inliers the loose pass needs: ``loose_chance_factor`` x the chance level of its
    candidates (each constrains one angle: ``n sin(epipolar_threshold)`` fit by chance),
    and at least ``min_inliers``."""
    chance = n_candidates * np.sin(np.deg2rad(settings.epipolar_threshold_deg))
    return max(settings.min_inliers, int(np.ceil(settings.loose_chance_factor * chance)))


def match_and_verify(
    fa,
    fb,
    match_settings,
    align_settings: AlignSettings = AlignSettings(),
    prior=np.nan,
    rng=None,
    matches=None,
) -> PairMatches:
    """Match two feature sets and verify the matches with a rotation model.

    Parameters
    ----------
    fa, fb : alvimg.features.Features
        The two views (a, b); the estimate is ``b ~ R a``.
    match_settings : alvimg.pairs.matching.MatchSettings
    prior : float or ndarray of shape (3, 3)
        ``heading_a - heading_b`` (rad) from a compass, or NaN; or a whole rotation
        ``b ~ R a`` (tilt included, e.g. chained through the pair graph by
        :mod:`alvimg.pairs.regraph`), whose yaw then plays the compass's part: with it (and
        ``align_settings.guided``) the guided, retry and loose passes may run (see the
        module docstring).
    rng : numpy Generator (default: seeded from ``align_settings.seed``).
    matches : ndarray (M, 2), optional
        The first pass's matches if already known (``match_features`` with
        ``match_settings``); the descriptors are then compared only if a guided pass runs.
    """
    s = align_settings
    rng = np.random.default_rng(s.seed) if rng is None else rng
    memo: list = []

    def at_ratio(ratio: float) -> np.ndarray:
        if not memo:
            memo.append(NearestNeighbours(fa, fb, match_settings))
        return memo[0].matches(ratio)

    m = at_ratio(match_settings.ratio) if matches is None else matches
    est = estimate_rotation(fa.bearings_cam[m[:, 0]], fb.bearings_cam[m[:, 1]], s, rng)
    if not s.guided or not np.all(np.isfinite(prior)):
        return PairMatches(m, est.inliers, est)
    if np.ndim(prior) == 2:
        prior_yaw = float(yaw_from_rotation(prior))
    else:
        prior_yaw, prior = float(prior), world_from_cam_yaw(prior)

    def under_compass(mg, settings=s, near_yaw_rad=None) -> RotationEstimate:
        """Matches ``mg`` verified by :func:`estimate_guided` under the compass."""
        a, b = fa.bearings_cam[mg[:, 0]], fb.bearings_cam[mg[:, 1]]
        return estimate_guided(a, b, prior, settings, rng, near_yaw_rad=near_yaw_rad)

    contradicted = contradicts(est, prior_yaw, s)
    if needs_guided_pass(est, contradicted, s):
        m2 = at_ratio(s.guided_ratio)
        # A weak estimate's yaw is searched near its own: only an agreeing one replaces it.
        guided = under_compass(
            m2, near_yaw_rad=est.yaw_rad if est.ok and not contradicted else None
        )
        if guided_replaces(est, guided, contradicted, s):
            m, est = m2, guided
        if not est.ok and 0 < s.guided_retry_ratio < s.guided_ratio:
            m2 = at_ratio(s.guided_retry_ratio)
            retried = under_compass(m2)
            if retried.ok:
                m, est = m2, retried
    if not est.ok and s.loose_ratio > s.guided_ratio:
        m3 = at_ratio(s.loose_ratio)
        loose = under_compass(m3, replace(s, min_inliers=loose_min_inliers(len(m3), s)))
        if loose.ok:
            m, est = m3, loose
    return PairMatches(m, est.inliers, est)
