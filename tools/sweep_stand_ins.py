"""Sleep stand-ins for the sweep's tasks, for ``bench_sweep.py --stand-ins``.

Each sleeps as long as the real task takes on a quiet core of the 2-core development machine
(per-pair CPU seconds of the bench's spec on office_grid, measured serially: matching and
verifying 3.8 + 3.3 ms per pair undisturbed, 5.7 ms with 50% occlusion, 8.1 ms with 50 fakes,
3.4 ms with a 100-keypoint budget; verifying again 9.0 ms with 1 deg of bearing noise, 3.9 ms
with a 90 deg rotation; scoring a group 0.15-0.44 s), and returns empty matches. Sleeping uses
no CPU, so a run of them on a LocalCluster times Dask's scheduling of the sweep's real task
graph (submission, priorities, assignment, transfers of the small results) whatever the load of
the machine: the idle time the graph leaves, which real runs on a loaded machine hide.
"""

from __future__ import annotations

import time

import numpy as np

from alvimg.sweep.cells import MatchChunk
from alvimg.sweep.perturb import Perturbation

MATCH_S = 3.8e-3  # matching the undisturbed views of a pair
VERIFY_S = {"none": 3.3e-3, "bearing_noise_deg": 9.0e-3, "max_rotation_deg": 3.9e-3}
MATCH_VERIFY_S = {"none": 7.1e-3, "occlusion": 5.7e-3, "fake": 8.1e-3, "max_keypoints": 3.4e-3}
SCORE_S = {
    "none": 0.44,
    "occlusion": 0.31,
    "fake": 0.39,
    "max_keypoints": 0.15,
    "bearing_noise_deg": 0.30,
    "max_rotation_deg": 0.39,
}
TASKS = ("match_chunk", "match_verify_chunk", "score_group")


def _kind(p: Perturbation) -> str:
    names = ("occlusion", "fake", "max_keypoints", "bearing_noise_deg", "max_rotation_deg")
    return next((name for name in names if getattr(p, name)), "none")


def _done(seconds: float):
    time.sleep(seconds)
    return MatchChunk(), np.array([seconds, seconds])


def match_chunk(pairs, base_home, base_current, p, *rest):
    return _done(len(pairs) * MATCH_VERIFY_S[_kind(p)])


def match_verify_chunk(pairs, base_home, base_current, perts, *rest):
    mirror = rest[-1]
    seconds = len(pairs) * MATCH_S
    for p in perts:
        twice = 2 if mirror and p != Perturbation() else 1
        seconds += len(pairs) * VERIFY_S[_kind(p)] * twice
    _, spent = _done(seconds)
    return {p: (MatchChunk(), spent / len(perts)) for p in perts}


def score_group(chunks, base_home, base_current, p, seed, prep, lat_band, key, cells, *rest):
    seconds = SCORE_S[_kind(p)]
    time.sleep(seconds)
    share = seconds / len(cells)
    return {cell: {"seconds": share, "cpu_seconds": share} for cell in cells}
