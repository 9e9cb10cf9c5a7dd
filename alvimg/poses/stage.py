"""Poses from the panoramas themselves: structure-from-motion with pycolmap, in the dataset frame.

Stages (each resumable; the COLMAP database keeps features and matches across reruns):

1. *prepare*: check the images (readable, sizes, no identical files); panoramas that are not an
   exact 2:1 full sphere (cylindrical or partial strips, slightly off sizes) are resampled to one,
   with a mask over the part the camera never saw.
2. *features* and *matches* into ``work/<route>-<hash>/database.db``: exhaustive for small
   datasets, pairs of nearby given positions (or of neighbours in capture order) for larger ones.
3. *mapping*: incremental or global (GLOMAP); the largest model is used, the rest reported.
4. *alignment*: COLMAP's frame to the dataset's: gravity from the camera up vectors (refined by
   the floor plane through the camera centres), then a 2-D similarity to the positions in
   ``captures.csv``, or, where too few are known, the first capture at the origin and the home's
   heading as reference (scale from ``spacing_m`` or left in units of the capture spacing).

Two routes to COLMAP: ``"native"`` runs SIFT and the mappers on the panoramas with COLMAP's
``EQUIRECTANGULAR`` camera model; ``"rig"`` is COLMAP's panorama example (``pycolmap.panorama``):
12 virtual 90x90 degree pinhole views per panorama tied by a rig, matched with rig verification.
``tools/bench_poses.py`` measures both. On ``datasets/office_grid`` (35 captures, 1024x512) the
default (native, OpenCV SIFT written into COLMAP's database, peak threshold 0.004, exhaustive
matching, global mapper) took under a third of the wall and CPU time of the rig example
(COLMAP's SIFT, exhaustive, incremental) and was at least as accurate (both sub-millimetre);
global mapping was more accurate than incremental, and OpenCV's SIFT about 3-5x faster than
pycolmap's CPU SIFT at similar accuracy.

Outputs in ``out``: ``poses.csv`` (``id,x,y,z,heading,registered,reproj_error,observations``),
``sparse/`` (the COLMAP binary model, moved into the dataset frame), ``poses.png``,
``settings.json`` and ``report.json``.
"""

from __future__ import annotations

import csv
import hashlib
import logging
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from alvimg.conventions import EQUIRECTANGULAR, Projection, angular_error, compass_from_xy
from alvimg.dataset import CAPTURES_CSV, DATASET_JSON, Dataset, captures_csv_text, load_dataset
from alvimg.errors import AlvimgError
from alvimg.utils import (
    atomic_path,
    atomic_write_json,
    atomic_write_text,
    logger,
    progress,
    read_json_state,
    settings_hash,
)

POSES_CSV = "poses.csv"
POSES_COLUMNS = ["id", "x", "y", "z", "heading", "registered", "reproj_error", "observations"]
ROUTES = ("native", "rig")
EXTRACTORS = ("opencv", "colmap")
MATCHINGS = ("auto", "exhaustive", "neighbours", "sequential")
MAPPERS = ("global", "incremental")
FORMAT_VERSION = 1  # bump when the meaning of the outputs changes (invalidates cached results)

