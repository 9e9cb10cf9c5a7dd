"""A disturbed compass: a copy of a dataset whose ``heading`` column a wrong compass wrote.

Real compasses are wrong indoors (steel, motors and wiring turn them by tens of degrees).
:func:`disturb_compass` writes such a column from the true headings: every capture gets
Gaussian noise, and a seeded fraction of them a large extra offset of random sign. The truth
stays in ``heading_true`` for scoring, and the captures given an offset are returned, so a
test can check that the compass health summary names them.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from alvimg.errors import DatasetError


@dataclass(frozen=True)
class CompassDisturbance:
    """How the heading column is disturbed (degrees; the issue's held-out case)."""

    noise_sd_deg: float = 3.0  # every capture: Gaussian noise of this sd
    off_fraction: float = 0.3  # this fraction of the captures (rounded) also gets an offset
    off_range_deg: tuple[float, float] = (25.0, 40.0)  # |offset| drawn uniformly in this range
    seed: int = 0


def disturb_compass(
    source, out_dir, disturbance: CompassDisturbance = CompassDisturbance()
) -> dict[str, float]:
    """Copy the dataset ``source`` to ``out_dir`` with a disturbed ``heading`` column.

    The images are hard-linked where the file system allows (else copied); ``heading_true``
    holds the true heading (the source's ``heading_true``, or its ``heading`` when the
    source's ``heading_source`` is ``ground_truth``), ``heading`` the disturbed one.

    Returns
    -------
    offsets : dict
        Capture id -> the extra offset (degrees) of each capture given one (the noise aside).
    """
    from alvimg.dataset import load_dataset, write_dataset
    from alvimg.truth import true_headings_deg

    d = disturbance
    dataset = load_dataset(source)
    truth = true_headings_deg(dataset)
    if truth is None or not np.isfinite(truth).all():
        raise DatasetError(
            f"{dataset.root / 'captures.csv'}: a disturbed compass needs the true heading of "
            f"every capture (heading_true, or heading_source=ground_truth)"
        )
    rng = np.random.default_rng(d.seed)
    n = len(dataset)
    off = np.zeros(n)
    chosen = rng.choice(n, size=int(round(d.off_fraction * n)), replace=False)
    off[chosen] = rng.uniform(*d.off_range_deg, size=len(chosen)) * rng.choice(
        [-1.0, 1.0], size=len(chosen)
    )
    heading = (truth + rng.normal(0.0, d.noise_sd_deg, n) + off) % 360.0
    out = Path(out_dir)
    rows = dataset.rows()
    for row, h, t in zip(rows, heading.tolist(), truth.tolist(), strict=True):
        row["heading"], row["heading_true"] = h, t
    for image in dataset.images:
        target = out / image
        target.parent.mkdir(parents=True, exist_ok=True)
        if not target.exists():
            try:
                os.link(dataset.root / image, target)
            except OSError:
                shutil.copy2(dataset.root / image, target)
    write_dataset(out, rows, replace(dataset.meta, name=out.name, heading_source="compass"))
    return {dataset.ids[i]: float(off[i]) for i in sorted(chosen.tolist())}
