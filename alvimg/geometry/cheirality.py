"""Cheirality: which matches a relative pose puts in front of both views.

One test for every model that knows the rotation: the essential matrix's decomposition, the
compass-guided translation and the epipolar homing method.
"""

from __future__ import annotations

import numpy as np


def depths(x, y, t) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares depths ``(lam_x, lam_y)`` of ``lam_y y - lam_x x = t`` per match.

    Parameters
    ----------
    x, y : ndarray of shape (..., M, 3)
        Unit bearings of the same landmarks from the two centres, in one frame (one view's
        bearings already rotated into the other's frame).
    t : ndarray of shape (..., 3)
        The first centre seen from the second (the translation between them), that frame.

    Returns
    -------
    lam_x, lam_y : ndarray of shape (..., M)
        Both positive: the landmark is in front of both views. Negating ``t`` negates both
        exactly, so one evaluation answers for either sign.
    """
    k = np.einsum("...mi,...mi->...m", x, y)
    xt = np.matmul(x, t[..., :, None])[..., 0]
    yt = np.matmul(y, t[..., :, None])[..., 0]
    det = np.maximum(1.0 - k * k, 1e-12)
    return (k * yt - xt) / det, (yt - k * xt) / det


def in_front(x, y, t) -> np.ndarray:
    """Matches (..., M) with positive depths in both views (:func:`depths`)."""
    lam_x, lam_y = depths(x, y, t)
    return (lam_x > 0) & (lam_y > 0)


def behind(x, y, t) -> np.ndarray:
    """Matches (..., M) with negative depths in both views: in front for ``-t``."""
    lam_x, lam_y = depths(x, y, t)
    return (lam_x < 0) & (lam_y < 0)


def front_facing_sign(x, y, t) -> tuple[np.ndarray, np.ndarray]:
    """The sign of ``t`` (3,) that puts most matches in front of both views, and those.

    The epipolar constraint holds for ``t`` and ``-t``; ties keep ``t``.
    """
    lam_x, lam_y = depths(x, y, t)
    front, back = (lam_x > 0) & (lam_y > 0), (lam_x < 0) & (lam_y < 0)
    if back.sum() > front.sum():
        return -t, back
    return t, front
