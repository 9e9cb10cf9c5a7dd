"""Table 2's disturbances on extracted keypoints: occlusion, fake detections, noise, budget, rotation.

Goldhoorn et al. (2007) disturb the point world before each projection; on images the same
experiments act on the keypoints a panorama yields. Every disturbance but the budget acts on
the CURRENT view only (the home snapshot is the one stored when the robot was there), as in
the paper:

- ``occlusion``: a random fraction of the current view's keypoints is removed.
- ``fake``: N fake detections are added: bearings uniform on the sphere inside the features'
  latitude band, random non-negative unit descriptors, sizes and responses drawn from the
  view's own keypoints (so the strongest-N cut of matching keeps fakes in proportion).
- ``bearing_noise_deg``: each current bearing moves by Gaussian noise of this sd (degrees,
  per tangent axis). The paper's noise is in metres on features about 2.5 m away
  (``noise_sd_m / 2.5`` rad); ``POINT_WORLD_DISTANCE_M`` maps one to the other.
- ``compass_error_deg``: Gaussian error (sd, degrees) on the current view's compass heading;
  it only reaches the results through ``--align compass``.
- ``max_keypoints``: the detector's budget: only the strongest N keypoints of BOTH views
  (0 = all), the images' counterpart of the paper's number of features per world.
- ``max_rotation_deg``: the paper's random panorama rotation: the current panorama is turned
  by a yaw uniform in [-max, max], which the compass does not see. It is rounded to whole
  columns, so it is exactly a column roll of the image (:func:`roll_columns`), which the
  visual compass and the feature alignment see as they would on a rolled panorama.

Each disturbance draws from its own generator keyed by (seed, disturbance, capture), so the
draws do not depend on how the work is split, the same capture gets the same unit draws at
every value of an axis (removed sets are nested, noise scales), and every method and
alignment of a cell sees the same disturbed views.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from alvimg.conventions import Projection, rotate_bearings_yaw
from alvimg.features import Features
from alvimg.validate import (
    COUNT,
    FRACTION,
    NON_NEGATIVE_DEGREES,
    Number,
    check_numbers,
    number_rules,
)

# The paper's features lie on walls about this far from the robot (5 m room, robot near the
# centre): noise of s metres on a feature moves its bearing by about s / 2.5 rad.
POINT_WORLD_DISTANCE_M = 2.5

_STREAMS = {"occlusion": 1, "fake": 2, "noise": 3, "compass": 4, "rotation": 5}


@number_rules(
    occlusion=FRACTION,
    fake=COUNT,
    bearing_noise_deg=NON_NEGATIVE_DEGREES,
    compass_error_deg=NON_NEGATIVE_DEGREES,
    max_keypoints=COUNT,
    max_rotation_deg=Number(lo=0, hi=180, unit="degrees"),
)
@dataclass(frozen=True)
class Perturbation:
    """One setting of every disturbance; the defaults disturb nothing."""

    occlusion: float = 0.0  # fraction of the current view's keypoints removed, [0, 1]
    fake: int = 0  # fake detections added to the current view
    bearing_noise_deg: float = 0.0  # sd of the noise on each current bearing (deg per axis)
    compass_error_deg: float = 0.0  # sd of the error on the current view's compass (deg)
    max_keypoints: int = 0  # strongest keypoints kept in both views (0 = all)
    max_rotation_deg: float = 0.0  # the current panorama turned by U(-max, max) (deg)

    def __post_init__(self) -> None:
        check_numbers(self, self.number_rules)

    @property
    def keypoint_part(self) -> Perturbation:
        """The part that changes keypoints (so matching): all but the compass error."""
        return replace(self, compass_error_deg=0.0)


PERTURBATION_AXES = tuple(f.name for f in fields(Perturbation))


def _rng(seed: int, stream: str, capture: int) -> np.random.Generator:
    return np.random.default_rng((int(seed), _STREAMS[stream], int(capture)))


def rotation_rad(p: Perturbation, seed: int, capture: int, width: int) -> float:
    """The yaw (rad) by which capture ``capture``'s current panorama is turned, whole columns.

    A turn of ``r`` makes the camera's real heading ``heading + r`` while the compass still
    reads ``heading``; the panorama's content moves ``r W / 2 pi`` columns to the left.
    """
    if p.max_rotation_deg == 0.0:
        return 0.0
    r = _rng(seed, "rotation", capture).uniform(-1.0, 1.0) * np.deg2rad(p.max_rotation_deg)
    return float(np.round(r * width / (2 * np.pi)) * 2 * np.pi / width)


def roll_columns(image: np.ndarray, yaw_rad: float) -> np.ndarray:
    """The panorama ``(H, W)`` seen by a camera turned by ``yaw_rad`` (whole columns)."""
    shift = int(round(yaw_rad * image.shape[1] / (2 * np.pi)))
    return np.roll(image, -shift, axis=1) if shift else image


def compass_error_rad(p: Perturbation, seed: int, capture: int) -> float:
    """The error (rad) added to capture ``capture``'s current compass heading."""
    if p.compass_error_deg == 0.0:
        return 0.0
    return float(_rng(seed, "compass", capture).normal() * np.deg2rad(p.compass_error_deg))


