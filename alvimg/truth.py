"""The truth that scoring and the poses stage share: the poses table, spacing, true bearings.

One reader of ``poses.csv`` (:func:`read_poses_table`, file order; :func:`poses_for_dataset`,
matched to a dataset's captures by id), one definition of its columns and of a ``registered``
cell, one capture spacing (:func:`median_spacing`), the true heading of each capture
(:func:`true_headings_deg`) and the true bearing of a pair (:func:`true_bearings`). It
depends on the dataset only: every stage may import it, it imports no stage.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alvimg.conventions import compass_from_xy
from alvimg.dataset import COLUMN_RULES, Dataset, csv_records, parse_number, warn_if_radians
from alvimg.errors import AlvimgError
from alvimg.utils import logger
from alvimg.validate import DEGREES, FINITE, NON_NEGATIVE_METRES

POSES_CSV = "poses.csv"
BEARING_SD_CSV = "bearing_sd.csv"  # beside poses.csv: each pair's true-bearing sd (degrees)
POSES_COLUMNS = ("id", "x", "y", "z", "heading", "registered", "reproj_error", "observations")
_REQUIRED = ("id", "x", "y", "heading")
_NUMBERS = ("x", "y", "z", "heading", "reproj_error", "observations")
# A `registered` cell, case-insensitive; a file without the column counts every row whose x
# and y are numbers as registered.
_TRUE, _FALSE = ("1", "true", "yes"), ("0", "false", "no", "")


@dataclass
class PosesTable:
    """The rows of a ``poses.csv``, in file order; NaN where a cell is empty."""

    ids: list[str]
    xyz: np.ndarray  # (N, 3) metres, dataset frame
    heading_deg: np.ndarray  # (N,) compass degrees, clockwise from +y
    registered: np.ndarray  # (N,) bool: registered and with finite x, y
    reproj_error: np.ndarray  # (N,) mean reprojection error, pixels
    observations: np.ndarray  # (N,) keypoints with a 3-D point
    same_spot: list[str]  # the first capture of the spot each shares with others, else ""


def read_poses_table(path: str | Path) -> PosesTable:
    """Read a ``poses.csv`` (``id,x,y,z,heading,registered,reproj_error,observations``).

    Raises
    ------
    AlvimgError
        A missing or unreadable file, missing columns, a short row (a truncated file), a
        ``registered`` cell that is not 0/1/true/false/yes/no, or a non-number in a registered
        row (unregistered rows may hold anything).
    """
    path = Path(path)
    if not path.is_file():
        raise AlvimgError(f"{path}: poses file does not exist")
    try:
        rows = csv_records(path)
    except (OSError, csv.Error) as exc:
        raise AlvimgError(f"{path}: cannot read poses ({exc})") from None
    if not rows or any(c not in rows[0] for c in _REQUIRED):
        raise AlvimgError(f"{path}: expected a poses.csv with columns {', '.join(POSES_COLUMNS)}")
    n, header = len(rows), [c for c in rows[0] if c is not None]
    cols = {k: np.full(n, np.nan) for k in _NUMBERS}
    registered = np.zeros(n, bool)
    for k, row in enumerate(rows):
        line = k + 2
        if None in row or any(v is None for v in row.values()):  # csv: extra / missing cells
            n_cells = len(header) + len(row.get(None, [])) - sum(v is None for v in row.values())
            raise AlvimgError(
                f"{path}: line {line}: {n_cells} fields but the header has {len(header)} "
                f"(a truncated or damaged file?)"
            )
        cell = row.get("registered")
        if cell is None:
            registered[k] = True
        elif cell.strip().lower() in _TRUE:
            registered[k] = True
        elif cell.strip().lower() not in _FALSE:
            raise AlvimgError(
                f"{path}: line {line}: registered={cell!r} must be one of 1/0, true/false, yes/no"
            )
        for c in _NUMBERS:
            text = row.get(c) or ""
            if registered[k]:  # captures.csv's rules: finite, in range
                cols[c][k] = parse_number(text, path, line, c, COLUMN_RULES.get(c, FINITE))
            else:  # an unregistered row may hold anything; it is not used
                try:
                    cols[c][k] = float(text) if text.strip() else math.nan
                except ValueError:
                    cols[c][k] = math.nan
    registered &= np.isfinite(cols["x"]) & np.isfinite(cols["y"])
    return PosesTable(
        ids=[r["id"].strip() for r in rows],
        xyz=np.stack([cols["x"], cols["y"], cols["z"]], axis=-1),
        heading_deg=cols["heading"],
        registered=registered,
        reproj_error=cols["reproj_error"],
        observations=cols["observations"],
        same_spot=[(r.get("same_spot") or "").strip() for r in rows],
    )


@dataclass
class Poses:
    """Per-capture floor positions and headings used for scoring, in the dataset's order.

    ``heading_rad`` is the home's reference heading: the frame in which a visual or feature
    alignment (which only knows the relative rotation) is expressed in world bearings.
    """

    xy: np.ndarray  # (N, 2) metres
    heading_rad: np.ndarray  # (N,) compass radians, NaN where unknown
    ok: np.ndarray  # (N,) bool: registered / known position
    source: str  # where they came from
    # (N,) str: a label shared by captures at one spot (``poses.csv``'s same_spot), else ""
    spot: np.ndarray | None = None
    # {(id_a, id_b): sd} (both orders): sd (degrees) of each pair's true bearing, or None
    pair_sd_deg: dict | None = None
    # (N,) metres: sd of each given position (``position_sd``), or None
    position_sd_m: np.ndarray | None = None
    recovered_from_images: bool = False  # the poses came from these images (alvimg poses)
    # What ``xy`` is measured in: metres, or the capture spacing where ``alvimg poses`` had no
    # scale (its report.json: ``alignment.scale_known`` false).
    length_unit: str = "m"

    def bearing_sd_deg(self, ids, home, current) -> np.ndarray:
        """The sd (degrees) of each pair's true bearing; NaN where unknown."""
        out = np.full(len(home), np.nan)
        if self.pair_sd_deg:
            out[:] = [
                self.pair_sd_deg.get((ids[h], ids[c]), np.nan)
                for h, c in zip(home, current, strict=True)
            ]
        elif self.position_sd_m is not None:
            dist = np.linalg.norm(self.xy[home] - self.xy[current], axis=1)
            spread = np.hypot(self.position_sd_m[home], self.position_sd_m[current])
            with np.errstate(divide="ignore", invalid="ignore"):
                out[:] = np.degrees(np.arctan2(spread, dist))
        return out


