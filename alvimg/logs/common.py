"""What every log importer shares: settings, pose tracks paired with image stamps,
subsampling, and the dataset writer.

An importer turns its log into a stream of :class:`Frame` (a timestamp plus a way to get the
image) and :class:`Track` samples (headings, positions); :func:`write_frames` pairs, subsamples
and writes the dataset of ``docs/CONVENTIONS.md``.
"""

from __future__ import annotations

import shutil
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from alvimg import store
from alvimg.conventions import Projection, wrap_2pi
from alvimg.dataset import CAPTURES_CSV, DatasetMeta, write_dataset
from alvimg.errors import AlvimgError
from alvimg.logs.headings import FORWARD_AXES, MAGNETOMETER_FRAMES
from alvimg.parallel import default_workers
from alvimg.utils import (
    atomic_path,
    atomic_write_json,
    logger,
    progress,
    read_json_state,
)
from alvimg.validate import (
    DEGREES,
    LATITUDE,
    NON_NEGATIVE_METRES,
    SECONDS,
    Number,
    check_numbers,
    number_rules,
)

PAIRINGS = ("interpolate", "nearest")
RESUME_FILE = ".alvimg-import.json"


@number_rules(
    tolerance_s=SECONDS,
    every_s=SECONDS,
    every_m=NON_NEGATIVE_METRES,
    heading_offset_deg=DEGREES,
    declination_deg=Number(lo=-180, hi=180, unit="degrees"),
    bob_heading_zero_deg=DEGREES,
    vertical_fov_deg=LATITUDE,
)
@dataclass(frozen=True)
class ImportSettings:
    """How a robot log becomes a dataset folder. The defaults suit most logs."""

    image_topic: str | None = None  # ROS image topic; None picks the only image topic
    heading_topic: str | None = None  # ROS Imu/MagneticField/Odometry/PoseStamped topic; None: auto
    position_topic: str | None = None  # ROS Odometry/PoseStamped topic; None: auto
    pairing: str = "interpolate"  # "interpolate" between bracketing samples, or "nearest"
    tolerance_s: float = 0.1  # the nearest heading/position sample must be this close to a frame
    every_s: float = 0.0  # keep a frame only this many seconds after the last kept one
    every_m: float = 0.0  # keep a frame only after this many metres travelled since the last kept
    heading_offset_deg: float = 0.0  # camera forward relative to body forward, clockwise
    forward_axis: str = (
        "x"  # body axis of pose orientations facing forward: x (REP-103), z (optical)
    )
    magnetometer_frame: str = "flu"  # MagneticField axes: "flu" (REP-103) or "frd"
    declination_deg: float = 0.0  # magnetic declination (east positive) added to magnetometer
    # bob_robotics' route code writes the direction of travel measured clockwise from +y
    # (yaw = 90 deg + atan2(-dy, dx)): already a compass heading, so 0 faces north, clockwise.
    bob_heading_zero_deg: float = 0.0  # compass bearing that a bob_robotics heading of 0 faces
    bob_heading_clockwise: bool = True  # True when bob_robotics headings grow clockwise
    projection: str = "equirectangular"  # dataset.json projection of the imported panoramas
    vertical_fov_deg: tuple[float, float] | None = None  # [bottom, top]; None: projection default

    def __post_init__(self) -> None:
        if self.pairing not in PAIRINGS:
            raise AlvimgError(f"pairing={self.pairing!r} is not one of {PAIRINGS}")
        check_numbers(self, self.number_rules)
        if self.forward_axis not in FORWARD_AXES:
            raise AlvimgError(f"forward_axis={self.forward_axis!r} must be 'x' or 'z'")
        if self.magnetometer_frame not in MAGNETOMETER_FRAMES:
            raise AlvimgError(
                f"magnetometer_frame={self.magnetometer_frame!r} must be 'flu' or 'frd'"
            )
        self.projection_obj()  # validates kind and field of view

    def projection_obj(self) -> Projection:
        fov = self.vertical_fov_deg
        if fov is None:
            if self.projection == "cylindrical":
                raise AlvimgError("a cylindrical projection needs vertical_fov_deg (bottom, top)")
            fov = (-90.0, 90.0)
        return Projection(self.projection, fov)


