"""Stage 2, features: SIFT keypoints on panoramas, as unit bearings in the camera frame.

:func:`extract_features` is the pure array function (one grey panorama in, :class:`Features`
out). The panorama wraps around at its seam, so the image is padded with its own opposite edge
before detection and only keypoints whose centre falls inside the original width are kept: a
feature across the seam is found once, with its full support, not twice or never.
A latitude band and an optional mask image exclude the robot body, floor, ceiling or poles.

:func:`extract_dataset_features` runs it over a dataset on a process pool and caches one file
per image in ``<cache>/features-<settings hash>/``, keyed by the image's relative path, so a
rerun is instant and an interrupted run resumes.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from alvimg import store
from alvimg.conventions import Projection
from alvimg.errors import AlvimgError
from alvimg.loading import MAX_WIDTH
from alvimg.parallel import single_threaded_worker, worker_pool
from alvimg.utils import atomic_path, file_digest, logger, progress, settings_hash
from alvimg.validate import (
    KEYPOINT_BUDGET,
    LATITUDE,
    POSITIVE,
    Number,
    check_numbers,
    number_rules,
)

FEATURES_VERSION = 3  # bump when the cached arrays change meaning (3: keyed on content)
SIFT_UPSCALE_OFFSET_PX = 0.25  # OpenCV SIFT's position bias from its upsampled first octave


@number_rules(
    max_features=KEYPOINT_BUDGET,
    contrast_threshold=Number(lo=0, lo_open=True, hi=1),
    edge_threshold=POSITIVE,
    lat_band_deg=LATITUDE,
    seam_pad=Number(lo=0, hi=0.5),
    first_octave=Number(lo=-1, hi=0, whole=True),
    max_width=Number(lo=16, hi=65536, whole=True, unit="pixels"),
)
@dataclass(frozen=True)
class FeatureSettings:
    """SIFT extraction settings; their hash names the cache folder."""

    max_features: int = 3000  # keep the strongest N keypoints per panorama (0 = all)
    contrast_threshold: float = 0.04  # SIFT DoG contrast threshold (OpenCV's default)
    edge_threshold: float = 10.0  # SIFT edge-response threshold (OpenCV default)
    root_sift: bool = True  # Hellinger-normalised descriptors (RootSIFT); else L2-normalised
    lat_band_deg: tuple[float, float] = (-70.0, 70.0)  # keep keypoints with latitude in band
    mask: str = ""  # mask image path (non-zero = keep), resized to each panorama; "" = none
    seam_pad: float = 0.06  # fraction of the width wrapped around each side before detection
    first_octave: int = -1  # -1: SIFT's 2x-upsampled first octave; 0: none (~3x faster, coarser)
    max_width: int = MAX_WIDTH  # wider panoramas are downscaled to this width (memory bound)
    # Mask the black band a 360 camera leaves where its tripod or robot was painted out (full
    # rows at the top or bottom edge that are almost all black), plus a margin: the band's
    # edge is a strong, view-independent contour whose keypoints match in every pair at the
    # same image position, i.e. as a pure rotation.
    auto_mask: bool = True

    def __post_init__(self) -> None:
        check_numbers(self, self.number_rules)
        lo, hi = self.lat_band_deg
        if not lo < hi:
            raise AlvimgError(f"lat_band_deg={[lo, hi]} must satisfy -90 <= lo < hi <= 90")


@dataclass
class Features:
    """Keypoints of one panorama, sorted by decreasing response.

    Attributes
    ----------
    uv : ndarray of shape (N, 2), float64
        Pixel coordinates (u, v) as pixel indices: the centre of pixel (0, 0) is (0, 0), the
        conventions' ``(u + 0.5, v + 0.5)``; u in [-0.5, W - 0.5).
    bearings_cam : ndarray of shape (N, 3), float64
        Unit bearings in the camera frame (x right, y forward, z up).
    descriptors : ndarray of shape (N, 128), float32
        Unit-L2 descriptors (RootSIFT or L2-normalised SIFT), so ``a @ b.T`` is a similarity.
    size : ndarray of shape (N,), float32
        SIFT keypoint diameter in pixels (the scale HiSS compares).
    response : ndarray of shape (N,), float32
        DoG response.
    width, height : int
        Image size in pixels.
    """

    uv: np.ndarray
    bearings_cam: np.ndarray
    descriptors: np.ndarray
    size: np.ndarray
    response: np.ndarray
    width: int
    height: int
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.uv)

    def save(self, path: Path) -> None:
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez(
                tmp,
                uv=self.uv,
                bearings_cam=self.bearings_cam,
                descriptors=self.descriptors,
                size=self.size,
                response=self.response,
                shape=np.array([self.width, self.height]),
                version=np.array(FEATURES_VERSION),
                key=np.array(self.meta.get("key", "")),
            )

    @classmethod
    def load(cls, path: Path, descriptors: bool = True) -> Features:
        """The features in ``path``; ``descriptors=False`` leaves an ``(N, 0)`` placeholder
        unread (what a run holds per capture: only matching, from the file, reads them)."""
        with np.load(path) as f:
            w, h = (int(a) for a in f["shape"])
            return cls(
                f["uv"],
                f["bearings_cam"],
                f["descriptors"] if descriptors else np.zeros((len(f["uv"]), 0), np.float32),
                f["size"],
                f["response"],
                w,
                h,
                meta={"key": str(f["key"]), "version": int(f["version"])},
            )


# --------------------------------------------------------------------------------------------
# One image
# --------------------------------------------------------------------------------------------
def _normalise_descriptors(desc: np.ndarray, root_sift: bool) -> np.ndarray:
    desc = desc.astype(np.float32)
    if root_sift:
        # RootSIFT: L1-normalise, square root; the result has unit L2 norm.
        desc = np.sqrt(desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12))
    else:
        desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    return desc


def load_mask(path: str | Path, width: int, height: int) -> np.ndarray:
    """A boolean keep-mask ``(H, W)`` from a mask image (non-zero = keep), resized to fit."""
    import cv2

    from alvimg.loading import read_image

    mask = read_image(path)
    if mask.shape != (height, width):
        mask = cv2.resize(mask, (width, height), interpolation=cv2.INTER_NEAREST)
    return mask > 0


BAND_DARK_LEVEL = 12  # grey level at or below which a pixel counts as masked black
BAND_ROW_FRACTION = 0.9  # a row this dark (fraction of its pixels) belongs to the band
BAND_MARGIN = 0.03  # the band is widened by this fraction of the height (its edge's support)


def black_band_mask(image: np.ndarray) -> np.ndarray:
    """Keep-mask ``(H, W)`` without the black bands at the top and bottom of a panorama.

    A band is the run of rows from an edge in which at least ``BAND_ROW_FRACTION`` of the
    pixels are at most ``BAND_DARK_LEVEL``; it is widened by ``BAND_MARGIN`` of the height
    (at least 2 rows) so that keypoints on its edge go too. An image without such rows keeps
    every pixel.

    Parameters
    ----------
    image : ndarray of shape (H, W), uint8
    """
    height = image.shape[0]
    dark_rows = (image <= BAND_DARK_LEVEL).mean(axis=1) >= BAND_ROW_FRACTION
    keep = np.ones(image.shape, bool)
    margin = max(2, int(round(BAND_MARGIN * height)))
    # Length of the dark run from each edge.
    top = int(np.argmin(dark_rows)) if not dark_rows.all() else height
    bottom = int(np.argmin(dark_rows[::-1])) if not dark_rows.all() else height
    if top:
        keep[: min(height, top + margin)] = False
    if bottom:
        keep[max(0, height - bottom - margin) :] = False
    return keep


def extract_features(
    image: np.ndarray,
    projection: Projection,
    settings: FeatureSettings = FeatureSettings(),
    mask: np.ndarray | None = None,
) -> Features:
    """SIFT keypoints and descriptors of one panorama, with camera-frame bearings.

    Parameters
    ----------
    image : ndarray of shape (H, W), uint8
        Grey panorama in ``projection`` (see :func:`alvimg.loading.read_image`).
    projection : the panorama's projection.
    settings : extraction settings.
    mask : ndarray of bool, shape (H, W), optional
        Where keypoints may lie (True = keep); combined with ``settings.mask`` and the
        latitude band.

    Returns
    -------
    Features
        Sorted by decreasing response, at most ``settings.max_features`` keypoints.
    """
    import cv2

    if image.ndim != 2 or image.dtype != np.uint8:
        raise AlvimgError(f"{image.shape=} {image.dtype=} but expected a (H, W) uint8 image")
    height, width = image.shape
    keep = np.ones((height, width), bool) if mask is None else np.asarray(mask, bool)
    if keep.shape != image.shape:
        raise AlvimgError(f"{keep.shape=} but the image is {image.shape}")
    if settings.mask:
        keep = keep & load_mask(settings.mask, width, height)
    if settings.auto_mask:
        keep = keep & black_band_mask(image)
    lo, hi = np.deg2rad(settings.lat_band_deg)
    lat_rows = projection.lat_from_row(np.arange(height), height)
    keep = keep & ((lat_rows >= lo) & (lat_rows <= hi))[:, None]

    # Wrap the seam: pad each side with the opposite edge so a keypoint near u = 0 or u = W
    # sees its whole neighbourhood; keypoints detected in the padding are copies and dropped.
    pad = int(round(settings.seam_pad * width))
    # first_octave 0: detect on the 2x2-averaged panorama. OpenCV upsamples it back, so its
    # first octave runs at the panorama's own resolution with SIFT's base blur (sigma 1.6 px)
    # and the finer, upsampled octave is skipped (a quarter of the pixels). Half-image pixel
    # q covers pixels 2q and 2q + 1; with OpenCV's quarter-pixel bias (below) a reported
    # position p is pixel index 2 (p - 0.25) + 0.5 = 2 p.
    scale = 2 if settings.first_octave == 0 else 1
    pad += pad % scale
    padded = np.concatenate([image[:, width - pad :], image, image[:, :pad]], axis=1)
    padded_keep = np.concatenate([keep[:, width - pad :], keep, keep[:, :pad]], axis=1)
    # Detect on the whole padded image and filter after (OpenCV's SIFT applies a mask to the
    # keypoints it detected on the whole image, before computing their descriptors).
    sift = cv2.SIFT_create(
        nfeatures=0,
        contrastThreshold=settings.contrast_threshold,
        edgeThreshold=settings.edge_threshold,
    )
    if scale == 1:
        keypoints, desc = sift.detectAndCompute(padded, padded_keep.astype(np.uint8) * 255)
    else:
        even = padded[: height - height % 2, : padded.shape[1] - padded.shape[1] % 2]
        small = cv2.resize(even, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        inside_keep = padded_keep.copy()  # the original width: a keypoint kept below
        inside_keep[:, : pad - 1] = False
        inside_keep[:, pad + width + 1 :] = False
        keypoints, desc = sift.detectAndCompute(small, _half_size_mask(inside_keep, small.shape))
    if not keypoints:
        return _empty(width, height)
    # OpenCV's SIFT builds its pyramid on a 2x-upsampled base whose pixel j lies at original
    # index j / 2 - 0.25, but reports j / 2: every keypoint comes out +0.25 px right and down
    # (measured on blobs at known positions, tests/test_features.py). Undo it to get pixel
    # indices (centre of pixel (0, 0) at (0, 0)), the conventions' (u + 0.5, v + 0.5).
    pts = np.array([kp.pt for kp in keypoints], dtype=np.float64)
    pts = pts - SIFT_UPSCALE_OFFSET_PX if scale == 1 else pts * scale
    size = np.array([kp.size for kp in keypoints], dtype=np.float32) * scale
    response = np.array([kp.response for kp in keypoints], dtype=np.float32)
    u = pts[:, 0] - pad
    inside = (u >= -0.5) & (u < width - 0.5)
    if scale != 1:  # the mask, applied at the keypoint's pixel as OpenCV does
        rows = np.clip(np.rint(pts[:, 1]).astype(np.intp), 0, height - 1)
        cols = np.clip(np.rint(pts[:, 0]).astype(np.intp), 0, padded.shape[1] - 1)
        inside &= padded_keep[rows, cols]
    order = np.flatnonzero(inside)[np.argsort(-response[inside], kind="stable")]
    if settings.max_features:
        order = order[: settings.max_features]
    uv = np.stack([u[order], pts[order, 1]], axis=-1)
    return Features(
        uv=uv,
        bearings_cam=projection.bearings_from_pixels(uv[:, 0], uv[:, 1], width, height),
        descriptors=_normalise_descriptors(desc[order], settings.root_sift),
        size=size[order],
        response=response[order],
        width=width,
        height=height,
    )


def _half_size_mask(keep: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A keypoint mask (uint8, ``shape``) for SIFT on the half-size image, from ``keep``
    (bool, the full-size image's): on where a kept pixel lies within two full-size pixels.

    OpenCV's SIFT detects on the whole image, then drops the keypoints whose pixel
    (``(int)(x + 0.5)``) is off in the mask, then computes the descriptors of the rest: the
    keypoints in the seam padding and outside the latitude band (a tenth or more) cost no
    descriptor. A keypoint in half-size pixel (r, c) is at full-size pixel ``2r +- 1``,
    ``2c +- 1`` after the doubling and rounding of :func:`extract_features`'s exact filter,
    which every kept keypoint still passes: the mask only spares work, the features are the
    same (tested).
    """
    h, w = shape
    k = np.pad(np.asarray(keep, bool), 2)
    rows = np.zeros((h, k.shape[1]), bool)
    for d in range(5):  # any over full-size rows 2r - 2 .. 2r + 2 ...
        rows |= k[d : d + 2 * h : 2]
    out = np.zeros((h, w), bool)
    for d in range(5):  # ... and columns 2c - 2 .. 2c + 2
        out |= rows[:, d : d + 2 * w : 2]
    return out.astype(np.uint8) * 255


