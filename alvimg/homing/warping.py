"""Holistic homing by image warping: ``min_warping`` and ``warping_1d``.

Both compare low-resolution panoramic strips column by column, with no features, and find
the direction of movement ``alpha`` (seen from home, home camera frame) and the rotation
``psi`` of the current view relative to home (their own compass) that best explain the
current view as a warped snapshot. The homing direction in the current camera frame is
``alpha + pi - psi``. Implemented from the papers:

- Franz, Schoelkopf, Mallot and Buelthoff (1998), "Where did I take that snapshot?
  Scene-based homing by image matching", Biol. Cybern. 79: the warping model. Seen from
  home, a landmark at azimuth ``theta`` (``phi = theta - alpha`` from the direction of
  movement) at distance ``r`` appears after a movement ``d`` at
  ``phi' = atan2(sin phi, cos phi - nu)``, ``nu = d / r``. Their 1-D method assumes every
  landmark at the same distance (one ``nu`` for the whole image) and matches the warped
  horizon with the current one (``warping_1d``).
- Moeller, Krzykawski and Gerstmayr (2010), "Three 2D-warping schemes for visual robot
  navigation", Auton. Robots 29, and Moeller (2009), "Local visual homing by warping of
  two-dimensional images", Robot. Auton. Syst. 57: min-warping drops the equal-distance
  assumption. For every snapshot column and each ``(alpha, psi)`` it takes the minimum over
  ``nu`` of the distance between the snapshot column and the current column the model puts
  it in, with the current column magnified vertically by the model's scale
  ``sigma = r / r' = sin phi' / sin phi``. The column distances for a few magnifications
  form the scale-plane stack; each is computed once per pair, when the search first reads
  it (a compiled kernel, :mod:`alvimg.homing.warp_kernel`). The distance is the
  normalised sum of absolute differences (NSAD) of vertically edge-filtered columns
  (Moeller, Horst and Fricke 2014 on illumination tolerance).

The search runs coarse to fine: every ``(alpha, psi)`` on strips of ``coarse_width``
columns, then the best few basins at full ``width`` in a window. A rotation by a fraction of
a column leaves every current column between two snapshot columns, which blurs the cost
minimum, so min-warping then re-samples the current strip (stored oversampled) at the
rotation's fractional part, searches the full-width cells around the optimum again, and fits
a 2-D quadratic to the cost there for the sub-column ``(alpha, psi)``. Strips are computed
once per capture (the :class:`~alvimg.homing.base.PanoramaStore` memoises them). Angles here run clockwise, like
the panorama's longitude (the mirror image of the papers' counter-clockwise columns; the
model is symmetric under reflection).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from alvimg.conventions import TWO_PI, Projection, wrap_pi
from alvimg.homing.base import HomingResult, PairSet
from alvimg.utils import progress


@dataclass(frozen=True)
class WarpingSettings:
    """Strips and search of the warping methods (the defaults follow Moeller et al. 2010)."""

    width: int = 288  # strip columns (the authors' resolution: 1.25 deg per column)
    rows: int = 48  # strip rows, linear in tan(elevation) (a cylindrical strip)
    # The strip spans +-this elevation around the horizon: the walls and furniture, whose
    # columns the model treats as vertical landmarks. Wider bands take in floor and ceiling,
    # planes that warp unlike a column at one distance (+-45 deg: median error below 2 m on
    # office_grid 0.52 deg; +-20 deg: 0.35 deg, with 9 planes; beyond 2 m the wide band's
    # compass also missed by more than 2 deg on 5 of 21 pairs, the narrow one on none).
    elevation_deg: float = 20.0
    coarse_width: int = 72  # columns of the coarse full search (width / 4)
    # Planes in the scale-plane stack, magnifications from 1 / max_scale to max_scale (17
    # planes: a ratio of 1.09 between planes; 9 planes, 1.19, left the median error below
    # 2 m at 0.35 deg against 0.26 deg, and the mean beyond 2 m at 0.42 against 0.32 deg;
    # every 8th / 10th pair of office_grid, tools/measure_warping.py)
    n_scales: int = 17
    max_scale: float = 2.0
    n_nu: int = 20  # distance ratios nu = d / r searched per column, coarse stage
    n_nu_fine: int = 48  # ... fine stage
    candidates: int = 3  # coarse basins refined at full width
    refine: bool = True  # re-sample the current strip at the sub-column rotation, search again
    refine_radius: int = 3  # ... over (2 r + 1)^2 cells around the first optimum
    oversample: int = 3  # columns per strip column of the stored strip (for the re-sampling)
    min_contrast: float = 0.08  # min_warping: (mean - best) / mean cost below this: no direction
    # Both methods: a strip whose grey levels (0-255) spread less than this (standard
    # deviation) has no contrast to match: no direction (an all-black view).
    min_std: float = 1.0
    # Both methods: where the turn alone explains the current view to this cost (the warp
    # without movement: min_warping's mean NSAD, warping_1d's mean squared difference), the
    # robot is already at home: no direction. Measured: identical views 0 / 0; a view
    # rendered again at the same place, turned 70 deg, 0.065 / 0.004; a panorama rolled by
    # 35-106 deg 0.002-0.033 / 0.0001-0.017; pairs 0.5-0.6 m apart (office_grid, the
    # rendered office of tests/test_methods.py) 0.71 / 0.53 and more.
    at_home_cost: float = 0.2
    max_cost_1d: float = 1.0  # warping_1d: best mean squared difference above this: none
    horizon_deg: float = 10.0  # warping_1d: the horizon band averaged into one profile
    nu_max_1d: float = 0.95  # warping_1d: largest d / R (the model needs d < R)


# --------------------------------------------------------------------------------------------
# Strips
# --------------------------------------------------------------------------------------------
def panorama_strip(
    grey,
    projection: Projection,
    settings=WarpingSettings(),
    heading_rad: float | None = None,
    oversample: int = 1,
) -> np.ndarray:
    """A low-resolution cylindrical strip of a panorama's band around the horizon.

    Parameters
    ----------
    grey : ndarray of shape (H, W), uint8
        The panorama in ``projection``.
    projection : Projection
    settings : WarpingSettings (width, rows, elevation)
    heading_rad : float, optional
        The camera's heading: given, the strip is resampled in the world frame (column k
        looks along compass bearing ``(k + 0.5) / width * 2 pi - pi``), as if the view had
        been taken at heading 0; None: the camera frame.
    oversample : int
        Columns per strip column (odd): the same low-passed strip sampled ``oversample``
        times denser, so that column ``k`` of the plain strip is column
        ``oversample * k + oversample // 2`` here (for sub-column shifts, see
        :func:`shifted_strip`).

    Returns
    -------
    strip : ndarray of shape (rows, width * oversample), float32
        Intensity (0-255), low-passed before resampling; column k looks along camera-frame
        longitude ``(k + 0.5) / width * 2 pi - pi`` (clockwise from forward), row 0 at the
        top; rows are evenly spaced in tan(elevation). Elevations outside the image's
        field of view are clamped to its edge rows.
    """
    import cv2

    h, w = grey.shape[:2]
    sigma = 0.5 * w / settings.width  # about half a strip column, in source pixels
    img = cv2.GaussianBlur(grey.astype(np.float32), (0, 0), sigmaX=sigma, sigmaY=sigma)
    n_col = settings.width * oversample
    lon = (np.arange(n_col) + 0.5) / n_col * TWO_PI - np.pi
    tan_max = np.tan(np.deg2rad(settings.elevation_deg))
    tan_e = tan_max - (np.arange(settings.rows) + 0.5) / settings.rows * 2 * tan_max
    lat = np.arctan(tan_e)
    if heading_rad is not None:
        lon = lon - heading_rad  # camera longitude of each world bearing
    u = np.mod((lon + np.pi) / TWO_PI * w - 0.5, w)
    v = np.clip(projection.row_from_lat(lat, h), 0, h - 1)
    map_x = np.broadcast_to(u[None, :], (settings.rows, n_col)).astype(np.float32)
    map_y = np.broadcast_to(v[:, None], (settings.rows, n_col)).astype(np.float32)
    return cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)


def shifted_strip(strip_hi, shift: float, oversample: int) -> np.ndarray:
    """The plain strip of an oversampled one, shifted by a fraction of a column.

    Parameters
    ----------
    strip_hi : ndarray of shape (R, W * oversample)
        From :func:`panorama_strip` with ``oversample``.
    shift : float
        In strip columns: column ``k`` of the result looks where column ``k + shift`` of the
        plain strip would (linear interpolation between the oversampled columns, wrapping).
    oversample : int

    Returns
    -------
    ndarray of shape (R, W), float32
    """
    n = strip_hi.shape[1]
    pos = (np.arange(0, n, oversample) + oversample // 2 + shift * oversample) % n
    lo = np.floor(pos).astype(np.intp)
    f = (pos - lo).astype(np.float32)
    return strip_hi[:, lo] * (1 - f) + strip_hi[:, (lo + 1) % n] * f


def _scales(settings) -> np.ndarray:
    k = np.arange(settings.n_scales) - (settings.n_scales - 1) / 2
    return settings.max_scale ** (k / max((settings.n_scales - 1) / 2, 1))


def scale_planes(strip, settings=WarpingSettings()) -> tuple[np.ndarray, np.ndarray]:
    """A strip resampled for every plane of the scale-plane stack, edge-filtered.

    Plane ``s`` with magnification ``sigma_s`` compares snapshot rows ``y`` with current rows
    ``sigma_s y`` (rows linear in tan(elevation), measured from the horizon), so the snapshot
    side samples ``y = u Y min(1, 1 / sigma)`` and the current side ``u Y min(1, sigma)``
    for the same normalised positions ``u`` in [-1, 1]. Each sampled column is then filtered
    with a vertical first difference (edges; insensitive to a brightness offset).

    Parameters
    ----------
    strip : ndarray of shape (R, W)
        From :func:`panorama_strip`.

    Returns
    -------
    as_snapshot, as_current : ndarray of shape (S, R - 1, W), float32
        The strip's planes in the snapshot role and in the current role.
    """
    strip = np.asarray(strip, dtype=np.float32)
    r = strip.shape[0]
    centre = (r - 1) / 2.0
    u = np.linspace(-1.0, 1.0, r) * centre  # row offsets from the horizon, full band
    out = []
    for f in (lambda s: np.minimum(1.0, 1.0 / s), lambda s: np.minimum(1.0, s)):
        planes = []
        for s in _scales(settings):
            y = np.clip(centre + u * f(s), 0, r - 1)
            lo = np.floor(y).astype(int)
            hi = np.minimum(lo + 1, r - 1)
            wgt = (y - lo)[:, None].astype(np.float32)
            sampled = strip[lo] * (1 - wgt) + strip[hi] * wgt
            planes.append(np.diff(sampled, axis=0))
        out.append(np.stack(planes))
    return out[0], out[1]


class _Distances(NamedTuple):
    """One level's NSAD inputs for :func:`alvimg.homing.warp_kernel.min_warp_costs`.

    The column distances ``D[s, x, c] = sum_y |a - b| / sum_y (|a| + |b|)`` of snapshot
    column x and current column c in scale plane s (in [0, 1]) are computed by the kernel
    on first use into ``table`` (``done`` marks them); plane S is the penalty plane.
    """

    snap_cols: np.ndarray  # (S, W, R) float32: snapshot planes, one column per row
    cur_cols: np.ndarray  # (S, W, R) float32: current planes
    snap_norm: np.ndarray  # (S, W) float32: sum_y |a| of each snapshot column
    cur_norm: np.ndarray  # (S, W) float32: sum_y |b|
    table: np.ndarray  # (S + 1, W, 2 W + 1) float32 (each distance stored twice)
    done: np.ndarray  # (S + 1, W, W) bool


def _distances(snap_planes, cur_planes) -> _Distances:
    """:class:`_Distances` of snapshot and current planes (S, R, W), nothing computed yet."""
    a = np.ascontiguousarray(np.swapaxes(snap_planes, 1, 2), dtype=np.float32)
    b = np.ascontiguousarray(np.swapaxes(cur_planes, 1, 2), dtype=np.float32)
    s, w, _ = a.shape
    return _Distances(
        a,
        b,
        np.abs(a, dtype=np.float64).sum(axis=2, dtype=np.float32),
        np.abs(b, dtype=np.float64).sum(axis=2, dtype=np.float32),
        np.empty((s + 1, w, 2 * w + 1), np.float32),
        np.zeros((s + 1, w, w), bool),
    )


def _pool_columns(planes, factor: int) -> np.ndarray:
    """Average groups of ``factor`` columns: (S, R, W) -> (S, R, W // factor)."""
    s, r, w = planes.shape
    return planes.reshape(s, r, w // factor, factor).mean(axis=-1)


# --------------------------------------------------------------------------------------------
# The warping model, tabulated
# --------------------------------------------------------------------------------------------
@lru_cache(maxsize=16)
def _min_warp_tables(width: int, n_nu: int, n_scales: int, max_scale: float):
    """Column offset and scale plane of every (relative column q, nu step) of the model.

    ``q`` is ``x - a`` (snapshot column minus the column of alpha): ``phi = q * 2 pi / W``.
    The distance ratios ``nu_j = tan(j pi / (2 n_nu))`` spread the landmark's new azimuth
    evenly for landmarks abeam. Returns ``offset`` (W, n_nu) int (current column minus
    snapshot column, in the home frame) and ``plane`` (W, n_nu) int (-1 where the scale lies
    outside the stack), and ``frac`` (W, n_nu) float in [0, 1): the offset's part beyond the
    integer column (the fine stage interpolates between the two columns).
    """
    phi = wrap_pi(np.arange(width) * TWO_PI / width)[:, None]
    nu = np.tan(np.arange(n_nu) * (np.pi / 2) / n_nu)[None, :]
    phi_new = np.arctan2(np.sin(phi), np.cos(phi) - nu)
    sigma = 1.0 / np.sqrt(np.maximum(1.0 - 2.0 * nu * np.cos(phi) + nu * nu, 1e-12))
    exact = wrap_pi(phi_new - phi) * width / TWO_PI
    offset = np.floor(exact).astype(np.intp)
    step = np.log(max_scale) / max((n_scales - 1) / 2, 1)
    plane = np.rint(np.log(sigma) / step + (n_scales - 1) / 2).astype(np.intp)
    plane[(plane < 0) | (plane >= n_scales)] = -1
    return offset, plane, (exact - offset).astype(np.float32)


def _franz_tables(width: int, n_nu: int, nu_max: float):
    """Franz's equal-distance warp, inverted: snapshot column offset of every current column.

    For a current (home-frame) azimuth ``phi'`` from alpha and ``nu = d / R`` (every landmark
    at distance R from home), the landmark's distance from the current place is
    ``rho = -nu cos phi' + sqrt(1 - nu^2 sin^2 phi')`` (in R) and its azimuth from home
    ``phi = atan2(rho sin phi', nu + rho cos phi')``. Returns ``offset`` (W, n_nu) int:
    snapshot column minus current (home-frame) column.
    """
    phi_new = wrap_pi(np.arange(width) * TWO_PI / width)[:, None]
    nu = np.linspace(0.0, nu_max, n_nu)[None, :]
    rho = -nu * np.cos(phi_new) + np.sqrt(np.maximum(1.0 - (nu * np.sin(phi_new)) ** 2, 0.0))
    phi = np.arctan2(rho * np.sin(phi_new), nu + rho * np.cos(phi_new))
    return np.rint(wrap_pi(phi - phi_new) * width / TWO_PI).astype(np.intp)


def _extended(stack) -> np.ndarray:
    """A stack (S, W, W) with its current-column axis tiled to 4 W, flattened.

    Entry ``[s, x, k]`` holds ``D[s, x, (k - 2 W) % W]``, so a column ``c - psi`` with
    ``c`` in [0, W) and ``psi`` within W of [0, W) needs no modulo.
    """
    return np.tile(stack, (1, 1, 4)).ravel()


@lru_cache(maxsize=8)
def _min_warp_model(width: int, n_nu: int, n_scales: int, max_scale: float):
    """:func:`_min_warp_tables` as the kernel reads them: the penalty plane ``n_scales``
    where the scale lies outside the stack, C-contiguous (W, n_nu) arrays."""
    offset, plane, frac = _min_warp_tables(width, n_nu, n_scales, max_scale)
    plane = np.where(plane < 0, n_scales, plane)
    return tuple(np.ascontiguousarray(t) for t in (plane, offset, frac))


@lru_cache(maxsize=8)
def _franz_index(width: int, n_nu: int, nu_max: float) -> np.ndarray:
    """Flat indices ``B[a, j, nu]`` into :func:`_extended` of Franz's (1, W, W) distances.

    The distance table is indexed (snapshot column, current column); home-frame column j
    takes the snapshot at ``j + offset[j - a]`` and ``B - psi`` the current at ``j - psi``.
    """
    offset = _franz_tables(width, n_nu, nu_max)
    a = np.arange(width)[:, None]
    j = np.arange(width)[None, :]
    snap_col = (j[..., None] + offset[(j - a) % width]) % width
    return snap_col * 4 * width + j[..., None] + 2 * width


def _gather_psi(flat, index, psi_lo: int, n_psi: int) -> np.ndarray:
    """``flat[index - psi]`` for ``psi = psi_lo .. psi_lo + n_psi - 1``: shape index.shape + (n,).

    For one index the values at consecutive psi lie next to each other (reversed), so the
    gather copies short contiguous rows of a sliding-window view instead of single floats.
    """
    from numpy.lib.stride_tricks import sliding_window_view

    rows = sliding_window_view(flat, n_psi)
    return rows[index - psi_lo - n_psi + 1][..., ::-1]


def _franz_cost(flat, index, alphas, psi_lo: int, n_psi: int) -> np.ndarray:
    """Franz's image distance ``min_nu mean_j (predicted - current)^2``: (len(alphas), n_psi)."""
    d = _gather_psi(flat, index[alphas], psi_lo, n_psi)  # (A, J, NU, n_psi)
    return d.mean(axis=1).min(axis=1)


# --------------------------------------------------------------------------------------------
# Coarse-to-fine search over (alpha, psi)
# --------------------------------------------------------------------------------------------
def _search(cost, w_coarse: int, w: int, candidates: int):
    """The (alpha, psi) minimising a warping cost: coarse grid, then refined at full width.

    ``cost(level, alphas, psi_lo, n_psi)`` gives the (len(alphas), n_psi) costs at level
    "coarse" (``w_coarse`` columns) or "fine" (``w``). Returns ``alpha_rad``, ``psi_rad``
    (sub-column, from a parabola through the neighbours of the best fine cell), the best
    cost and the contrast ``(mean - best) / mean`` of the coarse grid.
    """
    coarse = cost("coarse", np.arange(w_coarse), 0, w_coarse)  # (alpha, psi)
    mean = float(coarse.mean())
    # The best few basins (3 x 3 non-minimum suppression on the torus).
    nbr = np.min(
        [np.roll(coarse, (i, j), axis=(0, 1)) for i in (-1, 0, 1) for j in (-1, 0, 1)], axis=0
    )
    minima = np.flatnonzero(coarse.ravel() <= nbr.ravel())
    minima = minima[np.argsort(coarse.ravel()[minima])][:candidates]
    factor = w // w_coarse
    offs = np.arange(-factor, factor + 1)  # the coarse cell and half its neighbours
    best = (np.inf,)
    for m in minima:
        # Coarse column a pools fine columns a f .. a f + f - 1 (centre a f + f / 2 - 1/2).
        a0, p0 = (m // w_coarse) * factor + factor // 2, (m % w_coarse) * factor
        alphas = (a0 + offs) % w
        fine = cost("fine", alphas, p0 - factor, len(offs))
        k = np.unravel_index(int(fine.argmin()), fine.shape)
        if fine[k] < best[0]:
            best = (float(fine[k]), int(alphas[k[0]]), p0 - factor + int(k[1]), fine, k)
    c_best, a_best, p_best, fine, k = best
    da, dp = _quadratic_peak(fine, k)
    step = TWO_PI / w
    alpha = (a_best + 0.5 + da) * step - np.pi  # column a looks along its centre's azimuth
    psi = float(wrap_pi((p_best + dp) * step))
    return alpha, psi, c_best, (mean - c_best) / max(mean, 1e-12)


def _quadratic_peak(cost, k) -> tuple[float, float]:
    """Sub-cell offset of a minimum from a separable parabola fit through its neighbours."""
    out = []
    for axis in (0, 1):
        i = k[axis]
        if i == 0 or i == cost.shape[axis] - 1:
            out.append(0.0)
            continue
        idx = list(k)
        idx[axis] = i - 1
        y0 = cost[tuple(idx)]
        idx[axis] = i + 1
        y2 = cost[tuple(idx)]
        y1 = cost[k]
        denom = y0 - 2 * y1 + y2
        out.append(float(np.clip(0.5 * (y0 - y2) / denom, -0.5, 0.5)) if denom > 0 else 0.0)
    return out[0], out[1]


def _quadratic_peak_2d(cost, k) -> tuple[float, float]:
    """Sub-cell offset of a minimum from a full quadratic fit over its 3 x 3 neighbourhood.

    The fit ``c + g . d + d' H d / 2`` follows a valley that runs obliquely to the axes (in
    (alpha, psi) it runs near the diagonal: turning the view and moving sideways trade off),
    where separable parabolas are biased. Falls back to :func:`_quadratic_peak` at the
    border of ``cost``, where ``H`` is not positive definite, or where the vertex lies more
    than one cell away.
    """
    i, j = k
    if not (0 < i < cost.shape[0] - 1 and 0 < j < cost.shape[1] - 1):
        return _quadratic_peak(cost, k)
    z = cost[i - 1 : i + 2, j - 1 : j + 2].astype(float)
    gi = (z[2, 1] - z[0, 1]) / 2.0
    gj = (z[1, 2] - z[1, 0]) / 2.0
    # Least-squares curvatures over the 3 x 3 cells (the cross term from the corners).
    hii = (z[2].sum() - 2 * z[1].sum() + z[0].sum()) / 3.0
    hjj = (z[:, 2].sum() - 2 * z[:, 1].sum() + z[:, 0].sum()) / 3.0
    hij = (z[2, 2] - z[2, 0] - z[0, 2] + z[0, 0]) / 4.0
    det = hii * hjj - hij * hij
    if hii <= 0 or det <= 0:
        return _quadratic_peak(cost, k)
    di = -(hjj * gi - hij * gj) / det
    dj = -(hii * gj - hij * gi) / det
    if abs(di) > 1.0 or abs(dj) > 1.0:
        return _quadratic_peak(cost, k)
    return float(di), float(dj)


class WarpView(NamedTuple):
    """One capture's min-warping inputs (from :func:`warp_view`).

    Attributes
    ----------
    as_snapshot, as_current : ndarray of shape (S, R - 1, W)
        Its scale planes in the two roles (:func:`scale_planes`).
    strip_hi : ndarray of shape (R, W * oversample), optional
        Its oversampled strip, for re-sampling it at a sub-column rotation (None: no
        sub-column refinement of the rotation).
    oversample : int
    """

    as_snapshot: np.ndarray
    as_current: np.ndarray
    strip_hi: np.ndarray | None = None
    oversample: int = 1


def warp_view(strip_hi, settings=WarpingSettings(), oversample: int = 1) -> WarpView:
    """A :class:`WarpView` from a strip of :func:`panorama_strip` (with ``oversample``)."""
    strip = shifted_strip(strip_hi, 0.0, oversample) if oversample > 1 else strip_hi
    snap, cur = scale_planes(strip, settings)
    return WarpView(snap, cur, strip_hi if oversample > 1 else None, oversample)


def min_warp(home, current, settings=WarpingSettings()):
    """Min-warping of one pair: direction of movement, rotation, cost and contrast.

    The coarse-to-fine search (:func:`_search`) finds ``(alpha, psi)`` to a fraction of a
    column. With ``settings.refine`` and an oversampled current strip, the current strip is
    then re-sampled at the fractional part of ``psi`` (so that its columns line up with the
    snapshot's, which a rotation by a whole number of columns cannot do) and the fine
    search is repeated around the optimum, ending with a full 2-D quadratic fit.

    Parameters
    ----------
    home : WarpView or (as_snapshot, as_current) of the home, from :func:`scale_planes`
    current : the same for the current view
    settings : WarpingSettings

    Returns
    -------
    alpha_rad : float
        Direction of movement from home to the current place, home camera frame (clockwise).
    psi_rad : float
        Rotation of the current view relative to home (``heading_current - heading_home``).
    cost : float
        Mean NSAD of the best warp.
    contrast : float
        ``(mean cost - best) / mean cost`` over the coarse search (a confidence).
    """
    snap, cur = home[0], current[1]
    w, wc = snap.shape[-1], settings.coarse_width
    factor = w // wc
    n_s, top = settings.n_scales, settings.max_scale
    strip_hi = current[2] if len(current) > 2 else None
    refine = settings.refine and strip_hi is not None
    # With the refinement to come, the first fine search only has to find the right cell:
    # every other plane of the stack does (half the cost), where n_scales allows.
    thin = 2 if refine and n_s % 2 == 1 and n_s > 3 else 1
    try:
        from alvimg.homing.warp_kernel import min_warp_costs
    except ImportError as exc:  # numba: a dependency of alvimg (pyproject.toml)
        raise ImportError(f"min_warping needs numba: pip install 'numba>=0.61' ({exc})") from None

    model = {
        "coarse": _min_warp_model(wc, settings.n_nu, n_s, top),
        "fine": _min_warp_model(w, settings.n_nu_fine, (n_s - 1) // thin + 1, top),
    }
    distances = {
        "coarse": _distances(_pool_columns(snap, factor), _pool_columns(cur, factor)),
        "fine": _distances(snap[::thin], cur[::thin]),
    }

    def cost(level, alphas, psi_lo, n_psi):
        # The fine search interpolates between columns unless the refinement will.
        interpolate = level == "shifted" or (level == "fine" and not refine)
        alphas = np.ascontiguousarray(alphas, dtype=np.intp)
        return min_warp_costs(
            *distances[level], *model[level], alphas, int(psi_lo), int(n_psi), interpolate
        )

    alpha, psi, c_best, contrast = _search(cost, wc, w, settings.candidates)
    if not refine:
        return alpha, psi, c_best, contrast
    step = TWO_PI / w
    p_cols = psi / step
    base = int(np.rint(p_cols))
    delta = p_cols - base  # the rotation's fraction of a column, in [-0.5, 0.5]
    # Column k of the re-sampled current looks where column k - delta did.
    cur_shift = scale_planes(shifted_strip(strip_hi, -delta, current[3]), settings)[1]
    distances["shifted"] = _distances(snap, cur_shift)
    model["shifted"] = _min_warp_model(w, settings.n_nu_fine, n_s, top)
    r = settings.refine_radius
    a0 = int(np.rint((alpha + np.pi) / step - 0.5))
    alphas = (a0 + np.arange(-r, r + 1)) % w
    fine = cost("shifted", alphas, base - r, 2 * r + 1)
    k = np.unravel_index(int(fine.argmin()), fine.shape)
    da, dp = _quadratic_peak_2d(fine, k)
    alpha = float(wrap_pi((alphas[k[0]] + 0.5 + da) * step - np.pi))
    psi = float(wrap_pi((base - r + k[1] + dp + delta) * step))
    return alpha, psi, float(fine[k]), contrast


def horizon_profile(strip, settings=WarpingSettings()) -> np.ndarray:
    """The mean-free, unit-variance mean of the strip rows within ``horizon_deg`` (W,)."""
    r = strip.shape[0]
    tan_max = np.tan(np.deg2rad(settings.elevation_deg))
    tan_e = tan_max - (np.arange(r) + 0.5) / r * 2 * tan_max
    band = np.abs(tan_e) <= np.tan(np.deg2rad(settings.horizon_deg))
    prof = strip[band].mean(axis=0) if band.any() else strip[r // 2]
    return ((prof - prof.mean()) / max(float(prof.std()), 1e-6)).astype(np.float32)


def warp_1d(home_profile, current_profile, settings=WarpingSettings()):
    """Franz et al.'s 1-D warping of one pair; returns as :func:`min_warp`."""
    w, wc = len(home_profile), settings.coarse_width
    factor = w // wc
    levels = {}
    for level, width, n_nu, (a, b) in (
        (
            "coarse",
            wc,
            settings.n_nu,
            (home_profile.reshape(wc, factor).mean(1), current_profile.reshape(wc, factor).mean(1)),
        ),
        ("fine", w, settings.n_nu_fine, (home_profile, current_profile)),
    ):
        table = ((a[:, None] - b[None, :]) ** 2)[None].astype(np.float32)
        levels[level] = (_extended(table), _franz_index(width, n_nu, settings.nu_max_1d))

    def cost(level, alphas, psi_lo, n_psi):
        flat, index = levels[level]
        return _franz_cost(flat, index, alphas, psi_lo, n_psi)

    return _search(cost, wc, w, settings.candidates)


# --------------------------------------------------------------------------------------------
# The registered methods
# --------------------------------------------------------------------------------------------
def _holistic(
    pairs: PairSet, settings, one_pair, per_capture, turn_only, refuse, name
) -> HomingResult:
    """Run a holistic matcher over every pair; directions in the current camera frame.

    ``per_capture(img, projection, settings)`` gives a capture's ``(product, grey_std)``:
    what ``one_pair`` compares, and its strip's intensity spread. ``turn_only(home,
    current, psi_rad, settings)`` is the method's cost of the warp without movement (every
    landmark where it was, the view turned by psi); ``refuse(cost, contrast)``
    gives the reason a pair's evidence is not enough for a direction ("" where it is).
    Besides those, a pair gets no direction where either strip has no contrast (spread below
    ``settings.min_std``), and where the turn alone explains the current view (its cost at
    most ``settings.at_home_cost``): the robot is already at home (``psi_rad`` still holds
    the turn). ``extra["no_direction"]`` says why. ``name``: the method's, on its progress bar.
    """
    p = len(pairs)
    vec = np.zeros((p, 3))
    psi = np.full(p, np.nan)
    contrast = np.zeros(p)
    cost = np.full(p, np.nan)
    why = np.full(p, "", dtype=object)
    store = pairs.panoramas
    if store is None:  # no images: a holistic method cannot answer
        why[:] = "no panoramas to compare"
        return HomingResult.from_current_frame(
            vec,
            pairs.delta_rad,
            np.zeros(p),
            contrast,
            np.zeros(p, bool),
            extra={"no_direction": why.astype(str)},
        )
    key = (one_pair.__name__, settings)

    def derived(i):
        return store.derived(key, i, lambda img: per_capture(img, store.projection, settings))

    for k in progress(range(p), total=p, desc=name):
        (home, home_std), (current, current_std) = derived(pairs.home[k]), derived(pairs.current[k])
        if min(home_std, current_std) < settings.min_std:
            which = "home" if home_std < settings.min_std else "current"
            why[k] = f"no contrast in the {which} panorama's horizon band: blank, dark or uniform"
            continue
        alpha, psi[k], cost[k], contrast[k] = one_pair(home, current, settings)
        homing = alpha + np.pi - psi[k]  # current camera frame, clockwise from forward
        vec[k] = np.sin(homing), np.cos(homing), 0.0
        still = turn_only(home, current, psi[k], settings)
        if still <= settings.at_home_cost:
            why[k] = (
                f"already at home: the current view is the home view turned by "
                f"{np.rad2deg(psi[k]):.1f} deg (cost without movement {still:.2g})"
            )
        else:
            why[k] = refuse(cost[k], contrast[k])
    answered = why == ""
    return HomingResult.from_current_frame(
        vec,
        pairs.delta_rad,
        np.full(p, float(settings.width)),
        np.clip(contrast, 0.0, 1.0),
        answered,
        extra={"psi_rad": psi, "cost": cost, "no_direction": why.astype(str)},
    )


def _still_planes(home: WarpView, current: WarpView, psi_rad: float, settings) -> float:
    """Min-warping's cost without movement: mean NSAD of snapshot column x and current
    column x - psi in the middle scale plane (magnification 1: the stack is symmetric).

    The lower of two readings of psi: the nearest whole column, and (with an oversampled
    current strip) psi itself, the current strip re-sampled at its fraction of a column as
    :func:`min_warp` does. The first is exact for views turned by whole columns (identical
    views: 0), where a fraction misread by the fit would cost 0.01; the second for turns
    between columns.
    """
    p_cols = psi_rad / TWO_PI * home.as_snapshot.shape[-1]
    base = int(np.rint(p_cols))
    s = (home.as_snapshot.shape[0] - 1) // 2
    a = home.as_snapshot[s].astype(np.float64)
    currents = [current.as_current[s]]
    if current.strip_hi is not None:
        shifted = shifted_strip(current.strip_hi, base - p_cols, current.oversample)
        currents.append(scale_planes(shifted, settings)[1][s])
    costs = []
    for cur in currents:
        b = np.roll(cur, base, axis=1).astype(np.float64)
        norm = np.maximum(np.abs(a).sum(axis=0) + np.abs(b).sum(axis=0), 1e-6)
        costs.append(float(np.mean(np.abs(a - b).sum(axis=0) / norm)))
    return min(costs)


def _still_profile(home, current, psi_rad: float, settings) -> float:
    """1-D warping's cost without movement: mean squared difference of home column j and
    current column j - psi (whole columns)."""
    psi_cols = int(np.rint(psi_rad / TWO_PI * len(home)))
    return float(np.mean((home - np.roll(current, psi_cols)) ** 2))


def _planes_of(img, projection, settings):
    strip = panorama_strip(img, projection, settings, oversample=settings.oversample)
    return warp_view(strip, settings, settings.oversample), float(strip.std())


def _profile_of(img, projection, settings):
    strip = panorama_strip(img, projection, settings)
    return horizon_profile(strip, settings), float(strip.std())


def homing_min_warping(pairs: PairSet, settings: WarpingSettings = WarpingSettings()):
    """Min-warping (Moeller et al. 2010) with its own compass, for every pair.

    Parameters
    ----------
    pairs : PairSet
        Needs ``pairs.panoramas`` (no direction without it); ignores features and alignment.
    settings : WarpingSettings

    Returns
    -------
    HomingResult
        Unit floor vectors in the current camera frame (``vectors_current``);
        ``extra["psi_rad"]`` its compass estimate of ``heading_current - heading_home``;
        ``confidence`` the search's cost contrast; no direction where that contrast is below
        ``settings.min_contrast``, where a view has no contrast and where the views are one
        view turned (already at home); ``extra["no_direction"]`` the reason ("" where
        answered).
    """

    def refuse(cost, contrast):
        if contrast >= settings.min_contrast:
            return ""
        return f"no warp stands out: cost contrast {contrast:.3f} below {settings.min_contrast}"

    return _holistic(pairs, settings, min_warp, _planes_of, _still_planes, refuse, "min_warping")


def homing_warping_1d(pairs: PairSet, settings: WarpingSettings = WarpingSettings()):
    """Franz et al.'s (1998) 1-D warping of the horizon, with its own compass.

    As :func:`homing_min_warping`, over one horizon profile per capture and one distance
    ratio per image (the equal-distance assumption). A pair gets no direction when even the
    best warp leaves a mean squared difference above ``settings.max_cost_1d`` (unit-variance
    profiles: 2 is no correlation), and, as min-warping, where a view has no contrast or the
    views are one view turned. Two unrelated rooms' horizons often warp onto each other
    below that, so unlike min-warping this method rarely notices a pair without overlap.
    """

    def refuse(cost, contrast):
        if cost <= settings.max_cost_1d:
            return ""
        return f"no warp fits: best mean squared difference {cost:.2f} above {settings.max_cost_1d}"

    return _holistic(pairs, settings, warp_1d, _profile_of, _still_profile, refuse, "warping_1d")