@dataclass(frozen=True)
class TopicInfo:
    """One stream of a log, as listed by ``alvimg import SOURCE --list``."""

    name: str  # topic (or file) name
    msgtype: str  # ROS message type in ROS 2 form, or a description
    count: int  # number of messages
    role: str  # what alvimg can take from it: "image", "heading", "heading+position" or ""


@dataclass
class Track:
    """Time-stamped samples of a heading and/or a position, from one log stream.

    ``heading_rad`` is a compass heading (clockwise from north); NaN where a sample has none.
    """

    name: str  # where the samples come from, e.g. "/odom (nav_msgs/msg/Odometry)"
    t: list[float] = field(default_factory=list)  # seconds
    heading_rad: list[float] = field(default_factory=list)  # compass radians; NaN = none
    xyz: list[tuple[float, float, float]] = field(default_factory=list)  # metres, world frame

    def add(self, t: float, heading_rad: float = np.nan, xyz=(np.nan, np.nan, np.nan)) -> None:
        self.t.append(float(t))
        self.heading_rad.append(float(heading_rad))
        self.xyz.append(tuple(float(a) for a in xyz))

    def __len__(self) -> int:
        return len(self.t)


class TrackSampler:
    """Headings and positions of a :class:`Track` at query times.

    A query gets a value only when the nearest sample lies within ``tolerance_s``; with
    ``pairing="interpolate"`` the value is interpolated linearly between the two samples that
    bracket the query (headings unwrapped first, so 359 -> 1 degree passes through 0).
    Headings and positions are each sampled on the samples that have them (an Imu flagged
    "no orientation" gives none).
    """

    def __init__(self, track: Track, pairing: str, tolerance_s: float) -> None:
        t = np.asarray(track.t, dtype=float)
        order = np.argsort(t, kind="stable")
        t = t[order]
        heading = np.asarray(track.heading_rad, dtype=float)[order]
        xyz = np.asarray(track.xyz, dtype=float).reshape(-1, 3)[order]
        ok_h = np.isfinite(heading)
        ok_p = np.isfinite(xyz).all(axis=1)
        self.n_ambiguous = 0
        self._heading = self._collapse(
            track.name, "heading", t[ok_h], np.unwrap(heading[ok_h])[:, None]
        )
        self._xyz = self._collapse(track.name, "position", t[ok_p], xyz[ok_p])
        self.pairing, self.tolerance_s = pairing, tolerance_s

    def _collapse(self, name: str, what: str, t, values):
        """One sample per stamp; a stamp with several different values becomes unknown (NaN).

        Frames at such a stamp cannot be told apart by time, so none of them is given one of
        the values (all would get the first).
        """
        if len(t) < 2 or np.all(np.diff(t) > 0):
            return t, values
        stamps, first, counts = np.unique(t, return_index=True, return_counts=True)
        out = values[first].astype(float)
        for k in np.flatnonzero(counts > 1):
            group = values[first[k] : first[k] + counts[k]]
            if np.ptp(group, axis=0).max() > 1e-9:
                out[k] = np.nan
                self.n_ambiguous += 1
        if self.n_ambiguous:
            logger.warning(
                "%s: %d stamp(s) carry several different %s samples; frames at those stamps "
                "cannot be paired by time and get no %s",
                name,
                self.n_ambiguous,
                what,
                what,
            )
        return stamps, out

    def __call__(self, t_query) -> tuple[np.ndarray, np.ndarray]:
        """Sample at ``t_query (M,)`` seconds.

        Returns
        -------
        heading_rad : ndarray of shape (M,), compass radians in [0, 2 pi); NaN where none
        xyz : ndarray of shape (M, 3), metres, world frame; NaN where none
        """
        t_query = np.atleast_1d(np.asarray(t_query, dtype=float))
        heading = _sample(*self._heading, t_query, self.pairing, self.tolerance_s)[:, 0]
        xyz = _sample(*self._xyz, t_query, self.pairing, self.tolerance_s)
        return np.where(np.isfinite(heading), wrap_2pi(heading), np.nan), xyz


