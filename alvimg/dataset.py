"""The dataset folder of ``docs/CONVENTIONS.md``: ``captures.csv``, ``dataset.json``, images.

:func:`load_dataset` validates a folder and returns a :class:`Dataset`; :func:`write_dataset`
writes one atomically. Every error names the file and the value that is wrong.
"""

from __future__ import annotations

import csv
import errno
import io
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from alvimg.conventions import PROJECTIONS, Projection
from alvimg.errors import DatasetError
from alvimg.utils import atomic_write_json, atomic_write_text, csv_cell, logger
from alvimg.validate import DEGREES, FINITE, Number

CAPTURES_CSV = "captures.csv"
DATASET_JSON = "dataset.json"

# The columns with a meaning; any other column is kept as per-capture metadata.
NUMERIC_COLUMNS = ("x", "y", "z", "heading", "t")
KNOWN_COLUMNS = ("image", "id", *NUMERIC_COLUMNS)
# Beyond these magnitudes a value is a unit or export error, and float rounding alone would
# move a heading by degrees (1e300 mod 360 is noise): refused with the line that has it.
_POSITION = Number(lo=-1e7, hi=1e7, unit="metres")
COLUMN_RULES = {"x": _POSITION, "y": _POSITION, "z": _POSITION, "heading": DEGREES, "t": FINITE}
# A cell may be this long (csv's own limit is 131,072 characters: a long free-text note in a
# metadata column would stop the whole table).
MAX_CELL_CHARS = 2**31 - 1

# dataset.json keys of the conventions, plus alvimg's extensions (never required).
# heading_source for a heading column that is a bearing of travel, not the camera's front (a
# GPS image direction computed from the track): the rotation average reads it with the
# images' direction of travel (alvimg.pairs.rotation_average).
TRAVEL_SOURCE = "travel"
DATASET_KEYS = {
    "projection": "equirectangular or cylindrical",
    "vertical_fov_deg": "[bottom, top] latitude of the image edges, degrees",
    "name": "a short name",
    "description": "free text",
    "heading_source": "where the heading column comes from, e.g. compass, ground_truth or "
    "travel (a bearing of travel, e.g. a GPS image direction computed from the track)",
    "home": "a capture id used as the default goal",
    # alvimg extensions
    "provenance": "how the dataset was made (free-form object)",
    "labels": "files with per-capture ground-truth labels (free-form object)",
}


@dataclass(frozen=True)
class DatasetMeta:
    """The contents of ``dataset.json`` with defaults filled in."""

    projection: Projection = field(default_factory=Projection)  # pixel <-> bearing mapping
    name: str = ""  # short name; defaults to the folder name
    description: str = ""  # free text
    heading_source: str = ""  # e.g. "compass", "ground_truth"
    home: str | None = None  # default goal capture id
    provenance: dict = field(default_factory=dict)  # how the dataset was made
    labels: dict = field(default_factory=dict)  # ground-truth label files

    def to_json(self) -> dict:
        out: dict = self.projection.to_json()
        for key in ("name", "description", "heading_source", "home"):
            value = getattr(self, key)
            if value:
                out[key] = value
        if self.provenance:
            out["provenance"] = self.provenance
        if self.labels:
            out["labels"] = self.labels
        return out


