"""Stage 1, loading: read and validate panoramas, and open loose Photo Sphere (GPano) photos.

:func:`read_image` reads one panorama (8- or 16-bit; grey, colour or with alpha) as an 8-bit
grey image and checks that it is complete and fits the dataset's projection.
:func:`open_source` turns what the user pointed at into a :class:`~alvimg.dataset.Dataset`:
a dataset folder (``captures.csv``), or a folder / list of equirectangular JPEGs whose XMP
carries Google's GPano tags (projection, heading of the image centre, cropped area).
"""

from __future__ import annotations

import hashlib
import math
import re
import sys
import threading
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alvimg.conventions import Projection
from alvimg.dataset import CAPTURES_CSV, Dataset, DatasetMeta, load_dataset, not_a_file
from alvimg.errors import AlvimgError, DatasetError
from alvimg.utils import logger

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")
GPANO_NS = "http://ns.google.com/photos/1.0/panorama/"


# --------------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------------
# Entropy-coded JPEG data ends at the first 0xFF followed by neither a stuffed 0x00 nor a
# restart marker (0xD0-0xD7): the next marker.
_JPEG_MARKER = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")


def _jpeg_end(data: bytes) -> int | None:
    """The offset just past a JPEG's end-of-image marker, or None when the stream stops first.

    The marker segments are walked (and each scan's entropy-coded data skipped), so data
    appended after a complete image (a motion photo's video, a camera's trailer) is left
    alone, and an end marker inside a thumbnail or the appended data is not mistaken for it.
    """
    pos, n = 2, len(data)
    while pos + 2 <= n:
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0xD9:
            return pos + 2
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:  # no length field
            pos += 2
            continue
        if pos + 4 > n:
            return None
        pos += 2 + int.from_bytes(data[pos + 2 : pos + 4], "big")
        if marker == 0xDA:  # start of scan: skip its entropy-coded data
            found = _JPEG_MARKER.search(data, pos)
            if found is None:
                return None
            pos = found.start()
    return None


def _png_complete(data: bytes) -> bool:
    """Whether a PNG's chunks run to an IEND chunk (anything after it is ignored)."""
    pos, n = 8, len(data)
    while pos + 8 <= n:
        length = int.from_bytes(data[pos : pos + 4], "big")
        if data[pos + 4 : pos + 8] == b"IEND":
            return True
        pos += 12 + length
    return False


def _check_complete(path: Path, data: bytes) -> None:
    """Raise if a JPEG or PNG file is cut short (OpenCV decodes those silently, part grey).

    A complete image followed by other data (motion photos append a video) is accepted.
    """
    if data[:2] == b"\xff\xd8":
        if _jpeg_end(data) is None:
            raise DatasetError(f"{path}: truncated JPEG (no end-of-image marker)")
    elif data[:8] == b"\x89PNG\r\n\x1a\n":
        if not _png_complete(data):
            raise DatasetError(f"{path}: truncated PNG (no IEND chunk)")


def grey_from_array(image, where: str = "image") -> tuple[np.ndarray, np.ndarray | None]:
    """Convert a decoded panorama array to 8-bit grey, with its alpha channel as a mask.

    Parameters
    ----------
    image : array_like of shape (H, W), (H, W, 1), (H, W, 3) BGR or (H, W, 4) BGRA, uint8 or uint16.
    where : name of the image for error messages (a path or a description).

    Returns
    -------
    grey : ndarray of shape (H, W), uint8
        16-bit values are scaled to 8 bits; colour is converted with OpenCV's BGR->grey weights.
    mask : ndarray of bool, shape (H, W) (True = alpha > 127, opaque), or None without alpha.

    Raises
    ------
    AlvimgError
        Another pixel type, or a shape that is not one of the above.
    """
    import cv2

    image = np.asarray(image)
    if image.dtype == np.uint16:
        image = (image.astype(np.float32) * (255.0 / 65535.0) + 0.5).astype(np.uint8)
    if image.dtype != np.uint8:
        raise AlvimgError(
            f"{where}: unsupported pixel type {image.dtype}; expected uint8 or uint16"
        )
    alpha = None
    if image.ndim == 3 and image.shape[2] == 4:
        alpha = image[:, :, 3] > 127
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    elif image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    elif image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    elif image.ndim != 2:
        raise AlvimgError(
            f"{where}: unsupported image shape {image.shape}; expected (H, W[, 1|3|4])"
        )
    return image, alpha


