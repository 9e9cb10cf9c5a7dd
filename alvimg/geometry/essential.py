"""Essential matrices ``b^T E a = 0`` of matched bearings: fit, residual and decomposition."""

from __future__ import annotations

import numpy as np

from alvimg.geometry.cheirality import in_front
from alvimg.geometry.ransac import Matches, outer9


def qr_null(rows) -> np.ndarray:
    """Unit null vectors (..., 9) of minimal 8-point rows (..., 8, 9).

    The last column of the complete QR of their transpose: the same vector as an eigh of
    ``rows^T rows``, in a third of the time (and faster than a batched LU solve with the
    exactly singular samples it would have to set aside: a match twice in one sample).
    """
    return np.linalg.qr(np.swapaxes(rows, -1, -2), mode="complete")[0][..., :, 8]


def essential_from_rows(rows) -> np.ndarray:
    """Essential matrices ``(..., 3, 3)`` from 8-point rows (..., N, 9) (:func:`outer9`)."""
    if rows.shape[-2] == 8:
        e = qr_null(rows)  # minimal samples
    else:
        # The least-squares null vector: rows^T rows' eigenvector of the smallest eigenvalue.
        e = np.linalg.eigh(np.swapaxes(rows, -1, -2) @ rows)[1][..., :, 0]
    e = e.reshape(*rows.shape[:-2], 3, 3)
    # Project onto the essential manifold (two equal singular values, one zero): with
    # E = U S V^T, U diag(1, 1, 0) V^T = E (v1 v1^T / s1 + v2 v2^T / s2), from the
    # eigenvectors of E^T E (half the time of a batched SVD, the same to rounding).
    lam, v = np.linalg.eigh(np.swapaxes(e, -1, -2) @ e)
    v12 = v[..., :, 1:]
    with np.errstate(divide="ignore", invalid="ignore"):
        return (e @ (v12 / np.sqrt(lam[..., None, 1:]))) @ np.swapaxes(v12, -1, -2)


def essential_8pt(a, b, weights=None) -> np.ndarray:
    """Essential matrices ``(..., 3, 3)`` with ``b^T E a = 0`` from bearings ``(..., N, 3)``."""
    rows = outer9(np.asarray(b, dtype=float), np.asarray(a, dtype=float))
    if weights is not None:
        rows = rows * np.asarray(weights, dtype=float)[..., None]
    return essential_from_rows(rows)


def epipolar_residual(e, a, b) -> np.ndarray:
    """Larger angle (rad) of ``a`` and ``b`` to their epipolar planes; e (..., 3, 3)."""
    n_b = e @ a.T  # (..., 3, M): epipolar plane normals in b's frame
    n_a = np.swapaxes(e, -1, -2) @ b.T  # ... and in a's frame
    alg = np.abs(np.sum(n_b * b.T, axis=-2))  # |b^T E a|, the same from both sides
    eps = 1e-12
    s_b = alg / np.sqrt(np.sum(n_b * n_b, axis=-2) + eps)
    s_a = alg / np.sqrt(np.sum(n_a * n_a, axis=-2) + eps)
    return np.arcsin(np.clip(np.maximum(s_a, s_b), 0.0, 1.0))


def epipolar_inliers(e, m: Matches, threshold: float) -> np.ndarray:
    """``epipolar_residual(e, m.a, m.b) < threshold`` by three products: (..., M) bool.

    The larger angle is under the threshold iff ``(b^T E a)^2 < sin^2(threshold) (min(|E a|^2,
    |E^T b|^2) + eps)``: no square roots or arcsines, and the hypotheses meet the matches in
    matrix products of (..., 9) with (9, M).
    """
    lead = e.shape[:-2]
    et = np.swapaxes(e, -1, -2)
    alg = e.reshape(*lead, 9) @ m.ba.T
    nb2 = (et @ e).reshape(*lead, 9) @ m.aa.T  # |E a|^2
    na2 = (e @ et).reshape(*lead, 9) @ m.bb.T  # |E^T b|^2
    return alg * alg < np.sin(threshold) ** 2 * (np.minimum(na2, nb2) + 1e-12)


_W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def decompose_essential(e, a, b) -> tuple[np.ndarray, np.ndarray]:
    """The (R, t) of ``E = [t]x R`` that puts the most matches in front of both views.

    ``t`` is view a's centre seen from view b (b's frame), unit length.
    """
    u, _, vt = np.linalg.svd(e)
    if np.linalg.det(u) < 0:
        u = -u
    if np.linalg.det(vt) < 0:
        vt = -vt
    # The four candidates in the order (W, t), (W, -t), (W^T, t), (W^T, -t); ties go to the
    # first.
    r1, r2 = u @ _W @ vt, u @ _W.T @ vt
    r = np.stack([r1, r1, r2, r2])  # (4, 3, 3)
    t = np.stack([u[:, 2], -u[:, 2], u[:, 2], -u[:, 2]])  # (4, 3)
    # lam_b b = lam_a R a + t per match.
    front = in_front(a @ np.swapaxes(r, -1, -2), b, t)
    k = int(np.argmax(np.count_nonzero(front, axis=1)))
    return r[k], t[k]
