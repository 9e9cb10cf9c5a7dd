"""The second verification round: pairs the images did not decide, steered by the pair graph.

The first round verifies every pair under the raw compass, or under nothing where there is
none (:mod:`alvimg.pairs.verify`). Where the images cannot tell the rotation alone, the
compass-guided passes search for it within ``compass_tolerance_deg`` of the compass, which
misses it wherever one of the two compasses is off by more; without a compass no pass is
guided at all, and a pair far apart along a walk fails on the few matches that survive the
ratio test. The pairs that the images decided (the edges of
:func:`alvimg.pairs.both.pair_graph`) chain a whole rotation between any two captures of one
connected component (:mod:`alvimg.pairs.rotation_chain`: relative, no anchor needed, the
tilt of a hand-held camera included), so :func:`reverify_under_graph` verifies such pairs
again with that rotation as the prior, through the same guided passes and acceptance rules
as the compass (``min_inliers``, the loose pass's chance level), within
:data:`~alvimg.pairs.both.GRAPH_AGREEMENT_DEG` of it:

- a pair the first round verified under a compass: where it is not a visual estimate (those
  the guided passes have judged already) and the graph's prior differs from the compass's
  by more than half of ``compass_tolerance_deg``, the half-width of the guided yaw search (a
  smaller shift leaves the yaw well inside the first round's search, which the second would
  repeat);
- a pair the first round verified with no prior (no compass for one of its captures): any
  pair whose images did not decide it (:func:`~alvimg.pairs.decide.images_decide`), as its
  first round had no guided pass.

Its result replaces the first round's; an estimate that a guided pass found under the graph's
prior is labelled :data:`~alvimg.pairs.both.GRAPH_GUIDED` (``align_model`` in pairs.csv).
The pairs are cached like the first round's, in a folder keyed on the chained rotations.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from alvimg.conventions import wrap_pi
from alvimg.geometry.rotation import yaw_from_rotation
from alvimg.pairs.both import GRAPH_AGREEMENT_DEG, GRAPH_GUIDED, pair_estimates, pair_graph
from alvimg.pairs.cache import PairCache, pairs_dir
from alvimg.pairs.decide import VISUAL_MODELS, images_decide
from alvimg.pairs.rotation_chain import chain_rotations, chained_b_from_a
from alvimg.pairs.verify import PairMatches


def graph_pairs(pair_data, home, current, chained, prior_rad, settings) -> list[tuple[int, int]]:
    """The unordered pairs ``(i, j)``, i < j, that the second round verifies again.

    ``chained(i, j)`` is the graph's rotation ``j ~ R i`` (None: none); ``prior_rad`` (N,)
    are the headings the first round was guided by (NaN: none)."""
    first = np.asarray(prior_rad, dtype=float)
    limit = np.deg2rad(settings.compass_tolerance_deg / 2)
    out = set()
    for h, c in zip(np.asarray(home).tolist(), np.asarray(current).tolist(), strict=True):
        i, j = min(h, c), max(h, c)
        pm = pair_data.get(i, j)
        if pm is None or (i, j) in out:
            continue
        est = pm.estimate
        if images_decide(est.model, est.n_inliers, settings):
            continue
        steered = wrap_pi(first[i] - first[j])  # NaN: the first round had no prior
        if np.isfinite(steered) and est.model in VISUAL_MODELS:
            continue
        rotation = chained(i, j)
        if rotation is None:
            continue
        shift = wrap_pi(yaw_from_rotation(rotation) - steered)
        if not np.isfinite(steered) or abs(shift) > limit:
            out.add((i, j))
    return sorted(out)


def chained_rotations(pair_data, n: int, graph):
    """The orientations that the graph's edges chain (N, 3, 3; ``cam_from_reference``,
    :func:`~alvimg.pairs.rotation_chain.chain_rotations`), and the rotation ``j ~ R i`` they
    give captures i and j as a function ``(i, j) -> ndarray (3, 3)`` (None where they are
    not connected)."""
    # home_from_current of edge (home, current) maps the current's bearings to the home's.
    j_from_i = [
        pair_data.oriented(h, c).home_from_current()[0].T
        for h, c in zip(graph.i.tolist(), graph.j.tolist(), strict=True)
    ]
    rot, comp = chain_rotations(n, graph.i, graph.j, np.reshape(j_from_i, (-1, 3, 3)))
    return rot, (lambda i, j: chained_b_from_a(rot, comp, i, j))


def graph_labelled(pm: PairMatches) -> PairMatches:
    """The pair with a guided estimate labelled :data:`GRAPH_GUIDED` (it came from the
    graph's prior); any other estimate as it is."""
    if pm.estimate.model != "guided":
        return pm
    return replace(pm, estimate=replace(pm.estimate, model=GRAPH_GUIDED))


def reverify_under_graph(dataset, settings, cache_dir, pair_data, home, current, executor) -> int:
    """Verify the :func:`graph_pairs` again under the graph's chained rotation, in
    ``pair_data``.

    Parameters
    ----------
    dataset, settings : the run's dataset and ``EvaluateSettings`` (nothing is done where
        ``settings.alignment.guided`` is off, e.g. the sweep's cells)
    cache_dir : the stage cache root (the features are there already)
    pair_data : :class:`~alvimg.pairs.cache.PairStore`, updated in place
    home, current : the scored pairs (the graph is theirs)
    executor : the run's pool (``submit``)

    Returns
    -------
    int
        The number of pairs verified again.
    """
    from alvimg.features import plan_dataset_features
    from alvimg.pairs.pipeline import match_pairs_job, pair_jobs, pair_prior, pair_verification

    if not settings.alignment.guided or not len(pair_data):
        return 0
    first = pair_prior(dataset, settings)
    first = np.full(len(dataset), np.nan) if first is None else first
    compass = np.deg2rad(dataset.heading_deg)
    yaw, model, inliers = pair_estimates(pair_data, home, current)
    graph = pair_graph(
        len(dataset), home, current, yaw, model, inliers, compass, settings.alignment
    )
    rot, chained = chained_rotations(pair_data, len(dataset), graph)
    todo = graph_pairs(pair_data, home, current, chained, first, settings.alignment)
    if not todo:
        return 0
    # The chained rotation is as good as the decisive pairs it rests on (measured on the
    # garden walk: its yaw within 0.1 deg of COLMAP's across 9 frames), not a compass: the
    # guided passes search and accept within GRAPH_AGREEMENT_DEG of it, the band in which
    # alvimg.pairs.both takes a pair's own yaw as agreeing with the graph; fewer yaws tried
    # are fewer chances for a chance fit. (Measured: the compass's 15 deg gives the same
    # pairs and yaws on the garden walk and office_grid.)
    align = replace(pair_verification(settings), compass_tolerance_deg=GRAPH_AGREEMENT_DEG)
    used = sorted({k for pair in todo for k in pair})
    plan = plan_dataset_features(dataset, settings.features, cache_dir, used)
    cache = PairCache(
        dataset,
        pairs_dir(cache_dir, settings.features, settings.matching, align, rot.ravel()),
        plan.keys,
    )
    missing = []
    for i, j in todo:
        pm = cache.get(i, j)
        if pm is None:
            missing.append((i, j))
        else:
            pair_data.add(i, j, graph_labelled(pm))
    files = {i: str(path) for i, path in plan.files.items()}
    jobs = pair_jobs(missing, files.__getitem__, prior=chained)
    futures = [
        executor.submit(
            match_pairs_job, job, match_settings=settings.matching, align_settings=align
        )
        for job in jobs
    ]
    try:
        for future in futures:
            for i, j, pm in future.result():
                cache.add(i, j, pm)
                pair_data.add(i, j, graph_labelled(pm))
    finally:
        cache.flush()
    return len(todo)