def poses_for_dataset(path: str | Path, dataset: Dataset) -> Poses:
    """A ``poses.csv`` matched to the dataset's captures by id.

    Captures missing from the file or not registered are not ok (left out, with a warning);
    ids that are not captures are ignored with a warning.
    """
    table = read_poses_table(path)
    n = len(dataset)
    xy, heading, ok = np.full((n, 2), np.nan), np.full(n, np.nan), np.zeros(n, bool)
    spot = np.full(n, "", dtype=object)
    index = {cid: i for i, cid in enumerate(dataset.ids)}
    for k, cid in enumerate(table.ids):
        i = index.get(cid)
        if i is None:
            logger.warning("%s: line %d: id %r is not a capture; ignored", path, k + 2, cid)
            continue
        xy[i] = table.xyz[k, :2]
        heading[i] = np.deg2rad(table.heading_deg[k])
        ok[i] = table.registered[k]
        spot[i] = table.same_spot[k]
    missing = [dataset.ids[i] for i in np.flatnonzero(~ok)]
    if missing:
        logger.warning(
            "%s: %d capture(s) unregistered or missing, left out of scoring: %s",
            path,
            len(missing),
            ", ".join(missing[:10]) + (" ..." if len(missing) > 10 else ""),
        )
    sd = read_bearing_sd_csv(Path(path).with_name(BEARING_SD_CSV))
    # alvimg poses writes report.json beside its poses.csv: a truth recovered from the images.
    report = Path(path).with_name("report.json")
    from_images = report.is_file() or bool(sd)
    return Poses(
        xy, heading, ok, str(path), spot, sd or None, None, from_images, poses_length_unit(report)
    )


SPACING_UNIT = "spacing"  # Poses.length_unit of positions in units of the capture spacing


