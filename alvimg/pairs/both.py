"""``--align both``, evaluate's default: the compass as a prior, the images where they tell
the rotation, by the rules of :mod:`alvimg.pairs.decide`.

:func:`align_both`: each pair's rotation from its own images where they tell it and agree
with the rest of the graph (status ``features``: verified by the images alone; ``guided``: a
compass-guided verification), else from the headings that the rotation average over the
pair graph (:mod:`alvimg.pairs.rotation_average`) gives both captures (status ``graph``):
the pair rotations anchored to the compass's robust circular mean, so one capture's wrong
compass enters no pair. The images outvote the compass; the other pairs' images outvote one
pair (a yaw more than :data:`GRAPH_AGREEMENT_DEG` from the graph's, e.g. a repeated
structure matched). Without a heading column it is ``features`` alignment.

:func:`pair_graph` is the rotation average it rests on, :func:`pair_estimates` the pairs'
verified estimates read home-first, :func:`travel_directions` each capture's direction of
travel in its own frame (which tests the heading column as a bearing of travel), :func:`pair_models_used` the pair models the methods
may use under it. (Apart from :mod:`alvimg.pairs.decide` so that the pair cache's code digest,
which follows the rule, does not follow the alignment modes of :mod:`alvimg.align`.)
"""

from __future__ import annotations

import numpy as np

from alvimg.align import NOT_ALIGNED, PairAlignment, feature_confidence
from alvimg.conventions import wrap_pi
from alvimg.geometry.settings import AlignSettings
from alvimg.pairs.decide import VISUAL_MODELS, compass_disagreement_rad, images_decide
from alvimg.pairs.rotation_average import YawAverage, average_yaws

# The model of an estimate that a guided pass found under the pair graph's chained rotation
# (alvimg.pairs.regraph), not under the compass: status ``guided`` here, like a compass-guided one.
GRAPH_GUIDED = "graph_guided"
GUIDED_MODELS = ("guided", GRAPH_GUIDED)

# A pair's own yaw this far from the graph's (deg) is outvoted by the other pairs: a guided
# yaw searched around a wrong compass, or a visual model on a repeated structure.
GRAPH_AGREEMENT_DEG = 5.0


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


def travel_directions(pair_data, order, settings: AlignSettings) -> np.ndarray:
    """Each capture's direction of travel in its own frame (rad, clockwise from its front):
    towards the next capture in ``order`` (the last: from the one before), where that pair's
    images decide an essential model; NaN elsewhere.

    Parameters
    ----------
    pair_data : :class:`~alvimg.pairs.cache.PairStore`
    order : ndarray of int (N,), the captures in capture order (time, else file order)
    """
    order = np.asarray(order, dtype=np.intp)
    travel = np.full(len(order), np.nan)
    for k, i in enumerate(order.tolist()):
        other = order[k + 1] if k + 1 < len(order) else order[k - 1] if k else None
        if other is None or (i, int(other)) not in pair_data:
            continue
        pair = pair_data.oriented(i, int(other))
        est = pair.estimate
        if est.model != "essential" or not images_decide([est.model], [est.n_inliers], settings)[0]:
            continue
        towards_i = pair.home_from_current()[1]  # from the other capture to i, in i's frame
        step = -towards_i if k + 1 < len(order) else towards_i  # i -> next, or previous -> i
        travel[i] = np.arctan2(step[0], step[1])
    return travel


def pair_graph(
    n,
    home,
    current,
    yaw_rad,
    model,
    n_inliers,
    headings_rad,
    settings: AlignSettings,
    travel_rad=None,
    column: str = "auto",
) -> YawAverage:
    """The rotation average over the pairs whose images decide (:func:`images_decide`; each
    unordered pair once), anchored to ``headings_rad`` (NaN: no compass).

    Weaker pairs are left out: a graph that rests on one weak pair would move the headings
    of every pair with those captures (measured: night views against one office_grid home,
    whose 34 pairs have one visual estimate of 12-49 inliers, alv_matched 5.0 -> 7.3 deg
    with it in the graph). ``travel_rad`` (:func:`travel_directions`) and ``column`` say
    how the column is read: as a compass or as a bearing of travel
    (:func:`~alvimg.pairs.rotation_average.average_yaws`).
    """
    home = np.asarray(home, dtype=np.intp)
    current = np.asarray(current, dtype=np.intp)
    visual = np.flatnonzero(images_decide(model, n_inliers, settings))
    # Each unordered pair once, whichever way round it was scored (a --home run: one way).
    key = np.minimum(home, current)[visual] * n + np.maximum(home, current)[visual]
    edges = visual[np.unique(key, return_index=True)[1]]
    return average_yaws(
        n,
        home[edges],
        current[edges],
        np.asarray(yaw_rad, float)[edges],
        headings_rad,
        travel_rad=travel_rad,
        column=column,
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
        status ``features`` (a visual model) or ``guided`` (matches guided by the compass or
        the graph, :data:`GUIDED_MODELS`), each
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
    guided = np.isin(model, GUIDED_MODELS)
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