def _empty(width: int, height: int) -> Features:
    return Features(
        np.zeros((0, 2)),
        np.zeros((0, 3)),
        np.zeros((0, 128), np.float32),
        np.zeros(0, np.float32),
        np.zeros(0, np.float32),
        width,
        height,
    )


def settings_identity(settings: FeatureSettings) -> dict:
    """The feature settings as a cache key sees them: ``asdict`` with the mask image named by
    its content (:func:`~alvimg.utils.file_digest`), not its path, so that one mask written
    into each output folder (``body_mask.png``) is one mask to every cache.

    Raises :class:`AlvimgError` when the mask file cannot be read.
    """
    out = asdict(settings)
    if settings.mask:
        try:
            out["mask"] = file_digest(settings.mask)
        except OSError as exc:
            raise AlvimgError(f"--mask {settings.mask}: cannot read ({exc.strerror})") from None
    return out


def features_dir(
    cache_dir: Path, settings: FeatureSettings, projection: Projection | None = None
) -> Path:
    """The cache folder of one feature setting: ``features-<hash>``.

    The hash covers everything a feature file depends on besides its image: the settings (the
    mask by its content, :func:`settings_identity`) and the dataset's projection (bearings
    follow from it). Raises :class:`AlvimgError` when the mask file cannot be read.
    """
    inputs = [(projection or Projection()).to_json()]
    identity = settings_identity(settings)
    key = store.key("features", FEATURES_VERSION, identity, inputs, length=10)
    return Path(cache_dir) / f"features-{key}"