@dataclass
class Dataset:
    """A validated dataset folder. Per-capture arrays share one order; NaN means unknown.

    Attributes
    ----------
    root : Path
        The dataset folder.
    ids : list of str
        Unique capture names.
    images : list of str
        Image paths relative to ``root``, as written in ``captures.csv``.
    x, y, z : ndarray of shape (N,)
        Position in metres, world frame (x east, y north, z up).
    heading_deg : ndarray of shape (N,)
        Compass heading of the camera's forward direction, degrees clockwise from north.
    t : ndarray of shape (N,)
        Timestamp in seconds.
    extra : dict of str -> list of str
        Any other column of ``captures.csv``, as text.
    meta : DatasetMeta
    """

    root: Path
    ids: list[str]
    images: list[str]
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    heading_deg: np.ndarray
    t: np.ndarray
    extra: dict[str, list[str]] = field(default_factory=dict)
    meta: DatasetMeta = field(default_factory=DatasetMeta)

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def projection(self) -> Projection:
        return self.meta.projection

    @property
    def name(self) -> str:
        return self.meta.name or self.root.name

    @property
    def positions_xy(self) -> np.ndarray:
        """Floor-plane positions ``(N, 2)`` in metres; NaN where unknown."""
        return np.stack([self.x, self.y], axis=-1)

    @property
    def has_positions(self) -> np.ndarray:
        """Bool ``(N,)``: both x and y are known."""
        return np.isfinite(self.x) & np.isfinite(self.y)

    @property
    def has_heading(self) -> np.ndarray:
        """Bool ``(N,)``: the heading is known."""
        return np.isfinite(self.heading_deg)

    def image_path(self, i: int) -> Path:
        """Path of capture ``i``'s image: ``root / images[i]``."""
        return self.root / self.images[i]

    def index(self, capture_id: str) -> int:
        """The position of a capture id; a :class:`DatasetError` naming the file if absent."""
        try:
            return self.ids.index(capture_id)
        except ValueError:
            raise DatasetError(
                f"{self.root / CAPTURES_CSV}: no capture with id {capture_id!r} "
                f"(ids are e.g. {', '.join(self.ids[:5])})"
            ) from None

    def column(self, name: str) -> np.ndarray | list[str]:
        """A numeric column as an array, or an extra column as text."""
        if name in NUMERIC_COLUMNS:
            return getattr(self, "heading_deg" if name == "heading" else name)
        if name in self.extra:
            return self.extra[name]
        raise KeyError(name)

    def number_column(self, name: str, rule: Number = FINITE) -> np.ndarray:
        """Column ``name`` as float64 (empty cells NaN), each cell checked by ``rule``; a text
        cell is a :class:`DatasetError` naming the file, the column and the capture."""
        if name in NUMERIC_COLUMNS:
            return self.column(name)
        if name not in self.extra:
            raise DatasetError(
                f"{self.root / CAPTURES_CSV}: no column {name!r} (extra columns: "
                f"{', '.join(self.extra) or 'none'})"
            )
        return np.array(
            [
                parse_number(
                    text, self.root / CAPTURES_CSV, i + 2, f"{name} (capture {cid!r})", rule
                )
                for i, (cid, text) in enumerate(zip(self.ids, self.extra[name], strict=True))
            ],
            dtype=float,
        )

    def subset(self, indices) -> Dataset:
        """A dataset of the given capture indices, in that order (same root and meta)."""
        idx = [int(i) for i in indices]
        return Dataset(
            root=self.root,
            ids=[self.ids[i] for i in idx],
            images=[self.images[i] for i in idx],
            x=self.x[idx],
            y=self.y[idx],
            z=self.z[idx],
            heading_deg=self.heading_deg[idx],
            t=self.t[idx],
            extra={k: [v[i] for i in idx] for k, v in self.extra.items()},
            meta=self.meta,
        )

    def rows(self) -> list[dict]:
        """``captures.csv`` rows as dicts (for writing a copy or a subset)."""
        out = []
        for i in range(len(self)):
            row = {"id": self.ids[i], "image": self.images[i]}
            for col in NUMERIC_COLUMNS:
                row[col] = self.column(col)[i]
            for k, v in self.extra.items():
                row[k] = v[i]
            out.append(row)
        return out


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------
def load_meta(root: Path) -> DatasetMeta:
    """Read and validate ``dataset.json`` (all keys optional; the file itself optional)."""
    path = root / DATASET_JSON
    if not path.exists():
        return DatasetMeta(name=root.name)
    if not path.is_file():
        raise DatasetError(f"{path}: not a file (dataset.json must be a JSON object file)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from None
    except RecursionError:
        raise DatasetError(f"{path}: not a dataset.json (nested too deeply to read)") from None
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read ({exc.strerror})") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object, got {type(data).__name__}")
    unknown = sorted(set(data) - set(DATASET_KEYS))
    if unknown:
        raise DatasetError(
            f"{path}: unknown key(s) {unknown}; known keys are {sorted(DATASET_KEYS)}"
        )
    kind = data.get("projection", "equirectangular")
    if kind not in PROJECTIONS:
        raise DatasetError(
            f"{path}: projection={kind!r} must be 'equirectangular' or 'cylindrical'"
        )
    if "vertical_fov_deg" in data:
        fov = data["vertical_fov_deg"]
        ok = (
            isinstance(fov, list)
            and len(fov) == 2
            and all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in fov)
        )
        if not ok:
            raise DatasetError(f"{path}: vertical_fov_deg={fov!r} must be [bottom, top] degrees")
    elif kind == "cylindrical":
        raise DatasetError(f"{path}: a cylindrical dataset needs vertical_fov_deg [lo, hi]")
    else:
        fov = [-90.0, 90.0]
    try:
        projection = Projection(kind, tuple(fov))
    except ValueError as exc:
        raise DatasetError(f"{path}: {exc}") from None
    for key in ("name", "description", "heading_source", "home"):
        if key in data and not isinstance(data[key], str):
            raise DatasetError(f"{path}: {key}={data[key]!r} must be a string")
    for key in ("provenance", "labels"):
        if key in data and not isinstance(data[key], dict):
            raise DatasetError(f"{path}: {key} must be a JSON object")
    return DatasetMeta(
        projection=projection,
        name=data.get("name", root.name),
        description=data.get("description", ""),
        heading_source=data.get("heading_source", ""),
        home=data.get("home"),
        provenance=data.get("provenance", {}),
        labels=data.get("labels", {}),
    )


