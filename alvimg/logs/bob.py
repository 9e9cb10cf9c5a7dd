"""bob_robotics ImageDatabase folders (route and grid databases, image files or one video).

``database_entries.csv`` has header names separated by ", " and is matched by name: ``X [mm]``,
``Y [mm]``, ``Z [mm]``, ``Heading [degrees]`` and ``Filename`` (or ``Frame`` for a video
database); every other column (``Grid X``, ``Pitch [degrees]``, ``Timestamp [ms]``...) is kept
as per-capture metadata. ``database_metadata.yaml`` is OpenCV FileStorage YAML, read with
``cv2.FileStorage``. The format itself fixes no zero or sign for the heading; bob_robotics'
route code (``RouteContinuous``: yaw = 90 deg + atan2(y0 - y1, x1 - x0)) writes the direction of
travel measured clockwise from +y, a compass heading, so the default is zero = north,
clockwise. Other conventions: the compass heading is ``bob_heading_zero_deg + h`` (clockwise)
or ``bob_heading_zero_deg - h`` (counter-clockwise).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from alvimg.dataset import DatasetMeta, csv_rows, parse_number, read_table_text
from alvimg.errors import AlvimgError
from alvimg.logs.common import (
    Frame,
    ImportSettings,
    TopicInfo,
    copy_file,
    write_frames,
    write_png,
)

ENTRIES = "database_entries.csv"
METADATA = "database_metadata.yaml"
POSITION_COLUMNS = ("X [mm]", "Y [mm]", "Z [mm]")
HEADING_COLUMN = "Heading [degrees]"
TIMESTAMP_COLUMN = "Timestamp [ms]"


def is_bob_database(path: Path) -> bool:
    return path.is_dir() and (path / ENTRIES).is_file()


def read_metadata(path: Path) -> dict:
    """``metadata:`` of ``database_metadata.yaml`` as plain Python values ({} if no file)."""
    import cv2

    file = path / METADATA
    if not file.is_file():
        return {}
    try:
        fs = cv2.FileStorage(str(file), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise AlvimgError(f"{file}: not OpenCV FileStorage YAML ({exc.msg.strip()})") from None
    try:
        node = fs.getNode("metadata")
        return _from_node(node) if not node.empty() else {}
    finally:
        fs.release()


def _from_node(node):
    if node.isMap() and {"rows", "cols", "data"} <= set(node.keys()):  # an opencv-matrix
        return node.mat().tolist()
    if node.isMap():
        return {k: _from_node(node.getNode(k)) for k in node.keys()}
    if node.isSeq():
        return [_from_node(node.at(i)) for i in range(node.size())]
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return float(node.real())
    if node.isString():
        return node.string()
    return None


def read_entries(path: Path) -> tuple[list[str], list[list[str]]]:
    """Header (trimmed names) and rows of ``database_entries.csv``."""
    file = path / ENTRIES
    rows = [
        r
        for r in csv_rows(read_table_text(file), skipinitialspace=True)
        if any(c.strip() for c in r)
    ]
    if not rows:
        raise AlvimgError(f"{file}: empty file (expected a header row)")
    header = [h.strip() for h in rows[0]]
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise AlvimgError(
                f"{file}: line {line}: {len(row)} fields but the header has {len(header)}"
            )
    return header, [[c.strip() for c in r] for r in rows[1:]]


def _number(text: str, file: Path, line: int, column: str) -> float:
    # Unlike captures.csv, a database cell may hold "nan" for an unknown value.
    return parse_number(text, file, line, column, rule=None)


def _needs_unwrapping(metadata: dict) -> bool:
    """bob_robotics' own rule: ``needsUnwrapping`` if given, else ``camera.isPanoramic``."""
    if metadata.get("needsUnwrapping") is not None:
        return bool(metadata["needsUnwrapping"])
    camera = metadata.get("camera")
    return bool(isinstance(camera, dict) and camera.get("isPanoramic"))


