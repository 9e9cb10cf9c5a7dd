"""What ``alvimg poses`` recovered (:class:`PosesResult`) and its ``poses.csv``."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from alvimg.dataset import captures_csv_text
from alvimg.truth import POSES_COLUMNS, POSES_CSV
from alvimg.utils import atomic_write_text

# What alvimg poses writes: the columns every poses.csv reader knows, then same_spot.
WRITTEN_COLUMNS = (*POSES_COLUMNS, "same_spot")


@dataclass
class PosesResult:
    """Recovered poses of every capture, in the dataset frame, and where they were written.

    Attributes
    ----------
    ids : list of str
        Capture ids, in ``captures.csv`` order.
    xyz : ndarray of shape (N, 3)
        Camera centres, dataset frame (metres, or units of the capture spacing when the scale is
        unknown); NaN where not registered.
    heading_rad : ndarray of shape (N,)
        Compass heading of each camera's forward direction, clockwise from +y; NaN where not
        registered.
    registered : ndarray of bool, shape (N,)
    reproj_error_px : ndarray of shape (N,)
        Mean reprojection error of each registered capture's observations, panorama pixels.
    observations : ndarray of int, shape (N,)
        Number of the capture's keypoints with a 3-D point.
    world_from_cam : ndarray of shape (N, 3, 3)
        Camera-to-world rotations (alvimg camera frame x right, y forward, z up); NaN where not
        registered.
    same_spot : list of str
        For a capture at one spot with others (no parallax between their images), the id of
        the first of them; "" otherwise.
    out : Path
        The output folder; ``poses_csv``, ``model_dir``, ``plot`` and ``report`` lie in it.
    report : dict
        The contents of ``report.json``.
    """

    ids: list[str]
    xyz: np.ndarray
    heading_rad: np.ndarray
    registered: np.ndarray
    reproj_error_px: np.ndarray
    observations: np.ndarray
    world_from_cam: np.ndarray
    out: Path
    same_spot: list[str] = field(default_factory=list)
    report: dict = field(default_factory=dict)

    @property
    def poses_csv(self) -> Path:
        return self.out / POSES_CSV

    @property
    def model_dir(self) -> Path:
        return self.out / "sparse"

    @property
    def plot(self) -> Path:
        return self.out / "poses.png"


def write_poses_csv(result: PosesResult) -> Path:
    rows = []
    for i, cid in enumerate(result.ids):
        ok = bool(result.registered[i])
        rows.append(
            {
                "id": cid,
                "x": result.xyz[i, 0],
                "y": result.xyz[i, 1],
                "z": result.xyz[i, 2],
                "heading": math.degrees(result.heading_rad[i]) if ok else None,
                "registered": int(ok),
                "reproj_error": result.reproj_error_px[i] if ok else None,
                "observations": int(result.observations[i]) if ok else None,
                "same_spot": result.same_spot[i] if result.same_spot else "",
            }
        )
    return atomic_write_text(result.poses_csv, captures_csv_text(rows, list(WRITTEN_COLUMNS)))
