"""Alignment of a COLMAP model to the dataset frame: gravity, floor plane, 2-D similarity,
and the checks that tell a good reconstruction from a partial or collapsed one."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from alvimg.conventions import angular_error, compass_from_xy
from alvimg.errors import AlvimgError
from alvimg.poses.frames import headings_from_rotations
from alvimg.poses.settings import PoseSettings
from alvimg.truth import distances_to_others, median_spacing
from alvimg.utils import (
    logger,
)


def rotation_between(a, b) -> np.ndarray:
    """The smallest rotation ``(3, 3)`` taking direction ``a`` onto direction ``b``."""
    a = np.asarray(a, dtype=float) / np.linalg.norm(a)
    b = np.asarray(b, dtype=float) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # Opposite: a half turn about any axis perpendicular to a.
        perp = np.eye(3)[np.argmin(np.abs(a))]
        k = np.cross(a, perp)
        k /= np.linalg.norm(k)
        return 2.0 * np.outer(k, k) - np.eye(3)
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


def gravity_up(world_from_cam, centres, max_plane_angle_deg: float = 5.0):
    """The world's up direction from upright panoramas, refined by the floor plane.

    Each camera's up axis (alvimg camera +z) is a vote for gravity; their mean is the estimate.
    When the camera centres span a plane (a grid on a floor, not a line) whose normal agrees
    with that estimate within ``max_plane_angle_deg``, the plane's normal is used instead: a
    camera mounted slightly tilted biases every up vector alike, but not the floor.

    Parameters
    ----------
    world_from_cam : ndarray of shape (N, 3, 3)
    centres : ndarray of shape (N, 3)

    Returns
    -------
    up : ndarray of shape (3,)
        Unit vector, world frame.
    info : dict
        ``source`` ("floor_plane" or "up_vectors"), ``angle_deg`` between the two estimates
        (NaN without a plane), and ``up_spread_deg`` (RMS angle of the up vectors to their mean).
    """
    ups = np.asarray(world_from_cam, dtype=float)[:, :, 2]
    up = ups.sum(axis=0)
    up /= np.linalg.norm(up)
    spread = float(np.sqrt(np.mean(np.arccos(np.clip(ups @ up, -1, 1)) ** 2)))
    info = {"source": "up_vectors", "angle_deg": math.nan, "up_spread_deg": math.degrees(spread)}
    centres = np.asarray(centres, dtype=float)
    if len(centres) >= 3:
        _, sing, vt = np.linalg.svd(centres - centres.mean(axis=0))
        if sing[1] > 0.1 * sing[0] > 0:  # centres span a plane, not a line or a point
            normal = vt[2] * np.sign(vt[2] @ up)
            angle = math.degrees(math.acos(min(1.0, float(normal @ up))))
            info["angle_deg"] = angle
            if angle <= max_plane_angle_deg:
                info["source"] = "floor_plane"
                up = normal
    return up, info


def umeyama_2d(src, dst):
    """Least-squares 2-D similarity ``dst ~ scale * R @ src + t`` with a proper rotation.

    Umeyama (1991) with the reflection guard: the rotation always has determinant +1, since the
    frames on both sides are right-handed once gravity is aligned.

    Parameters
    ----------
    src, dst : ndarray of shape (N, 2)
        Corresponding points, N >= 2, ``src`` not all equal.

    Returns
    -------
    scale : float
    rotation : ndarray of shape (2, 2)
    translation : ndarray of shape (2,)
    """
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2 or len(src) < 2:
        raise AlvimgError(f"umeyama_2d needs two (N>=2, 2) arrays, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    s_c, d_c = src - mu_s, dst - mu_d
    var_s = float(np.mean(np.sum(s_c**2, axis=1)))
    if var_s <= 1e-24:
        raise AlvimgError("umeyama_2d: the source points all coincide")
    cov = d_c.T @ s_c / len(src)
    u, sing, vt = np.linalg.svd(cov)
    e = np.diag([1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0])
    rotation = u @ e @ vt
    scale = float(np.trace(np.diag(sing) @ e) / var_s)
    return scale, rotation, mu_d - scale * rotation @ mu_s


@dataclass(frozen=True)
class Alignment:
    """A similarity ``x_dataset = scale * rotation @ x_colmap + translation`` and how it was found."""

    scale: float  # dataset units per COLMAP unit
    rotation: np.ndarray  # (3, 3), COLMAP world to dataset frame
    translation: np.ndarray  # (3,), dataset frame
    info: dict  # gravity source, frame anchor, fit residuals

    def apply(self, world_from_cam, centres):
        """Rotations ``(N, 3, 3)`` and centres ``(N, 3)`` from COLMAP's world to the dataset's."""
        return (
            self.rotation @ np.asarray(world_from_cam, dtype=float),
            self.scale * np.asarray(centres, dtype=float) @ self.rotation.T + self.translation,
        )


def align_to_dataset(
    world_from_cam,
    centres,
    known_xy=None,
    known_z=None,
    anchor: int = 0,
    home: int | None = None,
    home_heading_rad: float = math.nan,
    spacing_m: float | None = None,
    min_known_positions: int = 3,
) -> Alignment:
    """The similarity from COLMAP's world frame to the dataset's frame.

    Parameters
    ----------
    world_from_cam : ndarray of shape (N, 3, 3)
        Registered cameras' rotations (alvimg camera frame to COLMAP world), see
        :func:`poses_from_colmap`.
    centres : ndarray of shape (N, 3)
        Their centres, COLMAP world frame.
    known_xy : ndarray of shape (N, 2), optional
        Given floor positions in metres; NaN where unknown.
    known_z : ndarray of shape (N,), optional
        Given camera heights in metres; NaN where unknown.
    anchor : int
        Without enough known positions: the capture put at the origin.
    home : int, optional
        Without enough known positions: the capture whose heading is the reference
        (default ``anchor``); it gets ``home_heading_rad`` (0 when NaN).
    spacing_m : float, optional
        Without enough known positions: metres of the median neighbour distance; without it the
        unit is that distance (directions need no scale).
    min_known_positions : int
        Captures with a known position needed for the 2-D similarity.

    Returns
    -------
    Alignment
    """
    world_from_cam = np.asarray(world_from_cam, dtype=float)
    centres = np.asarray(centres, dtype=float)
    n = len(centres)
    up, gravity = gravity_up(world_from_cam, centres)
    r_up = rotation_between(up, [0.0, 0.0, 1.0])
    c_up = centres @ r_up.T
    known_xy = np.full((n, 2), np.nan) if known_xy is None else np.asarray(known_xy, float)
    known_z = np.full(n, np.nan) if known_z is None else np.asarray(known_z, float)
    known = np.isfinite(known_xy).all(axis=1)
    info: dict = {"gravity": gravity, "n_known_positions": int(known.sum())}
    src = c_up[known, :2]
    if known.sum() >= min_known_positions and np.ptp(src, axis=0).max() > 0:
        scale, rot2, t2 = umeyama_2d(src, known_xy[known])
        residual = scale * src @ rot2.T + t2 - known_xy[known]
        info.update(
            frame="similarity_to_given_positions",
            scale_known=True,
            fit_rmse=float(np.sqrt(np.mean(np.sum(residual**2, axis=1)))),
        )
    else:
        if known.sum():
            logger.warning(
                "only %d given positions (need %d for the 2-D similarity): the frame is anchored "
                "at the first registered capture instead",
                known.sum(),
                min_known_positions,
            )
        home = anchor if home is None else home
        # Rotate about z so that the home capture gets its reference heading.
        heading_now = headings_from_rotations(r_up @ world_from_cam[home])
        target = 0.0 if not np.isfinite(home_heading_rad) else float(home_heading_rad)
        alpha = float(heading_now - target)  # a counter-clockwise turn lowers compass headings
        rot2 = np.array([[math.cos(alpha), -math.sin(alpha)], [math.sin(alpha), math.cos(alpha)]])
        nn = median_spacing(c_up[:, :2]) if n >= 2 else 0.0
        if nn <= 0:
            raise AlvimgError("the registered cameras all coincide: no scale can be fixed")
        scale = (spacing_m or 1.0) / nn
        t2 = -scale * rot2 @ c_up[anchor, :2]
        info.update(
            frame="first_capture_at_origin",
            anchor=int(anchor),
            home=int(home),
            home_heading_deg=math.degrees(target),
            scale_known=spacing_m is not None,
            unit="metres" if spacing_m is not None else "median neighbour distance",
        )
    rotation = np.eye(3)
    rotation[:2, :2] = rot2
    rotation = rotation @ r_up
    has_z = np.isfinite(known_z)
    z_scaled = scale * c_up[:, 2]
    # Heights: matched to the given ones on average, else relative to the mean camera height.
    tz = (
        float(np.mean(known_z[has_z] - z_scaled[has_z]))
        if has_z.any()
        else -float(np.mean(z_scaled))
    )
    info["z_reference"] = "given heights" if has_z.any() else "mean camera height = 0"
    return Alignment(scale, rotation, np.array([t2[0], t2[1], tz]), info)


def compare_to_truth(xy_est, heading_est_rad, xy_true, heading_true_rad=None) -> dict:
    """Accuracy of estimated poses after a 2-D similarity fitted to the truth.

    Parameters
    ----------
    xy_est, xy_true : ndarray of shape (N, 2)
        Estimated and true floor positions (NaN rows are left out).
    heading_est_rad, heading_true_rad : ndarray of shape (N,)
        Compass headings; the true ones are optional.

    Returns
    -------
    dict
        ``n``, ``rmse`` (units of ``xy_true``), ``extent`` (largest side of the true bounding
        box), ``rmse_pct_extent``, ``heading_err_deg_{median,max}``, and the errors of the
        compass bearing from every capture to every other (the direction a homing run must
        take), ``bearing_err_deg_{median,max}``.
    """
    xy_est = np.asarray(xy_est, float)
    xy_true = np.asarray(xy_true, float)
    ok = np.isfinite(xy_est).all(1) & np.isfinite(xy_true).all(1)
    scale, rot2, t2 = umeyama_2d(xy_est[ok], xy_true[ok])
    xy_fit = scale * xy_est[ok] @ rot2.T + t2
    err = np.linalg.norm(xy_fit - xy_true[ok], axis=1)
    extent = float(np.ptp(xy_true[ok], axis=0).max())
    out = {
        "n": int(ok.sum()),
        "rmse": float(np.sqrt(np.mean(err**2))),
        "max_error": float(err.max()),
        "extent": extent,
    }
    out["rmse_pct_extent"] = 100.0 * out["rmse"] / extent if extent > 0 else math.nan
    if heading_true_rad is not None:
        alpha = math.atan2(rot2[1, 0], rot2[0, 0])
        h_err = np.degrees(
            angular_error(
                np.asarray(heading_est_rad, float)[ok] - alpha,
                np.asarray(heading_true_rad, float)[ok],
            )
        )
        out["heading_err_deg_median"] = float(np.median(h_err))
        out["heading_err_deg_max"] = float(h_err.max())
    i, j = np.nonzero(~np.eye(len(xy_fit), dtype=bool))
    b_est = compass_from_xy(*(xy_fit[j] - xy_fit[i]).T)
    b_true = compass_from_xy(*(xy_true[ok][j] - xy_true[ok][i]).T)
    b_err = np.degrees(angular_error(b_est, b_true))
    out["bearing_err_deg_median"] = float(np.median(b_err))
    out["bearing_err_deg_max"] = float(b_err.max())
    return out


def _closeness_reference(xy, registered, given_xy, settings: PoseSettings, passes=None):
    """The registered captures, the distance each is compared with when checking for
    coinciding captures, and the spacing and unit that the messages name.

    With given positions: each capture's given nearest-neighbour distance (metres; their
    median for a capture without one); without, the recovered spacing (metres with
    ``spacing_m``, else units of the capture spacing). With ``passes`` (a label per capture:
    the datasets of a joint reconstruction) a nearest neighbour is sought within a capture's
    own pass: a second pass down one route may revisit the first one's spots.
    """
    registered = np.asarray(registered, bool)
    rows = np.flatnonzero(registered)
    known = np.isfinite(given_xy[rows]).all(axis=1)
    other_pass = None
    if passes is not None:
        label = np.asarray(passes)[rows]
        other_pass = label[:, None] != label[None, :]

    def own_pass(d, keep):
        return d if other_pass is None else np.where(other_pass[np.ix_(keep, keep)], np.inf, d)

    if known.sum() >= max(settings.min_known_positions, 2):  # the frame is the given positions
        nearest = own_pass(distances_to_others(given_xy[rows[known]]), known).min(axis=1)
        nearest = np.where(np.isfinite(nearest), nearest, np.nan)
        spacing = float(np.nanmedian(nearest))
        reference = np.full(len(rows), spacing)
        reference[known] = np.where(np.isfinite(nearest), nearest, spacing)
        return rows, reference, spacing, "m"
    if len(rows) < 3:
        return np.zeros(0, int), np.zeros(0), 0.0, "m"
    d = distances_to_others(xy[rows])
    # The median nearest distance, unless most captures crowd onto a few spots: then at least
    # half the span over the number of gaps (the spacing of a line; less for a grid).
    span = float(np.max(np.where(np.isfinite(d), d, 0.0)))
    nearest = own_pass(d, np.arange(len(rows))).min(axis=1)
    nearest = nearest[np.isfinite(nearest)]
    median = float(np.median(nearest)) if len(nearest) else 0.0
    gaps = len(rows) - 1 if passes is None else max(len(rows) - len(set(label)), 1)
    spacing = max(median, 0.5 * span / gaps)
    return rows, np.full(len(rows), spacing), spacing, "m" if settings.spacing_m else "units"


def coinciding_pairs(
    xy, registered, given_xy, settings: PoseSettings, passes=None
) -> list[tuple[int, int]]:
    """Capture index pairs ``(i, j)``, ``i < j``, that coincide in the recovered positions: one
    lies closer to the other than ``collapse_fraction`` of its reference distance (see
    :func:`assess_reconstruction`)."""
    xy, given_xy = np.asarray(xy, float), np.asarray(given_xy, float)
    rows, reference, _, _ = _closeness_reference(xy, registered, given_xy, settings, passes)
    if len(rows) < 3:
        return []
    close = distances_to_others(xy[rows]) < settings.collapse_fraction * reference[:, None]
    a, b = np.nonzero(close | close.T)
    return sorted({(int(rows[p]), int(rows[q])) for p, q in zip(a, b, strict=True) if p < q})


def _spots(pairs: list[tuple[int, int]]) -> list[list[int]]:
    """Groups of captures joined by ``pairs`` (each group sorted, groups by first member)."""
    parent: dict[int, int] = {}

    def root(k: int) -> int:
        while parent.setdefault(k, k) != k:
            k = parent[k]
        return k

    for i, j in pairs:
        parent[root(j)] = root(i)
    groups: dict[int, list[int]] = {}
    for k in sorted(parent):
        groups.setdefault(root(k), []).append(k)
    return sorted(groups.values())


def assess_reconstruction(
    ids: list[str],
    xy,
    registered,
    given_xy,
    settings: PoseSettings,
    parallax_deg=None,
    given_sd_m=None,
    passes=None,
) -> dict:
    """Checks that tell a good reconstruction from a partial or collapsed one.

    Parameters
    ----------
    ids : list of str
        Capture ids, for the messages.
    xy : ndarray of shape (N, 2)
        Recovered positions in the dataset frame (NaN where not registered).
    registered : ndarray of bool, shape (N,)
    given_xy : ndarray of shape (N, 2)
        Positions from captures.csv, metres (NaN where unknown).
    settings : PoseSettings
        The thresholds ``min_registered_fraction``, ``max_fit_rmse_fraction`` (fit RMSE over
        the median given nearest-neighbour spacing), ``collapse_fraction`` (a capture whose
        recovered nearest neighbour is closer than this fraction of its given one, or of the
        median recovered spacing without given positions, coincides with it),
        ``same_spot_parallax_deg`` and ``max_same_spot_fraction``.
    parallax_deg : dict, optional
        ``{(i, j): (median_deg, n_matches)}`` of coinciding pairs
        (:func:`alvimg.poses.parallax.pair_parallax_deg`). A coinciding pair whose images show
        less parallax than ``same_spot_parallax_deg`` is one spot (a camera standing still):
        accepted. Coinciding pairs whose images show parallax, or whose parallax is unknown,
        are a collapsed reconstruction, and so is a share of the registered captures above
        ``max_same_spot_fraction`` crowding onto shared spots.
    given_sd_m : ndarray of shape (N,), optional
        The accuracy of the given positions (sd per axis, metres; NaN where unknown), e.g.
        GPS. Where known, the fit RMSE is compared with it (at most ``max_fit_rmse_sd`` times
        the RMS of ``sqrt(2) * sd``, the RMSE that noise alone leaves) instead of with the
        capture spacing.
    passes : array of shape (N,), optional
        Which pass (dataset of a joint reconstruction) each capture belongs to. The spacing
        is then measured within each pass, and captures of two passes that coincide are a
        revisit, not a collapse: at one spot when their images show no parallax (reported),
        else near each other. The share limit counts, per pass, the captures on a spot shared
        within that pass.

    Returns
    -------
    dict
        ``ok``, ``problems`` (one sentence each), ``registered_fraction``,
        ``fit_rmse_over_spacing`` (None without given positions), ``collapsed`` (ids),
        ``same_spot`` (groups of ids at one spot) and ``parallax_deg`` (``"id_a id_b"`` ->
        median parallax of each coinciding pair, null where unknown).
    """
    xy, given_xy = np.asarray(xy, float), np.asarray(given_xy, float)
    registered = np.asarray(registered, bool)
    parallax_deg = parallax_deg or {}
    n, n_reg = len(registered), int(registered.sum())
    problems = []
    fraction = n_reg / n if n else 0.0
    if fraction < settings.min_registered_fraction:
        problems.append(
            f"only {n_reg} of {n} captures registered ({fraction:.0%}, below "
            f"{settings.min_registered_fraction:.0%})"
        )
    _, _, spacing, unit = _closeness_reference(xy, registered, given_xy, settings, passes)
    known = registered & np.isfinite(given_xy).all(axis=1)
    fit = fit_sd = None
    sd = None if given_sd_m is None else np.asarray(given_sd_m, float)[known]
    if known.sum() >= max(settings.min_known_positions, 2):  # the frame is the given positions
        rmse = float(np.sqrt(np.mean(np.sum((xy[known] - given_xy[known]) ** 2, axis=1))))
        if sd is not None and np.isfinite(sd).any():
            expected = math.sqrt(2.0 * float(np.nanmean(sd**2)))  # 2-D RMSE of the noise alone
            fit_sd = rmse / expected if expected > 0 else math.inf
            if fit_sd > settings.max_fit_rmse_sd:
                problems.append(
                    f"the fit to the given positions has RMSE {rmse:.3g} m, {fit_sd:.1f} times "
                    f"the {expected:.3g} m that their stated accuracy (position_sd) explains "
                    f"(limit {settings.max_fit_rmse_sd:g})"
                )
        elif spacing > 0:
            fit = rmse / spacing
            if fit > settings.max_fit_rmse_fraction:
                problems.append(
                    f"the fit to the given positions has RMSE {rmse:.3g} m, {fit:.0%} of the "
                    f"{spacing:.3g} m capture spacing (limit "
                    f"{settings.max_fit_rmse_fraction:.0%})"
                )
    pairs = coinciding_pairs(xy, registered, given_xy, settings, passes)
    measured = {p: parallax_deg.get(p, (math.nan, 0))[0] for p in pairs}
    still = [p for p in pairs if measured[p] < settings.same_spot_parallax_deg]
    label = np.zeros(n, int) if passes is None else np.asarray(passes)
    moved = [p for p in pairs if p not in still and label[p[0]] == label[p[1]]]
    close = sorted({k for p in moved for k in p})
    if moved:
        within = max(float(np.linalg.norm(xy[i] - xy[j])) for i, j in moved)
        names = ", ".join(ids[i] for i in close[:8]) + (" ..." if len(close) > 8 else "")
        shown = [measured[p] for p in moved if np.isfinite(measured[p])]
        seen = (
            f"; their images show a median parallax of {min(shown):.2g} deg or more"
            if shown
            else ""
        )
        problems.append(
            f"{len(close)} captures lie within {within:.3g} {unit} of another where the "
            f"capture spacing is {spacing:.3g} {unit} (a collapsed reconstruction{seen}): {names}"
        )
    spots = _spots(still)
    for name in dict.fromkeys(label[registered]):
        here = registered & (label == name)
        within = _spots([p for p in still if label[p[0]] == label[p[1]] == name])
        n_spot, n_here = sum(len(g) for g in within), int(here.sum())
        if n_spot > settings.max_same_spot_fraction * n_here:
            of = "" if passes is None else f" of {name}"
            problems.append(
                f"{n_spot} of {n_here} registered captures{of} share a spot with another "
                f"(limit {settings.max_same_spot_fraction:.0%}: a collapsed reconstruction?)"
            )
    return {
        "ok": not problems,
        "problems": problems,
        "registered_fraction": fraction,
        "fit_rmse_over_spacing": fit,
        "fit_rmse_over_position_sd": fit_sd,
        "collapsed": [ids[i] for i in close],
        "same_spot": [[ids[k] for k in g] for g in spots],
        "parallax_deg": {
            f"{ids[i]} {ids[j]}": (None if not np.isfinite(v) else v)
            for (i, j), v in measured.items()
        },
    }