def feature_key(folder: Path, image_path: Path) -> str:
    """The identity of one feature file: its folder (settings) and its image's bytes.

    Pair caches key their entries on it, so a changed image or setting never meets old
    matches.
    """
    return settings_hash((Path(folder).name, file_digest(image_path)), length=20)


def read_verified(cache_file: Path, key: str) -> Features | None:
    """The cached features if the file is whole, current and made from ``key``; else None.

    Every array is read (which checks each member's CRC), so a damaged file is recomputed
    instead of failing later.
    """
    if not cache_file.is_file():
        return None
    try:
        feats = Features.load(cache_file)
    except Exception:  # a damaged cache file is simply redone
        return None
    if feats.meta["version"] != FEATURES_VERSION or feats.meta["key"] != key:
        return None
    n = len(feats.uv)
    shapes_ok = (
        feats.bearings_cam.shape == (n, 3)
        and feats.descriptors.shape == (n, 128)
        and feats.size.shape == (n,)
        and feats.response.shape == (n,)
    )
    return feats if shapes_ok else None


def image_features(
    image_path: str | os.PathLike, projection: Projection, settings: FeatureSettings
) -> Features:
    """The features of one image file: read (at most ``settings.max_width`` wide, its alpha
    channel as a mask) and extracted. Raises :class:`AlvimgError` for an unusable image."""
    from alvimg.loading import read_image

    grey, alpha = read_image(image_path, projection, keep_alpha=True, max_width=settings.max_width)
    return extract_features(grey, projection, settings, mask=alpha)


