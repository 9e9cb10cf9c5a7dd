"""COLMAP <-> alvimg conventions: the one place where COLMAP's camera frames are converted."""

from __future__ import annotations

import numpy as np

from alvimg.conventions import compass_from_xy

# COLMAP's camera frame is x right, y down, z forward; alvimg's is x right, y forward, z up
# (docs/CONVENTIONS.md). Rows map COLMAP camera axes to alvimg camera axes:
# v_alvimg = ALV_FROM_COLMAP_CAM @ v_colmap.
ALV_FROM_COLMAP_CAM = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def poses_from_colmap(cam_from_world_rotation, cam_from_world_translation):
    """World-from-camera rotations (alvimg camera frame) and centres of COLMAP poses.

    Parameters
    ----------
    cam_from_world_rotation : ndarray of shape (N, 3, 3)
        COLMAP's ``cam_from_world`` rotations (COLMAP camera frame: x right, y down, z forward).
    cam_from_world_translation : ndarray of shape (N, 3)

    Returns
    -------
    world_from_cam : ndarray of shape (N, 3, 3)
        Rotations taking alvimg camera-frame vectors (x right, y forward, z up) to COLMAP's world
        frame.
    centres : ndarray of shape (N, 3)
        Camera centres in COLMAP's world frame, ``-R^T t``.
    """
    rot = np.asarray(cam_from_world_rotation, dtype=float)
    t = np.asarray(cam_from_world_translation, dtype=float)
    world_from_colmap_cam = np.swapaxes(rot, -1, -2)
    centres = -np.einsum("...ij,...j->...i", world_from_colmap_cam, t)
    return world_from_colmap_cam @ ALV_FROM_COLMAP_CAM.T, centres


def colmap_pixels_from_alvimg(u, v):
    """COLMAP image coordinates of alvimg pixel indices: COLMAP puts pixel centres at +0.5."""
    return np.asarray(u, dtype=float) + 0.5, np.asarray(v, dtype=float) + 0.5


def alvimg_pixels_from_colmap(x, y):
    """alvimg pixel indices of COLMAP image coordinates (the inverse of the above)."""
    return np.asarray(x, dtype=float) - 0.5, np.asarray(y, dtype=float) - 0.5


def headings_from_rotations(world_from_cam) -> np.ndarray:
    """Compass headings (radians, [0, 2 pi)) of the forward axis of rotations ``(N, 3, 3)``.

    ``world_from_cam`` maps alvimg camera vectors to a world frame with z up; the forward axis
    is the camera's +y, projected onto the floor.
    """
    forward = np.asarray(world_from_cam, dtype=float)[..., :, 1]
    return compass_from_xy(forward[..., 0], forward[..., 1])
