"""The second verification round of ``--align both``: weak pairs steered by the pair graph.

The first round verifies every pair under the raw compass (:mod:`alvimg.pairs.verify`):
where the images cannot tell the rotation alone, the compass-guided passes search for it
within ``compass_tolerance_deg`` of the compass, which misses it wherever one of the two
compasses is off by more. The rotation average over the pairs that the images decided
(:func:`alvimg.pairs.both.pair_graph`) corrects those compasses, so
:func:`reverify_under_graph` verifies such pairs again under the graph's headings: each pair
that the images did not verify alone, between two captures with a graph heading, whose
graph prior differs from the compass's by more than half of ``compass_tolerance_deg``, the
half-width of the guided yaw search (a smaller shift leaves the yaw well inside the first
round's search, which the second would repeat). Its result replaces the first round's. The pairs are
cached like the first round's, in a folder keyed on the graph's headings.
"""

from __future__ import annotations

import numpy as np

from alvimg.conventions import wrap_pi
from alvimg.pairs.both import pair_estimates, pair_graph
from alvimg.pairs.cache import PairCache, pairs_dir
from alvimg.pairs.decide import VISUAL_MODELS


def graph_pairs(pair_data, home, current, graph, compass_rad, settings) -> list[tuple[int, int]]:
    """The unordered pairs ``(i, j)``, i < j, that the second round verifies again."""
    heading = graph.heading_rad
    compass = np.asarray(compass_rad, dtype=float)
    limit = np.deg2rad(settings.compass_tolerance_deg / 2)
    out = set()
    for h, c in zip(np.asarray(home).tolist(), np.asarray(current).tolist(), strict=True):
        i, j = min(h, c), max(h, c)
        pm = pair_data.get(i, j)
        if pm is None or pm.estimate.model in VISUAL_MODELS or (i, j) in out:
            continue
        if not (np.isfinite(heading[i]) and np.isfinite(heading[j])):
            continue
        shift = wrap_pi((heading[i] - heading[j]) - (compass[i] - compass[j]))
        if not np.isfinite(shift) or abs(shift) > limit:
            out.add((i, j))
    return sorted(out)


def reverify_under_graph(dataset, settings, cache_dir, pair_data, home, current, executor) -> int:
    """Verify the :func:`graph_pairs` again under the graph's headings, in ``pair_data``.

    Parameters
    ----------
    dataset, settings : the run's dataset and ``EvaluateSettings``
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
    from alvimg.pairs.pipeline import match_pairs_job, pair_jobs, pair_verification

    compass = np.deg2rad(dataset.heading_deg)
    if not np.isfinite(compass).any() or not len(pair_data):
        return 0
    yaw, model, inliers = pair_estimates(pair_data, home, current)
    graph = pair_graph(
        len(dataset), home, current, yaw, model, inliers, compass, settings.alignment
    )
    align = pair_verification(settings)
    todo = graph_pairs(pair_data, home, current, graph, compass, settings.alignment)
    if not todo:
        return 0
    heading = graph.heading_rad
    used = sorted({k for pair in todo for k in pair})
    plan = plan_dataset_features(dataset, settings.features, cache_dir, used)
    cache = PairCache(
        dataset,
        pairs_dir(cache_dir, settings.features, settings.matching, align, heading),
        plan.keys,
    )
    missing = []
    for i, j in todo:
        pm = cache.get(i, j)
        if pm is None:
            missing.append((i, j))
        else:
            pair_data.add(i, j, pm)
    files = {i: str(path) for i, path in plan.files.items()}
    jobs = pair_jobs(missing, files.__getitem__, prior=lambda i, j: heading[i] - heading[j])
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
                pair_data.add(i, j, pm)
    finally:
        cache.flush()
    return len(todo)
