"""The Average Landmark Vector (Lambrinos et al. 2000; Goldhoorn et al. 2007, eqs. 1-2).

The ALV of a place is the mean of the unit vectors pointing at the landmarks seen there, all
expressed in one (aligned) frame. The homing vector ``ALV(current) - ALV(home)`` points from the
current place towards home. Everything here is vectorised and batched: a leading batch axis
holds many captures at once; ragged sets of bearings use :func:`alv_ragged`.
"""

from __future__ import annotations

import numpy as np

from alvimg.conventions import compass_from_xy, rotate_bearings_yaw


def normalize(vectors, axis: int = -1, eps: float = 1e-300):
    """Unit vectors along ``axis``; zero vectors stay zero."""
    vectors = np.asarray(vectors, dtype=float)
    norm = np.linalg.norm(vectors, axis=axis, keepdims=True)
    return vectors / np.maximum(norm, eps)


def average_landmark_vector(bearings, weights=None, mask=None) -> np.ndarray:
    """ALV of landmark bearings.

    Parameters
    ----------
    bearings : ndarray of shape (..., N, 3)
        Unit vectors towards landmarks, all in one frame (usually the world frame after
        alignment). Leading axes are a batch of captures.
    weights : ndarray of shape (..., N), optional
        Non-negative weight of each landmark (default 1).
    mask : ndarray of bool, shape (..., N), optional
        Which landmarks are present; lets ragged batches share one padded array.

    Returns
    -------
    alv : ndarray of shape (..., 3)
        The weighted mean of the bearings; all zeros where no landmark (or zero total weight).
    """
    bearings = np.asarray(bearings, dtype=float)
    w = np.ones(bearings.shape[:-1]) if weights is None else np.asarray(weights, dtype=float)
    if mask is not None:
        w = w * np.asarray(mask, dtype=bool)
    total = w.sum(axis=-1)
    summed = np.einsum("...n,...nk->...k", w, bearings)
    return summed / np.where(total > 0, total, 1.0)[..., None]


def alv_ragged(bearings, group, n_groups: int, weights=None) -> tuple[np.ndarray, np.ndarray]:
    """ALVs of many captures whose bearings are concatenated in one array.

    Parameters
    ----------
    bearings : ndarray of shape (M, 3)
        All captures' landmark bearings, one after another.
    group : ndarray of int, shape (M,)
        The capture index (0 .. n_groups-1) of each bearing.
    n_groups : int
        Number of captures.
    weights : ndarray of shape (M,), optional

    Returns
    -------
    alv : ndarray of shape (n_groups, 3)
        Zero for captures with no landmark.
    count : ndarray of shape (n_groups,)
        The total weight (landmark count when unweighted) per capture.
    """
    bearings = np.asarray(bearings, dtype=float)
    group = np.asarray(group, dtype=np.intp)
    w = np.ones(len(bearings)) if weights is None else np.asarray(weights, dtype=float)
    count = np.bincount(group, weights=w, minlength=n_groups)
    summed = np.stack(
        [np.bincount(group, weights=w * bearings[:, k], minlength=n_groups) for k in range(3)],
        axis=-1,
    )
    return summed / np.where(count > 0, count, 1.0)[:, None], count


def homing_vector(alv_current, alv_home) -> np.ndarray:
    """``ALV(current) - ALV(home)`` (eq. 2); broadcasts over batch axes. Shape (..., 3)."""
    return np.asarray(alv_current, dtype=float) - np.asarray(alv_home, dtype=float)


def homing_direction(homing_vectors) -> tuple[np.ndarray, np.ndarray]:
    """Floor-plane compass bearing and length of homing vectors ``(..., 3)`` (world frame).

    Returns
    -------
    bearing_rad : ndarray of shape (...)
        Clockwise from +y (north), in [0, 2 pi); 0 where the vector has no floor-plane part.
    length : ndarray of shape (...)
        Length of the vector's (x, y) part, in the units of the bearings (unit vectors: none).
    """
    h = np.asarray(homing_vectors, dtype=float)
    return compass_from_xy(h[..., 0], h[..., 1]), np.hypot(h[..., 0], h[..., 1])


# A pair of views shows parallax when the mean floor-plane displacement of its matched
# bearings (after the yaw that best turns one view onto the other) differs from zero beyond
# chance: Hotelling's T^2 of that mean against the matches' own scatter, above the chi-square
# (2 degrees of freedom) quantile of p = 0.001, -2 ln(0.001). Measured with office_grid's
# panoramas and SIFT: a panorama and its copy turned by 45 degrees, 0.17; pairs 0.5 m apart,
# 290-820.
PARALLAX_T2 = 13.8
MIN_PARALLAX_MATCHES = 8  # fewer matched bearings: no test (the scatter is not known)
PARALLAX_FLOOR_PX = 0.1  # keypoint localisation floor: identical views scatter by no less


def parallax_t2(bearings_home, bearings_current, width_px: int) -> float:
    """Hotelling's T^2 of the matched bearings' mean floor-plane displacement.

    Parameters
    ----------
    bearings_home, bearings_current : ndarray of shape (N, 3)
        Unit bearings of N matched landmarks in each camera frame (x right, y forward, z up).
    width_px : int
        Panorama width in pixels: the scatter gets a floor of ``PARALLAX_FLOOR_PX`` pixels'
        angle per axis (a copy of one panorama turned by whole pixels has none).

    Returns
    -------
    float
        Under a pure rotation (no parallax) about chi-square with 2 degrees of freedom; above
        :data:`PARALLAX_T2` the views were taken at two places. NaN with fewer than
        :data:`MIN_PARALLAX_MATCHES` matches.
    """
    b_h = np.asarray(bearings_home, float)
    b_c = np.asarray(bearings_current, float)
    n = len(b_h)
    if n < MIN_PARALLAX_MATCHES:
        return float("nan")
    az_h, az_c = np.arctan2(b_h[:, 0], b_h[:, 1]), np.arctan2(b_c[:, 0], b_c[:, 1])
    yaw = np.angle(np.mean(np.exp(1j * (az_h - az_c))))  # current frame -> home frame
    d = (b_h - rotate_bearings_yaw(b_c, yaw))[:, :2]
    mean = d.mean(axis=0)
    floor = (PARALLAX_FLOOR_PX * 2 * np.pi / width_px) ** 2
    scatter = np.cov(d.T) + floor * np.eye(2)
    return float(n * mean @ np.linalg.solve(scatter, mean))