def parse_number(
    text: str, path: Path, line: int, column: str, rule: Number | None = FINITE
) -> float:
    """One table cell as a float: empty is NaN (unknown); anything else must be a number.

    Raises :class:`DatasetError` naming ``path``, ``line``, ``column`` and the text. ``rule``
    (:mod:`alvimg.validate`; the ``captures.csv`` rule refuses "nan" and "inf") checks the
    number; None takes any float, "nan" included (a log's own "unknown").
    """
    text = text.strip()
    if text == "":
        return math.nan
    try:
        value = float(text)
    except ValueError:
        shown = text if len(text) <= 40 else text[:40] + "..."
        raise DatasetError(f"{path}: line {line}: {column}={shown!r} is not a number") from None
    why = None if rule is None else rule.problem(value)
    if why is not None:
        what = (
            "is not finite (leave the cell empty for an unknown value)"
            if not math.isfinite(value)
            else f"is out of range: it {why}"
        )
        raise DatasetError(f"{path}: line {line}: {column}={text!r} {what}")
    return value


_WARNED_RADIANS: set[str] = set()


def warn_if_radians(heading_deg: np.ndarray, where: str) -> bool:
    """Warn when headings look like radians: at least 3 known, all within [0, 2 pi] and
    spread over more than a radian (degrees that tight would all face one way). Returns
    whether it warned."""
    known = heading_deg[np.isfinite(heading_deg)]
    if len(known) < 3 or known.min() < 0 or known.max() > 2 * math.pi:
        return False
    if known.max() - known.min() <= 1.0 or where in _WARNED_RADIANS:
        return False
    _WARNED_RADIANS.add(where)  # once per column and process (read by several stages)
    logger.warning(
        "%s: every heading lies within [0, 2 pi] (%.3g to %.3g): are they radians? "
        "Headings are degrees clockwise from north (docs/CONVENTIONS.md)",
        where,
        known.min(),
        known.max(),
    )
    return True


def not_a_file(path: Path) -> str:
    """Why ``path`` is not a readable file, in words: a symlink loop, a folder, or missing."""
    try:
        path.resolve(strict=True)
    except RuntimeError:  # a symlink loop before Python 3.13
        return "is a symlink loop"
    except OSError as exc:
        return "is a symlink loop" if exc.errno == errno.ELOOP else "does not exist"
    return "is a folder, not a file" if path.is_dir() else "is not a regular file"


def read_table_text(path: Path) -> str:
    """A text table a user or a tool wrote (CSV, TUM lists): UTF-8 (a BOM is dropped), else
    Latin-1 with a warning naming the file (Windows tools save cp1252/Latin-1, in which every
    byte is a character, so the table is still read; only accents may be wrong)."""
    data = path.read_bytes()
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        logger.warning(
            "%s: not UTF-8 (byte 0x%02x at offset %d); read as Latin-1",
            path,
            data[exc.start],
            exc.start,
        )
        return data.decode("latin-1")


def csv_rows(text: str, **kw) -> list[list[str]]:
    """The rows of CSV ``text`` (``kw`` are :func:`csv.reader`'s), long cells allowed."""
    _allow_long_cells()
    return list(csv.reader(io.StringIO(text), **kw))


def csv_records(path: Path) -> list[dict]:
    """The rows of CSV file ``path`` as dicts (:class:`csv.DictReader`'s, missing cells None),
    read by :func:`read_table_text`, long cells allowed."""
    _allow_long_cells()
    return list(csv.DictReader(io.StringIO(read_table_text(path))))


def _allow_long_cells() -> None:
    if csv.field_size_limit() < MAX_CELL_CHARS:
        csv.field_size_limit(MAX_CELL_CHARS)


