"""Stage 5, scoring: pure array functions over the scored pairs (no files, no datasets).

The grid-database protocol of Vardy and Moller (2005): for each home, the angular error of
the homing direction at every other capture; the average angular error (AAE) is averaged
over the current positions of one home, then over homes. The return ratio (RR) lets an agent
walk from each capture along the homing direction of its nearest capture, in fixed steps,
and counts it home when it comes within a radius before a path-length limit; the catchment
area (CA) is the connected region around home from which every agent arrives. A method may
abstain on a pair (no direction): :func:`abstention_metrics` scores that honestly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from alvimg.conventions import angular_error, xy_from_compass
from alvimg.truth import median_spacing
from alvimg.utils import logger
from alvimg.validate import NON_NEGATIVE_METRES, POSITIVE, check_numbers, number_rules


@number_rules(rr_step_m=NON_NEGATIVE_METRES, rr_radius_m=NON_NEGATIVE_METRES, rr_limit=POSITIVE)
@dataclass(frozen=True)
class ScoreSettings:
    """Return-ratio agent settings (Vardy and Moller 2005); 0 means derived from the grid."""

    rr_step_m: float = 0.0  # agent step length; 0 = half the median capture spacing
    rr_radius_m: float = 0.0  # success radius around home; 0 = half the median spacing
    rr_limit: float = 3.0  # give up after walking this multiple of the start-home distance

    def __post_init__(self) -> None:
        check_numbers(self, self.number_rules)


@dataclass(frozen=True)
class MethodScores:
    """One homing method's answers over the scored pairs, and its metrics."""

    est_rad: np.ndarray  # (P,) world compass bearing of the homing direction (rad)
    err_rad: np.ndarray  # (P,) angular error against the true bearing (rad); NaN unanswered
    length: np.ndarray  # (P,) floor length of the homing vector
    n_used: np.ndarray  # (P,) landmarks (or image columns) the answer rests on
    answered: np.ndarray  # (P,) bool: the method gave a direction
    confidence: np.ndarray  # (P,) in [0, 1], comparable within one method
    truth_rad: np.ndarray  # (P,) true compass bearing towards home (rad)
    distance_m: np.ndarray  # (P,) distance between the pair's captures (m)
    metrics: dict  # its metrics.json entry: abstention_metrics, rr / ca, its own compass


RR_MAX_STEPS = 10_000  # return-ratio agents stop (failed) after this many steps


def return_ratio(
    xy, home_ids, direction_table, settings: ScoreSettings = ScoreSettings()
) -> tuple[np.ndarray, dict]:
    """Return ratio per home by walking agents on the capture grid (all agents at once).

    The same walk as :func:`walk_agents`, started from every capture that has a bearing.

    Parameters
    ----------
    xy : ndarray of shape (N, 2)
        Capture positions (metres).
    home_ids : ndarray of int, shape (K,)
        Homes to evaluate.
    direction_table : ndarray of shape (K, N)
        Homing compass bearing (rad) at capture n towards home k; NaN where none (the home
        itself, failed captures). An agent uses the bearing of its nearest capture that has one.
    settings : step, radius and limit.

    Returns
    -------
    rr : ndarray of shape (K,)
        Fraction of starts (every other capture with a bearing) that reached home; NaN for
        every home when no step can be derived (all known positions at one place).
    used : dict with the step, radius and limit in metres.

    Captures with an unknown (NaN) position are neither starts nor lookup positions.
    """
    xy = np.asarray(xy, dtype=float)
    table = np.asarray(direction_table, dtype=float)
    starts = np.isfinite(table) & np.isfinite(xy).all(axis=1)[None]
    rr, _, used = walk_agents(xy, home_ids, table, starts, settings)
    return rr, used


def summarise_errors(errors_rad, home_index) -> dict:
    """AAE (mean per home, then over homes), median and fractions under 45 / 90 degrees.

    Parameters
    ----------
    errors_rad : ndarray of shape (P,)
        Angular error of each pair (rad, in [0, pi]).
    home_index : ndarray of shape (P,)
        The home of each pair (any hashable capture key; the AAE averages per home first).

    Returns
    -------
    dict
        ``aae_deg``, ``median_deg`` (degrees), ``frac_under_45``, ``frac_under_90``, ``n_pairs``
        and ``aae_per_home_deg`` (home -> degrees); NaN figures when there are no pairs.
    """
    err = np.rad2deg(np.asarray(errors_rad, dtype=float))
    homes, inv = np.unique(home_index, return_inverse=True)
    per_home = np.bincount(inv, weights=err) / np.bincount(inv)
    return {
        "aae_deg": float(per_home.mean()) if len(per_home) else float("nan"),
        "median_deg": float(np.median(err)) if len(err) else float("nan"),
        "frac_under_45": float(np.mean(err < 45.0)) if len(err) else float("nan"),
        "frac_under_90": float(np.mean(err < 90.0)) if len(err) else float("nan"),
        "n_pairs": int(len(err)),
        "aae_per_home_deg": dict(zip(homes.tolist(), per_home.tolist(), strict=True)),
    }


