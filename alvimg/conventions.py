"""The geometric contract of alvimg (``docs/CONVENTIONS.md``), in one place.

World frame: x east, y north, z up, metres. A heading ``theta`` is measured clockwise from +y
(north), like a compass; the camera's forward direction in the floor plane is
``(sin theta, cos theta)``. Camera frame: x right, y forward, z up.

Panorama pixels have their centres at ``(u + 0.5, v + 0.5)``. Longitude
``lambda = ((u + 0.5) / W) * 2 pi - pi``: zero at the image centre (forward), positive to the
camera's right. Latitude depends on the projection (see :class:`Projection`).

Radians everywhere in code; degrees only at the edges (files, CLI, reports).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from alvimg.errors import AlvimgError

TWO_PI = 2.0 * np.pi

PROJECTIONS = ("equirectangular", "cylindrical")
_WARNED_SIZES: set = set()  # (projection, width, height) of strips already warned about


# --------------------------------------------------------------------------------------------
# Angles and headings
# --------------------------------------------------------------------------------------------
MAX_ABS_HEADING_DEG = 1e5  # larger headings are input errors (alvimg.validate.DEGREES)


def wrap_2pi(angle_rad):
    """Wrap angles to [0, 2 pi)."""
    wrapped = np.mod(angle_rad, TWO_PI)
    # np.mod can return exactly 2 pi for tiny negative inputs; fold it back.
    return np.where(wrapped >= TWO_PI, 0.0, wrapped)


def wrap_pi(angle_rad):
    """Wrap angles to [-pi, pi)."""
    return np.mod(np.asarray(angle_rad) + np.pi, TWO_PI) - np.pi


def angular_error(a_rad, b_rad):
    """Absolute wrapped difference of two compass angles, in [0, pi] radians."""
    return np.abs(wrap_pi(np.asarray(a_rad) - np.asarray(b_rad)))


def compass_from_xy(x, y):
    """Compass bearing (clockwise from +y, [0, 2 pi)) of floor-plane vectors ``(x, y)``."""
    return wrap_2pi(np.arctan2(x, y))


def xy_from_compass(bearing_rad):
    """Unit floor-plane vectors ``(..., 2)`` for compass bearings in radians."""
    bearing_rad = np.asarray(bearing_rad, dtype=float)
    return np.stack([np.sin(bearing_rad), np.cos(bearing_rad)], axis=-1)


def world_from_cam_yaw(heading_rad) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` taking camera-frame vectors to the world frame.

    A camera with compass heading ``theta`` sees a pixel at longitude ``lambda`` along world
    compass bearing ``theta + lambda``; this is the rotation about +z by ``-theta``.
    """
    heading_rad = np.asarray(heading_rad, dtype=float)
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    zero, one = np.zeros_like(c), np.ones_like(c)
    return np.stack(
        [
            np.stack([c, s, zero], axis=-1),
            np.stack([-s, c, zero], axis=-1),
            np.stack([zero, zero, one], axis=-1),
        ],
        axis=-2,
    )


def rotate_bearings_yaw(bearings, heading_rad):
    """Camera-frame bearings ``(..., 3)`` to the world frame, given the camera heading.

    ``heading_rad`` broadcasts against ``bearings.shape[:-1]``: a scalar for one capture,
    ``(C, 1)`` for bearings ``(C, N, 3)`` of C captures. Equivalent to
    ``bearings @ world_from_cam_yaw(heading).T`` without building matrices.
    """
    bearings = np.asarray(bearings, dtype=float)
    heading_rad = np.asarray(heading_rad, dtype=float)
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    x, y = bearings[..., 0], bearings[..., 1]
    out = np.empty(np.broadcast_shapes(bearings.shape[:-1], heading_rad.shape) + (3,))
    out[..., 0] = c * x + s * y
    out[..., 1] = -s * x + c * y
    out[..., 2] = bearings[..., 2]
    return out


