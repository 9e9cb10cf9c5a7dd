"""Yaw-only rotation averaging over the pair graph: every capture's heading from the pairs'
relative yaws, anchored to a compass's robust circular mean.

A pair (i, j) whose images determine the rotation gives ``delta_ij = theta_j - theta_i``
(rad) far more precisely than two compass readings do. :func:`average_yaws` finds the
headings ``theta`` that fit every such edge on the circle, by iteratively reweighted least
squares (a Cauchy weight on each edge's wrapped residual, its scale lowered from
``start_scale_deg`` to ``scale_deg`` so that a wrong start cannot lock in, started from the
compass where there is one), then turns each connected component of the graph as a whole so
that the compass's offset from it has a robust circular mean of zero: the mean of the
captures within ``anchor_inlier_deg`` of the circular median (or within
:data:`BAND_SPREADS` robust spreads of it, where the offsets scatter more widely: a noisy
column, whose few offsets near the median would make a noisy anchor). A capture whose
compass is off by tens of degrees moves neither the relative headings (its edges say where
it is) nor the anchor (it is outside the inlier band).

A heading column may be a bearing of travel rather than the camera's front: a GPS image
direction is often computed from the track (the bearing to the next fix), and a camera
carried askew then reads tens of degrees off, every capture alike. Where the images give
each capture's direction of travel in its own frame (``travel_rad``: the essential model's
translation to the next capture), the column is also read as ``heading + travel``; that
reading anchors the component where it fits the images markedly better
(:data:`TRAVEL_SPREAD_RATIO`), a test that needs no positions. A camera that keeps one angle
to its travel, or a column whose noise hides how that angle varies (a bearing over 1 m steps
of a track with 0.3 m jitter scatters by about 20 deg), leaves the two readings alike, and
the column is then read as a compass, unless the dataset says it is a bearing of travel
(``column="travel"``: ``heading_source`` ``travel`` in dataset.json).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from alvimg.conventions import wrap_pi

# The anchor's inlier band widens to this many robust spreads (1.4826 x the median absolute
# deviation from the circular median) where that is wider than ``anchor_inlier_deg``.
BAND_SPREADS = 3.0
# The column reads as a bearing of travel where its robust spread as one is under this
# fraction of its spread as a compass, over at least TRAVEL_MIN captures whose travel the
# images give, and its spread as a compass is at least TRAVEL_MIN_SPREAD_DEG (below that the
# compass reading fits as well as the images can tell).
TRAVEL_SPREAD_RATIO = 0.5
TRAVEL_MIN = 4
TRAVEL_MIN_SPREAD_DEG = 2.0
COLUMN_READINGS = ("auto", "compass", "travel")  # average_yaws(column=...)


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
    column_offset_rad : ndarray (N,)
        What the heading column reads beyond the camera's heading: 0 where it was read as a
        compass, the images' direction of travel where it was read as a bearing of travel,
        NaN where the component was read as travel but the capture's travel is unknown.
    spread_rad : ndarray (2, N)
        The robust spread of the component's offsets read as a compass (row 0) and as a
        bearing of travel (row 1; NaN where not tested).
    read_as_travel : ndarray of bool (N,)
        The capture's component read the column as a bearing of travel.
    travel_rad : ndarray (N,)
        The images' direction of travel in each capture's frame, as given (NaN: unknown).
    """

    heading_rad: np.ndarray
    component: np.ndarray
    residual_rad: np.ndarray
    anchor_se_rad: np.ndarray
    anchor_n: np.ndarray
    i: np.ndarray
    j: np.ndarray
    delta_rad: np.ndarray
    column_offset_rad: np.ndarray
    spread_rad: np.ndarray
    read_as_travel: np.ndarray
    travel_rad: np.ndarray


def circular_median(angles_rad) -> float:
    """The angle minimising the summed absolute wrapped distance to ``angles_rad`` (one of
    them; NaN for none)."""
    a = np.asarray(angles_rad, dtype=float)
    if not len(a):
        return float("nan")
    cost = np.abs(wrap_pi(a[:, None] - a[None, :])).sum(axis=0)
    return float(a[int(np.argmin(cost))])


def robust_spread(angles_rad) -> float:
    """1.4826 x the median absolute wrapped deviation from the circular median (rad; the sd
    of Gaussian angles; NaN for none)."""
    a = np.asarray(angles_rad, dtype=float)
    if not len(a):
        return float("nan")
    return 1.4826 * float(np.median(np.abs(wrap_pi(a - circular_median(a)))))


def robust_circular_mean(angles_rad, inlier_rad: float) -> tuple[float, np.ndarray]:
    """The circular mean of the angles within ``inlier_rad`` (or :data:`BAND_SPREADS` robust
    spreads, if wider) of their circular median, and which they are."""
    a = np.asarray(angles_rad, dtype=float)
    med = circular_median(a)
    band = max(inlier_rad, BAND_SPREADS * robust_spread(a)) if len(a) else inlier_rad
    inl = np.abs(wrap_pi(a - med)) <= band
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
    travel_rad=None,
    column: str = "auto",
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
    travel_rad : ndarray (N,), optional
        Each capture's direction of travel in its own frame (rad, clockwise from its front;
        NaN where the images do not give it): the column is also tested as a bearing of
        travel (see the module docstring).
    column : how the heading column is read (:data:`COLUMN_READINGS`): ``auto`` tests it as
        a bearing of travel, ``compass`` never reads it so, ``travel`` always does (where the
        images give any of the component's captures' travel)

    Raises
    ------
    ValueError
        An unknown ``column``.

    Returns
    -------
    YawAverage
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.linalg import lsqr

    if column not in COLUMN_READINGS:
        raise ValueError(f"column={column!r} is not one of {', '.join(COLUMN_READINGS)}")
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
    column_offset = np.zeros(n)
    as_travel_read = np.zeros(n, bool)
    spread = np.full((2, n), np.nan)
    travel = np.full(n, np.nan) if travel_rad is None else np.asarray(travel_rad, float)
    for c in np.unique(comp):
        members = np.flatnonzero(comp == c)
        known = members[np.isfinite(prior[members])]
        if not len(known):
            continue
        offsets = wrap_pi(prior[known] - theta[known])
        spread[0, members] = robust_spread(offsets)
        moving = known[np.isfinite(travel[known])]
        if len(moving) >= (1 if column == "travel" else TRAVEL_MIN) and column != "compass":
            as_travel = wrap_pi(prior[moving] - travel[moving] - theta[moving])
            spread[1, members] = robust_spread(as_travel)
            as_compass = robust_spread(wrap_pi(prior[moving] - theta[moving]))
            if column == "travel" or (
                as_compass >= np.deg2rad(TRAVEL_MIN_SPREAD_DEG)
                and robust_spread(as_travel) < TRAVEL_SPREAD_RATIO * as_compass
            ):
                known, offsets = moving, as_travel
                column_offset[members] = travel[members]
                as_travel_read[members] = True
        mean, inl = robust_circular_mean(offsets, np.deg2rad(anchor_inlier_deg))
        heading[members] = wrap_pi(theta[members] + mean)
        k = int(inl.sum())
        sd = float(np.std(wrap_pi(offsets[inl] - mean), ddof=1)) if k > 1 else np.nan
        se[members] = sd / np.sqrt(k) if k > 1 else np.nan
        count[members] = k
    return YawAverage(
        heading,
        comp,
        residual,
        se,
        count,
        i,
        j,
        delta,
        column_offset,
        spread,
        as_travel_read,
        travel,
    )