def _take(f: Features, keep: np.ndarray) -> Features:
    return Features(
        f.uv[keep],
        f.bearings_cam[keep],
        f.descriptors[keep],
        f.size[keep],
        f.response[keep],
        f.width,
        f.height,
        dict(f.meta),
    )


def budget(f: Features, max_keypoints: int) -> Features:
    """The strongest ``max_keypoints`` keypoints (features are sorted by response); 0 = all."""
    if max_keypoints == 0 or len(f) <= max_keypoints:
        return f
    return _take(f, np.arange(max_keypoints))


def perturb_current(
    f: Features,
    p: Perturbation,
    seed: int,
    capture: int,
    projection: Projection,
    lat_band_deg: tuple[float, float] = (-90.0, 90.0),
) -> Features:
    """The current view of one capture under ``p`` (budget, occlusion, fakes, noise, rotation).

    Parameters
    ----------
    f : Features of the clean panorama (sorted by decreasing response).
    p : the disturbances.
    seed, capture : key the random draws (see the module docstring).
    projection : the panorama's projection (fake detections' pixels and latitude range).
    lat_band_deg : latitudes (deg) where keypoints may lie; fakes are drawn inside it.

    Returns
    -------
    Features
        Sorted by decreasing response, like an extraction's.
    """
    f = budget(f, p.max_keypoints)
    n = len(f)
    if p.occlusion > 0.0 and n:
        removed = int(round(p.occlusion * n))
        order = _rng(seed, "occlusion", capture).permutation(n)
        keep = np.sort(order[removed:])
        f = _take(f, keep)
    if p.fake > 0:
        f = _add_fakes(f, p.fake, _rng(seed, "fake", capture), projection, lat_band_deg)
    bearings = f.bearings_cam
    if p.bearing_noise_deg > 0.0 and len(f):
        noise = _rng(seed, "noise", capture).normal(size=(len(f), 3))
        # Tangent-plane noise: the radial part would only change the length.
        noise -= np.sum(noise * bearings, axis=1, keepdims=True) * bearings
        bearings = bearings + np.deg2rad(p.bearing_noise_deg) * noise
        bearings /= np.linalg.norm(bearings, axis=1, keepdims=True)
    yaw = rotation_rad(p, seed, capture, f.width)
    if yaw:
        bearings = rotate_bearings_yaw(bearings, -yaw)
    if bearings is f.bearings_cam:
        return f
    u, v, _ = projection.pixels_from_bearings(bearings, f.width, f.height)
    return Features(
        np.stack([u, v], axis=-1),
        bearings,
        f.descriptors,
        f.size,
        f.response,
        f.width,
        f.height,
        dict(f.meta),
    )


def _add_fakes(f: Features, n_fake: int, rng, projection: Projection, lat_band_deg) -> Features:
    lo = max(np.deg2rad(lat_band_deg[0]), projection.lat_range_rad[0])
    hi = min(np.deg2rad(lat_band_deg[1]), projection.lat_range_rad[1])
    # Uniform on the sphere's band: sin(latitude) uniform.
    z = rng.uniform(np.sin(lo), np.sin(hi), n_fake)
    lon = rng.uniform(-np.pi, np.pi, n_fake)
    r = np.sqrt(1.0 - z**2)
    bearings = np.stack([r * np.sin(lon), r * np.cos(lon), z], axis=-1)
    desc = np.abs(rng.normal(size=(n_fake, f.descriptors.shape[1] or 128))).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    if len(f):
        pick = rng.integers(0, len(f), n_fake)
        size, response = f.size[pick], f.response[pick]
    else:
        size = np.full(n_fake, 4.0, np.float32)
        response = np.full(n_fake, 0.01, np.float32)
    u, v, _ = projection.pixels_from_bearings(bearings, f.width, f.height)
    all_response = np.concatenate([f.response, response])
    order = np.argsort(-all_response, kind="stable")
    return Features(
        np.concatenate([f.uv, np.stack([u, v], axis=-1)])[order],
        np.concatenate([f.bearings_cam, bearings])[order],
        np.concatenate([f.descriptors, desc])[order],
        np.concatenate([f.size, size])[order],
        all_response[order],
        f.width,
        f.height,
        dict(f.meta),
    )