# COLMAP's camera frame is x right, y down, z forward; alvimg's is x right, y forward, z up
# (docs/CONVENTIONS.md). Rows map COLMAP camera axes to alvimg camera axes:
# v_alvimg = ALV_FROM_COLMAP_CAM @ v_colmap.
ALV_FROM_COLMAP_CAM = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class PoseSettings:
    """How ``alvimg poses`` runs COLMAP and puts the result into the dataset frame."""

    route: str = "native"  # "native" (EQUIRECTANGULAR camera) or "rig" (12 virtual pinhole views)
    matching: str = "auto"  # "auto", "exhaustive", "neighbours" (given positions), "sequential"
    exhaustive_max: int = 40  # "auto" matches exhaustively up to this many captures
    neighbours: int = 10  # "neighbours": pairs with this many nearest given positions per capture
    sequential_overlap: int = 10  # "sequential": pairs with this many following captures
    mapper: str = "global"  # "global" (GLOMAP) or "incremental"
    extractor: str = "opencv"  # SIFT of "opencv" (~5x faster) or "colmap" (pycolmap's CPU SIFT)
    max_num_features: int = 8192  # SIFT keypoints per panorama (per virtual view on "rig")
    peak_threshold: float = 0.004  # SIFT peak threshold (COLMAP's is 0.0067); 0.0015: weak texture
    min_keypoints: int = 100  # captures with fewer SIFT keypoints are reported as textureless
    min_known_positions: int = 3  # fewer given positions than this: anchor on the first capture
    spacing_m: float | None = None  # without positions: metres per median neighbour distance
    seed: int = 0  # COLMAP's random seed
    num_threads: int = -1  # COLMAP threads (-1: all cores)
    # A reconstruction is refused (outputs kept, exit 2) when one of these checks fails:
    min_registered_fraction: float = 0.5  # fewer captures registered than this fraction
    max_fit_rmse_fraction: float = 0.25  # fit RMSE to given positions above this x spacing
    collapse_fraction: float = 0.1  # a capture this much closer to a neighbour than given
    allow_partial: bool = False  # use a reconstruction that fails the checks (a warning only)

    def __post_init__(self) -> None:
        for name, allowed in (
            ("route", ROUTES),
            ("matching", MATCHINGS),
            ("mapper", MAPPERS),
            ("extractor", EXTRACTORS),
        ):
            if getattr(self, name) not in allowed:
                raise AlvimgError(f"{name}={getattr(self, name)!r} is not one of {allowed}")
        for name in ("exhaustive_max", "neighbours", "sequential_overlap", "max_num_features"):
            if int(getattr(self, name)) < 1:
                raise AlvimgError(f"{name}={getattr(self, name)!r} must be at least 1")
        if not self.peak_threshold > 0:
            raise AlvimgError(f"peak_threshold={self.peak_threshold!r} must be positive")
        if self.min_known_positions < 2:
            raise AlvimgError(
                f"min_known_positions={self.min_known_positions!r}: a 2-D similarity needs 2"
            )
        if self.spacing_m is not None and not self.spacing_m > 0:
            raise AlvimgError(f"spacing_m={self.spacing_m!r} must be positive (metres)")
        for name in ("min_registered_fraction", "max_fit_rmse_fraction", "collapse_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                raise AlvimgError(f"{name}={getattr(self, name)!r} must lie in [0, 1]")

    def features_key(self) -> dict:
        """The settings that decide the COLMAP database (features and matches)."""
        keys = (
            "route",
            "extractor",
            "max_num_features",
            "peak_threshold",
            "matching",
            "exhaustive_max",
            "neighbours",
            "sequential_overlap",
        )
        return {k: getattr(self, k) for k in keys}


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


# --------------------------------------------------------------------------------------------
# COLMAP <-> alvimg conventions (the one place where COLMAP's frames are converted)
# --------------------------------------------------------------------------------------------
def poses_from_colmap(cam_from_world_rotation, cam_from_world_translation):
    """World-from-camera rotations (alvimg camera frame) and centres of COLMAP poses.

    Parameters
    ----------
    cam_from_world_rotation : ndarray of shape (N, 3, 3)
        COLMAP's ``cam_from_world`` rotations (COLMAP camera frame: x right, y down, z forward).
    cam_from_world_translation : ndarray of shape (N, 3)

    Returns
    -------
    world_from_cam : ndarray of shape (N, 3, 3)
        Rotations taking alvimg camera-frame vectors (x right, y forward, z up) to COLMAP's world
        frame.
    centres : ndarray of shape (N, 3)
        Camera centres in COLMAP's world frame, ``-R^T t``.
    """
    rot = np.asarray(cam_from_world_rotation, dtype=float)
    t = np.asarray(cam_from_world_translation, dtype=float)
    world_from_colmap_cam = np.swapaxes(rot, -1, -2)
    centres = -np.einsum("...ij,...j->...i", world_from_colmap_cam, t)
    return world_from_colmap_cam @ ALV_FROM_COLMAP_CAM.T, centres


def colmap_pixels_from_alvimg(u, v):
    """COLMAP image coordinates of alvimg pixel indices: COLMAP puts pixel centres at +0.5."""
    return np.asarray(u, dtype=float) + 0.5, np.asarray(v, dtype=float) + 0.5


def headings_from_rotations(world_from_cam) -> np.ndarray:
    """Compass headings (radians, [0, 2 pi)) of the forward axis of rotations ``(N, 3, 3)``.

    ``world_from_cam`` maps alvimg camera vectors to a world frame with z up; the forward axis
    is the camera's +y, projected onto the floor.
    """
    forward = np.asarray(world_from_cam, dtype=float)[..., :, 1]
    return compass_from_xy(forward[..., 0], forward[..., 1])


# --------------------------------------------------------------------------------------------
# Alignment: gravity, floor plane, 2-D similarity
# --------------------------------------------------------------------------------------------
def rotation_between(a, b) -> np.ndarray:
    """The smallest rotation ``(3, 3)`` taking direction ``a`` onto direction ``b``."""
    a = np.asarray(a, dtype=float) / np.linalg.norm(a)
    b = np.asarray(b, dtype=float) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # Opposite: a half turn about any axis perpendicular to a.
        perp = np.eye(3)[np.argmin(np.abs(a))]
        k = np.cross(a, perp)
        k /= np.linalg.norm(k)
        return 2.0 * np.outer(k, k) - np.eye(3)
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


def gravity_up(world_from_cam, centres, max_plane_angle_deg: float = 5.0):
    """The world's up direction from upright panoramas, refined by the floor plane.

    Each camera's up axis (alvimg camera +z) is a vote for gravity; their mean is the estimate.
    When the camera centres span a plane (a grid on a floor, not a line) whose normal agrees
    with that estimate within ``max_plane_angle_deg``, the plane's normal is used instead: a
    camera mounted slightly tilted biases every up vector alike, but not the floor.

    Parameters
    ----------
    world_from_cam : ndarray of shape (N, 3, 3)
    centres : ndarray of shape (N, 3)

    Returns
    -------
    up : ndarray of shape (3,)
        Unit vector, world frame.
    info : dict
        ``source`` ("floor_plane" or "up_vectors"), ``angle_deg`` between the two estimates
        (NaN without a plane), and ``up_spread_deg`` (RMS angle of the up vectors to their mean).
    """
    ups = np.asarray(world_from_cam, dtype=float)[:, :, 2]
    up = ups.sum(axis=0)
    up /= np.linalg.norm(up)
    spread = float(np.sqrt(np.mean(np.arccos(np.clip(ups @ up, -1, 1)) ** 2)))
    info = {"source": "up_vectors", "angle_deg": math.nan, "up_spread_deg": math.degrees(spread)}
    centres = np.asarray(centres, dtype=float)
    if len(centres) >= 3:
        _, sing, vt = np.linalg.svd(centres - centres.mean(axis=0))
        if sing[1] > 0.1 * sing[0] > 0:  # centres span a plane, not a line or a point
            normal = vt[2] * np.sign(vt[2] @ up)
            angle = math.degrees(math.acos(min(1.0, float(normal @ up))))
            info["angle_deg"] = angle
            if angle <= max_plane_angle_deg:
                info["source"] = "floor_plane"
                up = normal
    return up, info


def umeyama_2d(src, dst):
    """Least-squares 2-D similarity ``dst ~ scale * R @ src + t`` with a proper rotation.

    Umeyama (1991) with the reflection guard: the rotation always has determinant +1, since the
    frames on both sides are right-handed once gravity is aligned.

    Parameters
    ----------
    src, dst : ndarray of shape (N, 2)
        Corresponding points, N >= 2, ``src`` not all equal.

    Returns
    -------
    scale : float
    rotation : ndarray of shape (2, 2)
    translation : ndarray of shape (2,)
    """
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2 or len(src) < 2:
        raise AlvimgError(f"umeyama_2d needs two (N>=2, 2) arrays, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    s_c, d_c = src - mu_s, dst - mu_d
    var_s = float(np.mean(np.sum(s_c**2, axis=1)))
    if var_s <= 1e-24:
        raise AlvimgError("umeyama_2d: the source points all coincide")
    cov = d_c.T @ s_c / len(src)
    u, sing, vt = np.linalg.svd(cov)
    e = np.diag([1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0])
    rotation = u @ e @ vt
    scale = float(np.trace(np.diag(sing) @ e) / var_s)
    return scale, rotation, mu_d - scale * rotation @ mu_s


def _distances_to_others(xy) -> np.ndarray:
    """Pairwise distances ``(N, N)`` of points ``(N, 2)``, inf on the diagonal."""
    xy = np.asarray(xy, dtype=float)
    d = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    return d


def median_neighbour_distance(xy) -> float:
    """Median distance from each point ``(N, 2)`` to its nearest other point."""
    return float(np.median(_distances_to_others(xy).min(axis=1)))


@dataclass(frozen=True)
class Alignment:
    """A similarity ``x_dataset = scale * rotation @ x_colmap + translation`` and how it was found."""

    scale: float  # dataset units per COLMAP unit
    rotation: np.ndarray  # (3, 3), COLMAP world to dataset frame
    translation: np.ndarray  # (3,), dataset frame
    info: dict  # gravity source, frame anchor, fit residuals

    def apply(self, world_from_cam, centres):
        """Rotations ``(N, 3, 3)`` and centres ``(N, 3)`` from COLMAP's world to the dataset's."""
        return (
            self.rotation @ np.asarray(world_from_cam, dtype=float),
            self.scale * np.asarray(centres, dtype=float) @ self.rotation.T + self.translation,
        )


def align_to_dataset(
    world_from_cam,
    centres,
    known_xy=None,
    known_z=None,
    anchor: int = 0,
    home: int | None = None,
    home_heading_rad: float = math.nan,
    spacing_m: float | None = None,
    min_known_positions: int = 3,
) -> Alignment:
    """The similarity from COLMAP's world frame to the dataset's frame.

    Parameters
    ----------
    world_from_cam : ndarray of shape (N, 3, 3)
        Registered cameras' rotations (alvimg camera frame to COLMAP world), see
        :func:`poses_from_colmap`.
    centres : ndarray of shape (N, 3)
        Their centres, COLMAP world frame.
    known_xy : ndarray of shape (N, 2), optional
        Given floor positions in metres; NaN where unknown.
    known_z : ndarray of shape (N,), optional
        Given camera heights in metres; NaN where unknown.
    anchor : int
        Without enough known positions: the capture put at the origin.
    home : int, optional
        Without enough known positions: the capture whose heading is the reference
        (default ``anchor``); it gets ``home_heading_rad`` (0 when NaN).
    spacing_m : float, optional
        Without enough known positions: metres of the median neighbour distance; without it the
        unit is that distance (directions need no scale).
    min_known_positions : int
        Captures with a known position needed for the 2-D similarity.

    Returns
    -------
    Alignment
    """
    world_from_cam = np.asarray(world_from_cam, dtype=float)
    centres = np.asarray(centres, dtype=float)
    n = len(centres)
    up, gravity = gravity_up(world_from_cam, centres)
    r_up = rotation_between(up, [0.0, 0.0, 1.0])
    c_up = centres @ r_up.T
    known_xy = np.full((n, 2), np.nan) if known_xy is None else np.asarray(known_xy, float)
    known_z = np.full(n, np.nan) if known_z is None else np.asarray(known_z, float)
    known = np.isfinite(known_xy).all(axis=1)
    info: dict = {"gravity": gravity, "n_known_positions": int(known.sum())}
    src = c_up[known, :2]
    if known.sum() >= min_known_positions and np.ptp(src, axis=0).max() > 0:
        scale, rot2, t2 = umeyama_2d(src, known_xy[known])
        residual = scale * src @ rot2.T + t2 - known_xy[known]
        info.update(
            frame="similarity_to_given_positions",
            scale_known=True,
            fit_rmse=float(np.sqrt(np.mean(np.sum(residual**2, axis=1)))),
        )
    else:
        if known.sum():
            logger.warning(
                "only %d given positions (need %d for the 2-D similarity): the frame is anchored "
                "at the first registered capture instead",
                known.sum(),
                min_known_positions,
            )
        home = anchor if home is None else home
        # Rotate about z so that the home capture gets its reference heading.
        heading_now = headings_from_rotations(r_up @ world_from_cam[home])
        target = 0.0 if not np.isfinite(home_heading_rad) else float(home_heading_rad)
        alpha = float(heading_now - target)  # a counter-clockwise turn lowers compass headings
        rot2 = np.array([[math.cos(alpha), -math.sin(alpha)], [math.sin(alpha), math.cos(alpha)]])
        nn = median_neighbour_distance(c_up[:, :2]) if n >= 2 else 0.0
        if nn <= 0:
            raise AlvimgError("the registered cameras all coincide: no scale can be fixed")
        scale = (spacing_m or 1.0) / nn
        t2 = -scale * rot2 @ c_up[anchor, :2]
        info.update(
            frame="first_capture_at_origin",
            anchor=int(anchor),
            home=int(home),
            home_heading_deg=math.degrees(target),
            scale_known=spacing_m is not None,
            unit="metres" if spacing_m is not None else "median neighbour distance",
        )
    rotation = np.eye(3)
    rotation[:2, :2] = rot2
    rotation = rotation @ r_up
    has_z = np.isfinite(known_z)
    z_scaled = scale * c_up[:, 2]
    # Heights: matched to the given ones on average, else relative to the mean camera height.
    tz = (
        float(np.mean(known_z[has_z] - z_scaled[has_z]))
        if has_z.any()
        else -float(np.mean(z_scaled))
    )
    info["z_reference"] = "given heights" if has_z.any() else "mean camera height = 0"
    return Alignment(scale, rotation, np.array([t2[0], t2[1], tz]), info)


def compare_to_truth(xy_est, heading_est_rad, xy_true, heading_true_rad=None) -> dict:
    """Accuracy of estimated poses after a 2-D similarity fitted to the truth.

    Parameters
    ----------
    xy_est, xy_true : ndarray of shape (N, 2)
        Estimated and true floor positions (NaN rows are left out).
    heading_est_rad, heading_true_rad : ndarray of shape (N,)
        Compass headings; the true ones are optional.

    Returns
    -------
    dict
        ``n``, ``rmse`` (units of ``xy_true``), ``extent`` (largest side of the true bounding
        box), ``rmse_pct_extent``, ``heading_err_deg_{median,max}``, and the errors of the
        compass bearing from every capture to every other (the direction a homing run must
        take), ``bearing_err_deg_{median,max}``.
    """
    xy_est = np.asarray(xy_est, float)
    xy_true = np.asarray(xy_true, float)
    ok = np.isfinite(xy_est).all(1) & np.isfinite(xy_true).all(1)
    scale, rot2, t2 = umeyama_2d(xy_est[ok], xy_true[ok])
    xy_fit = scale * xy_est[ok] @ rot2.T + t2
    err = np.linalg.norm(xy_fit - xy_true[ok], axis=1)
    extent = float(np.ptp(xy_true[ok], axis=0).max())
    out = {
        "n": int(ok.sum()),
        "rmse": float(np.sqrt(np.mean(err**2))),
        "max_error": float(err.max()),
        "extent": extent,
    }
    out["rmse_pct_extent"] = 100.0 * out["rmse"] / extent if extent > 0 else math.nan
    if heading_true_rad is not None:
        alpha = math.atan2(rot2[1, 0], rot2[0, 0])
        h_err = np.degrees(
            angular_error(
                np.asarray(heading_est_rad, float)[ok] - alpha,
                np.asarray(heading_true_rad, float)[ok],
            )
        )
        out["heading_err_deg_median"] = float(np.median(h_err))
        out["heading_err_deg_max"] = float(h_err.max())
    i, j = np.nonzero(~np.eye(len(xy_fit), dtype=bool))
    b_est = compass_from_xy(*(xy_fit[j] - xy_fit[i]).T)
    b_true = compass_from_xy(*(xy_true[ok][j] - xy_true[ok][i]).T)
    b_err = np.degrees(angular_error(b_est, b_true))
    out["bearing_err_deg_median"] = float(np.median(b_err))
    out["bearing_err_deg_max"] = float(b_err.max())
    return out


# --------------------------------------------------------------------------------------------
# Image pairs for matching
# --------------------------------------------------------------------------------------------
def neighbour_pairs(xy, k: int) -> list[tuple[int, int]]:
    """Unordered pairs ``(i, j)``, ``i < j``, of each point ``(N, 2)`` with its ``k`` nearest."""
    d = _distances_to_others(xy)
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


# --------------------------------------------------------------------------------------------
# pycolmap plumbing
# --------------------------------------------------------------------------------------------
def _import_pycolmap():
    # pycolmap 4.2.1 aborts in Pillow's PNG writer (rig route) unless zlib and friends are loaded
    # first (shared/notes/pycolmap.md).
    import zlib  # noqa: F401

    import cv2  # noqa: F401

    try:
        import pycolmap
    except ImportError as exc:  # pragma: no cover - a dependency of the package
        raise AlvimgError(
            f"alvimg poses needs pycolmap>=4.2 ({exc}); pip install pycolmap"
        ) from None
    import importlib.util

    if not hasattr(pycolmap.CameraModelId, "EQUIRECTANGULAR") or not importlib.util.find_spec(
        "pycolmap.panorama"
    ):
        raise AlvimgError(
            f"pycolmap {pycolmap.__version__} has no EQUIRECTANGULAR camera or panorama module; "
            "alvimg poses needs pycolmap>=4.2"
        )
    pycolmap.logging.minloglevel = 0 if logger.isEnabledFor(logging.DEBUG) else 2
    return pycolmap


def _file_digest(path: Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _dataset_digest(dataset: Dataset) -> str:
    """A digest of what the poses depend on: the capture table, the metadata and every image
    (a subset of a dataset has its own)."""
    h = hashlib.sha1()
    for name in (CAPTURES_CSV, DATASET_JSON):
        p = dataset.root / name
        if p.exists():
            h.update(p.read_bytes())
    for i, rel in enumerate(dataset.images):
        path = dataset.image_path(i)
        h.update(f"{rel}:{_file_digest(path) if path.is_file() else 'missing'};".encode())
    return h.hexdigest()[:16]


def check_images(dataset: Dataset) -> tuple[tuple[int, int], list[str]]:
    """Check every panorama: readable, one size, fits the projection, no two files identical.

    Returns the common ``(width, height)`` and the SHA-1 of each file (the cache key of the
    features: a changed or added image gets a fresh COLMAP database).
    """
    from PIL import Image

    sizes = {}
    digests: dict[str, int] = {}
    for i in progress(range(len(dataset)), total=len(dataset), desc="checking images"):
        path = dataset.image_path(i)
        try:
            with Image.open(path) as im:
                sizes[i] = im.size
        except Exception as exc:  # noqa: BLE001 - any decoder error is a bad image
            raise AlvimgError(f"{path}: cannot read the image ({exc})") from None
        digest = _file_digest(path)
        if digest in digests:
            raise AlvimgError(
                f"{dataset.root / CAPTURES_CSV}: captures {dataset.ids[digests[digest]]!r} and "
                f"{dataset.ids[i]!r} are the same image file ({dataset.images[digests[digest]]}, "
                f"{dataset.images[i]}); remove duplicates before running COLMAP"
            )
        digests[digest] = i
    distinct = sorted(set(sizes.values()))
    if len(distinct) > 1:
        first = {s: dataset.images[i] for i, s in reversed(sizes.items())}
        listing = ", ".join(f"{w}x{h} ({first[(w, h)]})" for w, h in distinct[:4])
        raise AlvimgError(f"{dataset.root}: panoramas of several sizes: {listing}")
    width, height = distinct[0]
    dataset.projection.check_size(width, height, where=str(dataset.image_path(0)))
    return (width, height), list(digests)


def _needs_resampling(projection: Projection, width: int, height: int) -> bool:
    return not (projection.is_full_sphere and width == 2 * height)


def resample_to_equirectangular(image, projection: Projection, width_out: int):
    """A full-sphere 2:1 equirectangular copy of a panorama, and the mask of what was seen.

    Parameters
    ----------
    image : ndarray of shape (H, W) or (H, W, C)
        A panorama in ``projection``.
    projection : Projection
    width_out : int
        Width of the output; its height is ``width_out // 2``.

    Returns
    -------
    full : ndarray of shape (width_out // 2, width_out[, C]), same dtype
        Rows outside the source's vertical field of view repeat its edge rows (a smooth fill
        that gives SIFT no false edges).
    mask : ndarray of uint8, shape (width_out // 2, width_out)
        255 where the source saw the sphere.
    """
    import cv2

    h_src, w_src = image.shape[:2]
    b = EQUIRECTANGULAR.pixel_grid_bearings(width_out, width_out // 2)
    u, v, visible = projection.pixels_from_bearings(b, w_src, h_src)
    # One wrapped column on each side makes interpolation across the seam continuous.
    padded = np.concatenate([image[:, -1:], image, image[:, :1]], axis=1)
    full = cv2.remap(
        padded,
        (u + 1).astype(np.float32),
        np.nan_to_num(v, nan=-1.0).astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return full, np.where(visible, 255, 0).astype(np.uint8)


class _Workspace:
    """The cache of one route and feature/matching setting: database, pairs, models."""

    def __init__(self, out: Path, settings: PoseSettings, matching: str, images: list):
        key = {
            **settings.features_key(),
            "matching": matching,
            "images": images,
            "v": FORMAT_VERSION,
        }
        self.dir = out / "work" / f"{settings.route}-{settings_hash(key)}"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.database = self.dir / "database.db"
        self.panos = self.dir / "panos"  # panoramas as COLMAP sees them (when not the dataset's)
        self.masks = self.dir / "masks"

    def models_dir(self, settings: PoseSettings) -> Path:
        key = {"mapper": settings.mapper, "seed": settings.seed, "v": FORMAT_VERSION}
        return self.dir / "models" / f"{settings.mapper}-{settings_hash(key)}"

    def marker(self, name: str) -> Path:
        return self.dir / f"{name}.done.json"

    def reset(self, why: str) -> None:
        """Forget the database and all made from it: a damaged file is never resumed from."""
        logger.warning("%s: %s; recomputing features, matches and models", self.database, why)
        for path in (
            *self.dir.glob("database.db*"),
            self.marker("features"),
            self.marker("matches"),
        ):
            path.unlink(missing_ok=True)
        shutil.rmtree(self.dir / "models", ignore_errors=True)


def _verify_database(pycolmap, ws: _Workspace, names: list[str]) -> None:
    """Check the database of an earlier run before resuming from it; reset it when damaged.

    Damaged: not readable as a COLMAP database (e.g. truncated), an image whose descriptors are
    missing or differ in number from its keypoints, or a finished features step (its marker)
    that lacks an image's keypoints.
    """
    if not ws.database.exists():
        return
    finished = ws.marker("features").exists()
    problem = None
    try:
        with pycolmap.Database.open(ws.database) as db:
            ids = {im.name: im.image_id for im in db.read_all_images()}
            for name in names:
                image_id = ids.get(name)
                if image_id is None or not db.exists_keypoints(image_id):
                    if finished:
                        problem = f"{name} has no keypoints although the features step finished"
                        break
                    continue  # not extracted yet: the resumed run does it
                n_kp = db.num_keypoints_for_image(image_id)
                n_desc = (
                    db.num_descriptors_for_image(image_id) if db.exists_descriptors(image_id) else 0
                )
                if n_desc != n_kp:
                    problem = f"{name} has {n_desc} descriptors for {n_kp} keypoints"
                    break
    except (RuntimeError, ValueError, OSError) as exc:
        problem = f"not a readable COLMAP database ({exc})"
    if problem is not None:
        ws.reset(problem)


def _flat_name(rel: str) -> str:
    return rel.replace("\\", "/").replace("/", "__")


def _prepare_panoramas(dataset: Dataset, ws: _Workspace, size: tuple[int, int], flat: bool):
    """Where COLMAP reads the panoramas: ``(image_dir, names, mask_dir or None)``.

    Exact 2:1 full spheres are read where they are (or through symlinks when ``flat`` names are
    needed); anything else is resampled once into the workspace with a mask.
    """
    import cv2

    width, height = size
    if not _needs_resampling(dataset.projection, width, height):
        if not flat:
            return dataset.root, list(dataset.images), None
        ws.panos.mkdir(parents=True, exist_ok=True)
        names = []
        for i, rel in enumerate(dataset.images):
            name = _flat_name(rel)
            link = ws.panos / name
            if not link.exists():
                os.symlink(dataset.image_path(i).resolve(), link)
            names.append(name)
        return ws.panos, names, None
    width_out = width + width % 2  # keep the horizontal resolution; even, for 2:1
    names = []
    for i in progress(range(len(dataset)), total=len(dataset), desc="resampling panoramas"):
        rel = dataset.images[i]
        name = _flat_name(rel) if flat else rel.replace("\\", "/")
        name = str(Path(name).with_suffix(".png"))
        target, mask_path = ws.panos / name, ws.masks / f"{name}.png"
        names.append(name)
        if target.exists() and mask_path.exists():
            continue
        image = cv2.imread(str(dataset.image_path(i)), cv2.IMREAD_COLOR)
        if image is None:
            raise AlvimgError(f"{dataset.image_path(i)}: cannot read the image")
        full, mask = resample_to_equirectangular(image, dataset.projection, width_out)
        for path, data in ((mask_path, mask), (target, full)):
            with atomic_path(path) as tmp:
                if not cv2.imwrite(str(tmp), data):
                    raise AlvimgError(f"{path}: OpenCV could not write the resampled image")
    logger.info(
        "resampled %d %s panoramas to full 2:1 spheres in %s",
        len(dataset),
        dataset.projection.kind,
        ws.panos,
    )
    return ws.panos, names, ws.masks


def _extract(
    pycolmap,
    ws: _Workspace,
    settings: PoseSettings,
    image_dir: Path,
    names: list,
    reader,
    camera_mode,
) -> None:
    """SIFT keypoints and descriptors of ``names`` into the database (skipping finished ones)."""
    if settings.extractor == "colmap":
        pycolmap.extract_features(
            ws.database,
            image_dir,
            image_names=names,
            camera_mode=camera_mode,
            reader_options=reader,
            extraction_options=_sift_options(pycolmap, settings),
        )
        return
    import cv2

    with pycolmap.Database.open(ws.database) as db:  # import_images wants the file to exist
        known = {im.name for im in db.read_all_images()}
    missing = [name for name in names if name not in known]  # a resumed run imports the rest
    if missing:
        pycolmap.import_images(
            ws.database, image_dir, camera_mode=camera_mode, image_names=missing, options=reader
        )
    # OpenCV's contrast threshold is divided by 2 x its 3 octave layers; COLMAP's peak threshold
    # is not: 6 x 0.02/3 = 0.04, OpenCV's default, for COLMAP's default.
    # Precise upscaling maps pixel x of the doubled first octave to 2x: without it every
    # keypoint is shifted by a fraction of a pixel, which biases all headings alike.
    sift = cv2.SIFT_create(
        nfeatures=settings.max_num_features,
        contrastThreshold=6.0 * settings.peak_threshold,
        enable_precise_upscale=True,
    )
    mask_dir = Path(reader.mask_path) if str(reader.mask_path) not in ("", ".") else None
    with pycolmap.Database.open(ws.database) as db:
        todo = [im for im in db.read_all_images() if not db.exists_keypoints(im.image_id)]
        for im in progress(todo, total=len(todo), desc="SIFT (OpenCV)"):
            gray = cv2.imread(str(image_dir / im.name), cv2.IMREAD_GRAYSCALE)
            if gray is None:
                raise AlvimgError(f"{image_dir / im.name}: cannot read the image")
            mask = (
                None
                if mask_dir is None
                else cv2.imread(str(mask_dir / f"{im.name}.png"), cv2.IMREAD_GRAYSCALE)
            )
            keypoints, desc = sift.detectAndCompute(gray, mask)
            rows, data = _colmap_sift(keypoints, desc)
            db.write_keypoints(im.image_id, rows)
            db.write_descriptors(
                im.image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, data)
            )


def _colmap_sift(keypoints, descriptors):
    """OpenCV SIFT as COLMAP stores it: keypoints ``(N, 6)`` float32 ``x, y, a11, a12, a21,
    a22`` and RootSIFT (L1 root, COLMAP's normalisation) descriptors ``(N, 128)`` uint8."""
    if descriptors is None or not len(keypoints):
        return np.zeros((0, 6), np.float32), np.zeros((0, 128), np.uint8)
    # OpenCV keypoints are in pixel-index coordinates, like alvimg's (u, v).
    pt = np.array([k.pt for k in keypoints], dtype=np.float64)
    xy = np.column_stack(colmap_pixels_from_alvimg(pt[:, 0], pt[:, 1]))
    scale = np.array([k.size for k in keypoints]) / 2.0
    angle = np.radians([k.angle for k in keypoints])
    c, s = scale * np.cos(angle), scale * np.sin(angle)
    rows = np.column_stack([xy, c, -s, s, c]).astype(np.float32)
    d = np.asarray(descriptors, dtype=np.float64)
    root = np.sqrt(d / np.maximum(d.sum(axis=1, keepdims=True), 1e-12))
    return rows, np.clip(np.round(512.0 * root), 0, 255).astype(np.uint8)


def _sift_options(pycolmap, settings: PoseSettings):
    opts = pycolmap.FeatureExtractionOptions(num_threads=settings.num_threads, use_gpu=False)
    opts.sift.max_num_features = settings.max_num_features
    opts.sift.peak_threshold = settings.peak_threshold
    return opts


def _write_pairs(path: Path, pairs_of_names: list[tuple[str, str]]) -> Path:
    spaced = sorted({n for pair in pairs_of_names for n in pair if any(c.isspace() for c in n)})
    if spaced:
        raise AlvimgError(
            f"image path {spaced[0]!r} has white space, which COLMAP's pair lists cannot hold; "
            f"rename the images or use --matching exhaustive"
        )
    atomic_write_text(path, "".join(f"{a} {b}\n" for a, b in pairs_of_names))
    return path


def _match(pycolmap, ws: _Workspace, settings: PoseSettings, matching_options, pairs_of_names):
    """Exhaustive matching (``pairs_of_names`` None) or matching of the listed image pairs."""
    matching_options.num_threads = settings.num_threads
    matching_options.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = settings.seed  # COLMAP's default (-1) differs per run
    if pairs_of_names is None:
        pycolmap.match_exhaustive(
            ws.database, matching_options=matching_options, verification_options=verification
        )
    else:
        pairs_file = _write_pairs(ws.dir / "pairs.txt", pairs_of_names)
        pycolmap.match_image_pairs(
            ws.database,
            matching_options=matching_options,
            pairing_options=pycolmap.ImportedPairingOptions(match_list_path=pairs_file),
            verification_options=verification,
        )


def _map(pycolmap, ws: _Workspace, settings: PoseSettings, image_dir: Path, rig: bool):
    """Run (or load the finished run of) the mapper; returns ``{index: Reconstruction}``."""
    models_dir = ws.models_dir(settings)
    finished = read_json_state(models_dir / "models.json")
    if "models" in finished:
        try:
            return _load_models(pycolmap, models_dir, finished)
        except (RuntimeError, ValueError, IndexError, KeyError, TypeError, OSError) as exc:
            logger.warning("%s: damaged models (%s); mapping again", models_dir, exc)
    tmp = models_dir.with_name(models_dir.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    if settings.mapper == "incremental":
        opts = pycolmap.IncrementalPipelineOptions(
            num_threads=settings.num_threads, random_seed=settings.seed
        )
        opts.min_model_size = 3  # report small fragments too
        if rig:
            opts.ba_refine_sensor_from_rig = False
            opts.ba_refine_focal_length = False
            opts.ba_refine_principal_point = False
            opts.ba_refine_extra_params = False
        recs = pycolmap.incremental_mapping(ws.database, image_dir, tmp, opts)
    else:
        opts = pycolmap.GlobalPipelineOptions(
            num_threads=settings.num_threads, random_seed=settings.seed
        )
        opts.min_model_size = 3
        opts.mapper.num_threads = settings.num_threads
        opts.mapper.random_seed = settings.seed
        if rig:
            opts.mapper.refine_sensor_from_rig = False
            opts.mapper.bundle_adjustment.refine_focal_length = False
            opts.mapper.bundle_adjustment.refine_principal_point = False
            opts.mapper.bundle_adjustment.refine_extra_params = False
        recs = pycolmap.global_mapping(ws.database, image_dir, tmp, opts)
    recs = {int(k): r for k, r in recs.items() if r.num_reg_images() > 0}
    for k, rec in recs.items():
        (tmp / str(k)).mkdir(exist_ok=True)
        rec.write(tmp / str(k))
    atomic_write_json(tmp / "models.json", {"models": sorted(recs), "files": _model_digests(tmp)})
    shutil.rmtree(models_dir, ignore_errors=True)
    os.replace(tmp, models_dir)
    return recs


def _model_digests(models_dir: Path) -> dict[str, str]:
    """Content digests of every file of the models under ``models_dir`` (``k/name``)."""
    return {
        p.relative_to(models_dir).as_posix(): _file_digest(p)
        for p in sorted(models_dir.glob("*/*"))
        if p.is_file()
    }


def _load_models(pycolmap, models_dir: Path, finished: dict) -> dict:
    """The finished models that models.json lists, checked before COLMAP reads them: every
    file has the digest recorded when it was written (COLMAP itself may allocate without
    bound on a truncated points3D.bin: minutes, then std::bad_alloc), and every model
    registers images."""
    digests = finished.get("files")
    if not isinstance(digests, dict):
        raise ValueError("models.json records no file digests (an older run)")
    found = _model_digests(models_dir)
    for k in finished["models"]:
        if not any(name.startswith(f"{int(k)}/") for name in digests):
            raise ValueError(f"model {k} is listed but has no files")
    for name, digest in digests.items():
        if found.get(name) != digest:
            raise ValueError(f"{name} is {'changed' if name in found else 'missing'}")
    recs = {}
    for k in finished["models"]:
        rec = pycolmap.Reconstruction(models_dir / str(int(k)))
        if rec.num_reg_images() == 0:
            raise ValueError(f"model {k} registers no image")
        recs[int(k)] = rec
    return recs


def _keypoint_counts(pycolmap, database: Path) -> dict[str, int]:
    with pycolmap.Database.open(database) as db:
        return {
            im.name: int(db.num_keypoints_for_image(im.image_id)) for im in db.read_all_images()
        }


def _check_texture(counts_by_capture: np.ndarray, dataset: Dataset, settings: PoseSettings):
    weak = np.flatnonzero(counts_by_capture < settings.min_keypoints)
    if len(weak):
        names = ", ".join(dataset.images[i] for i in weak[:5]) + (" ..." if len(weak) > 5 else "")
        logger.warning(
            "%d of %d panoramas have fewer than %d SIFT keypoints (textureless?): %s",
            len(weak),
            len(dataset),
            settings.min_keypoints,
            names,
        )
    if len(dataset) - len(weak) < 2:
        raise AlvimgError(
            f"{dataset.root}: only {len(dataset) - len(weak)} of {len(dataset)} panoramas have "
            f"at least {settings.min_keypoints} SIFT keypoints (median "
            f"{int(np.median(counts_by_capture))}); the images look textureless. Try a lower "
            f"--peak-threshold (e.g. 0.0015; now {settings.peak_threshold:g})"
        )
    return [dataset.ids[i] for i in weak]


def _run_native(pycolmap, dataset, ws, settings, size, pairs):
    image_dir, names, mask_dir = _prepare_panoramas(dataset, ws, size, flat=False)
    reader = pycolmap.ImageReaderOptions(camera_model="EQUIRECTANGULAR")
    if mask_dir is not None:
        reader.mask_path = mask_dir
    t0 = time.perf_counter()
    _verify_database(pycolmap, ws, names)
    if not ws.marker("features").exists():
        _extract(pycolmap, ws, settings, image_dir, names, reader, pycolmap.CameraMode.SINGLE)
        atomic_write_json(ws.marker("features"), {"images": len(names)})
    counts = _keypoint_counts(pycolmap, ws.database)
    kp = np.array([counts.get(name, 0) for name in names])
    weak = _check_texture(kp, dataset, settings)
    t1 = time.perf_counter()
    if not ws.marker("matches").exists():
        named = None if pairs is None else [(names[i], names[j]) for i, j in pairs]
        _match(pycolmap, ws, settings, pycolmap.FeatureMatchingOptions(), named)
        atomic_write_json(ws.marker("matches"), {"pairs": None if pairs is None else len(pairs)})
    t2 = time.perf_counter()
    recs = _map(pycolmap, ws, settings, image_dir, rig=False)
    t3 = time.perf_counter()
    timing = {"features_s": t1 - t0, "matching_s": t2 - t1, "mapping_s": t3 - t2}
    return recs, dict(zip(names, range(len(names)), strict=True)), kp, weak, timing, image_dir


def _run_rig(pycolmap, dataset, ws, settings, size, pairs):
    from pycolmap import panorama

    pano_dir, names, _ = _prepare_panoramas(dataset, ws, size, flat=True)
    views, masks = ws.dir / "views", ws.dir / "masks"
    render = panorama.PANO_RENDER_OPTIONS[panorama.PanoRenderType.PERSPECTIVE_OVERLAPPING]
    processor = panorama.PanoProcessor(pano_dir, views, masks, render)
    prefixes = [cam.image_prefix for cam in processor.rig_config.cameras]
    t0 = time.perf_counter()
    for k, name in enumerate(progress(names, total=len(names), desc="rendering views")):
        done = all(
            (views / f"{p}{name}").exists() and (masks / f"{p}{name}.png").exists()
            for p in prefixes
        )
        # The first panorama is always processed: it sets up the virtual camera.
        if k == 0 or not done:
            processor.process(name)
    camera = processor.rig_config.cameras[0].camera
    view_names = [f"{p}{name}" for name in names for p in prefixes]
    _verify_database(pycolmap, ws, view_names)
    if not ws.marker("features").exists():
        reader = pycolmap.ImageReaderOptions(
            mask_path=masks,
            camera_model=camera.model_name,
            camera_params=camera.params_to_string(),
        )
        _extract(
            pycolmap,
            ws,
            settings,
            views,
            view_names,
            reader,
            pycolmap.CameraMode.PER_FOLDER,
        )
        with pycolmap.Database.open(ws.database) as db:
            pycolmap.apply_rig_config([processor.rig_config], db)
        atomic_write_json(ws.marker("features"), {"images": len(names) * len(prefixes)})
    counts = _keypoint_counts(pycolmap, ws.database)
    kp = np.array([sum(counts.get(f"{p}{name}", 0) for p in prefixes) for name in names])
    weak = _check_texture(kp, dataset, settings)
    t1 = time.perf_counter()
    if not ws.marker("matches").exists():
        opts = pycolmap.FeatureMatchingOptions()
        # Exact virtual-view poses in the rig; the masks leave views of one frame no overlap.
        opts.rig_verification = True
        opts.skip_image_pairs_in_same_frame = True
        named = (
            None
            if pairs is None
            else [
                (f"{p}{names[i]}", f"{q}{names[j]}")
                for i, j in pairs
                for p in prefixes
                for q in prefixes
            ]
        )
        _match(pycolmap, ws, settings, opts, named)
        atomic_write_json(ws.marker("matches"), {"pairs": None if pairs is None else len(pairs)})
    t2 = time.perf_counter()
    recs = _map(pycolmap, ws, settings, views, rig=True)
    # One EQUIRECTANGULAR image per panorama (pose of the rig), as on the native route.
    recs = {k: processor.convert_to_equirectangular(r) for k, r in recs.items()}
    t3 = time.perf_counter()
    timing = {"features_s": t1 - t0, "matching_s": t2 - t1, "mapping_s": t3 - t2}
    return recs, dict(zip(names, range(len(names)), strict=True)), kp, weak, timing, pano_dir


def _image_stats(rec, image) -> tuple[float, int]:
    """Mean reprojection error (pixels) and number of observations of a registered image."""
    cam = rec.cameras[image.camera_id]
    pts = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
    if not pts:
        return math.nan, 0
    xy = np.array([p[0] for p in pts])
    xyz = np.array([p[1] for p in pts])
    pose = image.cam_from_world()
    in_cam = xyz @ pose.rotation.matrix().T + pose.translation
    proj = np.asarray(cam.img_from_cam(in_cam))
    d = proj - xy
    if cam.model_name == "EQUIRECTANGULAR":  # the seam: u wraps at the width
        d[:, 0] = (d[:, 0] + cam.width / 2) % cam.width - cam.width / 2
    return float(np.mean(np.linalg.norm(d, axis=1))), len(pts)


# --------------------------------------------------------------------------------------------
# The stage
# --------------------------------------------------------------------------------------------
def _largest_model(recs: dict, index_of_name: dict, dataset: Dataset):
    """The model with most registered captures, every model's size, and the others' captures."""
    sizes = {k: r.num_reg_images() for k, r in recs.items()}
    best = max(sizes, key=lambda k: (sizes[k], -k))
    others = [
        {
            "model": k,
            "registered": sizes[k],
            "ids": [
                dataset.ids[i]
                for i in sorted(
                    index_of_name[im.name] for im in recs[k].images.values() if im.has_pose
                )
            ],
        }
        for k in sorted(recs)
        if k != best
    ]
    if others:
        logger.warning(
            "COLMAP split the dataset into %d models; using the largest (%d of %d captures), "
            "the others hold %s",
            len(recs),
            sizes[best],
            len(dataset),
            "; ".join(f"{len(o['ids'])}: {', '.join(o['ids'][:6])}" for o in others),
        )
    return recs[best], sizes, best, others


def _registered_poses(rec, index_of_name: dict):
    """Capture indices (sorted), COLMAP ``cam_from_world`` (R (N,3,3), t (N,3)), mean
    reprojection errors (pixels) and observation counts of a model's registered images."""
    rows = []
    for im in rec.images.values():
        if im.has_pose:
            pose = im.cam_from_world()
            rows.append(
                (
                    index_of_name[im.name],
                    pose.rotation.matrix(),
                    np.asarray(pose.translation).ravel(),
                    *_image_stats(rec, im),
                )
            )
    rows.sort(key=lambda r: r[0])
    if not rows:
        return np.zeros(0, int), np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0)
    idx, rot, t, err, obs = zip(*rows, strict=True)
    return np.array(idx), np.array(rot), np.array(t), np.array(err), np.array(obs)


def assess_reconstruction(ids: list[str], xy, registered, given_xy, settings: PoseSettings) -> dict:
    """Checks that tell a good reconstruction from a partial or collapsed one.

    Parameters
    ----------
    ids : list of str
        Capture ids, for the messages.
    xy : ndarray of shape (N, 2)
        Recovered positions in the dataset frame (NaN where not registered).
    registered : ndarray of bool, shape (N,)
    given_xy : ndarray of shape (N, 2)
        Positions from captures.csv, metres (NaN where unknown).
    settings : PoseSettings
        The thresholds ``min_registered_fraction``, ``max_fit_rmse_fraction`` (fit RMSE over
        the median given nearest-neighbour spacing) and ``collapse_fraction`` (a capture whose
        recovered nearest neighbour is closer than this fraction of its given one, or of the
        median recovered spacing without given positions, has collapsed onto it).

    Returns
    -------
    dict
        ``ok``, ``problems`` (one sentence each), ``registered_fraction``,
        ``fit_rmse_over_spacing`` (None without given positions) and ``collapsed`` (ids).
    """
    xy, given_xy = np.asarray(xy, float), np.asarray(given_xy, float)
    registered = np.asarray(registered, bool)
    n, n_reg = len(registered), int(registered.sum())
    problems = []
    fraction = n_reg / n if n else 0.0
    if fraction < settings.min_registered_fraction:
        problems.append(
            f"only {n_reg} of {n} captures registered ({fraction:.0%}, below "
            f"{settings.min_registered_fraction:.0%})"
        )
    known = registered & np.isfinite(given_xy).all(axis=1)
    fit, close, unit = None, np.zeros(0, int), "m"
    if known.sum() >= max(settings.min_known_positions, 2):  # the frame is the given positions
        rows = np.flatnonzero(known)
        reference = _distances_to_others(given_xy[known]).min(axis=1)
        spacing = float(np.median(reference))
        rmse = float(np.sqrt(np.mean(np.sum((xy[known] - given_xy[known]) ** 2, axis=1))))
        if spacing > 0:
            fit = rmse / spacing
            if fit > settings.max_fit_rmse_fraction:
                problems.append(
                    f"the fit to the given positions has RMSE {rmse:.3g} m, {fit:.0%} of the "
                    f"{spacing:.3g} m capture spacing (limit "
                    f"{settings.max_fit_rmse_fraction:.0%})"
                )
    elif n_reg >= 3:
        rows = np.flatnonzero(registered)
        reference = None
        unit = "m" if settings.spacing_m else "units"
    else:
        rows = np.zeros(0, int)
    if len(rows) >= 3:
        nearest = _distances_to_others(xy[rows]).min(axis=1)
        if reference is None:
            reference = np.full(len(rows), np.median(nearest))
            spacing = float(reference[0])
        close = rows[nearest < settings.collapse_fraction * reference]
        if len(close) >= 2:
            within = float(nearest[np.isin(rows, close)].max())
            names = ", ".join(ids[i] for i in close[:8]) + (" ..." if len(close) > 8 else "")
            problems.append(
                f"{len(close)} captures lie within {within:.3g} {unit} of another where the "
                f"capture spacing is {spacing:.3g} {unit} (a collapsed reconstruction): {names}"
            )
        else:
            close = np.zeros(0, int)
    return {
        "ok": not problems,
        "problems": problems,
        "registered_fraction": fraction,
        "fit_rmse_over_spacing": fit,
        "collapsed": [ids[i] for i in close],
    }


def check_quality(report: dict, settings: PoseSettings, out: Path) -> None:
    """Refuse a reconstruction whose report says it failed a check, unless ``allow_partial``.

    Raises
    ------
    AlvimgError
        One line naming every failed check; the outputs stay in ``out`` for inspection.
    """
    quality = report.get("quality") or {"ok": True}
    if quality["ok"]:
        return
    what = "; ".join(quality["problems"])
    if settings.allow_partial:
        logger.warning("poses: %s (used anyway: --allow-partial)", what)
        return
    raise AlvimgError(
        f"{Path(out) / 'report.json'}: the reconstruction failed its checks: {what}. The "
        f"outputs are kept for inspection; rerun with --allow-partial to use them anyway"
    )


def default_out_dir(dataset: Dataset) -> Path:
    """``./<dataset name>_poses`` under the current directory (never inside the dataset)."""
    return Path.cwd() / f"{dataset.name}_poses"


def run_poses(
    dataset: Dataset | str | Path,
    out: str | Path | None = None,
    settings: PoseSettings | None = None,
) -> PosesResult:
    """Recover every capture's pose with COLMAP and write them in the dataset frame.

    Parameters
    ----------
    dataset : Dataset or path
        The dataset folder (read only; nothing is written into it).
    out : path, optional
        Output and cache folder (default :func:`default_out_dir`). Features, matches and models
        are kept under ``out/work`` so that a rerun (also after a failure) redoes nothing.
    settings : PoseSettings, optional

    Returns
    -------
    PosesResult

    Raises
    ------
    AlvimgError
        Too few captures, unreadable, identical or textureless images, or no model at all; the
        message says what to try. Finished work stays in ``out/work``.
    """
    settings = settings or PoseSettings()
    if not isinstance(dataset, Dataset):
        dataset = load_dataset(dataset)
    out = Path(out) if out is not None else default_out_dir(dataset)
    if out.resolve().is_relative_to(dataset.root.resolve()):
        raise AlvimgError(
            f"{out}: the output folder must not lie inside the dataset {dataset.root}"
        )
    n = len(dataset)
    if n < 3:
        raise AlvimgError(
            f"{dataset.root / CAPTURES_CSV}: {n} capture(s); COLMAP and the alignment need at "
            f"least 3"
        )
    pycolmap = _import_pycolmap()
    pycolmap.set_random_seed(settings.seed)
    t_start = time.perf_counter()
    size, digests = check_images(dataset)
    if settings.route == "rig" and _needs_resampling(dataset.projection, *size):
        raise AlvimgError(
            f"{dataset.root}: route 'rig' (COLMAP's panorama example) needs full-sphere 2:1 "
            f"equirectangular panoramas, not {dataset.projection.kind} {size[0]}x{size[1]} with "
            f"vertical_fov_deg={list(dataset.projection.vertical_fov_deg)}; use --route native"
        )
    has_positions = bool(dataset.has_positions.all())
    matching = choose_matching(settings, n, has_positions)
    if matching == "neighbours" and not has_positions:
        raise AlvimgError(
            f"{dataset.root / CAPTURES_CSV}: matching 'neighbours' needs x and y of every capture "
            f"({int((~dataset.has_positions).sum())} missing); use 'sequential' or 'exhaustive'"
        )
    pairs = {
        "exhaustive": None,
        "neighbours": lambda: neighbour_pairs(dataset.positions_xy, settings.neighbours),
        "sequential": lambda: sequential_pairs(n, settings.sequential_overlap),
    }[matching]
    pairs = pairs() if pairs is not None else None
    ws = _Workspace(out, settings, matching, list(zip(dataset.images, digests, strict=True)))
    logger.info(
        "poses: %d captures, route %s, %s matching%s, %s mapping; work in %s",
        n,
        settings.route,
        matching,
        "" if pairs is None else f" ({len(pairs)} pairs)",
        settings.mapper,
        ws.dir,
    )
    runner = _run_native if settings.route == "native" else _run_rig
    recs, index_of_name, keypoints, weak, timing, image_dir = runner(
        pycolmap, dataset, ws, settings, size, pairs
    )
    if not recs:
        raise AlvimgError(
            f"{dataset.root}: COLMAP built no model from {n} panoramas (median "
            f"{int(np.median(keypoints))} keypoints each); features and matches are kept in "
            f"{ws.database}. {_hints(settings, matching)}"
        )
    rec, sizes, best, others = _largest_model(recs, index_of_name, dataset)
    reg_idx, r_cw, t_cw, reproj, obs = _registered_poses(rec, index_of_name)
    if len(reg_idx) < 3:
        raise AlvimgError(
            f"{dataset.root}: COLMAP registered only {len(reg_idx)} of {n} panoramas; features "
            f"and matches are kept in {ws.database}. {_hints(settings, matching)}"
        )
    w_from_c, centres = poses_from_colmap(r_cw, t_cw)
    # Without positions: the first registered capture at the origin, the home's heading as
    # the reference (its compass heading when known).
    home_pos = 0
    if dataset.meta.home in dataset.ids:
        found = np.flatnonzero(reg_idx == dataset.index(dataset.meta.home))
        if len(found):
            home_pos = int(found[0])
        else:
            logger.warning(
                "home %r is not registered; the first registered capture is the heading reference",
                dataset.meta.home,
            )
    alignment = align_to_dataset(
        w_from_c,
        centres,
        known_xy=dataset.positions_xy[reg_idx],
        known_z=dataset.z[reg_idx],
        anchor=0,
        home=home_pos,
        home_heading_rad=math.radians(dataset.heading_deg[reg_idx[home_pos]]),
        spacing_m=settings.spacing_m,
        min_known_positions=settings.min_known_positions,
    )
    w_from_c, centres = alignment.apply(w_from_c, centres)

    result = PosesResult(
        ids=list(dataset.ids),
        xyz=np.full((n, 3), np.nan),
        heading_rad=np.full(n, np.nan),
        registered=np.zeros(n, bool),
        reproj_error_px=np.full(n, np.nan),
        observations=np.zeros(n, int),
        world_from_cam=np.full((n, 3, 3), np.nan),
        out=out,
    )
    result.xyz[reg_idx] = centres
    result.heading_rad[reg_idx] = headings_from_rotations(w_from_c)
    result.registered[reg_idx] = True
    result.reproj_error_px[reg_idx] = reproj
    result.observations[reg_idx] = obs
    result.world_from_cam[reg_idx] = w_from_c

    # The COLMAP model in the dataset frame, under the dataset's image names.
    rec.transform(
        pycolmap.Sim3d(
            alignment.scale,
            pycolmap.Rotation3d(alignment.rotation),
            alignment.translation.reshape(3, 1),
        )
    )
    if settings.route == "rig":  # flat symlink names back to the dataset's relative paths
        for im in rec.images.values():
            im.name = dataset.images[index_of_name[im.name]]
    _write_model(rec, out / "sparse")

    model_image_path = dataset.root if settings.route == "rig" else image_dir
    report = _report(
        dataset,
        settings,
        matching,
        pairs,
        result,
        alignment,
        sizes,
        best,
        others,
        weak,
        keypoints,
        timing,
        time.perf_counter() - t_start,
        ws,
        model_image_path,
    )
    result.report = report
    _write_poses_csv(result)
    atomic_write_json(out / "report.json", report)
    plot_poses(result, dataset, out / "poses.png")
    # Written last: its key and digests say that the outputs above are finished and whole.
    atomic_write_json(out / "settings.json", _settings_record(dataset, settings, out))
    check_quality(report, settings, out)
    return result


def _hints(settings: PoseSettings, matching: str) -> str:
    hints = []
    if matching != "exhaustive":
        hints.append("--matching exhaustive")
    hints.append("--mapper " + ("global" if settings.mapper == "incremental" else "incremental"))
    if settings.route == "rig":
        hints.append("--route native")
    hints.append(f"a lower --peak-threshold (now {settings.peak_threshold:.4g}) for weak texture")
    return "Try " + ", ".join(hints) + "; check that the panoramas overlap and are upright"


def _write_model(rec, target: Path) -> None:
    tmp = target.with_name(f".{target.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "0").mkdir(parents=True)
    rec.write_binary(str(tmp / "0"))
    shutil.rmtree(target, ignore_errors=True)
    os.replace(tmp, target)


# The outputs a finished run vouches for in settings.json, by content digest.
_VERIFIED_OUTPUTS = (POSES_CSV, "report.json")


def _settings_record(dataset: Dataset, settings: PoseSettings, out: Path) -> dict:
    import pycolmap

    return {
        "key": _result_key(dataset, settings),
        "settings": asdict(settings),
        "dataset": str(dataset.root),
        "pycolmap": pycolmap.__version__,
        "format_version": FORMAT_VERSION,
        "outputs": {name: _file_digest(out / name) for name in _VERIFIED_OUTPUTS},
    }


def _result_key(dataset: Dataset, settings: PoseSettings) -> str:
    # The thread count changes how fast, not what is computed: a result made on 1 thread serves
    # a caller asking for all cores; allow_partial decides only whether a result is refused.
    meaning = {
        k: v for k, v in asdict(settings).items() if k not in ("num_threads", "allow_partial")
    }
    return settings_hash({"s": meaning, "d": _dataset_digest(dataset), "v": FORMAT_VERSION})


def _report(
    dataset,
    settings,
    matching,
    pairs,
    result,
    alignment,
    sizes,
    best,
    others,
    weak,
    keypoints,
    timing,
    wall_s,
    ws,
    image_path,
) -> dict:
    reg = result.registered
    report = {
        "quality": assess_reconstruction(
            dataset.ids, result.xyz[:, :2], reg, dataset.positions_xy, settings
        ),
        "dataset": str(dataset.root),
        "route": settings.route,
        "matching": matching,
        "pairs": None if pairs is None else len(pairs),
        "mapper": settings.mapper,
        "captures": len(dataset),
        "registered": int(reg.sum()),
        "unregistered": [dataset.ids[i] for i in np.flatnonzero(~reg)],
        "models": {str(k): v for k, v in sizes.items()},
        "model_used": best,
        "other_models": others,
        "textureless": weak,
        "keypoints_median": int(np.median(keypoints)),
        "reproj_error_px_mean": float(np.nanmean(result.reproj_error_px)),
        "alignment": {"scale": alignment.scale, **alignment.info},
        "timing_s": {**timing, "total_s": wall_s},
        "work_dir": str(ws.dir),
        "model_image_path": str(image_path),
    }
    known = reg & dataset.has_positions
    if known.sum() >= 2:
        d = result.xyz[known, :2] - dataset.positions_xy[known]
        report["given_positions"] = {
            "n": int(known.sum()),
            "rmse_m": float(np.sqrt(np.mean(np.sum(d**2, axis=1)))),
            "max_error_m": float(np.linalg.norm(d, axis=1).max()),
        }
    # Against the true headings where the dataset has them (a rendered dataset's `heading`
    # is a noisy simulated compass), else against the `heading` column.
    from alvimg.evaluate import true_headings_deg

    given_deg = true_headings_deg(dataset)
    source = "heading_true"
    if given_deg is None:
        given_deg, source = dataset.heading_deg, dataset.meta.heading_source or "heading"
    has_h = reg & np.isfinite(given_deg)
    if has_h.any():
        dh = np.degrees(angular_error(result.heading_rad[has_h], np.radians(given_deg[has_h])))
        report["given_headings"] = {
            "n": int(has_h.sum()),
            "median_diff_deg": float(np.median(dh)),
            "max_diff_deg": float(dh.max()),
            "source": source,
        }
    return report


def _write_poses_csv(result: PosesResult) -> Path:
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
            }
        )
    return atomic_write_text(result.poses_csv, captures_csv_text(rows, POSES_COLUMNS))


def read_poses(path: str | Path) -> dict:
    """Read a ``poses.csv``: ``{"ids": [...], "xyz": (N, 3), "heading_deg": (N,),
    "registered": (N,) bool, "reproj_error": (N,), "observations": (N,)}`` (NaN where empty)."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise AlvimgError(f"{path}: cannot read poses ({exc})") from None
    if not rows or any(c not in rows[0] for c in ("id", "x", "y", "heading")):
        raise AlvimgError(f"{path}: expected a poses.csv with columns {POSES_COLUMNS}")
    for line, row in enumerate(rows, start=2):
        short = [k for k, v in row.items() if v is None]
        if short:
            raise AlvimgError(
                f"{path}: line {line} has no {', '.join(short)} cell (a short row: the file "
                f"is truncated or damaged)"
            )

    def num(row, key, line):
        text = (row.get(key) or "").strip()
        try:
            return float(text) if text else math.nan
        except ValueError:
            raise AlvimgError(f"{path}: line {line}: {key}={text!r} is not a number") from None

    cols = {
        k: np.array([num(r, k, i + 2) for i, r in enumerate(rows)])
        for k in ("x", "y", "z", "heading", "reproj_error", "observations")
    }
    registered = (
        np.array(
            [
                (r.get("registered") or "").strip() in ("1", "true", "True")
                if "registered" in r
                else True
                for r in rows
            ]
        )
        & np.isfinite(cols["x"])
        & np.isfinite(cols["y"])
    )
    return {
        "ids": [r["id"] for r in rows],
        "xyz": np.stack([cols["x"], cols["y"], cols["z"]], axis=-1),
        "heading_deg": cols["heading"],
        "registered": registered,
        "reproj_error": cols["reproj_error"],
        "observations": cols["observations"],
    }


def cached_poses(dataset: Dataset, out: str | Path, settings: PoseSettings) -> Path | None:
    """The finished ``poses.csv`` in ``out`` if it was made with these settings from this
    ``captures.csv``/``dataset.json`` and it and ``report.json`` are whole (their digests match
    the ones the run recorded), else None: a damaged or truncated output is never trusted."""
    out = Path(out)
    record = read_json_state(out / "settings.json")
    if record.get("key") != _result_key(dataset, settings):
        return None
    digests = record.get("outputs")
    if not isinstance(digests, dict):
        return None
    for name in _VERIFIED_OUTPUTS:
        path = out / name
        if not path.is_file() or digests.get(name) != _file_digest(path):
            logger.warning("%s: changed or damaged since it was written; recomputing", path)
            return None
    return out / POSES_CSV


def ensure_poses(dataset_root, cache_dir=None, settings: PoseSettings | None = None) -> Path:
    """The path of a ``poses.csv`` for a dataset, computed only if not already there.

    Parameters
    ----------
    dataset_root : path
        The dataset folder (never written to).
    cache_dir : path, optional
        A stage cache folder: the poses go to ``cache_dir/poses/``. Without it, to
        :func:`default_out_dir` (where ``alvimg poses`` writes by default).
    settings : PoseSettings, optional

    A finished result made with the same settings from the same ``captures.csv`` and
    ``dataset.json`` is reused, from the cache or from :func:`default_out_dir`; otherwise
    :func:`run_poses` runs, resuming from any features and matches already in the cache.
    """
    settings = settings or PoseSettings()
    dataset = load_dataset(dataset_root)
    out = Path(cache_dir) / "poses" if cache_dir is not None else default_out_dir(dataset)
    for candidate in (out, default_out_dir(dataset)):
        found = cached_poses(dataset, candidate, settings)
        if found is not None:
            check_quality(read_json_state(candidate / "report.json"), settings, candidate)
            return found
    return run_poses(dataset, out, settings).poses_csv


# --------------------------------------------------------------------------------------------
# Plot
# --------------------------------------------------------------------------------------------
def plot_poses(result: PosesResult, dataset: Dataset, path: Path) -> Path:
    """Recovered positions and headings over the given ones, with their differences."""
    from alvimg.utils import pyplot

    plt = pyplot()

    reg = result.registered
    given = dataset.has_positions
    fig, ax = plt.subplots(figsize=(7.5, 6.5), dpi=110)
    if given.any():
        ax.scatter(
            dataset.x[given],
            dataset.y[given],
            s=60,
            facecolors="none",
            edgecolors="0.45",
            label="given position",
            zorder=2,
        )
    both = reg & given
    if both.any():
        d = result.xyz[both, :2] - dataset.positions_xy[both]
        err = np.linalg.norm(d, axis=1)
        spacing = median_neighbour_distance(dataset.positions_xy[given]) if given.sum() > 1 else 1
        # Differences are tiny next to the grid: magnify them (by 1, 2 or 5 x 10^k) so that the
        # largest is about 40% of the capture spacing.
        target = 0.4 * spacing / max(float(err.max()), 1e-12)
        gain = max(
            (m * 10.0**k for k in range(0, 7) for m in (1, 2, 5) if m * 10.0**k <= target),
            default=1.0,
        )
        ax.quiver(
            dataset.x[both],
            dataset.y[both],
            d[:, 0] * gain,
            d[:, 1] * gain,
            angles="xy",
            scale_units="xy",
            scale=1,
            color="tab:red",
            width=0.005,
            label=f"recovered - given, x{gain:g}",
            zorder=5,
        )
        rmse = float(np.sqrt(np.mean(err**2)))
        title = f"RMSE {rmse * 1000:.1f} mm, max {err.max() * 1000:.1f} mm"
    else:
        title = "no given positions"
    ax.scatter(
        result.xyz[reg, 0],
        result.xyz[reg, 1],
        s=14,
        color="tab:blue",
        label="recovered (COLMAP)",
        zorder=4,
    )
    span = np.nanmax(np.ptp(result.xyz[reg, :2], axis=0)) if reg.sum() > 1 else 1.0
    hx, hy = np.sin(result.heading_rad[reg]), np.cos(result.heading_rad[reg])
    ax.quiver(
        result.xyz[reg, 0],
        result.xyz[reg, 1],
        hx,
        hy,
        angles="xy",
        scale_units="xy",
        scale=1 / (0.05 * max(span, 1e-9)),
        color="tab:blue",
        alpha=0.45,
        width=0.003,
        label="recovered heading",
        zorder=4,
    )
    for i in np.flatnonzero(~reg & given):
        ax.annotate(dataset.ids[i], (dataset.x[i], dataset.y[i]), color="tab:orange", fontsize=7)
    if (~reg & given).any():
        ax.scatter(
            dataset.x[~reg & given],
            dataset.y[~reg & given],
            marker="x",
            color="tab:orange",
            label="not registered",
            zorder=5,
        )
    rep = result.report
    ax.set_title(
        f"{dataset.name}: {int(reg.sum())}/{len(reg)} registered "
        f"({rep.get('route', '')}, {rep.get('matching', '')}, {rep.get('mapper', '')}); {title}",
        fontsize=9,
    )
    unit = "m" if rep.get("alignment", {}).get("scale_known", True) else "spacing units"
    ax.set_xlabel(f"x east ({unit})")
    ax.set_ylabel(f"y north ({unit})")
    ax.set_aspect("equal")
    ax.margins(0.12)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return path


__all__ = [
    "ALV_FROM_COLMAP_CAM",
    "Alignment",
    "PoseSettings",
    "PosesResult",
    "align_to_dataset",
    "colmap_pixels_from_alvimg",
    "compare_to_truth",
    "cached_poses",
    "default_out_dir",
    "ensure_poses",
    "gravity_up",
    "headings_from_rotations",
    "neighbour_pairs",
    "plot_poses",
    "poses_from_colmap",
    "read_poses",
    "resample_to_equirectangular",
    "rotation_between",
    "run_poses",
    "sequential_pairs",
    "umeyama_2d",
]