def extract_to_cache(
    job: tuple[str, str, str], projection: Projection, settings: FeatureSettings
) -> str | None:
    """Worker: extract one image into its cache file; returns an error message or None.

    ``job`` is (image path, cache file, feature key from :func:`feature_key`).
    """
    single_threaded_worker()
    image_path, cache_file, key = Path(job[0]), Path(job[1]), job[2]
    try:
        feats = image_features(image_path, projection, settings)
    except AlvimgError as exc:
        return str(exc)
    feats.meta["key"] = key
    feats.save(cache_file)
    return None


@dataclass
class FeaturePlan:
    """Which feature files a dataset needs and which of them must still be extracted.

    Attributes
    ----------
    files : dict of capture index -> cache file (``<cache>/features-<hash>/<image>.npz``)
    todo : list of capture indices whose cache file is missing, stale or damaged
    problems : dict of capture index -> one-line message (image missing)
    keys : dict of capture index -> feature key (:func:`feature_key`) of every readable image
    """

    files: dict[int, Path]
    todo: list[int]
    problems: dict[int, str]
    keys: dict[int, str] = field(default_factory=dict)

    def job(self, dataset, i: int) -> tuple[str, str, str]:
        """The argument of :func:`extract_to_cache` for capture ``i``."""
        return str(dataset.image_path(i)), str(self.files[i]), self.keys[i]


