"""The two-point translation model of two views whose rotation is known.

With the rotation known (one view's bearings rotated into the other's frame), each match says
that the translation ``t`` lies in the plane of its two bearings: ``t . n = 0`` with ``n =
a_rot x b``. Two matches fix ``t`` up to sign: the model that both the compass-guided
verification (:mod:`alvimg.geometry.translation`) and the epipolar homing method sample.
"""

from __future__ import annotations

import numpy as np


def unit_rows(v) -> tuple[np.ndarray, np.ndarray]:
    """Vectors (..., 3) scaled to unit length, and their lengths (...); a zero stays zero."""
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(norm, 1e-12), norm[..., 0]


def two_point_translations(n_first, n_second) -> tuple[np.ndarray, np.ndarray]:
    """Unit translations (..., 3) orthogonal to two matches' constraint normals (..., 3), and
    the cross product's length (near 0: the two matches fix no direction)."""
    return unit_rows(np.cross(n_first, n_second))