DISTANCE_BANDS_M = ((0.0, 0.75), (0.75, 1.25), (1.25, 2.0), (2.0, np.inf))  # AAE by distance


def band_label(lo: float, hi: float) -> str:
    """``"0-0.75"`` ... ``">=2"``: the key of a distance band in metrics.json."""
    return f">={lo:g}" if not np.isfinite(hi) else f"{lo:g}-{hi:g}"


def abstention_metrics(errors_rad, answered, home_index, distance_m) -> dict:
    """Scores of a method that may give no direction (the abstention contract).

    Parameters
    ----------
    errors_rad : ndarray of shape (P,)
        Angular error of each pair (rad, [0, pi]); ignored where not answered.
    answered : ndarray of bool, shape (P,)
        Pairs with a direction.
    home_index : ndarray of shape (P,)
        The home of each pair (per-home means first, as the AAE does).
    distance_m : ndarray of shape (P,)
        Distance between the pair's captures (metres), for the distance bands.

    Returns
    -------
    dict
        :func:`summarise_errors` over the answered pairs (``aae_deg``, ``median_deg``,
        ``aae_per_home_deg``), and ``coverage`` (fraction answered), ``n_pairs`` (all),
        ``n_answered``, ``n_no_direction``, ``aae90_deg`` (abstentions counted as 90 deg),
        ``frac_under_45`` / ``frac_under_90`` over all pairs (an abstention is neither), and
        ``aae_by_distance_deg`` / ``median_by_distance_deg`` / ``coverage_by_distance``
        (band label -> value; bands of :data:`DISTANCE_BANDS_M`), and ``aae_below_2m_deg`` /
        ``median_below_2m_deg`` over the answered pairs less than 2 m apart.
    """
    err = np.asarray(errors_rad, dtype=float)
    ok = np.asarray(answered, dtype=bool)
    home_index = np.asarray(home_index)
    dist = np.asarray(distance_m, dtype=float)
    out = summarise_errors(err[ok], home_index[ok])
    deg = np.rad2deg(np.where(ok, err, np.inf))
    n = len(err)
    out.update(
        {
            "n_pairs": int(n),
            "n_answered": int(ok.sum()),
            "n_no_direction": int(n - ok.sum()),
            "coverage": float(ok.mean()) if n else float("nan"),
            "aae90_deg": summarise_errors(np.where(ok, err, np.pi / 2), home_index)["aae_deg"],
            "frac_under_45": float(np.mean(deg < 45.0)) if n else float("nan"),
            "frac_under_90": float(np.mean(deg < 90.0)) if n else float("nan"),
        }
    )
    by_aae, by_median, by_cov = {}, {}, {}
    for lo, hi in DISTANCE_BANDS_M:
        band = (dist >= lo) & (dist < hi)
        sel = band & ok
        key = band_label(lo, hi)
        s = summarise_errors(err[sel], home_index[sel])
        by_aae[key], by_median[key] = s["aae_deg"], s["median_deg"]
        by_cov[key] = float(ok[band].mean()) if band.any() else float("nan")
    near = ok & (dist < 2.0)  # the split the min-warping literature reports
    s = summarise_errors(err[near], home_index[near])
    out["aae_below_2m_deg"], out["median_below_2m_deg"] = s["aae_deg"], s["median_deg"]
    out["aae_by_distance_deg"] = by_aae
    out["median_by_distance_deg"] = by_median
    out["coverage_by_distance"] = by_cov
    return out


