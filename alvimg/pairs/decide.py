"""Compass or images: who decides each pair's rotation, as named rules.

A compass is a prior, not the truth: indoors steel and wiring turn it by tens of degrees. The
rules:

- :func:`images_decide` (**the images decide**): a pair verified by the images alone (a
  ``rotation`` or ``essential`` model, no compass used) on at least
  ``AlignSettings.decisive_inliers`` inliers keeps its rotation where the compass
  disagrees. The yaw's standard error is about the inlier threshold over sqrt(inliers),
  about 0.14 deg at 50 inliers and a 1 deg threshold, two orders of magnitude below the
  ``compass_tolerance_deg`` (15 deg) at which a disagreement counts, so the inlier count
  is the whole test. Below it the compass steers (guided verification, weak pairs).
- :func:`verification_settings`: ``--align compass`` is strict (the compass is the
  rotation; an estimate that contradicts it is verified again under it), so the rule is
  off there; every other mode verifies with it.

The ``--align both`` alignment that rests on them is :mod:`alvimg.pairs.both`.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from alvimg.conventions import wrap_pi
from alvimg.geometry.settings import AlignSettings

VISUAL_MODELS = ("rotation", "essential")  # models verified by the images alone


def images_decide(model, n_inliers, settings: AlignSettings):
    """Whether the images alone determine a pair's rotation (see the module docstring):
    a visual model on at least ``decisive_inliers`` inliers (never when it is 0: off)."""
    visual = np.isin(np.asarray(model, dtype=object), VISUAL_MODELS)
    return (
        visual
        & (np.asarray(n_inliers) >= settings.decisive_inliers)
        & (settings.decisive_inliers > 0)
    )


def verification_settings(mode: str, alignment: AlignSettings) -> AlignSettings:
    """The settings pairs are verified with under ``--align mode``: strict compass mode
    rejects every estimate that contradicts the compass (:func:`images_decide` off)."""
    return replace(alignment, decisive_inliers=0) if mode == "compass" else alignment


def compass_anchored(mode: str, heading_deg) -> bool:
    """Whether world bearings hang on the heading column: compass and truth always, ``both``
    where the column has any heading (else it is features alignment)."""
    return mode in ("compass", "truth") or (mode == "both" and np.isfinite(heading_deg).any())


def compass_disagreement_rad(home, current, yaw_rad, model, headings_rad) -> np.ndarray:
    """Per pair, the images' yaw minus the compass's (rad, wrapped); NaN where either is
    unknown (no verified estimate, or a capture without heading)."""
    yaw = np.asarray(yaw_rad, dtype=float)
    if headings_rad is None:
        return np.full(len(yaw), np.nan)
    h = np.asarray(headings_rad, dtype=float)
    ok = np.asarray(model, dtype=object) != "failed"
    return np.where(ok, wrap_pi(yaw - (h[current] - h[home])), np.nan)
