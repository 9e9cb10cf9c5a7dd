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
- :func:`align_both` (``--align both``, evaluate's default): each pair's rotation from its
  own images where they tell it and agree with the rest of the graph (status ``features``:
  verified by the images alone; ``guided``: a compass-guided verification), else from the
  headings that the rotation average over the pair graph
  (:mod:`alvimg.pairs.rotation_average`) gives both captures (status ``graph``): the pair
  rotations anchored to the compass's robust circular mean, so one capture's wrong compass
  enters no pair. The images outvote the compass; the other pairs' images outvote one pair
  (a yaw more than :data:`GRAPH_AGREEMENT_DEG` from the graph's, e.g. a repeated structure
  matched). Without a heading column it is ``features`` alignment.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from alvimg.align import NOT_ALIGNED, PairAlignment, feature_confidence
from alvimg.conventions import wrap_pi
from alvimg.geometry.settings import AlignSettings
from alvimg.pairs.rotation_average import YawAverage, average_yaws

VISUAL_MODELS = ("rotation", "essential")  # models verified by the images alone
# A pair's own yaw this far from the graph's (deg) is outvoted by the other pairs: a guided
# yaw searched around a wrong compass, or a visual model on a repeated structure.
GRAPH_AGREEMENT_DEG = 5.0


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


def pair_estimates(pair_data, home, current):
    """Each (home, current) pair's verified estimate: the yaw ``heading_current -
    heading_home`` (rad), the model and the inliers (P,) each."""
    p = len(home)
    yaw, model, inliers = np.zeros(p), np.full(p, "", dtype=object), np.zeros(p, np.intp)
    for k, (h_i, c_i) in enumerate(zip(home, current, strict=True)):
        pair = pair_data.oriented(h_i, c_i)
        model[k], inliers[k] = pair.estimate.model, pair.estimate.n_inliers
        yaw[k] = pair.delta_rad
    return yaw, model, inliers


def pair_graph(
    n, home, current, yaw_rad, model, n_inliers, headings_rad, settings: AlignSettings
) -> YawAverage:
    """The rotation average over the pairs whose images decide (:func:`images_decide`; each
    unordered pair once), anchored to ``headings_rad`` (NaN: no compass).

    Weaker pairs are left out: a graph that rests on one weak pair would move the headings
    of every pair with those captures (measured: night views against one office_grid home,
    whose 34 pairs have one visual estimate of 12-49 inliers, alv_matched 5.0 -> 7.3 deg
    with it in the graph).
    """
    home = np.asarray(home, dtype=np.intp)
    current = np.asarray(current, dtype=np.intp)
    visual = np.flatnonzero(images_decide(model, n_inliers, settings))
    # Each unordered pair once, whichever way round it was scored (a --home run: one way).
    key = np.minimum(home, current)[visual] * n + np.maximum(home, current)[visual]
    edges = visual[np.unique(key, return_index=True)[1]]
    return average_yaws(
        n, home[edges], current[edges], np.asarray(yaw_rad, float)[edges], headings_rad
    )


def align_both(
    home,
    current,
    settings: AlignSettings,
    headings_rad,
    feature_yaw,
    feature_model,
    feature_inliers,
    graph: YawAverage,
) -> PairAlignment:
    """``--align both``: the images' rotation where they tell it, the graph's headings where
    they do not (see the module docstring).

    Parameters
    ----------
    home, current : ndarray of int (P,)
    headings_rad : ndarray (N,), the compass (NaN where none)
    feature_yaw, feature_model, feature_inliers : each pair's verified estimate, the yaw as
        ``heading_current - heading_home``
    graph : :func:`pair_graph` of these pairs

    Returns
    -------
    PairAlignment
        status ``features`` (a visual model) or ``guided`` (compass-guided matches), each
        where its yaw is within :data:`GRAPH_AGREEMENT_DEG` of the graph's or the graph has
        none for the pair; else ``graph`` (the rotation average's headings), or
        ``not_aligned`` (no heading either).
    """
    home = np.asarray(home, dtype=np.intp)
    current = np.asarray(current, dtype=np.intp)
    model = np.asarray(feature_model, dtype=object).copy()
    inliers = np.asarray(feature_inliers, dtype=np.intp).copy()
    yaw = wrap_pi(np.asarray(feature_yaw, dtype=float))
    heading = graph.heading_rad
    graph_yaw = wrap_pi(heading[current] - heading[home])
    visual = np.isin(model, VISUAL_MODELS)
    guided = model == "guided"
    agrees = ~np.isfinite(graph_yaw) | (
        np.abs(wrap_pi(yaw - graph_yaw)) <= np.deg2rad(GRAPH_AGREEMENT_DEG)
    )
    from_images = (visual | guided) & agrees
    status = np.where(
        from_images,
        np.where(visual, "features", "guided"),
        np.where(np.isfinite(graph_yaw), "graph", NOT_ALIGNED),
    ).astype(object)
    delta = np.where(from_images, yaw, graph_yaw)
    aligned = status != NOT_ALIGNED
    confidence = np.where(
        from_images, feature_confidence(inliers, from_images, settings), aligned * 1.0
    )
    return PairAlignment(
        np.where(aligned, delta, np.nan),
        aligned,
        status,
        model,
        inliers,
        confidence,
        compass_disagreement_rad(home, current, yaw, model, headings_rad),
        images_decide(model, inliers, settings),
        graph,
    )


def pair_models_used(alignment: PairAlignment, rotation, translation):
    """The pair models that methods may use instead of the yaw: only where the alignment
    took the pair's own rotation (NaN rotation elsewhere, so they use ``delta_rad``)."""
    rotation = np.array(rotation, dtype=float)
    own = np.isin(alignment.status, ("features", "guided"))
    rotation[~own] = np.nan
    return rotation, translation
