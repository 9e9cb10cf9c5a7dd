"""Whole 3-D rotations chained through the pair graph: each capture's orientation, up to one
rotation per connected component, from the rotations of the pairs the images decided.

:func:`chain_rotations` solves ``R_j ~ E_ij R_i`` over the edges (``E_ij`` = ``j_from_i``
of pair (i, j), ``R_k`` = capture k's ``cam_from_reference``) by chordal averaging: started
along a breadth-first tree, then each capture's rotation is the projection onto SO(3) of
the sum of what its edges say, each edge weighted by a Cauchy weight on its angular residual
(so a wrong edge among consistent ones moves little). Unlike the yaw average of
:mod:`alvimg.pairs.rotation_average` it keeps the tilt: a hand-held camera is not level, and
the rotation it chains between two far captures of a walk (:func:`chained_b_from_a`) is the
prior of :mod:`alvimg.pairs.regraph`'s guided verification.
"""

from __future__ import annotations

import numpy as np

from alvimg.pairs.rotation_average import components


def _project_so3(m: np.ndarray) -> np.ndarray:
    """The rotations (..., 3, 3) nearest to matrices ``m`` (Frobenius norm)."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, 2] *= d[..., None]
    return u @ vt


def _angle(r: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) of rotations (..., 3, 3)."""
    return np.arccos(np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0))


def chain_rotations(
    n: int, i, j, j_from_i, scale_deg: float = 2.0, iterations: int = 20
) -> tuple[np.ndarray, np.ndarray]:
    """Orientations of ``n`` captures from the rotations of edges (i, j).

    Parameters
    ----------
    n : number of captures
    i, j : ndarray of int (E,)
        Each edge's two captures.
    j_from_i : ndarray (E, 3, 3)
        Each edge's rotation: a bearing in capture i's camera frame maps to j's by it.
    scale_deg : the Cauchy scale of an edge's residual angle (weight 1/2 this far off)
    iterations : averaging sweeps

    Returns
    -------
    cam_from_reference : ndarray (N, 3, 3)
        Each capture's rotation from its component's reference frame (identity for a capture
        without edges).
    component : ndarray of int (N,)
        The connected component of each capture.
    """
    i = np.asarray(i, dtype=np.intp)
    j = np.asarray(j, dtype=np.intp)
    edge = np.asarray(j_from_i, dtype=float).reshape(-1, 3, 3)
    comp = components(n, i, j)
    rot = np.tile(np.eye(3), (n, 1, 1))
    known = np.zeros(n, bool)
    neighbours: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(n)]
    for a, b, e in zip(i.tolist(), j.tolist(), edge, strict=True):
        neighbours[a].append((b, e))
        neighbours[b].append((a, e.T))
    for root in range(n):  # a breadth-first tree from each component's first capture
        if known[root]:
            continue
        known[root], queue = True, [root]
        while queue:
            a = queue.pop(0)
            for b, e in neighbours[a]:
                if not known[b]:
                    rot[b], known[b] = e @ rot[a], True
                    queue.append(b)
    scale = np.deg2rad(scale_deg)
    has = np.zeros(n, bool)  # captures with an edge (the others keep the identity)
    has[i] = has[j] = True
    for _ in range(iterations if len(i) else 0):
        residual = _angle(edge @ rot[i] @ np.swapaxes(rot[j], -1, -2))
        w = 1.0 / (1.0 + (residual / scale) ** 2)
        total = np.zeros((n, 3, 3))
        np.add.at(total, j, w[:, None, None] * (edge @ rot[i]))
        np.add.at(total, i, w[:, None, None] * (np.swapaxes(edge, -1, -2) @ rot[j]))
        rot[has] = _project_so3(total[has])
    return rot, comp


def chained_b_from_a(cam_from_reference, component, a: int, b: int) -> np.ndarray | None:
    """The rotation ``b ~ R a`` that the chain gives captures a and b; None where they are
    not in one component."""
    if component[a] != component[b]:
        return None
    return cam_from_reference[b] @ cam_from_reference[a].T
