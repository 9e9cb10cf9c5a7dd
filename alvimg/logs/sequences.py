"""Image sequence folders with time-stamped poses: TUM RGB-D and EuRoC (ASL ``mav0/``) layouts.

- TUM: ``rgb.txt`` = ``timestamp filename`` (seconds), ``groundtruth.txt`` =
  ``timestamp tx ty tz qx qy qz qw`` (quaternion w LAST); whitespace-separated, ``#`` comments.
- EuRoC: ``mav0/cam0/data.csv`` = ``#timestamp [ns],filename`` with the images in
  ``mav0/cam0/data/``; ``mav0/state_groundtruth_estimate0/data.csv`` = ``#timestamp, p x, p y,
  p z, q w, q x, q y, q z, ...`` (quaternion w FIRST).

Poses are read as body poses in a z-up world: heading = 90 deg - yaw of the quaternion for
REP-103 bodies (x forward; the default), or the floor bearing of the optical axis with
``forward_axis="z"`` (TUM's ground truth is of the camera's optical frame); position =
(tx, ty, tz). Poses are paired with image stamps like bag messages (interpolated or
nearest, within ``tolerance_s``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from alvimg.dataset import DatasetMeta, read_table_text
from alvimg.errors import AlvimgError
from alvimg.logs.common import Frame, ImportSettings, TopicInfo, Track, copy_file, write_frames
from alvimg.logs.headings import compass_from_quaternion
from alvimg.utils import logger

TUM_IMAGES, TUM_POSES = "rgb.txt", "groundtruth.txt"
EUROC_IMAGES = Path("cam0") / "data.csv"
EUROC_POSES = Path("state_groundtruth_estimate0") / "data.csv"


def is_tum(path: Path) -> bool:
    return path.is_dir() and (path / TUM_IMAGES).is_file()


def _euroc_root(path: Path) -> Path | None:
    """The ``mav0`` folder of a EuRoC sequence given it or its parent."""
    for root in (path / "mav0", path):
        if (root / EUROC_IMAGES).is_file():
            return root
    return None


def is_euroc(path: Path) -> bool:
    return path.is_dir() and _euroc_root(path) is not None


def _table(file: Path, delimiter: str | None, min_fields: int) -> list[tuple[int, list[str]]]:
    """``(line number, fields)`` of a text table, comments (``#``) and blank lines skipped;
    checks the field count."""
    rows = []
    for line, text in enumerate(read_table_text(file).splitlines(), start=1):
        text = text.strip()
        if not text or text.startswith("#"):
            continue
        fields = [f.strip() for f in (text.split(delimiter) if delimiter else text.split())]
        if len(fields) < min_fields:
            raise AlvimgError(
                f"{file}: line {line}: {len(fields)} fields, expected at least {min_fields}"
            )
        rows.append((line, fields))
    return rows


def _numbers(rows: list[tuple[int, list[str]]], file: Path, count: int, kind=float) -> np.ndarray:
    """The first ``count`` fields of every row as ``kind`` (float, or int for nanosecond
    stamps), shape ``(len(rows), count)``; a bad field is an error naming its line."""
    out = []
    for line, fields in rows:
        try:
            out.append([kind(v) for v in fields[:count]])
        except ValueError:
            raise AlvimgError(
                f"{file}: line {line}: {' '.join(fields[:count])!r} are not all numbers"
            ) from None
    return np.array(out, dtype=np.int64 if kind is int else float).reshape(-1, count)


def _pose_track(file: Path, t_s, xyz, quat_xyzw, forward_axis: str) -> Track:
    heading = compass_from_quaternion(*quat_xyzw.T, forward_axis=forward_axis)
    track = Track(str(file))
    track.t, track.heading_rad, track.xyz = list(t_s), list(heading), [tuple(p) for p in xyz]
    return track


def _images(root: Path, file: Path, t_s, names: list[str]) -> list[Frame]:
    frames = []
    for t, name in zip(t_s, names, strict=True):
        src = root / name
        if not src.is_file():
            raise AlvimgError(f"{file}: image {name!r} not found under {root}")
        frames.append(Frame(float(t), src.stem, src.suffix, copy_file(src)))
    return frames


def _import(path, out, settings, meta, frames, track, heading_source) -> Path:
    if track is None:
        logger.warning("%s: no ground-truth poses: headings and positions left empty", path)
    meta = DatasetMeta(
        name=meta.name, heading_source=heading_source if track else "", provenance=meta.provenance
    )
    return write_frames(
        out, frames, {"heading": track, "position": track}, settings, meta, total=len(frames)
    )


def import_tum(path: Path, out: Path, settings: ImportSettings, meta: DatasetMeta) -> Path:
    """Import a TUM RGB-D style folder (``rgb.txt``, optional ``groundtruth.txt``)."""
    file = path / TUM_IMAGES
    rows = _table(file, None, 2)
    frames = _images(path, file, _numbers(rows, file, 1)[:, 0], [f[1] for _, f in rows])
    track = None
    if (path / TUM_POSES).is_file():
        gt = _numbers(_table(path / TUM_POSES, None, 8), path / TUM_POSES, 8)
        track = _pose_track(
            path / TUM_POSES, gt[:, 0], gt[:, 1:4], gt[:, 4:8], settings.forward_axis
        )
    return _import(path, out, settings, meta, frames, track, "ground_truth")


def import_euroc(path: Path, out: Path, settings: ImportSettings, meta: DatasetMeta) -> Path:
    """Import a EuRoC (ASL) sequence: ``mav0/cam0`` images, state ground truth poses."""
    root = _euroc_root(path)
    file = root / EUROC_IMAGES
    rows = _table(file, ",", 2)
    t_ns = _numbers(rows, file, 1, int)[:, 0]
    frames = _images(root / "cam0" / "data", file, t_ns * 1e-9, [f[1] for _, f in rows])
    track = None
    if (root / EUROC_POSES).is_file():
        poses = _table(root / EUROC_POSES, ",", 8)
        gt = _numbers(poses, root / EUROC_POSES, 8)
        t_s = _numbers(poses, root / EUROC_POSES, 1, int)[:, 0] * 1e-9
        wxyz = gt[:, 4:8]
        track = _pose_track(
            root / EUROC_POSES, t_s, gt[:, 1:4], wxyz[:, [1, 2, 3, 0]], settings.forward_axis
        )
    return _import(path, out, settings, meta, frames, track, "ground_truth")


def list_sequence(path: Path, kind: str) -> list[TopicInfo]:
    if kind == "tum":
        files = [
            (path / TUM_IMAGES, "TUM images", "image"),
            (path / TUM_POSES, "TUM poses (tx ty tz qx qy qz qw)", "heading+position"),
        ]
    else:
        root = _euroc_root(path)
        files = [
            (root / EUROC_IMAGES, "EuRoC images", "image"),
            (root / EUROC_POSES, "EuRoC poses (p xyz, q wxyz)", "heading+position"),
        ]
    return [
        TopicInfo(
            str(f.relative_to(path)), what, len(_table(f, None if kind == "tum" else ",", 1)), role
        )
        for f, what, role in files
        if f.is_file()
    ]
