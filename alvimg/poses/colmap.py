"""pycolmap plumbing: image checks, resampling, the work folder, features, matches, mapping.

Everything under ``out/work`` is keyed by content and verified before it is resumed from: a
damaged database is recomputed, a damaged model mapped again.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import math
import os
import shutil
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alvimg.conventions import EQUIRECTANGULAR, Projection
from alvimg.dataset import CAPTURES_CSV, DATASET_JSON, Dataset
from alvimg.errors import AlvimgError
from alvimg.poses.frames import colmap_pixels_from_alvimg
from alvimg.poses.settings import FORMAT_VERSION, PoseSettings
from alvimg.utils import (
    atomic_path,
    atomic_write_json,
    atomic_write_text,
    logger,
    progress,
    progress_bar,
    progress_clock,
    read_json_state,
    settings_hash,
)


def import_pycolmap():
    # pycolmap 4.2.1 aborts in Pillow's PNG writer (rig route) unless zlib and friends are loaded
    # first (shared/notes/pycolmap.md).
    import zlib  # noqa: F401

    import cv2  # noqa: F401

    in_main = threading.current_thread() is threading.main_thread()
    sigterm = signal.getsignal(signal.SIGTERM) if in_main else None
    try:
        import pycolmap
    except ImportError as exc:  # pragma: no cover - a dependency of the package
        raise AlvimgError(
            f"alvimg poses needs pycolmap>=4.2 ({exc}); pip install pycolmap"
        ) from None
    if sigterm is not None:
        # pycolmap's import installs glog's failure handler for SIGTERM too (a native stack
        # trace, then an abort): the handler there before stays (the CLI's one-line exit).
        signal.signal(signal.SIGTERM, sigterm)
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


def file_digest(path: Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def dataset_digest(dataset: Dataset) -> str:
    """A digest of what the poses depend on: the capture table, the metadata and every image
    (a subset of a dataset has its own)."""
    h = hashlib.sha1()
    for name in (CAPTURES_CSV, DATASET_JSON):
        p = dataset.root / name
        if p.exists():
            h.update(p.read_bytes())
    for i, rel in enumerate(dataset.images):
        path = dataset.image_path(i)
        h.update(f"{rel}:{file_digest(path) if path.is_file() else 'missing'};".encode())
    return h.hexdigest()[:16]


def check_images(dataset: Dataset) -> tuple[tuple[int, int], list[str], bool]:
    """Check every panorama: readable, fits the projection, no two files identical.

    Panoramas may differ in size (two passes of a joint reconstruction shot at two
    resolutions): COLMAP then reads every one resampled to the largest size, one camera.

    Returns the largest ``(width, height)``, the SHA-1 of each file (the cache key of the
    features: a changed or added image gets a fresh COLMAP database), and whether every
    panorama has that size.
    """
    from alvimg.loading import check_image

    sizes = {}
    digests: dict[str, int] = {}
    for i in progress(range(len(dataset)), total=len(dataset), desc="checking images"):
        path = dataset.image_path(i)
        sizes[i] = check_image(path)  # the check evaluate makes: damaged files are refused
        digest = file_digest(path)
        if digest in digests:
            raise AlvimgError(
                f"{dataset.root / CAPTURES_CSV}: captures {dataset.ids[digests[digest]]!r} and "
                f"{dataset.ids[i]!r} are the same image file ({dataset.images[digests[digest]]}, "
                f"{dataset.images[i]}); remove duplicates before running COLMAP"
            )
        digests[digest] = i
    first = {s: i for i, s in reversed(sizes.items())}
    for (width, height), i in first.items():
        dataset.projection.check_size(width, height, where=str(dataset.image_path(i)))
    largest = max(first, key=lambda wh: (wh[0] * wh[1], wh))
    if len(first) > 1:
        listing = ", ".join(f"{w}x{h} ({dataset.images[first[(w, h)]]})" for w, h in sorted(first))
        logger.info(
            "%s: panoramas of several sizes (%s): COLMAP reads them resampled to %dx%d",
            dataset.root,
            listing,
            *largest,
        )
    return largest, list(digests), len(first) == 1


def needs_resampling(projection: Projection, width: int, height: int) -> bool:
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


def _mask_digest(path: str) -> str:
    if not path:
        return ""
    try:
        return file_digest(Path(path))
    except OSError as exc:
        raise AlvimgError(f"--mask {path}: cannot read ({exc.strerror})") from None


def _apply_keep_masks(settings: PoseSettings, ws: Workspace, image_dir, names, mask_dir):
    """The mask folder COLMAP reads: ``mask_dir`` (what a resampled panorama saw, or None),
    with ``settings.mask`` and ``settings.lat_band_deg`` applied (in ``ws.keep``)."""
    import cv2

    from alvimg.features import load_mask

    if not settings.mask and settings.lat_band_deg == (-90.0, 90.0):
        return mask_dir
    for name in names:
        target = ws.keep / f"{name}.png"
        if target.exists():
            continue
        if mask_dir is not None:
            keep = cv2.imread(str(Path(mask_dir) / f"{name}.png"), cv2.IMREAD_GRAYSCALE) > 0
        else:
            from PIL import Image

            with Image.open(Path(image_dir) / name) as im:
                width, height = im.size
            keep = np.ones((height, width), bool)
        height, width = keep.shape
        if settings.mask:
            keep &= load_mask(settings.mask, width, height)
        lo, hi = np.deg2rad(settings.lat_band_deg)
        lat = EQUIRECTANGULAR.lat_from_row(np.arange(height), height)
        keep &= ((lat >= lo) & (lat <= hi))[:, None]
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(target) as tmp:
            if not cv2.imwrite(str(tmp), np.where(keep, 255, 0).astype(np.uint8)):
                raise AlvimgError(f"{target}: OpenCV could not write the mask")
    return ws.keep


class Workspace:
    """The cache of one route and feature/matching setting: database, pairs, models."""

    def __init__(self, out: Path, settings: PoseSettings, matching: str, images: list):
        key = {
            **settings.features_key(),
            "mask_digest": _mask_digest(settings.mask),
            "matching": matching,
            "images": images,
            "v": FORMAT_VERSION,
        }
        self.dir = out / "work" / f"{settings.route}-{settings_hash(key)}"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.database = self.dir / "database.db"
        self.panos = self.dir / "panos"  # panoramas as COLMAP sees them (when not the dataset's)
        self.masks = self.dir / "masks"
        self.keep = self.dir / "keep"  # masks with --mask and the latitude band applied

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


def _verify_database(pycolmap, ws: Workspace, names: list[str]) -> None:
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


def _prepare_panoramas(
    dataset: Dataset, ws: Workspace, size: tuple[int, int], flat: bool, uniform: bool = True
):
    """Where COLMAP reads the panoramas: ``(image_dir, names, mask_dir or None)``.

    Exact 2:1 full spheres of one size (``uniform``) are read where they are (or through
    symlinks when ``flat`` names are needed); anything else is resampled once into the
    workspace, at ``size``, with a mask.
    """
    import cv2

    width, height = size
    if uniform and not needs_resampling(dataset.projection, width, height):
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
        "resampled %d %s panoramas to full 2:1 spheres of %dx%d in %s",
        len(dataset),
        dataset.projection.kind,
        width_out,
        width_out // 2,
        ws.panos,
    )
    return ws.panos, names, ws.masks


def _extract(
    pycolmap,
    ws: Workspace,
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


# Listed image pairs per pycolmap matching call: a bar step. Calls of 7 pairs cost nothing
# measurable (office_grid, 208 neighbour pairs: 61 s in 30 calls, 64 s in one).
MATCH_CHUNK = 200


def _write_pairs(path: Path, pairs_of_names: list[tuple[str, str]]) -> Path:
    spaced = sorted({n for pair in pairs_of_names for n in pair if any(c.isspace() for c in n)})
    if spaced:
        raise AlvimgError(
            f"image path {spaced[0]!r} has white space, which COLMAP's pair lists cannot hold; "
            f"rename the images or use --matching exhaustive"
        )
    atomic_write_text(path, "".join(f"{a} {b}\n" for a, b in pairs_of_names))
    return path


def _match(pycolmap, ws: Workspace, settings: PoseSettings, matching_options, pairs_of_names):
    """Exhaustive matching (``pairs_of_names`` None) or matching of the listed image pairs."""
    matching_options.num_threads = settings.num_threads
    matching_options.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = settings.seed  # COLMAP's default (-1) differs per run
    if pairs_of_names is None:
        with progress_clock("COLMAP exhaustive matching"):
            pycolmap.match_exhaustive(
                ws.database, matching_options=matching_options, verification_options=verification
            )
        return
    # Listed pairs are matched a chunk at a time, for a bar with a total: each pair is matched
    # and verified on its own (a seeded RANSAC per pair), so the database is the same. A rig's
    # verification looks at every view pair of two frames together: one call for all.
    step = len(pairs_of_names) if matching_options.rig_verification else MATCH_CHUNK
    desc = "COLMAP matching" + (" (rig: no count)" if step == len(pairs_of_names) else "")
    with progress_bar(len(pairs_of_names), desc, unit="pair") as bar:
        for k in range(0, len(pairs_of_names), step):
            chunk = pairs_of_names[k : k + step]
            pairs_file = _write_pairs(ws.dir / "pairs.txt", chunk)
            pycolmap.match_image_pairs(
                ws.database,
                matching_options=matching_options,
                pairing_options=pycolmap.ImportedPairingOptions(match_list_path=pairs_file),
                verification_options=verification,
            )
            bar.update(len(chunk))


def _map(
    pycolmap, ws: Workspace, settings: PoseSettings, image_dir: Path, rig: bool, n_images: int
):
    """Run (or load the finished run of) the mapper; returns ``{index: Reconstruction}``.

    ``n_images``: the panoramas (frames), the total of the incremental mapper's bar."""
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
        with progress_bar(n_images, "COLMAP incremental mapping", unit="image") as bar:
            recs = pycolmap.incremental_mapping(
                ws.database, image_dir, tmp, opts, next_image_callback=bar.update
            )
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
        with progress_clock("COLMAP global mapping"):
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
        p.relative_to(models_dir).as_posix(): file_digest(p)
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


