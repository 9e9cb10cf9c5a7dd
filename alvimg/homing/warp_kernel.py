"""The compiled inner loop of min-warping (numba): the cost of a window of ``(alpha, psi)``.

Imported by :func:`alvimg.homing.warping.min_warp` when it first runs (numba is heavy to
import). Vectorised numpy did not reach the authors' speed here: it gathers every
``(alpha, x, nu, psi)`` distance into one array before taking the minimum over ``nu``
(about 13 million floats a pair at the default settings, 60 ms a pair in those gathers
alone on the 2-core machine, against a 60 ms target for the whole pair), and it computed
every column distance of the scale-plane stack, although a window of the fine search
reads only 4-7% of them. This kernel reads the distances in place and computes each one
when a window first needs it.

The arithmetic is the numpy form's, operation for operation, so the costs are the same to
the bit (tests/test_warping.py; every pair of office_grid): each column pair's L1 distance
summed in float64 (see :func:`_l1`), rounded to float32 and divided by the float32 sum of
the columns' norms (floored at 1e-6); the interpolation ``d0 (1 - f) + d1 f`` and the mean
over snapshot columns (summed in column order, then divided by the width) in float32.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, fastmath={"reassoc"})
def _l1(snap_cols, cur_cols, s, x, c):
    """``sum_y |snap_cols[s, x, y] - cur_cols[s, c, y]|`` in float64, in any order.

    Each float32 difference is exact in float64, and so is their sum unless the terms span
    more than float64's 53 bits, so the order (left to the vectoriser: 3x faster) does not
    reach the float32 result but in such rare ties.
    """
    total = 0.0
    for y in range(snap_cols.shape[2]):
        total += abs(np.float64(snap_cols[s, x, y]) - np.float64(cur_cols[s, c, y]))
    return total


@njit(cache=True, nogil=True)
def min_warp_costs(
    snap_cols,
    cur_cols,
    snap_norm,
    cur_norm,
    table,
    done,
    plane,
    offset,
    frac,
    alphas,
    psi_lo,
    n_psi,
    interpolate,
):
    """Min-warping cost ``mean_x min_nu D`` for the columns ``alphas`` and a run of psi.

    Parameters
    ----------
    snap_cols, cur_cols : ndarray of shape (S, W, R), float32
        The scale planes of the snapshot (home) and current views, one column per row.
    snap_norm, cur_norm : ndarray of shape (S, W), float32
        Their columns' sums of absolute values.
    table : ndarray of shape (S + 1, W, 2 W + 1), float32
        The NSAD distances ``D[s, x, c]`` (plane S: the penalty plane, 1.0), each stored at
        ``i = (-c mod W) + 1`` and ``i + W`` (and 0 for ``i = W``), so that a run of psi
        reads one contiguous, ascending stretch; computed here where ``done`` is False,
        which is then set.
    done : ndarray of shape (S + 1, W, W), bool
    plane, offset : ndarray of shape (W, J), int
        Per relative column ``q = x - alpha`` and distance-ratio step: the scale plane
        (S where outside the stack) and the current column minus the snapshot column.
    frac : ndarray of shape (W, J), float32
        The offset's fraction beyond ``offset`` (used with ``interpolate``).
    alphas : ndarray of int
        Columns of the direction of movement.
    psi_lo, n_psi : int
        The rotations ``psi_lo .. psi_lo + n_psi - 1`` (columns, any integers; n_psi < W).
    interpolate : bool
        Interpolate the distance linearly at the model's fractional column.

    Returns
    -------
    ndarray of shape (len(alphas), n_psi), float32
    """
    n_planes, w, n_rows = snap_cols.shape
    n_j = plane.shape[1]
    extra = 1 if interpolate else 0
    # The distances the window reads, listed once each: psi_lo + p moves current column
    # c = x + offset - psi_lo down by p (wrapping), interpolation also reads c + 1.
    todo = np.empty((done.size, 3), np.int32)  # (s, x, c) of each distance to compute
    n_todo = 0
    run = n_psi + extra
    listed_row = np.zeros((n_planes + 1, w), np.bool_)
    for ia in range(len(alphas)):
        for x in range(w):
            q = (x - alphas[ia]) % w
            for j in range(n_j):
                s = plane[q, j]
                if run >= w:  # every column of the row (the coarse level's full search)
                    listed_row[s, x] = True
                    continue
                c = (x + offset[q, j] - psi_lo + extra) % w  # the run's top column
                for _ in range(run):
                    if not done[s, x, c]:
                        done[s, x, c] = True
                        todo[n_todo, 0], todo[n_todo, 1], todo[n_todo, 2] = s, x, c
                        n_todo += 1
                    c = c - 1 if c > 0 else w - 1
    for s in range(n_planes + 1):
        for x in range(w):
            if listed_row[s, x]:
                for c in range(w):
                    if not done[s, x, c]:
                        done[s, x, c] = True
                        todo[n_todo, 0], todo[n_todo, 1], todo[n_todo, 2] = s, x, c
                        n_todo += 1
    for t in range(n_todo):
        s, x, c = todo[t, 0], todo[t, 1], todo[t, 2]
        if s == n_planes:  # the penalty plane: scales outside the stack
            d = np.float32(1.0)
        else:
            l1 = _l1(snap_cols, cur_cols, s, x, c)
            norm = max(snap_norm[s, x] + cur_norm[s, c], np.float32(1e-6))
            d = np.float32(l1) / norm
        i = (w - c) % w + 1  # see ``table``
        table[s, x, i] = d
        table[s, x, i + w] = d
        if i == w:
            table[s, x, 0] = d
    one = np.float32(1.0)
    out = np.empty((len(alphas), n_psi), np.float32)
    best = np.empty(n_psi, np.float32)
    acc = np.empty(n_psi, np.float32)
    for ia in range(len(alphas)):
        acc[:] = 0.0
        for x in range(w):
            q = (x - alphas[ia]) % w
            best[:] = np.inf
            for j in range(n_j):
                row = table[plane[q, j], x]
                # Position of current column c at psi_lo: (psi_lo - x - offset) mod W, + 1.
                e = (psi_lo - x - offset[q, j]) % w + 1
                if interpolate:
                    f = frac[q, j]
                    g = one - f
                    for p in range(n_psi):
                        best[p] = min(best[p], row[e + p] * g + row[e + p - 1] * f)
                else:
                    for p in range(n_psi):
                        best[p] = min(best[p], row[e + p])
            for p in range(n_psi):
                acc[p] += best[p]
        for p in range(n_psi):
            out[ia, p] = acc[p] / np.float32(w)
    return out