def poses_length_unit(report_json: Path) -> str:
    """``"m"``, or :data:`SPACING_UNIT` where the ``report.json`` that ``alvimg poses`` wrote
    beside its poses.csv says the scale is unknown (no given positions or ``spacing_m``)."""
    try:
        report = json.loads(report_json.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return "m"
    alignment = report.get("alignment") if isinstance(report, dict) else None
    known = alignment.get("scale_known", True) if isinstance(alignment, dict) else True
    return "m" if known is not False else SPACING_UNIT


def read_bearing_sd_csv(path: str | Path) -> dict:
    """``{(id_a, id_b): sd_deg}`` (both orders) of a ``bearing_sd.csv``; empty if absent."""
    path = Path(path)
    if not path.is_file():
        return {}
    out = {}
    for k, line in enumerate(path.read_text(encoding="utf-8").splitlines()[1:], start=2):
        parts = line.split(",")
        try:
            a, b, sd = parts[0], parts[1], float(parts[2])
        except (IndexError, ValueError):
            raise AlvimgError(f"{path}: line {k}: expected id_a,id_b,bearing_sd_deg") from None
        out[(a, b)] = out[(b, a)] = sd
    return out


POSITION_SD = "position_sd"  # captures.csv: sd (metres) of a given position, per axis


def position_sd_m(dataset: Dataset) -> np.ndarray | None:
    """The ``position_sd`` column (metres; NaN where empty), or None without the column.

    Raises
    ------
    DatasetError
        A cell that is not a number, or a negative one.
    """
    if POSITION_SD not in dataset.extra:
        return None
    path = dataset.root / "captures.csv"
    # Line k + 2: the header is line 1.
    col = np.array(
        [
            parse_number(text, path, k + 2, POSITION_SD, NON_NEGATIVE_METRES)
            for k, text in enumerate(dataset.extra[POSITION_SD])
        ]
    )
    return col


def true_headings_deg(dataset: Dataset) -> np.ndarray | None:
    """True headings: the ``heading_true`` column, or ``heading`` if it is ground truth."""
    if "heading_true" in dataset.extra:
        heading = dataset.number_column("heading_true", DEGREES)
        warn_if_radians(heading, f"{dataset.root / 'captures.csv'} column 'heading_true'")
        return heading
    if dataset.meta.heading_source == "ground_truth":
        return dataset.heading_deg
    return None


def true_bearings(xy, home, current) -> np.ndarray:
    """Compass bearing from each current capture to its home.

    Parameters
    ----------
    xy : ndarray of shape (N, 2)
        Capture positions (metres, world frame: x east, y north).
    home, current : ndarray of int, shape (P,)
        Capture indices of each pair.

    Returns
    -------
    ndarray of shape (P,)
        Compass bearing (rad, clockwise from north, [0, 2 pi)) from current to home.
    """
    d = xy[home] - xy[current]
    return compass_from_xy(d[:, 0], d[:, 1])


def true_bearing_deg(current_xy, home_xy) -> float | np.ndarray:
    """Compass bearing in degrees (clockwise from north, [0, 360)) from ``current_xy`` to
    ``home_xy``: the direction a perfect homing method reports, for checking one by hand.

    >>> round(float(true_bearing_deg((0.0, 0.0), (1.0, 0.0))), 6)  # home due east
    90.0
    """
    d = np.asarray(home_xy, float) - np.asarray(current_xy, float)
    return np.rad2deg(compass_from_xy(d[..., 0], d[..., 1]))


def distances_to_others(xy) -> np.ndarray:
    """Pairwise distances ``(N, N)`` of points ``(N, 2)``, inf on the diagonal."""
    xy = np.asarray(xy, dtype=float)
    d = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    return d


COINCIDENT_M = 1e-6  # positions closer than this are one place: no true bearing between them


def median_spacing(xy) -> float:
    """Median distance (metres) from each position ``(N, 2)`` to its nearest other place.

    Unknown (NaN) positions are ignored, and so are repeated captures at one place (their
    zero distance is no spacing); 0.0 when fewer than two distinct places are known.
    """
    from scipy.spatial import cKDTree

    xy = np.asarray(xy, dtype=float)
    xy = xy[np.isfinite(xy).all(axis=1)]
    if len(xy) < 2:
        return 0.0
    tree = cKDTree(xy)
    k = min(len(xy), 8)
    while True:  # the k nearest through the tree, measured exactly; more while all coincide
        _, near = tree.query(xy, k=k)
        d = np.linalg.norm(xy[:, None] - xy[near], axis=-1)
        d[d <= COINCIDENT_M] = np.inf
        nearest = d.min(axis=1)
        if k == len(xy) or np.isfinite(nearest).all():
            break
        k = min(len(xy), 4 * k)
    nearest = nearest[np.isfinite(nearest)]
    return float(np.median(nearest)) if len(nearest) else 0.0