# --------------------------------------------------------------------------------------------
# Spherical angles <-> unit bearings
# --------------------------------------------------------------------------------------------
def bearings_from_angles(lon_rad, lat_rad) -> np.ndarray:
    """Unit bearings ``(..., 3)`` from longitude (clockwise from forward) and latitude (up)."""
    lon_rad = np.asarray(lon_rad, dtype=float)
    lat_rad = np.asarray(lat_rad, dtype=float)
    # Broadcast so that a row of longitudes and a column of latitudes make a grid.
    lon_rad, lat_rad = np.broadcast_arrays(lon_rad, lat_rad)
    cos_lat = np.cos(lat_rad)
    return np.stack([cos_lat * np.sin(lon_rad), cos_lat * np.cos(lon_rad), np.sin(lat_rad)], -1)


def angles_from_bearings(bearings) -> tuple[np.ndarray, np.ndarray]:
    """Longitude in [-pi, pi) and latitude in [-pi/2, pi/2] of bearings ``(..., 3)``.

    Bearings need not be unit length.
    """
    b = np.asarray(bearings, dtype=float)
    lon = wrap_pi(np.arctan2(b[..., 0], b[..., 1]))
    lat = np.arctan2(b[..., 2], np.hypot(b[..., 0], b[..., 1]))
    return lon, lat