# The working size: wider panoramas are downscaled while they are decoded, so that memory stays
# bounded whatever the input (measured: SIFT with its upsampled first octave peaks at 2.3 GB on
# a 4096 x 2048 panorama, 1.3 GB at 3072 x 1536; evaluate's first_octave=0 needs a quarter).
MAX_WIDTH = 3072
# Larger images are refused before decoding (PIL's decompression-bomb limit).
MAX_PIXELS = 2 * 89_478_485

_STDERR_LOCK = threading.Lock()


# The smallest image read as a panorama: a stray thumbnail or placeholder pixel is refused
# (and skipped with a warning by evaluate) rather than resized to nothing.
MIN_WIDTH, MIN_HEIGHT = 16, 4
# EXIF orientations (tag 0x0112) in words; only 1 (upright) is read.
EXIF_ORIENTATION = 0x0112
ORIENTATIONS = {
    2: "mirrored",
    3: "rotated 180 degrees",
    4: "upside down, mirrored",
    5: "rotated 90 degrees, mirrored",
    6: "rotated 90 degrees",
    7: "rotated 270 degrees, mirrored",
    8: "rotated 270 degrees",
}


def image_size(path: str | Path, data: bytes | None = None) -> tuple[int, int]:
    """(width, height) of an image file from its header, without decoding the pixels."""
    return _header(Path(path), data)[:2]


def _header(path: Path, data: bytes | None = None) -> tuple[int, int, int]:
    """(width, height, EXIF orientation) from an image's header; 1 when it has no tag.

    A TIFF that PIL cannot open (32-bit float colour) is measured by decoding it with OpenCV.
    """
    import io
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            source = io.BytesIO(data) if data is not None else path
            with Image.open(source) as im:
                orientation = int(im.getexif().get(EXIF_ORIENTATION, 1) or 1)
                return (*im.size, orientation)
    except Image.DecompressionBombError:
        raise DatasetError(
            f"{path}: image has more than {MAX_PIXELS:,} pixels; too large to read"
        ) from None
    except Image.UnidentifiedImageError:  # its message names the in-memory buffer
        if data is None:
            data = path.read_bytes()
        if data[:4] in (b"II*\x00", b"MM\x00*"):
            image = _decode(path, data, -1)
            if image is not None:
                return image.shape[1], image.shape[0], 1
        raise DatasetError(f"{path}: not a readable image (unknown format)") from None
    except Exception as exc:  # PIL raises many types for bad files
        raise DatasetError(f"{path}: not a readable image ({exc})") from None


def _decode(path: Path, data: bytes, flags: int) -> np.ndarray | None:
    import cv2

    if data[:2] == b"\xff\xd8":
        return _decode_jpeg_checked(path, data, flags)
    return cv2.imdecode(np.frombuffer(data, np.uint8), flags)


def _decode_jpeg_checked(path: Path, data: bytes, flags: int) -> np.ndarray | None:
    """Decode a JPEG, refusing data that libjpeg reports as corrupt.

    libjpeg decodes damaged entropy-coded data as grey and only prints a warning ("Corrupt
    JPEG data: ...") on stderr, which OpenCV does not return; a file cut short with an end
    marker appended passes every structural check. The warning is caught at the file
    descriptor (under a lock: fd 2 is process-wide) and turned into an error.
    """
    import os
    import tempfile

    import cv2

    with _STDERR_LOCK, tempfile.TemporaryFile() as captured:
        sys.stderr.flush()
        saved = os.dup(2)
        try:
            os.dup2(captured.fileno(), 2)
            image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        text = captured.read().decode("utf-8", "replace")
    warnings = [ln.strip() for ln in text.splitlines() if "JPEG" in ln or "jpeg" in ln]
    others = [ln for ln in text.splitlines() if ln.strip() and ln.strip() not in warnings]
    if others:  # not ours: pass it on
        sys.stderr.write("\n".join(others) + "\n")
    if warnings:
        raise DatasetError(f"{path}: damaged JPEG data (the decoder reports: {warnings[0]})")
    return image