def list_bob(path: Path) -> list[TopicInfo]:
    header, rows = read_entries(path)
    kind = read_metadata(path).get("type", "unknown type")
    return [
        TopicInfo(
            ENTRIES,
            f"bob_robotics ImageDatabase ({kind}): {', '.join(header)}",
            len(rows),
            "image+heading+position",
        )
    ]


def import_bob(path: Path, out: Path, settings: ImportSettings, meta: DatasetMeta) -> Path:
    """Import a bob_robotics ImageDatabase folder into the dataset folder ``out``."""
    file = path / ENTRIES
    header, rows = read_entries(path)
    metadata = read_metadata(path)
    video = metadata.get("videoFile")
    needed = [*POSITION_COLUMNS, HEADING_COLUMN, "Frame" if video else "Filename"]
    missing = [c for c in needed if c not in header]
    if missing:
        raise AlvimgError(f"{file}: missing column(s) {missing}; the header has {header}")
    if _needs_unwrapping(metadata):
        raise AlvimgError(
            f"{path / METADATA}: the images are raw panoramic-camera images (needsUnwrapping, "
            f"or camera.isPanoramic without it), not unwrapped panoramas; unwrap them first "
            f"(e.g. with bob_robotics' image_database_unwrapper)"
        )
    col = {h: i for i, h in enumerate(header)}
    extra_cols = [h for h in header if h not in needed]
    sign = 1.0 if settings.bob_heading_clockwise else -1.0
    frames = []
    for line, row in enumerate(rows, start=2):
        xyz_mm = [_number(row[col[c]], file, line, c) for c in POSITION_COLUMNS]
        h_deg = _number(row[col[HEADING_COLUMN]], file, line, HEADING_COLUMN)
        t_ms = (
            _number(row[col[TIMESTAMP_COLUMN]], file, line, TIMESTAMP_COLUMN)
            if TIMESTAMP_COLUMN in col
            else math.nan
        )
        heading = np.deg2rad(settings.bob_heading_zero_deg + sign * h_deg)
        frame = Frame(
            t=t_ms / 1000.0,
            name="",
            suffix=".png",
            write=None,
            extra={h: row[col[h]] for h in extra_cols},
            xyz=tuple(np.asarray(xyz_mm) / 1000.0),
            heading_rad=float(heading) if np.isfinite(heading) else None,
        )
        if video:
            index = _number(row[col["Frame"]], file, line, "Frame")
            if not np.isfinite(index) or index < 0 or index != int(index):
                raise AlvimgError(
                    f"{file}: line {line}: Frame={row[col['Frame']]!r} is not a video frame number"
                )
            frame.name = f"frame_{int(index):06d}"
        else:
            src = path / row[col["Filename"]]
            if not src.is_file():
                raise AlvimgError(f"{file}: line {line}: image {row[col['Filename']]!r} not found")
            frame.name, frame.suffix, frame.write = src.stem, src.suffix, copy_file(src)
        frames.append(frame)
    if video:
        _attach_video_frames(path / video, frames, file)
    provenance = dict(meta.provenance)
    provenance["bob_metadata"] = metadata
    meta = DatasetMeta(name=meta.name, heading_source="bob_robotics", provenance=provenance)
    return write_frames(
        out, frames, {}, settings, meta, total=len(frames), frames_have_positions=True
    )


def _attach_video_frames(video: Path, frames: list[Frame], file: Path) -> None:
    """Give video-database frames a writer: the video is decoded once, in order.

    The decoded frames are held in memory until written: fine for the short routes bob
    records, not for hours of video.
    """
    import cv2

    wanted = {int(f.name.split("_")[1]): f for f in frames}
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise AlvimgError(f"{video}: OpenCV cannot open the database's video")
    try:
        last = max(wanted)
        for index in range(last + 1):
            ok, image = cap.read()
            if not ok:
                break
            if index in wanted:
                wanted[index].write = write_png(image)
    finally:
        cap.release()
    absent = sorted(i for i, f in wanted.items() if f.write is None)
    if absent:
        raise AlvimgError(f"{file}: frame(s) {absent[:5]} are beyond the end of {video.name}")