def plan_dataset_features(
    dataset,
    settings: FeatureSettings = FeatureSettings(),
    cache_dir: str | os.PathLike = ".alvimg_cache",
    indices=None,
) -> FeaturePlan:
    """The cache files of every capture (or ``indices``) and those still to extract."""
    from alvimg.dataset import not_a_file
    from alvimg.loading import safe_name

    out_dir = features_dir(Path(cache_dir), settings, dataset.projection)
    out_dir.mkdir(parents=True, exist_ok=True)
    idx = list(range(len(dataset))) if indices is None else [int(i) for i in indices]
    files = {i: out_dir / f"{safe_name(dataset.images[i])}.npz" for i in idx}
    todo, problems, keys = [], {}, {}
    for i in idx:
        image_path = dataset.image_path(i)
        try:
            keys[i] = feature_key(out_dir, image_path)
        except OSError as exc:
            problems[i] = f"{image_path}: " + (
                f"image {not_a_file(image_path)}"
                if not image_path.is_file()
                else f"cannot read ({exc.strerror})"
            )
            continue
        if read_verified(files[i], keys[i]) is None:
            todo.append(i)
    logger.info(
        "features: %d of %d images cached in %s",
        len(idx) - len(todo) - len(problems),
        len(idx),
        out_dir,
    )
    return FeaturePlan(files, todo, problems, keys)


def extract_dataset_features(
    dataset,
    settings: FeatureSettings = FeatureSettings(),
    cache_dir: str | os.PathLike = ".alvimg_cache",
    workers: int | None = None,
    indices=None,
) -> tuple[list[Features | None], dict[int, str]]:
    """Features of every capture (or ``indices``), extracted once and cached.

    Parameters
    ----------
    dataset : alvimg.dataset.Dataset
    settings : extraction settings; their hash names the cache folder.
    cache_dir : the cache root (never inside a read-only dataset unless asked).
    workers : processes (default: every core).
    indices : capture indices to extract (default: all).

    Returns
    -------
    features : list of Features or None, one per capture of ``dataset``
        None where the image could not be read or was not requested.
    problems : dict of capture index -> one-line message for images that failed to load
    """
    plan = plan_dataset_features(dataset, settings, cache_dir, indices)
    problems = dict(plan.problems)
    if plan.todo:
        work = partial(extract_to_cache, projection=dataset.projection, settings=settings)
        jobs = [plan.job(dataset, i) for i in plan.todo]
        pool = worker_pool(workers if len(jobs) > 1 else 1)
        try:
            errors = list(progress(pool.map(work, jobs), total=len(jobs), desc="features"))
        finally:
            pool.shutdown()
        for i, err in zip(plan.todo, errors, strict=True):
            if err is not None:
                problems[i] = err
    result: list[Features | None] = [None] * len(dataset)
    for i in plan.files:
        if i not in problems:
            result[i] = Features.load(plan.files[i])
    return result, problems


_MEMO: dict[tuple[str, int, int], Features] = {}
_MEMO_SIZE = 256  # feature files a worker keeps in memory (about 1 MB each)


def load_features_memo(path: str | os.PathLike) -> Features:
    """:meth:`Features.load` through a per-process memo keyed by path, size and mtime.

    Matching loads every image once per partner; reading an npz costs several milliseconds,
    as much as matching the pair, so workers keep the files they have read.
    """
    st = os.stat(path)
    key = (str(path), st.st_size, st.st_mtime_ns)
    feats = _MEMO.get(key)
    if feats is None:
        if len(_MEMO) >= _MEMO_SIZE:
            _MEMO.pop(next(iter(_MEMO)))
        feats = _MEMO[key] = Features.load(Path(path))
    return feats


__all__ = [
    "FeatureSettings",
    "Features",
    "FeaturePlan",
    "black_band_mask",
    "extract_dataset_features",
    "extract_features",
    "extract_to_cache",
    "image_features",
    "feature_key",
    "features_dir",
    "load_features_memo",
    "load_mask",
    "plan_dataset_features",
    "read_verified",
    "settings_identity",
]
