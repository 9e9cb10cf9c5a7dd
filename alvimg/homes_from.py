"""Homes from one dataset, current views from another (``evaluate --homes-from``): which
capture of one is which of the other, and the merged dataset the recipe scores."""

from __future__ import annotations

import numpy as np

from alvimg.dataset import Dataset
from alvimg.errors import DatasetError
from alvimg.truth import true_headings_deg


def match_captures(homes: Dataset, current: Dataset, tolerance_m: float) -> np.ndarray:
    """For each capture of ``homes``, its counterpart in ``current`` (index), or -1.

    Pairs by id when the two datasets share ids (their positions must then agree within
    ``tolerance_m``: the same frame), else by position (the nearest capture within
    ``tolerance_m``).

    Raises
    ------
    DatasetError
        No capture matches, the projections differ, or id-paired positions disagree.
    """
    if homes.projection.to_json() != current.projection.to_json():
        raise DatasetError(
            f"--homes-from {homes.root}: projection {homes.projection.to_json()} differs from "
            f"{current.root}'s {current.projection.to_json()}; both must be the same"
        )
    index = {cid: i for i, cid in enumerate(current.ids)}
    h_xy, c_xy = homes.positions_xy, current.positions_xy
    counterpart = np.full(len(homes), -1, dtype=np.intp)
    if set(homes.ids) & set(index):
        for i, cid in enumerate(homes.ids):
            counterpart[i] = index.get(cid, -1)
        both = counterpart >= 0
        off = np.linalg.norm(h_xy[both] - c_xy[counterpart[both]], axis=1)
        bad = np.flatnonzero(off > tolerance_m)  # NaN (unknown position) is not compared
        if len(bad):
            k = bad[0]
            raise DatasetError(
                f"--homes-from {homes.root}: capture {np.array(homes.ids)[both][k]!r} is "
                f"{off[k]:.3f} m from the capture of the same id in {current.root} (tolerance "
                f"{tolerance_m} m): the two datasets are not in the same frame"
            )
    elif len(current) and h_xy.size:
        d = np.linalg.norm(h_xy[:, None] - c_xy[None], axis=-1)
        d = np.where(np.isfinite(d), d, np.inf)
        nearest = d.argmin(axis=1)
        close = d[np.arange(len(homes)), nearest] <= tolerance_m
        counterpart[close] = nearest[close]
    if not (counterpart >= 0).any():
        raise DatasetError(
            f"--homes-from {homes.root}: none of its {len(homes)} captures matches a capture of "
            f"{current.root} by id or by position within {tolerance_m} m (same_spot_m)"
        )
    return counterpart


def cross_dataset(
    current: Dataset, homes: Dataset, tolerance_m: float, all_homes: bool = False
) -> tuple[Dataset, int]:
    """One dataset: the matched captures of ``homes`` first, then every capture of ``current``.

    With ``all_homes`` every capture of ``homes`` is a home (poses from a joint reconstruction
    put both datasets in one frame: the captures need no counterpart).

    Image paths become absolute (the captures come from two folders); home ids get the
    home dataset's name as a prefix (``office_grid:x03_y02``) so ids stay unique. A
    ``heading_true`` column is filled from either side's truth (see :func:`true_headings_deg`).

    Returns
    -------
    merged : Dataset
    n_homes : int
        Captures ``0 .. n_homes - 1`` are the homes, the rest the current views.
    """
    if all_homes:
        if homes.projection.to_json() != current.projection.to_json():
            match_captures(homes, current, tolerance_m)  # raises the projection error
        h = homes
    else:
        counterpart = match_captures(homes, current, tolerance_m)
        h = homes.subset(np.flatnonzero(counterpart >= 0))
    parts = (h, current)
    prefix = homes.name if homes.name != current.name else "homes"

    def truth_text(d):
        th = true_headings_deg(d)
        if th is None:
            return [""] * len(d)
        return ["" if not np.isfinite(v) else repr(float(v)) for v in th]

    extra = {
        col: [v for d in parts for v in d.extra.get(col, [""] * len(d))]
        for col in dict.fromkeys([*h.extra, *current.extra])
        if col != "heading_true"
    }
    extra["heading_true"] = [v for d in parts for v in truth_text(d)]
    cat = np.concatenate
    merged = Dataset(
        root=current.root,
        ids=[f"{prefix}:{i}" for i in h.ids] + list(current.ids),
        images=[str(d.image_path(i).resolve()) for d in parts for i in range(len(d))],
        x=cat([h.x, current.x]),
        y=cat([h.y, current.y]),
        z=cat([h.z, current.z]),
        heading_deg=cat([h.heading_deg, current.heading_deg]),
        t=cat([h.t, current.t]),
        extra=extra,
        meta=current.meta,
    )
    return merged, len(h)


def paired_datasets(
    current: Dataset, homes: Dataset, tolerance_m: float
) -> tuple[Dataset, Dataset]:
    """``current`` and ``homes`` reduced to the captures that pair (:func:`match_captures`: by
    id, else by position within ``tolerance_m``), in ``current``'s order, one home each.

    Raises
    ------
    DatasetError
        Fewer than two pairs, or projections that differ.
    """
    counterpart = match_captures(homes, current, tolerance_m)
    pairs = sorted((int(c), h) for h, c in enumerate(counterpart) if c >= 0)
    if len(pairs) < 2:
        raise DatasetError(
            f"{homes.root}: {len(pairs)} capture(s) pair with {current.root}'s by id or "
            "position; homes_from needs at least two"
        )
    if homes.projection != current.projection:
        raise DatasetError(f"{homes.root}: projection differs from {current.root}'s")
    return current.subset([c for c, _ in pairs]), homes.subset([h for _, h in pairs])