# --------------------------------------------------------------------------------------------
# Projections
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Projection:
    """A panorama projection and its vertical extent.

    ``kind`` is ``"equirectangular"`` (rows linear in latitude; with a ``vertical_fov`` other
    than [-90, 90] degrees it is a *partial* equirectangular strip) or ``"cylindrical"`` (rows
    linear in tan(latitude)). Every projection covers 360 degrees of longitude.
    """

    kind: str = "equirectangular"  # "equirectangular" or "cylindrical"
    vertical_fov_deg: tuple[float, float] = (-90.0, 90.0)  # (bottom edge, top edge) latitude

    def __post_init__(self) -> None:
        if self.kind not in PROJECTIONS:
            raise AlvimgError(f"projection {self.kind!r} is not one of {PROJECTIONS}")
        lo, hi = (float(a) for a in self.vertical_fov_deg)
        object.__setattr__(self, "vertical_fov_deg", (lo, hi))
        if not -90.0 <= lo < hi <= 90.0:
            raise AlvimgError(f"vertical_fov_deg={[lo, hi]} must satisfy -90 <= lo < hi <= 90")
        if self.kind == "cylindrical" and (lo <= -90.0 or hi >= 90.0):
            raise AlvimgError(
                f"a cylindrical projection cannot reach the poles: vertical_fov_deg={[lo, hi]}"
            )

    @property
    def lat_range_rad(self) -> tuple[float, float]:
        """(bottom edge, top edge) latitude in radians."""
        lo, hi = self.vertical_fov_deg
        return np.deg2rad(lo), np.deg2rad(hi)

    @property
    def is_full_sphere(self) -> bool:
        """True for a full equirectangular sphere (latitudes -90 to 90 degrees)."""
        return self.kind == "equirectangular" and self.vertical_fov_deg == (-90.0, 90.0)

    def aspect(self) -> float:
        """The natural width / height ratio: pixels are square at the horizon."""
        lo, hi = self.lat_range_rad
        if self.kind == "equirectangular":
            return TWO_PI / (hi - lo)
        return TWO_PI / (np.tan(hi) - np.tan(lo))

    def height_for_width(self, width: int) -> int:
        """Image height in pixels (at least 1) that gives ``width`` this projection's aspect."""
        return max(1, int(round(width / self.aspect())))

    def check_size(self, width: int, height: int, tol: float = 0.02, where: str = "") -> None:
        """Check that an image of ``width x height`` fits this projection.

        A full equirectangular sphere must have W = 2H (within ``tol`` and a pixel of rounding):
        another aspect means the image is not one. A strip (cylindrical or partial
        equirectangular) maps rows by ``vertical_fov_deg`` and H alone, without requiring
        square pixels (the conventions), so real unwrapped strips of any aspect are accepted,
        with one warning per size that its pixels are not square.
        """
        expected = self.aspect()
        got = width / height
        # Allow a relative tolerance plus one pixel of rounding in the height.
        if abs(got - expected) > tol * expected + expected / max(height, 1):
            prefix = f"{where}: " if where else ""
            article = "an" if self.kind[0] in "aeiou" else "a"
            if not self.is_full_sphere:
                key = (self, width, height)
                if key not in _WARNED_SIZES:
                    _WARNED_SIZES.add(key)
                    logging.getLogger("alvimg").warning(
                        "%simage is %dx%d (aspect %.3f); %s %s strip with vertical_fov_deg=%s "
                        "has square pixels at aspect %.3f: pixels are %.2f times as tall as "
                        "wide (accepted; rows follow vertical_fov_deg)",
                        prefix,
                        width,
                        height,
                        got,
                        article,
                        self.kind,
                        list(self.vertical_fov_deg),
                        expected,
                        got / expected,
                    )
                return
            raise AlvimgError(
                f"{prefix}image is {width}x{height} (aspect {got:.3f}) but {article} {self.kind} "
                f"panorama with vertical_fov_deg={list(self.vertical_fov_deg)} has aspect "
                f"{expected:.3f} (expected height {self.height_for_width(width)})"
            )

    # -- rows <-> latitude ---------------------------------------------------------------------
    def lat_from_row(self, v, height: int):
        """Latitude (radians) of (fractional) pixel rows ``v``; pixel centres at ``v + 0.5``."""
        lo, hi = self.lat_range_rad
        t = (np.asarray(v, dtype=float) + 0.5) / height
        if self.kind == "equirectangular":
            return hi - t * (hi - lo)
        return np.arctan(np.tan(hi) - t * (np.tan(hi) - np.tan(lo)))

    def row_from_lat(self, lat_rad, height: int):
        """Fractional pixel rows of latitudes; may fall outside [0, H) when not visible."""
        lo, hi = self.lat_range_rad
        lat_rad = np.asarray(lat_rad, dtype=float)
        if self.kind == "equirectangular":
            t = (hi - lat_rad) / (hi - lo)
        else:
            with np.errstate(invalid="ignore", divide="ignore"):
                t = (np.tan(hi) - np.tan(lat_rad)) / (np.tan(hi) - np.tan(lo))
        return t * height - 0.5

    # -- pixels <-> bearings -------------------------------------------------------------------
    def bearings_from_pixels(self, u, v, width: int, height: int) -> np.ndarray:
        """Unit bearings ``(..., 3)`` in the camera frame of pixel coordinates ``u, v``.

        ``u, v`` are pixel indices (centres at +0.5), possibly fractional, any matching shape.
        """
        lon = (np.asarray(u, dtype=float) + 0.5) / width * TWO_PI - np.pi
        return bearings_from_angles(lon, self.lat_from_row(v, height))

    def pixels_from_bearings(self, bearings, width: int, height: int):
        """Fractional pixel coordinates ``(u, v)`` and a visibility mask of bearings ``(..., 3)``.

        ``u`` is in [-0.5, W - 0.5) (the seam wraps); ``visible`` is False where the bearing lies
        outside the vertical field of view.
        """
        lon, lat = angles_from_bearings(bearings)
        u = (lon + np.pi) / TWO_PI * width - 0.5
        v = self.row_from_lat(lat, height)
        lo, hi = self.lat_range_rad
        # A hair of tolerance so that bearings computed from the edge rows stay visible.
        visible = (lat >= lo - 1e-12) & (lat <= hi + 1e-12)
        return u, v, visible

    def pixel_grid_bearings(self, width: int, height: int) -> np.ndarray:
        """Bearings ``(H, W, 3)`` of every pixel centre of a ``width x height`` panorama."""
        u = np.arange(width, dtype=float)
        v = np.arange(height, dtype=float)
        return self.bearings_from_pixels(u[None, :], v[:, None], width, height)

    def to_json(self) -> dict:
        """The ``dataset.json`` keys of this projection."""
        return {"projection": self.kind, "vertical_fov_deg": list(self.vertical_fov_deg)}


EQUIRECTANGULAR = Projection()