def read_image(
    path: str | Path,
    projection: Projection | None = None,
    keep_alpha: bool = False,
    max_width: int | None = MAX_WIDTH,
) -> np.ndarray | tuple[np.ndarray, np.ndarray | None]:
    """Read a panorama as an 8-bit grey image and validate it.

    Parameters
    ----------
    path : path of the image file.
    projection : if given, the image's width x height must fit its aspect ratio.
    keep_alpha : also return the alpha channel as a validity mask (True = opaque), or None.
    max_width : the working width: a wider image is downscaled to it while decoding (JPEGs
        are decoded at 1/2, 1/4 or 1/8 scale first), keeping the aspect; None or 0 = never.
        Every image of a dataset goes through the same rule, and bearings depend only on the
        fractional pixel position, so the result is the same panorama at a coarser sampling.

    Returns
    -------
    grey : ndarray of shape (H, W), uint8
        16-bit images are scaled to 8 bits; colour is converted with OpenCV's BGR->grey weights.
    mask : ndarray of bool, shape (H, W), or None (only with ``keep_alpha``)

    Raises
    ------
    DatasetError
        Missing (or a symlink loop), empty, truncated, damaged, too large, too small (under
        ``MIN_WIDTH`` x ``MIN_HEIGHT``), not upright (an EXIF orientation other than 1) or
        undecodable file, a float image outside [0, 1], or a size that does not fit. Data after
        a complete JPEG or PNG (a motion photo's video) is ignored.
    """
    import cv2

    path = Path(path)
    data, width, height = _checked_bytes(path)
    factor = width / max_width if max_width and width > max_width else 1.0
    is_jpeg = data[:2] == b"\xff\xd8"
    # Orientation tags are refused (_checked_bytes), and OpenCV would apply one only to
    # reduced decoding: it is ignored in every mode so that no width reads differently.
    flags = cv2.IMREAD_UNCHANGED
    if is_jpeg and factor >= 2:  # libjpeg scales while decoding: the full size never exists
        reduce = 8 if factor >= 8 else 4 if factor >= 4 else 2
        flags = {
            2: cv2.IMREAD_REDUCED_GRAYSCALE_2,
            4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
            8: cv2.IMREAD_REDUCED_GRAYSCALE_8,
        }[reduce] | cv2.IMREAD_IGNORE_ORIENTATION
    image = _decode(path, data, flags)
    del data
    if image is None or image.size == 0:
        raise DatasetError(f"{path}: not a readable image (corrupt or unknown format)")
    if image.dtype in (np.float32, np.float64):
        image = _float_to_8bit(path, image)
    try:
        image, alpha = grey_from_array(image, where=str(path))
    except AlvimgError as exc:
        raise DatasetError(str(exc)) from None
    if factor > 1.0:
        size = (int(max_width), max(1, int(round(height * max_width / width))))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        if alpha is not None:
            alpha = cv2.resize(alpha.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
        logger.debug("%s: %dx%d read at the working size %dx%d", path, width, height, *size)
    if projection is not None:
        try:
            projection.check_size(image.shape[1], image.shape[0], where=str(path))
        except AlvimgError as exc:
            raise DatasetError(str(exc)) from None
    return (image, alpha) if keep_alpha else image


def _checked_bytes(path: Path) -> tuple[bytes, int, int]:
    """The bytes, width and height of an image file that exists, is complete and upright and
    is neither absurdly large nor too small."""
    if not path.is_file():
        raise DatasetError(f"{path}: image {not_a_file(path)}")
    data = path.read_bytes()
    if not data:
        raise DatasetError(f"{path}: empty file (0 bytes)")
    _check_complete(path, data)
    width, height, orientation = _header(path, data)
    if width * height > MAX_PIXELS:
        raise DatasetError(
            f"{path}: image is {width}x{height}, more than {MAX_PIXELS:,} pixels; too large to read"
        )
    if width < MIN_WIDTH or height < MIN_HEIGHT:
        raise DatasetError(
            f"{path}: image is {width}x{height}, too small for a panorama (at least "
            f"{MIN_WIDTH}x{MIN_HEIGHT} pixels)"
        )
    if orientation != 1:
        what = ORIENTATIONS.get(orientation, f"value {orientation}")
        raise DatasetError(
            f"{path}: EXIF orientation {orientation} ({what}); panoramas must be stored "
            "upright (docs/CONVENTIONS.md): rotate the pixels and reset the tag, e.g. "
            "exiftran -ai FILE, or exiftool -Orientation=1 -n FILE if already upright"
        )
    return data, width, height


def _float_to_8bit(path: Path, image: np.ndarray) -> np.ndarray:
    """A floating-point image (a float TIFF) as 8 bits: values are intensities in [0, 1]."""
    finite = np.isfinite(image)
    lo, hi = (float(image[finite].min()), float(image[finite].max())) if finite.any() else (0, 0)
    if not finite.all() or lo < -1e-3 or hi > 1 + 1e-3:
        raise DatasetError(
            f"{path}: floating-point image with values in [{lo:g}, {hi:g}]"
            f"{'' if finite.all() else ' and NaN/inf'}; alvimg reads float images as "
            "intensities in [0, 1] (save HDR or 0-255 floats as 8- or 16-bit)"
        )
    return np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)


