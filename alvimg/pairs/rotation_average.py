"""Yaw-only rotation averaging over the pair graph: every capture's heading from the pairs'
relative yaws, anchored to a compass's robust circular mean.

A pair (i, j) whose images determine the rotation gives ``delta_ij = theta_j - theta_i``
(rad) far more precisely than two compass readings do. :func:`average_yaws` finds the
headings ``theta`` that fit every such edge on the circle, by iteratively reweighted least
squares (a Cauchy weight on each edge's wrapped residual, its scale lowered from
``start_scale_deg`` to ``scale_deg`` so that a wrong start cannot lock in, started from the
compass where there is one), then turns each connected component of the graph as a whole so
that the compass's offset from it has a robust circular mean of zero: the mean of the
captures within ``anchor_inlier_deg`` of the circular median. A capture whose compass is off
by tens of degrees moves neither the relative headings (its edges say where it is) nor the
anchor (it is outside the inlier band).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from alvimg.conventions import wrap_pi


@dataclass(frozen=True)
class YawAverage:
    """What :func:`average_yaws` found.

    Attributes
    ----------
    heading_rad : ndarray (N,)
        Each capture's heading (rad, compass convention, in [-pi, pi)); NaN where its
        component has no compass reading (and for a capture without edges or compass).
    component : ndarray of int (N,)
        The connected component of each capture in the edge graph (a capture without edges
        is a component of its own).
    residual_rad : ndarray (E,)
        Each edge's wrapped residual ``theta_j - theta_i - delta_ij`` at the solution.
    anchor_se_rad : ndarray (N,)
        Standard error of each capture's component anchor (the spread of its compass offsets
        over the anchor's captures / sqrt(their number)); NaN where not anchored.
    anchor_n : ndarray of int (N,)
        The captures that the component's anchor rests on.
    i, j, delta_rad : ndarray (E,)
        The edges averaged (``heading_j - heading_i``, rad).
    """

    heading_rad: np.ndarray
    component: np.ndarray
    residual_rad: np.ndarray
    anchor_se_rad: np.ndarray
    anchor_n: np.ndarray
    i: np.ndarray
    j: np.ndarray
    delta_rad: np.ndarray


def circular_median(angles_rad) -> float:
    """The angle minimising the summed absolute wrapped distance to ``angles_rad`` (one of
    them; NaN for none)."""
    a = np.asarray(angles_rad, dtype=float)
    if not len(a):
        return float("nan")
    cost = np.abs(wrap_pi(a[:, None] - a[None, :])).sum(axis=0)
    return float(a[int(np.argmin(cost))])


def robust_circular_mean(angles_rad, inlier_rad: float) -> tuple[float, np.ndarray]:
    """The circular mean of the angles within ``inlier_rad`` of their circular median, and
    which they are."""
    a = np.asarray(angles_rad, dtype=float)
    med = circular_median(a)
    inl = np.abs(wrap_pi(a - med)) <= inlier_rad
    mean = med + float(np.mean(wrap_pi(a[inl] - med))) if inl.any() else med
    return float(wrap_pi(mean)), inl


def components(n: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """The connected component (N,) of each of ``n`` captures in the graph of edges (i, j)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def _start(n, i, j, delta, prior) -> np.ndarray:
    """Start headings: the compass where there is one, else along a breadth-first tree of
    the edges from captures already started (0 for a component without any compass)."""
    theta = np.where(np.isfinite(prior), prior, np.nan)
    neighbours: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    for a, b, d in zip(i.tolist(), j.tolist(), delta.tolist(), strict=True):
        neighbours[a].append((b, d))
        neighbours[b].append((a, -d))
    queue = np.flatnonzero(np.isfinite(theta)).tolist()
    for root in range(n):
        if not np.isfinite(theta[root]):
            if not queue:
                theta[root] = 0.0
                queue.append(root)
        while queue:
            a = queue.pop(0)
            for b, d in neighbours[a]:
                if not np.isfinite(theta[b]):
                    theta[b] = theta[a] + d
                    queue.append(b)
    return theta


def average_yaws(
    n: int,
    i,
    j,
    delta_rad,
    prior_rad,
    weights=None,
    scale_deg: float = 2.0,
    start_scale_deg: float = 20.0,
    iterations: int = 30,
    anchor_inlier_deg: float = 10.0,
) -> YawAverage:
    """Headings of ``n`` captures from relative yaws on edges, anchored to a compass.

    Parameters
    ----------
    n : number of captures
    i, j : ndarray of int (E,)
        Each edge's two captures.
    delta_rad : ndarray (E,)
        ``heading_j - heading_i`` (rad) that the edge's images determine.
    prior_rad : ndarray (N,)
        The compass heading of each capture (rad); NaN where none.
    weights : ndarray (E,), optional
        Each edge's weight before the robust reweighting (default 1).
    scale_deg : the Cauchy scale of the last iterations (an edge this far off has weight 1/2)
    start_scale_deg : the scale of the first iteration (lowered geometrically to scale_deg)
    iterations : reweighted least-squares steps
    anchor_inlier_deg : compass offsets this far from their circular median are left out of
        a component's anchor

    Returns
    -------
    YawAverage
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.linalg import lsqr

    i = np.asarray(i, dtype=np.intp)
    j = np.asarray(j, dtype=np.intp)
    delta = np.asarray(delta_rad, dtype=float)
    prior = np.asarray(prior_rad, dtype=float)
    w0 = np.ones(len(i)) if weights is None else np.asarray(weights, dtype=float)
    comp = components(n, i, j)
    theta = _start(n, i, j, delta, prior)
    e = len(i)
    scales = np.deg2rad(np.geomspace(start_scale_deg, scale_deg, max(iterations, 1)))
    rows = np.repeat(np.arange(e), 2)
    cols = np.stack([j, i], axis=1).ravel()
    signs = np.tile([1.0, -1.0], e)
    for scale in scales if e else []:
        r = wrap_pi(theta[j] - theta[i] - delta)
        sw = np.sqrt(w0 / (1.0 + (r / scale) ** 2))
        a = coo_matrix((signs * np.repeat(sw, 2), (rows, cols)), shape=(e, n)).tocsr()
        # The gauge of each component is free: lsqr's small damping picks the least change.
        step = lsqr(a, -sw * r, damp=1e-6, atol=1e-12, btol=1e-12)[0]
        theta = theta + step
        if np.max(np.abs(step)) < 1e-9:
            break
    residual = wrap_pi(theta[j] - theta[i] - delta) if e else np.zeros(0)
    heading = np.full(n, np.nan)
    se = np.full(n, np.nan)
    count = np.zeros(n, np.intp)
    for c in np.unique(comp):
        members = np.flatnonzero(comp == c)
        known = members[np.isfinite(prior[members])]
        if not len(known):
            continue
        offsets = wrap_pi(prior[known] - theta[known])
        mean, inl = robust_circular_mean(offsets, np.deg2rad(anchor_inlier_deg))
        heading[members] = wrap_pi(theta[members] + mean)
        k = int(inl.sum())
        spread = float(np.std(wrap_pi(offsets[inl] - mean), ddof=1)) if k > 1 else np.nan
        se[members] = spread / np.sqrt(k) if k > 1 else np.nan
        count[members] = k
    return YawAverage(heading, comp, residual, se, count, i, j, delta)
