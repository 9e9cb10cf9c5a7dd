"""A body riding with the camera: the same textured shape painted into every panorama.

A camera on a pole sees its operator; a robot's camera sees the robot. Both stay at the same
pixels whatever the camera does. :func:`rider_layer` draws such a body in camera pixels (a
band over the bottom of the panorama with a head-like bump, textured with seeded noise that
SIFT finds keypoints on), and :func:`add_rider` writes a copy of a dataset with it painted into
every image, for tests of :mod:`alvimg.bodymask`; with ``sway_deg`` it turns and nods against
the camera by a few degrees from frame to frame, as an operator's head does. The truth
(positions, headings) is unchanged: the body is not part of the scene.
"""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np

from alvimg.errors import AlvimgError

RIDER_HEIGHT = 0.15  # the band covers this fraction of the height at the bottom
RIDER_BUMP = 0.08  # a head-like bump rises this much higher, centred behind the camera


def rider_layer(width: int, height: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The rider's pixels in camera coordinates, identical for every frame of one size.

    Returns
    -------
    inside : ndarray of bool, shape (H, W)
        Where the rider covers the panorama.
    colour : ndarray of uint8, shape (H, W, 3)
        Its texture (RGB): blurred seeded noise with strong contrast at a few pixels' scale.
    """
    import cv2

    if width < 16 or height < 8:
        raise AlvimgError(f"rider_layer: {width} x {height} is too small")
    u = (np.arange(width) + 0.5) / width  # 0.5 = the camera's front, 0 / 1 = behind it
    behind = ((1 + np.cos(2 * np.pi * u)) / 2) ** 4  # 1 straight behind the camera, 0 in front
    top = 1.0 - RIDER_HEIGHT - RIDER_BUMP * behind  # top edge per column, fraction of H
    v = (np.arange(height) + 0.5) / height
    inside = v[:, None] >= top[None, :]
    rng = np.random.default_rng(seed)
    noise = rng.normal(size=(height, width, 3)).astype(np.float32)
    sigma = max(1.0, width / 512)
    tex = cv2.GaussianBlur(noise, (0, 0), sigma)
    tex = (tex - tex.mean()) / max(float(tex.std()), 1e-6)
    colour = np.clip(128 + 60 * tex, 0, 255).astype(np.uint8)
    return inside, colour


def sway_px(width: int, height: int, sway_deg: float, seed: int, frame: int) -> tuple[int, int]:
    """The rider's turn and nod in frame ``frame``: (columns, rows), each a seeded uniform
    draw within +-``sway_deg`` (a turn about the vertical moves every row by the same columns;
    a nod of a few degrees is taken as a shift of rows)."""
    if sway_deg <= 0:
        return 0, 0
    rng = np.random.default_rng([seed, frame, 23])
    yaw, pitch = rng.uniform(-sway_deg, sway_deg, size=2)
    return int(round(yaw * width / 360.0)), int(round(pitch * height / 180.0))


def paint_rider(
    rgb: np.ndarray, seed: int = 0, sway_deg: float = 0.0, frame: int = 0
) -> np.ndarray:
    """A copy of panorama ``rgb`` (H, W, 3 or H, W; uint8) with the rider painted in.

    With ``sway_deg`` the rider is turned and nodded against the camera by up to that many
    degrees, drawn anew for each ``frame`` (:func:`sway_px`), as an operator's head sways.
    """
    inside, colour = rider_layer(rgb.shape[1], rgb.shape[0], seed)
    du, dv = sway_px(rgb.shape[1], rgb.shape[0], sway_deg, seed, frame)
    inside, colour = np.roll(inside, (dv, du), axis=(0, 1)), np.roll(colour, (dv, du), axis=(0, 1))
    if dv < 0:  # nodding up: the bottom rows stay covered
        inside[dv:] = True
        colour[dv:] = colour[dv - 1 : dv]
    elif dv > 0:  # nodding down: nothing wraps round to the top
        inside[:dv] = False
    out = rgb.copy()
    out[inside] = colour[inside] if rgb.ndim == 3 else colour[inside].mean(axis=-1)
    return out


def add_rider(
    src: str | Path,
    out_dir: str | Path,
    seed: int = 0,
    jpeg_quality: int = 95,
    sway_deg: float = 0.0,
) -> Path:
    """Write a copy of dataset ``src`` into ``out_dir`` with the rider in every image.

    ``captures.csv`` and ``dataset.json`` are copied as they are (the truth does not change);
    each image is read, painted (:func:`paint_rider`, the k-th capture as ``frame=k``, swaying
    by up to ``sway_deg``) and written under its own name (JPEG at ``jpeg_quality``, else the
    format its suffix names). ``src`` is not modified.
    """
    import cv2

    src, out = Path(src), Path(out_dir)
    if not (src / "captures.csv").is_file():
        raise AlvimgError(f"{src}: not a dataset folder (no captures.csv)")
    out.mkdir(parents=True, exist_ok=True)
    for name in ("captures.csv", "dataset.json"):
        if (src / name).is_file():
            shutil.copyfile(src / name, out / name)
    with open(src / "captures.csv", newline="") as f:
        images = [row["image"] for row in csv.DictReader(f)]
    for frame, rel in enumerate(images):
        bgr = cv2.imread(str(src / rel), cv2.IMREAD_COLOR)
        if bgr is None:
            raise AlvimgError(f"{src / rel}: cannot read the image")
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
        if not cv2.imwrite(str(out / rel), paint_rider(bgr, seed, sway_deg, frame), params):
            raise AlvimgError(f"{out / rel}: cannot write the image")
    return out


__all__ = ["RIDER_BUMP", "RIDER_HEIGHT", "add_rider", "paint_rider", "rider_layer", "sway_px"]