def load_dataset(path: str | Path, check_images: bool = True) -> Dataset:
    """Read and validate a dataset folder (or the path of its ``captures.csv``).

    Raises :class:`DatasetError` naming the file and the problem: no ``captures.csv``, no
    ``image`` column, an empty table, a non-numeric or non-finite number, a duplicate id, an
    image path that is absolute, leaves the folder or (with ``check_images``) does not exist.
    Image contents are checked when they are read (``alvimg.loading``).
    """
    path = Path(path)
    root = path.parent if path.name == CAPTURES_CSV else path
    csv_path = root / CAPTURES_CSV
    if not root.exists():
        raise DatasetError(f"{root}: no such dataset folder")
    if not root.is_dir():
        raise DatasetError(f"{root}: not a folder (a dataset is a folder with {CAPTURES_CSV})")
    if not csv_path.is_file():
        raise DatasetError(f"{csv_path}: missing; a dataset folder needs a {CAPTURES_CSV}")
    meta = load_meta(root)
    reader = iter(csv_rows(read_table_text(csv_path)))
    try:
        header = next(reader)
    except StopIteration:
        raise DatasetError(f"{csv_path}: empty file (expected a header row with 'image')") from None
    header = [h.strip() for h in header]
    if "image" not in header:
        raise DatasetError(f"{csv_path}: no 'image' column (header is {header})")
    dupes = sorted({h for h in header if header.count(h) > 1})
    if dupes:
        raise DatasetError(f"{csv_path}: duplicate column(s) {dupes}")
    col = {h: i for i, h in enumerate(header)}
    ids, images = [], []
    numbers = {c: [] for c in NUMERIC_COLUMNS}
    extra_cols = [h for h in header if h not in KNOWN_COLUMNS]
    extra = {h: [] for h in extra_cols}
    for line, row in enumerate(reader, start=2):
        if not row or all(not cell.strip() for cell in row):
            continue
        if len(row) != len(header):
            raise DatasetError(
                f"{csv_path}: line {line}: {len(row)} fields but the header has {len(header)}"
            )
        image = row[col["image"]].strip()
        if not image:
            raise DatasetError(f"{csv_path}: line {line}: empty image path")
        rel = Path(image)
        if rel.is_absolute():
            raise DatasetError(
                f"{csv_path}: line {line}: image {image!r} is absolute; paths must be relative "
                f"to the dataset folder"
            )
        # The path itself must stay in the folder ("../x" is refused); a symlink in it may
        # point anywhere (a shared image store is a normal layout).
        if os.path.normpath(rel).split(os.sep)[0] == os.pardir:
            raise DatasetError(
                f"{csv_path}: line {line}: image {image!r} points outside the dataset folder ('..'); "
                "paths must stay inside it (a symlink inside it may point elsewhere)"
            )
        full = root / rel
        if check_images and not full.is_file():
            raise DatasetError(f"{csv_path}: line {line}: image {image!r} {not_a_file(full)}")
        images.append(image)
        cid = row[col["id"]].strip() if "id" in col else ""
        ids.append(cid or rel.stem)
        for c in NUMERIC_COLUMNS:
            cell = row[col[c]] if c in col else ""
            numbers[c].append(parse_number(cell, csv_path, line, c, COLUMN_RULES[c]))
        for h in extra_cols:
            extra[h].append(row[col[h]])
    if not ids:
        raise DatasetError(f"{csv_path}: no captures (the table has only a header)")
    seen: dict[str, int] = {}
    for i, cid in enumerate(ids):
        if cid in seen:
            raise DatasetError(
                f"{csv_path}: duplicate capture id {cid!r} (rows {seen[cid] + 2} and {i + 2}"
                f"{'' if 'id' in col else '; ids default to the image file stem'})"
            )
        seen[cid] = i
    if meta.home is not None and meta.home not in seen:
        raise DatasetError(f"{root / DATASET_JSON}: home={meta.home!r} is not a capture id")
    warn_if_radians(np.array(numbers["heading"]), f"{csv_path} column 'heading'")
    return Dataset(
        root=root,
        ids=ids,
        images=images,
        x=np.array(numbers["x"]),
        y=np.array(numbers["y"]),
        z=np.array(numbers["z"]),
        heading_deg=np.array(numbers["heading"]),
        t=np.array(numbers["t"]),
        extra=extra,
        meta=meta,
    )


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------
def _format_cell(value) -> str:
    if isinstance(value, (float, np.floating)) and math.isfinite(value):
        return repr(float(round(float(value), 9)))
    return csv_cell(value)


def captures_csv_text(rows: list[dict], columns: list[str] | None = None) -> str:
    """CSV text of capture rows; the columns default to the known ones present, then extras."""
    if columns is None:
        present = {k for row in rows for k in row}
        columns = [c for c in ("id", "image", *NUMERIC_COLUMNS) if c in present]
        columns += sorted(present - set(columns))
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_format_cell(row.get(c)) for c in columns])
    return buf.getvalue()


def write_dataset(
    root: str | Path,
    rows: list[dict],
    meta: DatasetMeta | None = None,
    columns: list[str] | None = None,
) -> Path:
    """Write ``captures.csv`` and ``dataset.json`` into ``root`` atomically.

    ``rows`` are dicts with at least ``image`` (relative path; the images are written by the
    caller). Numbers are written with 9 decimals, NaN/None as empty cells.
    """
    root = Path(root)
    for i, row in enumerate(rows):
        if "image" not in row:
            raise DatasetError(f"{root / CAPTURES_CSV}: row {i} has no 'image'")
    atomic_write_text(root / CAPTURES_CSV, captures_csv_text(rows, columns))
    atomic_write_json(root / DATASET_JSON, (meta or DatasetMeta(name=root.name)).to_json())
    return root
