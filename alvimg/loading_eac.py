"""GoPro MAX equi-angular cubemap (EAC) frames: two video tracks to one equirectangular panorama.

A GoPro MAX ``.360`` video stores each frame as two tracks of the same size (4096 x 1344 at
5.6K, 2272 x 736 at 3K). Each track holds three cube faces side by side; the outer two tiles
are wider than the middle one by a lens overlap (``blend_px`` on each side of the face's
centre line):

* track 0: ``left | front | right``, upright;
* track 5: ``down | back | top``, turned 90 degrees (each tile's top row faces the camera's
  right, +x).

Face coordinates are equi-angular: a tile coordinate ``a`` in [-1, 1] is the angle
``atan(c) * 4 / pi`` of the cube-plane coordinate ``c``, so pixels are evenly spread in angle.
Directions use alvimg's camera frame (x right, y forward, z up; ``docs/CONVENTIONS.md``).

:func:`eac_track_bearings` gives the direction seen by every pixel of the two tracks;
:func:`equirectangular_from_eac` resamples two tracks to an equirectangular panorama
(blending the two halves of each outer tile linearly across the lens overlap), and
:func:`read_gopro_eac` does it for two image files.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alvimg.conventions import EQUIRECTANGULAR
from alvimg.errors import AlvimgError


@dataclass(frozen=True)
class EacLayout:
    """The tile sizes of one GoPro MAX track (pixels)."""

    width: int  # track width: 2 * side_px + centre_px
    height: int  # track height = face size
    side_px: int  # width of the outer tiles (a face plus the lens overlap)
    centre_px: int  # width of the middle tile (one face)
    blend_px: int  # overlap on each side of an outer tile's centre line
    name: str  # the camera's name for the video mode ("5.6K", "3K")


# GoPro MAX 5.6K and 3K track sizes.
EAC_LAYOUTS = (
    EacLayout(4096, 1344, 1376, 1344, 32, "5.6K"),
    EacLayout(2272, 736, 768, 736, 16, "3K"),
)

# Per tile (track, tile index 0..2): the direction of tile coordinates (a right, b down), both
# in [-1, 1] on the cube plane, as (x, y, z) = rows of this 3 x 3 matrix @ (a, b, 1).
_FACES = {
    "left": (0, 0, np.array([[0, 0, -1], [1, 0, 0], [0, -1, 0]])),
    "front": (0, 1, np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])),
    "right": (0, 2, np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])),
    "down": (5, 0, np.array([[0, -1, 0], [-1, 0, 0], [0, 0, -1]])),
    "back": (5, 1, np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]])),
    "top": (5, 2, np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])),
}


def eac_layout(width: int, height: int, where: str = "") -> EacLayout:
    """The layout of a track of this size; an error naming ``where`` for an unknown one."""
    for layout in EAC_LAYOUTS:
        if (layout.width, layout.height) == (width, height):
            return layout
    known = ", ".join(f"{lay.width}x{lay.height}" for lay in EAC_LAYOUTS)
    raise AlvimgError(
        f"{where or 'EAC track'}: {width}x{height} is not a GoPro MAX track size ({known})"
    )


def _tile_span(layout: EacLayout, tile: int) -> tuple[int, int]:
    """First column and width of a tile."""
    starts = (0, layout.side_px, layout.side_px + layout.centre_px)
    return starts[tile], layout.centre_px if tile == 1 else layout.side_px


def eac_track_bearings(layout: EacLayout) -> dict[int, np.ndarray]:
    """Unit bearing ``(H, W, 3)`` (camera frame) of every pixel centre of each track (0 and 5).

    In an outer tile, columns left of its centre line belong to the face's left half, the
    others to its right half; each half runs ``blend_px`` past the face's centre line.
    """
    out = {}
    cols = np.arange(layout.width) + 0.5
    rows = np.arange(layout.height) + 0.5
    b_tile = 2.0 * rows / layout.height - 1.0
    for track in (0, 5):
        a_tile = np.empty(layout.width)
        face_of_col = np.empty(layout.width, dtype=object)
        for name, (t, tile, _) in _FACES.items():
            if t != track:
                continue
            x0, w = _tile_span(layout, tile)
            f = (cols[x0 : x0 + w] - x0) / w  # 0..1 across the tile
            if tile == 1:
                u = f
            else:
                d = layout.blend_px / w
                u = np.where(f < 0.5, f / (1 - 2 * d), (f - 0.5 - d) / (1 - 2 * d) + 0.5)
            a_tile[x0 : x0 + w] = 2.0 * u - 1.0
            face_of_col[x0 : x0 + w] = name
        a_cube = np.tan(np.pi / 4 * a_tile)[None, :]
        b_cube = np.tan(np.pi / 4 * b_tile)[:, None]
        a_cube, b_cube = np.broadcast_arrays(a_cube, b_cube)
        plane = np.stack([a_cube, b_cube, np.ones_like(a_cube)], axis=-1)
        bearings = np.empty((layout.height, layout.width, 3))
        for t, tile, m in _FACES.values():
            if t == track:
                x0, w = _tile_span(layout, tile)
                bearings[:, x0 : x0 + w] = plane[:, x0 : x0 + w] @ m.T
        out[track] = bearings / np.linalg.norm(bearings, axis=-1, keepdims=True)
    return out


def _samples(layout: EacLayout, bearings: np.ndarray):
    """Where each bearing ``(..., 3)`` is seen: track, and two (column, row) samples with the
    weight of the second (non-zero only in an outer tile's lens overlap)."""
    b = np.asarray(bearings, dtype=float)
    shape = b.shape[:-1]
    track = np.zeros(shape, np.int8)
    col_a, col_b, row = np.zeros(shape), np.zeros(shape), np.zeros(shape)
    weight_b = np.zeros(shape)
    axis = np.argmax(np.abs(b), axis=-1)
    sign = np.take_along_axis(b, axis[..., None], axis=-1)[..., 0] > 0
    # The face of each bearing: the axis and sign of its largest component.
    face_axis = {"left": (0, False), "front": (1, True), "right": (0, True)}
    face_axis.update({"down": (2, False), "back": (1, False), "top": (2, True)})
    for name, (t, tile, m) in _FACES.items():
        ax, positive = face_axis[name]
        sel = (axis == ax) & (sign == positive)
        if not sel.any():
            continue
        plane = b[sel] @ m  # m is orthonormal: (a, b, 1) * depth
        a_tile = 4.0 / np.pi * np.arctan(plane[:, 0] / plane[:, 2])
        b_tile = 4.0 / np.pi * np.arctan(plane[:, 1] / plane[:, 2])
        u = (a_tile + 1.0) / 2.0
        x0, w = _tile_span(layout, tile)
        row[sel] = (b_tile + 1.0) / 2.0 * layout.height - 0.5
        track[sel] = t
        if tile == 1:
            col_a[sel] = col_b[sel] = x0 + u * w - 0.5
            continue
        d = layout.blend_px / w
        f_left = u * (1 - 2 * d)
        f_right = (u - 0.5) * (1 - 2 * d) + 0.5 + d
        half = d / (1 - 2 * d)  # the overlap in face u on each side of the centre line
        col_a[sel] = x0 + f_left * w - 0.5
        col_b[sel] = x0 + f_right * w - 0.5
        weight_b[sel] = np.clip((u - (0.5 - half)) / (2 * half), 0.0, 1.0)
    return track, col_a, col_b, row, weight_b


def equirectangular_from_eac(track0: np.ndarray, track5: np.ndarray, width: int) -> np.ndarray:
    """An equirectangular panorama ``(width // 2, width[, C])`` of two GoPro MAX tracks.

    Parameters
    ----------
    track0, track5 : ndarray of shape (H, W) or (H, W, C), uint8
        The two tracks of one frame, one size, a GoPro MAX layout (:data:`EAC_LAYOUTS`).
    width : int
        Output width (even); bilinear sampling, so render at about the tracks' resolution
        (5.6K: 4096 or more) and downscale for smaller panoramas.

    Returns
    -------
    ndarray, uint8, same channels as the tracks. Image centre = the camera's front.
    """
    import cv2

    if track0.shape != track5.shape:
        raise AlvimgError(f"EAC tracks differ in shape: {track0.shape} and {track5.shape}")
    if width < 2 or width % 2:
        raise AlvimgError(f"width={width}: an equirectangular panorama needs an even width")
    layout = eac_layout(track0.shape[1], track0.shape[0])
    bearings = EQUIRECTANGULAR.pixel_grid_bearings(width, width // 2)
    track, col_a, col_b, row, weight_b = _samples(layout, bearings)
    out = np.zeros(bearings.shape[:2] + track0.shape[2:], np.float32)
    row32 = row.astype(np.float32)
    for t, image in ((0, track0), (5, track5)):
        on = track == t
        for cols, w in ((col_a, 1.0 - weight_b), (col_b, weight_b)):
            sample = cv2.remap(
                image,
                np.where(on, cols, -10.0).astype(np.float32),
                np.where(on, row32, -10.0).astype(np.float32),
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            ).astype(np.float32)
            weight = np.where(on, w, 0.0).astype(np.float32)
            out += sample * (weight if sample.ndim == 2 else weight[..., None])
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def read_gopro_eac(track0_path: str | Path, track5_path: str | Path, width: int) -> np.ndarray:
    """Read one GoPro MAX frame (its track 0 and track 5 images) as an RGB equirectangular
    panorama ``(width // 2, width, 3)`` (see :func:`equirectangular_from_eac`).

    Raises
    ------
    AlvimgError
        A file that cannot be read, or tracks of an unknown or differing size (the message
        names the file).
    """
    from PIL import Image

    tracks = []
    for path in (Path(track0_path), Path(track5_path)):
        try:
            with Image.open(path) as im:
                tracks.append(np.asarray(im.convert("RGB")))
        except (OSError, ValueError) as exc:
            raise AlvimgError(f"{path}: cannot read the EAC track ({exc})") from None
        eac_layout(tracks[-1].shape[1], tracks[-1].shape[0], where=str(path))
    if tracks[0].shape != tracks[1].shape:
        raise AlvimgError(
            f"{track5_path}: {tracks[1].shape[1]}x{tracks[1].shape[0]} but its track 0 "
            f"{track0_path} is {tracks[0].shape[1]}x{tracks[0].shape[0]}"
        )
    return equirectangular_from_eac(tracks[0], tracks[1], width)