def check_image(path: str | Path, projection: Projection | None = None) -> tuple[int, int]:
    """Check an image as :func:`read_image` would read it (complete, undamaged, upright,
    fitting ``projection``); returns its full ``(width, height)``. Every command that reads
    panoramas (``poses`` before COLMAP reads them itself) refuses the same files."""
    path = Path(path)
    width, height = image_size(path)
    image = read_image(path, max_width=max(MIN_WIDTH, width // 8))  # decodes every byte
    if projection is not None:
        try:
            projection.check_size(width, height, where=str(path))
        except AlvimgError as exc:
            raise DatasetError(str(exc)) from None
    del image
    return width, height


# --------------------------------------------------------------------------------------------
# Photo Sphere XMP (GPano)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GPano:
    """The GPano fields of a Photo Sphere's XMP that matter for bearings."""

    projection_type: str  # "equirectangular" for usable panoramas
    heading_deg: float  # compass heading of the image centre (NaN when absent)
    full_width: int  # FullPanoWidthPixels
    full_height: int  # FullPanoHeightPixels
    crop_width: int  # CroppedAreaImageWidthPixels
    crop_height: int  # CroppedAreaImageHeightPixels
    crop_left: int  # CroppedAreaLeftPixels
    crop_top: int  # CroppedAreaTopPixels

    def projection(self, where: str = "") -> Projection:
        """The (possibly partial) equirectangular projection of the cropped image."""
        if self.projection_type.lower() != "equirectangular":
            raise DatasetError(
                f"{where}: GPano ProjectionType={self.projection_type!r}; only "
                f"equirectangular photos are supported"
            )
        if self.crop_width != self.full_width or self.crop_left != 0:
            raise DatasetError(
                f"{where}: the photo covers {self.crop_width} of {self.full_width} columns "
                f"(CroppedAreaLeftPixels={self.crop_left}); alvimg needs the full 360 degrees"
            )
        # Rows are linear in latitude over the full canvas: 180 degrees per full height.
        top = 90.0 - 180.0 * self.crop_top / self.full_height
        bottom = 90.0 - 180.0 * (self.crop_top + self.crop_height) / self.full_height
        return Projection("equirectangular", (round(bottom, 9), round(top, 9)))


def _xmp_packet(data: bytes) -> bytes | None:
    start = data.find(b"<x:xmpmeta")
    if start < 0:
        return None
    end = data.find(b"</x:xmpmeta>", start)
    return None if end < 0 else data[start : end + len(b"</x:xmpmeta>")]


def read_gpano(path: str | Path) -> GPano | None:
    """The GPano tags of a photo's XMP packet, or None when it has none.

    Tags may be written as attributes of ``rdf:Description`` or as child elements; both are
    read. Missing crop fields default to the full image.
    """
    path = Path(path)
    packet = _xmp_packet(path.read_bytes())
    if packet is None:
        return None
    try:
        root = ET.fromstring(packet)
    except ET.ParseError as exc:
        raise DatasetError(f"{path}: unreadable XMP packet ({exc})") from None
    tags: dict[str, str] = {}
    prefix = "{" + GPANO_NS + "}"
    for elem in root.iter():
        for key, value in elem.attrib.items():
            if key.startswith(prefix):
                tags[key[len(prefix) :]] = value
        if elem.tag.startswith(prefix) and elem.text:
            tags[elem.tag[len(prefix) :]] = elem.text.strip()
    if "ProjectionType" not in tags:
        return None

    def number(name: str, default: float) -> float:
        if name not in tags:
            return default
        try:
            value = float(tags[name])
        except ValueError:
            raise DatasetError(f"{path}: GPano {name}={tags[name]!r} is not a number") from None
        if not math.isfinite(value):
            raise DatasetError(f"{path}: GPano {name}={tags[name]!r} is not a finite number")
        return value

    full_w = int(number("FullPanoWidthPixels", 0))
    full_h = int(number("FullPanoHeightPixels", 0))
    crop_w = int(number("CroppedAreaImageWidthPixels", full_w))
    crop_h = int(number("CroppedAreaImageHeightPixels", full_h))
    return GPano(
        projection_type=tags["ProjectionType"],
        heading_deg=number("PoseHeadingDegrees", float("nan")),
        full_width=full_w,
        full_height=full_h,
        crop_width=crop_w,
        crop_height=crop_h,
        crop_left=int(number("CroppedAreaLeftPixels", 0)),
        crop_top=int(number("CroppedAreaTopPixels", 0)),
    )


def dataset_from_photos(paths: list[Path], root: Path | None = None) -> Dataset:
    """A dataset (no positions) from loose equirectangular photos with GPano XMP.

    Every photo must carry GPano tags and all must share one projection; the heading column is
    ``PoseHeadingDegrees`` (NaN when a photo has none). Paths are kept relative to ``root``
    (default: their common folder).
    """
    if not paths:
        raise DatasetError(f"{root}: no images found")
    paths = [Path(p) for p in paths]
    root = Path(root) if root is not None else Path(*_common_parts(paths))
    projection = None
    headings, images = [], []
    for p in paths:
        gp = read_gpano(p)
        if gp is None:
            raise DatasetError(
                f"{p}: no GPano XMP tags; loose photos need Photo Sphere metadata "
                f"(or put them in a dataset folder with {CAPTURES_CSV})"
            )
        if gp.full_width == 0 or gp.full_height == 0:
            w, h = image_size(p)
            gp = GPano(gp.projection_type, gp.heading_deg, w, h, w, h, 0, 0)
        proj = gp.projection(where=str(p))
        if projection is None:
            projection = proj
        elif proj != projection:
            raise DatasetError(
                f"{p}: vertical field of view {list(proj.vertical_fov_deg)} differs from the "
                f"other photos' {list(projection.vertical_fov_deg)}"
            )
        headings.append(gp.heading_deg)
        images.append(p.resolve().relative_to(root.resolve()).as_posix())
    ids = [Path(i).stem for i in images]
    if len(set(ids)) != len(ids):
        ids = [Path(i).with_suffix("").as_posix() for i in images]
    n = len(images)
    nan = np.full(n, np.nan)
    return Dataset(
        root=root,
        ids=ids,
        images=images,
        x=nan.copy(),
        y=nan.copy(),
        z=nan.copy(),
        heading_deg=np.array(headings, dtype=float),
        t=nan.copy(),
        meta=DatasetMeta(
            projection=projection,
            name=root.name,
            heading_source="gpano",
            description="loose Photo Sphere photos",
        ),
    )


def _common_parts(paths: list[Path]) -> list[str]:
    parts = [p.resolve().parent.parts for p in paths]
    common = []
    for level in zip(*parts, strict=False):
        if all(x == level[0] for x in level):
            common.append(level[0])
        else:
            break
    return common


def open_source(source: str | Path | list) -> Dataset:
    """A dataset from a dataset folder, a ``captures.csv``, a folder of GPano photos or a list.

    Raises :class:`DatasetError` when the source is none of these.
    """
    if isinstance(source, (list, tuple)):
        return dataset_from_photos([Path(p) for p in source])
    source = Path(source)
    if source.is_dir() and not (source / CAPTURES_CSV).exists():
        photos = sorted(
            p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
        )
        if not photos:
            raise DatasetError(
                f"{source}: neither a dataset folder ({CAPTURES_CSV} missing) nor a folder of "
                f"panorama photos"
            )
        return dataset_from_photos(photos, root=source)
    if source.is_file() and source.suffix.lower() in IMAGE_SUFFIXES:
        return dataset_from_photos([source], root=source.parent)
    # Missing images are reported per capture when read (a warning and a skip), not here.
    return load_dataset(source, check_images=False)


def safe_name(relpath: str) -> str:
    """A flat, filesystem-safe cache key for an image path relative to the dataset.

    The readable part may collide (``a/b.png`` and ``a_b.png``); the hash suffix does not.
    """
    digest = hashlib.sha1(relpath.encode()).hexdigest()[:8]
    return f"{re.sub(r'[^A-Za-z0-9._-]+', '_', relpath)}-{digest}"
