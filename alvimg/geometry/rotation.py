"""Pure rotations between bearing sets (Kabsch), their residuals and their yaw."""

from __future__ import annotations

import numpy as np

from alvimg.conventions import wrap_pi
from alvimg.geometry.ransac import Matches, outer9


def yaw_from_rotation(b_from_a) -> np.ndarray:
    """Heading difference ``heading_a - heading_b`` (rad) of rotations ``(..., 3, 3)``.

    ``world_from_cam_yaw(delta)`` is ``[[c, s, 0], [-s, c, 0], [0, 0, 1]]``; this is the
    least-squares yaw of any rotation in that form.
    """
    r = np.asarray(b_from_a, dtype=float)
    return wrap_pi(np.arctan2(r[..., 0, 1] - r[..., 1, 0], r[..., 0, 0] + r[..., 1, 1]))


def cross3(p, q) -> np.ndarray:
    """``np.cross`` of (..., 3) arrays, without its axis handling (a tenth of its time)."""
    p0, p1, p2 = p[..., 0], p[..., 1], p[..., 2]
    q0, q1, q2 = q[..., 0], q[..., 1], q[..., 2]
    return np.stack([p1 * q2 - p2 * q1, p2 * q0 - p0 * q2, p0 * q1 - p1 * q0], axis=-1)


def kabsch(a, b, weights=None) -> np.ndarray:
    """Rotations ``(..., 3, 3)`` minimising ``sum w |b - R a|^2`` for bearings ``(..., N, 3)``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if weights is not None:
        b = b * np.asarray(weights, dtype=float)[..., None]
    return kabsch_from_rows(outer9(b, a))


def kabsch_from_rows(rows) -> np.ndarray:
    """:func:`kabsch` from the :func:`~alvimg.geometry.ransac.outer9` rows (..., N, 9) of its
    matches (b, a).

    With ``M = sum b a^T = U S V^T``, Kabsch's ``R = U diag(1, 1, d) V^T`` is ``u1 v1^T +
    u2 v2^T + det(V) (u1 x u2) v3^T`` with ``u_i = M v_i / s_i``: only the eigenvectors of
    the symmetric ``M^T M`` are needed, which a batched eigh finds in half the time of a
    batched SVD (the same rotations to rounding). Degenerate samples (``s2 = 0``) give NaN
    models, which no inlier test accepts.
    """
    m = rows.sum(axis=-2).reshape(*rows.shape[:-2], 3, 3)  # sum_n b_n a_n^T
    lam, v = np.linalg.eigh(np.swapaxes(m, -1, -2) @ m)  # ascending: v[..., 2] is v1
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (m @ v[..., :, 1:]) / np.sqrt(lam[..., None, 1:])  # (..., 3, 2): u2, u1
    # det(V) (u1 x u2), with V = (v1, v2, v3): eigh's columns come as (v3, v2, v1).
    u3 = cross3(u[..., :, 1], u[..., :, 0]) * -np.linalg.det(v)[..., None]
    return u @ np.swapaxes(v[..., :, 1:], -1, -2) + u3[..., :, None] * v[..., None, :, 0]


def rotation_residual(r, a, b) -> np.ndarray:
    """Angle (rad) between ``R a`` and ``b``; r (..., 3, 3), a and b (M, 3) -> (..., M)."""
    cos = np.sum((r @ a.T) * b.T, axis=-2)
    return np.arccos(np.clip(cos, -1.0, 1.0))


def rotation_inliers(r, m: Matches, threshold: float) -> np.ndarray:
    """``rotation_residual(r, m.a, m.b) < threshold`` as one product: (..., M) bool."""
    cos = r.reshape(*r.shape[:-2], 9) @ m.ba.T
    return cos > np.cos(threshold)