@dataclass
class ColmapRun:
    """What the COLMAP steps of one route produced (the stage aligns and reports it)."""

    models: dict  # {index: pycolmap.Reconstruction}, every model with registered images
    index_of_name: dict[str, int]  # COLMAP image name -> capture index
    keypoints: np.ndarray  # (N,) SIFT keypoints per capture (summed over a rig's views)
    textureless: list[str]  # ids of captures with fewer than min_keypoints keypoints
    timing_s: dict[str, float]  # features_s, matching_s, mapping_s
    image_dir: Path  # where COLMAP read the panoramas


def _disk_errors(run):
    """pycolmap reports a database or model it cannot write as a bare RuntimeError ("No
    registered database factory succeeded"). The folder's real reason (a full disk, a
    read-only folder) is found by writing a probe there and raised as that OSError, which
    the CLI prints in one line like every other command; any other COLMAP failure is one
    :class:`AlvimgError` naming the work folder."""

    @functools.wraps(run)
    def wrapped(pycolmap, dataset, ws, *args):
        try:
            return run(pycolmap, dataset, ws, *args)
        except RuntimeError as exc:
            probe = ws.dir / f".alvimg-probe-{os.getpid()}"
            try:
                with open(probe, "wb") as f:  # SQLite needs pages, not bytes: 1 MiB
                    f.write(bytes(1 << 20))
                    f.flush()
                    os.fsync(f.fileno())
            except OSError as disk:
                raise OSError(disk.errno, disk.strerror, str(ws.dir)) from None
            finally:
                probe.unlink(missing_ok=True)
            raise AlvimgError(f"{ws.dir}: COLMAP failed ({exc})") from None

    return wrapped