def walk_agents(
    xy,
    home_ids,
    direction_table,
    starts,
    settings: ScoreSettings = ScoreSettings(),
    spacing_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Return ratio and catchment area per home, where a capture may give no direction.

    An agent starts at every start capture and moves in fixed steps along the homing
    direction of its nearest start capture; where that capture has no direction (NaN) the
    agent stops there, a failure (the abstention contract). :func:`walk_pairs` on the
    table's starts.

    Parameters
    ----------
    xy : ndarray of shape (N, 2)
        Capture positions (metres).
    home_ids : ndarray of int, shape (K,)
    direction_table : ndarray of shape (K, N)
        Homing compass bearing (rad) at capture n towards home k; NaN where none.
    starts : ndarray of bool, shape (K, N)
        The scored captures of each home (the home itself excluded).
    settings : step, radius and limit (0 = half the median spacing).
    spacing_m : float, optional
        The grid spacing (default: the median nearest-neighbour distance of ``xy``; give it
        when captures share spots, as cross-condition homes and current views do).

    Returns
    -------
    rr : ndarray of shape (K,)
        Fraction of starts that reached home (the return ratio).
    ca : ndarray of shape (K,)
        Catchment area: the fraction of starts in the region around home from which every
        start arrives (successful starts connected to home through grid neighbours, i.e.
        captures within 1.5 x the spacing), as in the field's use of the term.
    used : dict with the step, radius and limit in metres.
    """
    table = np.asarray(direction_table, dtype=float)
    kk, nn = np.nonzero(np.asarray(starts, dtype=bool))
    return walk_pairs(xy, home_ids, kk, nn, table[kk, nn], settings, spacing_m)


_FLOOD_CELLS = 4_000_000  # adjacency entries the catchment flood holds at once


def walk_pairs(
    xy,
    home_ids,
    pair_home,
    pair_current,
    bearing_rad,
    settings: ScoreSettings = ScoreSettings(),
    spacing_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """:func:`walk_agents` over scored pairs: memory and time in the pairs, not homes x N.

    Parameters
    ----------
    xy : ndarray of shape (N, 2)
        Capture positions (metres).
    home_ids : ndarray of int, shape (K,)
    pair_home : ndarray of int, shape (P,)
        Each start's home, as an index into ``home_ids``.
    pair_current : ndarray of int, shape (P,)
        Each start's capture (at most once per home).
    bearing_rad : ndarray of shape (P,)
        The homing compass bearing there (rad); NaN where the method gave none.
    settings, spacing_m : as :func:`walk_agents`.

    Returns
    -------
    rr, ca, used : as :func:`walk_agents`. An agent looks up the nearest start of its own home
    (ties to the lowest capture index) and the catchment grows through those starts only, so
    a home's figures depend on its own pairs alone.
    """
    xy = np.asarray(xy, dtype=float)
    known = np.isfinite(xy).all(axis=1)
    spacing = median_spacing(xy) if spacing_m is None else float(spacing_m)
    xy = np.where(known[:, None], xy, 0.0)  # placeholders: never starts nor lookups (below)
    step = settings.rr_step_m or 0.5 * spacing
    radius = settings.rr_radius_m or 0.5 * spacing
    home_ids = np.asarray(home_ids, dtype=np.intp)
    k_n = len(home_ids)
    used = {
        "step_m": step,
        "radius_m": radius,
        "limit_x_distance": settings.rr_limit,
        "spacing_m": spacing,
    }
    if not step > 0 or not radius > 0:  # all known positions at one place: no step
        return np.full(k_n, np.nan), np.full(k_n, np.nan), used
    pair_home = np.asarray(pair_home, dtype=np.intp)
    pair_current = np.asarray(pair_current, dtype=np.intp)
    bearing_rad = np.asarray(bearing_rad, dtype=float)
    keep = known[pair_current]
    order = np.lexsort((pair_current[keep], pair_home[keep]))
    ph, pc, pb = pair_home[keep][order], pair_current[keep][order], bearing_rad[keep][order]
    # Each home's starts in one padded row, in capture order (so argmin ties as over N).
    counts = np.bincount(ph, minlength=k_n)
    width = int(counts.max(initial=0))
    slot = np.arange(len(ph)) - np.repeat(np.cumsum(counts) - counts, counts)
    cap = np.zeros((k_n, width), np.intp)
    starts = np.zeros((k_n, width), bool)
    table = np.full((k_n, width), np.nan)
    cap[ph, slot], starts[ph, slot], table[ph, slot] = pc, True, pb
    home_xy = xy[home_ids][:, None, :]
    limit = settings.rr_limit * np.linalg.norm(xy[cap] - home_xy, axis=-1)  # (K, S)
    pos = xy[cap]
    walked = np.zeros((k_n, width))
    arrived = np.zeros((k_n, width), bool)
    active = starts.copy()
    lookup_penalty = np.where(starts, 0.0, np.inf)  # only scored captures guide the agent
    max_steps = int(np.ceil(np.max(np.where(starts, limit, 0.0), initial=0.0) / step)) + 1
    if max_steps > RR_MAX_STEPS:  # a far outlier would walk for hours; it fails at the cap
        logger.warning(
            "return ratio: walks capped at %d steps of %.3g m (%d needed for the farthest start)",
            RR_MAX_STEPS,
            step,
            max_steps,
        )
        max_steps = RR_MAX_STEPS
    for _ in range(max_steps):
        # Only the agents still walking (most arrive within a few steps) look up a capture.
        kk, ss = np.nonzero(active)
        if not len(kk):
            break
        d = np.linalg.norm(pos[kk, ss][:, None, :] - xy[cap[kk]], axis=-1)  # (A, S)
        bearing = table[kk, np.argmin(d + lookup_penalty[kk], axis=-1)]
        stops = ~np.isfinite(bearing)  # no direction here: the agent stops
        active[kk[stops], ss[stops]] = False
        kk, ss, bearing = kk[~stops], ss[~stops], bearing[~stops]
        pos[kk, ss] += xy_from_compass(bearing) * step
        walked[kk, ss] += step
        reached = np.linalg.norm(pos[kk, ss] - home_xy[kk, 0], axis=-1) <= radius
        arrived[kk[reached], ss[reached]] = True
        active[kk, ss] = ~reached & (walked[kk, ss] < limit[kk, ss])
    n_starts = np.maximum(counts, 1)
    rr = arrived.sum(axis=1) / n_starts
    region = _catchment(xy, home_ids, cap, starts, arrived, 1.5 * spacing)
    ca = region.sum(axis=1) / n_starts
    return rr, ca, used


def _catchment(xy, home_ids, cap, starts, arrived, reach_m) -> np.ndarray:
    """(K, S) bool: the arrived starts connected to home through starts that arrived, a step
    between captures at most ``reach_m`` apart (a flood from home, homes in chunks)."""
    k_n, width = cap.shape
    region = np.zeros((k_n, width), bool)
    chunk = max(1, _FLOOD_CELLS // (width + 1) ** 2)
    for lo in range(0, k_n, chunk):
        hi = min(k_n, lo + chunk)
        nodes = np.concatenate([home_ids[lo:hi, None], cap[lo:hi]], axis=1)  # home first
        present = np.concatenate([np.ones((hi - lo, 1), bool), starts[lo:hi]], axis=1)
        p = xy[nodes]
        adjacent = np.linalg.norm(p[:, :, None] - p[:, None, :], axis=-1) <= reach_m
        adjacent &= present[:, :, None] & present[:, None, :]
        can = np.concatenate([np.zeros((hi - lo, 1), bool), arrived[lo:hi]], axis=1)
        grown = np.zeros_like(can)
        grown[:, 0] = True
        while True:
            nxt = grown | (can & (grown[:, :, None] & adjacent).any(axis=1))
            if np.array_equal(nxt, grown):
                break
            grown = nxt
        region[lo:hi] = grown[:, 1:] & (cap[lo:hi] != home_ids[lo:hi, None])
    return region


def compass_metrics(psi_rad, true_heading_deg, home, current) -> dict:
    """Error of a method's own compass (relative yaw, rad, per pair) against the true
    headings (degrees, per capture; None when unknown): {} when nothing can be compared."""
    true_deg = true_heading_deg
    if true_deg is None:
        return {}
    h = np.deg2rad(true_deg)
    ok = np.isfinite(psi_rad) & np.isfinite(h[home]) & np.isfinite(h[current])
    if not ok.any():
        return {}
    err = np.rad2deg(angular_error(psi_rad[ok], h[current][ok] - h[home][ok]))
    return {
        "compass_error_median_deg": float(np.median(err)),
        "compass_error_mean_deg": float(np.mean(err)),
        "compass_frac_within_2deg": float(np.mean(err <= 2.0)),
    }


def coverage_of(method_metrics: dict) -> float:
    """Fraction of pairs a method answered (``coverage`` where scoring gives it)."""
    if "coverage" in method_metrics:
        return float(method_metrics["coverage"])
    n = method_metrics["n_pairs"]
    return 1.0 - method_metrics.get("n_no_direction", 0) / n if n else float("nan")