def _sample(t, values, t_query, pairing: str, tolerance_s: float) -> np.ndarray:
    """Sample ``values (K, D)`` at sorted ``t (K,)`` for ``t_query (M,)``; NaN beyond tolerance."""
    out = np.full((len(t_query), values.shape[1]), np.nan)
    if len(t) == 0:
        return out
    hi = np.searchsorted(t, t_query, side="left").clip(0, len(t) - 1)
    lo = (hi - 1).clip(0, len(t) - 1)
    dist_lo, dist_hi = np.abs(t_query - t[lo]), np.abs(t[hi] - t_query)
    nearest = np.where(dist_lo <= dist_hi, lo, hi)
    ok = np.minimum(dist_lo, dist_hi) <= tolerance_s
    out[ok] = values[nearest[ok]]
    if pairing == "interpolate":
        span = t[hi] - t[lo]
        bracket = ok & (t[lo] <= t_query) & (t_query <= t[hi]) & (span > 0)
        w = ((t_query - t[lo]) / np.where(span > 0, span, 1.0))[:, None]
        interp = (1.0 - w) * values[lo] + w * values[hi]
        bracket &= np.isfinite(interp).all(axis=1)  # next to an ambiguous stamp: nearest only
        out[bracket] = interp[bracket]
    return out


class Subsampler:
    """Decides frame by frame, in log order, which frames to keep.

    A frame is kept when at least ``every_s`` seconds have passed AND at least ``every_m``
    metres have been travelled (summed along the path) since the last kept frame. The first
    frame is always kept; a step to or from a frame without a position adds no distance.
    """

    def __init__(self, every_s: float, every_m: float) -> None:
        self.every_s, self.every_m = every_s, every_m
        self._last_t: float | None = None
        self._last_xyz = np.full(3, np.nan)
        self._travelled = 0.0  # since the last kept frame

    def offer(self, t: float, xyz) -> bool:
        xyz = np.asarray(xyz, dtype=float)
        step = float(np.linalg.norm(xyz - self._last_xyz))
        if np.isfinite(step):
            self._travelled += step
        if np.isfinite(xyz).all():
            self._last_xyz = xyz
        keep = self._last_t is None or (
            (self.every_s <= 0 or t - self._last_t >= self.every_s)
            and (self.every_m <= 0 or self._travelled >= self.every_m)
        )
        if keep:
            self._last_t, self._travelled = t, 0.0
        return keep


@dataclass
class Frame:
    """One image of a log: its stamp, its name, and how to write it to disk.

    ``write(path_without_suffix) -> Path`` writes the image (choosing its file suffix) and
    returns the path written; ``suffix`` is the suffix it will choose, so that a resumed import
    can find an image written before.
    """

    t: float  # seconds
    name: str  # file stem, unique within the log, e.g. "frame_000012"
    suffix: str  # e.g. ".png"
    write: Callable[[Path], None]  # writes the image to the given path (atomically replaced)
    extra: dict = field(default_factory=dict)  # per-capture metadata columns
    xyz: tuple[float, float, float] | None = None  # position known with the frame itself
    heading_rad: float | None = None  # heading known with the frame itself


def write_png(image: np.ndarray) -> Callable[[Path], None]:
    """A :attr:`Frame.write` for an image array (lossless PNG, fast compression)."""
    import cv2

    def write(path: Path) -> None:
        if not cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise AlvimgError(f"{path}: OpenCV could not write a {image.shape} {image.dtype} PNG")

    return write


def write_bytes(data: bytes) -> Callable[[Path], None]:
    """A :attr:`Frame.write` for an already-encoded image (copied byte for byte)."""
    return lambda path: path.write_bytes(data)


def copy_file(src: Path) -> Callable[[Path], None]:
    """A :attr:`Frame.write` that copies an image file."""
    return lambda path: shutil.copyfile(src, path)