@_disk_errors
def run_native(pycolmap, dataset, ws, settings, size, pairs, uniform=True) -> ColmapRun:
    image_dir, names, mask_dir = _prepare_panoramas(dataset, ws, size, False, uniform)
    mask_dir = _apply_keep_masks(settings, ws, image_dir, names, mask_dir)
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
    recs = _map(pycolmap, ws, settings, image_dir, rig=False, n_images=len(names))
    t3 = time.perf_counter()
    timing = {"features_s": t1 - t0, "matching_s": t2 - t1, "mapping_s": t3 - t2}
    return ColmapRun(
        recs, dict(zip(names, range(len(names)), strict=True)), kp, weak, timing, image_dir
    )


@_disk_errors
def run_rig(pycolmap, dataset, ws, settings, size, pairs, uniform=True) -> ColmapRun:
    from pycolmap import panorama

    pano_dir, names, _ = _prepare_panoramas(dataset, ws, size, True, uniform)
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
    recs = _map(pycolmap, ws, settings, views, rig=True, n_images=len(names))
    # One EQUIRECTANGULAR image per panorama (pose of the rig), as on the native route.
    recs = {k: processor.convert_to_equirectangular(r) for k, r in recs.items()}
    t3 = time.perf_counter()
    timing = {"features_s": t1 - t0, "matching_s": t2 - t1, "mapping_s": t3 - t2}
    return ColmapRun(
        recs, dict(zip(names, range(len(names)), strict=True)), kp, weak, timing, pano_dir
    )


def image_stats(rec, image) -> tuple[float, int]:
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
