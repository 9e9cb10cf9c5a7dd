"""The Average Landmark Vector (Lambrinos et al. 2000; Goldhoorn et al. 2007, eqs. 1-2).

The ALV of a place is the mean of the unit vectors pointing at the landmarks seen there, all
expressed in one (aligned) frame. The homing vector ``ALV(current) - ALV(home)`` points from the
current place towards home. Everything here is vectorised and batched: a leading batch axis
holds many captures at once; ragged sets of bearings use :func:`alv_ragged`.
"""

from __future__ import annotations

import numpy as np

from alvimg.conventions import compass_from_xy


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