def import_key(source: Path, kind: str, settings: ImportSettings) -> str:
    """The identity of an import: the source's path, its files' sizes and times, the settings."""
    files = sorted(p for p in source.rglob("*") if p.is_file()) if source.is_dir() else [source]
    stats = [
        (
            str(p.relative_to(source)) if source.is_dir() else p.name,
            p.stat().st_size,
            p.stat().st_mtime_ns,
        )
        for p in files
    ]
    # Sizes and times, not bytes: a log is gigabytes, and its files are not edited in place.
    return store.key(f"import:{kind}", 1, asdict(settings), [str(source.resolve()), stats], "", 10)


def prepare_output(out: Path, key: str) -> bool:
    """Check that ``out`` may receive this import; True when it already holds it, finished.

    An empty or missing folder, or one left by an interrupted run of the same import, is fine;
    anything else is refused rather than overwritten.
    """
    marker = out / RESUME_FILE
    if out.exists() and not out.is_dir():
        raise AlvimgError(f"{out}: exists and is not a folder")
    if marker.exists():
        if read_json_state(marker).get("key") == key:
            return (out / CAPTURES_CSV).exists()
        raise AlvimgError(
            f"{out}: holds an import of another source or with other settings; choose another "
            f"output folder or remove it"
        )
    if out.exists() and any(out.iterdir()):
        raise AlvimgError(f"{out}: folder exists and is not empty; choose a new output folder")
    atomic_write_json(marker, {"key": key})
    return False


def discard_empty_output(out: Path) -> None:
    """Remove what :func:`prepare_output` made when no image was written yet."""
    images = out / "images"
    if images.is_dir() and any(images.iterdir()):
        return
    if images.is_dir():
        images.rmdir()
    (out / RESUME_FILE).unlink(missing_ok=True)
    if out.is_dir() and not any(out.iterdir()):
        out.rmdir()


def write_frames(
    out: Path,
    frames: Iterable[Frame],
    tracks: dict[str, Track | None],
    settings: ImportSettings,
    meta: DatasetMeta,
    total: int | None = None,
    frames_have_positions: bool = False,
) -> Path:
    """Pair frames with headings and positions, subsample, write images and ``captures.csv``.

    ``frames`` is consumed once, in log order, so an importer can decode each image only when
    it is written and hold none in memory. ``tracks`` has keys ``"heading"`` and
    ``"position"`` (either may be None or absent). Images already on disk from an interrupted
    run of the same import are kept.
    """
    source = meta.provenance.get("source", str(out))
    if settings.every_m > 0 and tracks.get("position") is None and not frames_have_positions:
        raise AlvimgError(
            f"{source}: every_m={settings.every_m} needs positions, but the log has none "
            f"(name a position topic, or subsample by time with every_s)"
        )
    samplers = {
        k: TrackSampler(tr, settings.pairing, settings.tolerance_s)
        for k, tr in tracks.items()
        if tr is not None
    }
    subsampler = Subsampler(settings.every_s, settings.every_m)
    offset_rad = np.deg2rad(settings.heading_offset_deg)
    images_dir = out / "images"
    images_dir.mkdir(parents=True, exist_ok=True)
    rows, have_heading, have_position = [], [], []
    projection = settings.projection_obj()
    checked = False
    with _ImageWriters(default_workers()) as writers:
        for f in progress(frames, total=total, desc="import"):
            if settings.every_s > 0 and not np.isfinite(f.t):
                raise AlvimgError(f"{source}: every_s needs timestamps, but {f.name} has none")
            heading = samplers["heading"](f.t)[0][0] if "heading" in samplers else np.nan
            xyz = samplers["position"](f.t)[1][0] if "position" in samplers else np.full(3, np.nan)
            if f.heading_rad is not None:  # values carried by the frame itself win
                heading = f.heading_rad
            if f.xyz is not None:
                xyz = np.asarray(f.xyz, dtype=float)
            have_heading.append(np.isfinite(heading))
            have_position.append(np.isfinite(xyz).all())
            if not subsampler.offer(f.t, xyz):
                continue
            rel = Path("images") / f"{f.name}{f.suffix}"
            path = out / rel
            if not checked:  # the first image, written now, shows whether the projection fits
                existed = path.exists()
                if not existed:
                    _ImageWriters._write(path, f.write)
                _check_projection(path, projection, source, written=not existed)
                checked = True
            elif not path.exists():
                writers.submit(path, f.write)
            heading_deg = (
                np.rad2deg(wrap_2pi(heading + offset_rad)) if np.isfinite(heading) else None
            )
            row = {
                "id": f.name,
                "image": rel.as_posix(),
                "t": f.t,
                "x": xyz[0],
                "y": xyz[1],
                "z": xyz[2],
                "heading": heading_deg,
            }
            row.update(f.extra)
            rows.append(row)
    if not rows:
        raise AlvimgError(f"{source}: the log has no images")
    _warn_missing(source, tracks.get("heading"), have_heading, "heading")
    _warn_missing(source, tracks.get("position"), have_position, "position")
    provenance = dict(meta.provenance)
    provenance.update(
        frames_in_log=len(have_heading), frames_kept=len(rows), settings=asdict(settings)
    )
    meta = DatasetMeta(
        projection=settings.projection_obj(),
        name=meta.name,
        description=meta.description,
        heading_source=meta.heading_source if any(have_heading) else "",
        home=meta.home,
        provenance=provenance,
        labels=meta.labels,
    )
    columns = ["id", "image", "t", "x", "y", "z", "heading"]
    columns += sorted({k for r in rows for k in r} - set(columns))
    write_dataset(out, rows, meta, columns)
    logger.info("%s: wrote %d of %d frames to %s", source, len(rows), len(have_heading), out)
    return out


