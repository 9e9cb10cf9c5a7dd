"""Image pairs for matching: exhaustive, nearest given positions, or capture order."""

from __future__ import annotations

import numpy as np

from alvimg.poses.settings import PoseSettings
from alvimg.truth import distances_to_others


def neighbour_pairs(xy, k: int) -> list[tuple[int, int]]:
    """Unordered pairs ``(i, j)``, ``i < j``, of each point ``(N, 2)`` with its ``k`` nearest."""
    d = distances_to_others(xy)
    k = min(k, len(d) - 1)
    nearest = np.argsort(d, axis=1, kind="stable")[:, :k]
    i = np.repeat(np.arange(len(d)), k)
    j = nearest.ravel()
    return sorted({(int(min(a, b)), int(max(a, b))) for a, b in zip(i, j, strict=True)})


def sequential_pairs(n: int, overlap: int) -> list[tuple[int, int]]:
    """Pairs of each capture with the ``overlap`` captures after it in capture order."""
    return [(i, j) for i in range(n) for j in range(i + 1, min(n, i + 1 + overlap))]


def choose_matching(settings: PoseSettings, n: int, has_positions: bool) -> str:
    """The matching that ``settings.matching`` means for ``n`` captures."""
    if settings.matching != "auto":
        return settings.matching
    if n <= settings.exhaustive_max:
        return "exhaustive"
    return "neighbours" if has_positions else "sequential"