def _check_projection(path: Path, projection: Projection, source, written: bool) -> None:
    """Refuse a log whose images cannot be panoramas of ``projection`` (e.g. pinhole frames).

    A full equirectangular panorama has W = 2H; anything else (a 752 x 480 camera frame, a
    720 x 150 strip) needs its real projection and vertical field of view. Strips of any
    aspect are accepted (:meth:`Projection.check_size`). The image just written is removed on
    refusal so that no half-made dataset stays behind.
    """
    from alvimg.loading import image_size

    width, height = image_size(path)
    try:
        projection.check_size(width, height, where=f"{source}: {path.name}")
    except AlvimgError as exc:
        if written:
            path.unlink(missing_ok=True)
        raise AlvimgError(
            f"{exc}. A camera frame that is not a panorama cannot be imported; a panoramic "
            f"strip needs --projection and --vertical-fov LO HI"
        ) from None


class _ImageWriters:
    """Writes images atomically on a few threads, at most ``2 x workers`` waiting in memory.

    Encoding (OpenCV) and file I/O release the GIL, so the writers overlap with reading the
    log. Leaving the block waits for every write and re-raises the first error.
    """

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self._pool = ThreadPoolExecutor(max_workers=workers)
        self._pending: deque = deque()

    def submit(self, path: Path, write: Callable[[Path], None]) -> None:
        self._pending.append(self._pool.submit(self._write, path, write))
        while len(self._pending) > 2 * self.workers:
            self._pending.popleft().result()

    @staticmethod
    def _write(path: Path, write: Callable[[Path], None]) -> None:
        with atomic_path(path) as tmp:
            write(tmp)

    def __enter__(self) -> _ImageWriters:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        try:
            if exc_type is None:
                while self._pending:
                    self._pending.popleft().result()
        finally:
            self._pool.shutdown(wait=True, cancel_futures=True)


def _warn_missing(source: str, track: Track | None, have, what: str) -> None:
    have = np.asarray(have)
    if track is None:
        return
    missing = int((~have).sum())
    if missing == len(have):
        logger.warning(
            "%s: no frame has a %s: %s has %d samples, none within tolerance of an image stamp",
            source,
            what,
            track.name,
            len(track),
        )
    elif missing:
        logger.warning(
            "%s: %d of %d frames have no %s within tolerance in %s; left empty",
            source,
            missing,
            len(have),
            what,
            track.name,
        )
