"""Stage 5, scoring, and :func:`run_evaluate`, the recipe that composes every stage.

Scoring follows the grid-database protocol of Vardy and Moller (2005): for each home, the
angular error of the homing direction at every other capture; the average angular error (AAE)
is averaged over the current positions of one home, then over homes. The return ratio (RR)
lets an agent walk from each capture along the homing direction of its nearest capture, in
fixed steps, and counts it home when it comes within a radius before a path-length limit.

``run_evaluate(source, settings, out)``: load -> features -> (match + verify) -> align ->
home (every method) -> score -> ``pairs.csv``, ``metrics.json``, ``report.md`` + figures.
"""

from __future__ import annotations

import csv
import io
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from alvimg.align import ALIGN_MODES, FLUSH_S, AlignSettings
from alvimg.conventions import angular_error, xy_from_compass
from alvimg.dataset import Dataset
from alvimg.errors import AlvimgError, DatasetError
from alvimg.features import FeatureSettings, MatchSettings
from alvimg.homing import DEFAULT_METHODS, IMAGE_METHODS, MATCH_METHODS, resolve_methods
from alvimg.truth import (
    Poses,
    median_spacing,
    poses_for_dataset,
    true_bearings,
    true_headings_deg,
)
from alvimg.utils import (
    atomic_write_json,
    atomic_write_text,
    default_workers,
    logger,
    remove_stale_temporaries,
)


@dataclass(frozen=True)
class ScoreSettings:
    """Return-ratio agent settings (Vardy and Moller 2005); 0 means derived from the grid."""

    rr_step_m: float = 0.0  # agent step length; 0 = half the median capture spacing
    rr_radius_m: float = 0.0  # success radius around home; 0 = half the median spacing
    rr_limit: float = 3.0  # give up after walking this multiple of the start-home distance

    def __post_init__(self) -> None:
        for name, option, low in (
            ("rr_step_m", "--rr-step", 0.0),
            ("rr_radius_m", "--rr-radius", 0.0),
            ("rr_limit", "--rr-limit", None),
        ):
            value = float(getattr(self, name))
            ok = np.isfinite(value) and (value >= low if low is not None else value > 0)
            if not ok:
                need = f">= {low:g} (0 = derived from the grid)" if low is not None else "> 0"
                raise AlvimgError(f"{option} {value:g}: must be a finite number {need}")


# evaluate's defaults, measured on office_grid and a second rendered office (seed 11), both
# 1024 x 512: SIFT without its upsampled octave at a lower contrast threshold (about 900
# coarser keypoints instead of 1,900; a third of the extraction time and of the matching)
# homes as well or better with alv_matched, with compass and with feature alignment, once the
# essential-matrix threshold allows for the coarser keypoints' localisation (0.5 -> 1 deg).
EVALUATE_FEATURES = FeatureSettings(first_octave=0, contrast_threshold=0.016)
EVALUATE_ALIGNMENT = AlignSettings(epipolar_threshold_deg=1.0)


@dataclass(frozen=True)
class EvaluateSettings:
    """Everything that determines the results of ``alvimg evaluate``; written to metrics.json."""

    align: str = "compass"  # compass | visual | features | none | truth
    method: str = "alv_matched"  # the headline homing method (measured best on office_grid)
    methods: tuple[str, ...] = DEFAULT_METHODS  # methods scored side by side ("all" = every one)
    home: str | None = None  # one home capture id; None = every capture is a home in turn
    poses: str = "given"  # given (captures.csv) | colmap | path of a poses.csv
    field_home: str | None = None  # home drawn in the vector-field figure (default: central)
    features: FeatureSettings = field(default_factory=lambda: EVALUATE_FEATURES)  # SIFT
    matching: MatchSettings = field(default_factory=MatchSettings)  # descriptor matching
    alignment: AlignSettings = field(default_factory=lambda: EVALUATE_ALIGNMENT)  # rotations
    score: ScoreSettings = field(default_factory=ScoreSettings)  # return-ratio agent
    figures: bool = True  # write the report's figures
    homes_from: str | None = None  # take the homes from this dataset (cross-condition)
    same_spot_m: float = 0.05  # homes_from pairing tolerance; closer pairs are left out

    def __post_init__(self) -> None:
        if self.align not in ALIGN_MODES:
            raise AlvimgError(f"--align {self.align!r} is not one of {', '.join(ALIGN_MODES)}")
        methods = resolve_methods((self.method, *resolve_methods(self.methods)))
        object.__setattr__(self, "methods", methods)
        if not self.same_spot_m > 0:
            raise AlvimgError(f"same_spot_m={self.same_spot_m} must be > 0 (metres)")


# --------------------------------------------------------------------------------------------
# Poses (the truth that scoring uses)
# --------------------------------------------------------------------------------------------
def load_poses(dataset: Dataset, poses: str, cache_dir: Path) -> Poses:
    """The scoring truth: ``given`` (captures.csv), ``colmap`` (estimated) or a poses.csv."""
    if poses == "given":
        true_h = true_headings_deg(dataset)
        ref = true_h if true_h is not None else dataset.heading_deg
        return Poses(
            dataset.positions_xy.copy(),
            np.deg2rad(ref),
            dataset.has_positions.copy(),
            "captures.csv x, y, "
            + (
                "heading_true"
                if "heading_true" in dataset.extra
                else "heading (ground truth)"
                if true_h is not None
                else "heading"
            ),
        )
    if poses == "colmap":
        try:
            from alvimg.poses import ensure_poses
        except ImportError as exc:
            raise AlvimgError(f"--poses colmap needs alvimg.poses ({exc})") from None
        return poses_for_dataset(ensure_poses(dataset.root, cache_dir), dataset)
    return poses_for_dataset(poses, dataset)


# --------------------------------------------------------------------------------------------
# Scoring: pure array functions
# --------------------------------------------------------------------------------------------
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
    agent stops there, a failure (the abstention contract).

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
    xy = np.asarray(xy, dtype=float)
    known = np.isfinite(xy).all(axis=1)
    spacing = median_spacing(xy) if spacing_m is None else float(spacing_m)
    xy = np.where(known[:, None], xy, 0.0)  # placeholders: never starts nor lookups (below)
    step = settings.rr_step_m or 0.5 * spacing
    radius = settings.rr_radius_m or 0.5 * spacing
    home_ids = np.asarray(home_ids, dtype=np.intp)
    table = np.asarray(direction_table, dtype=float)
    starts = np.asarray(starts, dtype=bool) & known[None]
    k_n, n = table.shape
    used = {
        "step_m": step,
        "radius_m": radius,
        "limit_x_distance": settings.rr_limit,
        "spacing_m": spacing,
    }
    if not step > 0 or not radius > 0:  # all known positions at one place: no step
        return np.full(k_n, np.nan), np.full(k_n, np.nan), used
    home_xy = xy[home_ids][:, None, :]
    limit = settings.rr_limit * np.linalg.norm(xy[None] - home_xy, axis=-1)  # (K, N)
    pos = np.broadcast_to(xy[None], (k_n, n, 2)).copy()
    walked = np.zeros((k_n, n))
    arrived = np.zeros((k_n, n), bool)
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
        kk, nn = np.nonzero(active)
        if not len(kk):
            break
        d = np.linalg.norm(pos[kk, nn][:, None, :] - xy[None], axis=-1)  # (A, N)
        bearing = table[kk, np.argmin(d + lookup_penalty[kk], axis=-1)]
        stops = ~np.isfinite(bearing)  # no direction here: the agent stops
        active[kk[stops], nn[stops]] = False
        kk, nn, bearing = kk[~stops], nn[~stops], bearing[~stops]
        pos[kk, nn] += xy_from_compass(bearing) * step
        walked[kk, nn] += step
        reached = np.linalg.norm(pos[kk, nn] - home_xy[kk, 0], axis=-1) <= radius
        arrived[kk[reached], nn[reached]] = True
        active[kk, nn] = ~reached & (walked[kk, nn] < limit[kk, nn])
    n_starts = np.maximum(starts.sum(axis=1), 1)
    rr = arrived.sum(axis=1) / n_starts
    # Catchment: flood from home through neighbouring captures that arrived.
    adjacent = np.linalg.norm(xy[:, None] - xy[None], axis=-1) <= 1.5 * spacing
    region = np.zeros((k_n, n), bool)
    region[np.arange(k_n), home_ids] = True
    for _ in range(n):
        grown = region | (arrived & ((region.astype(np.int32) @ adjacent) > 0))
        if np.array_equal(grown, region):
            break
        region = grown
    region[np.arange(k_n), home_ids] = False
    ca = region.sum(axis=1) / n_starts
    return rr, ca, used


# --------------------------------------------------------------------------------------------
# Cross-condition: homes from one dataset, current views from another
# --------------------------------------------------------------------------------------------
def match_captures(homes: Dataset, current: Dataset, tolerance_m: float) -> np.ndarray:
    """For each capture of ``homes``, its counterpart in ``current`` (index), or -1.

    Pairs by id when the two datasets share ids (their positions must then agree within
    ``tolerance_m``: the same frame), else by position (the nearest capture within
    ``tolerance_m``).

    Raises
    ------
    DatasetError
        No capture matches, the projections differ, or id-paired positions disagree.
    """
    if homes.projection.to_json() != current.projection.to_json():
        raise DatasetError(
            f"--homes-from {homes.root}: projection {homes.projection.to_json()} differs from "
            f"{current.root}'s {current.projection.to_json()}; both must be the same"
        )
    index = {cid: i for i, cid in enumerate(current.ids)}
    h_xy, c_xy = homes.positions_xy, current.positions_xy
    counterpart = np.full(len(homes), -1, dtype=np.intp)
    if set(homes.ids) & set(index):
        for i, cid in enumerate(homes.ids):
            counterpart[i] = index.get(cid, -1)
        both = counterpart >= 0
        off = np.linalg.norm(h_xy[both] - c_xy[counterpart[both]], axis=1)
        bad = np.flatnonzero(off > tolerance_m)  # NaN (unknown position) is not compared
        if len(bad):
            k = bad[0]
            raise DatasetError(
                f"--homes-from {homes.root}: capture {np.array(homes.ids)[both][k]!r} is "
                f"{off[k]:.3f} m from the capture of the same id in {current.root} (tolerance "
                f"{tolerance_m} m): the two datasets are not in the same frame"
            )
    elif len(current) and h_xy.size:
        d = np.linalg.norm(h_xy[:, None] - c_xy[None], axis=-1)
        d = np.where(np.isfinite(d), d, np.inf)
        nearest = d.argmin(axis=1)
        close = d[np.arange(len(homes)), nearest] <= tolerance_m
        counterpart[close] = nearest[close]
    if not (counterpart >= 0).any():
        raise DatasetError(
            f"--homes-from {homes.root}: none of its {len(homes)} captures matches a capture of "
            f"{current.root} by id or by position within {tolerance_m} m (same_spot_m)"
        )
    return counterpart


def cross_dataset(current: Dataset, homes: Dataset, tolerance_m: float) -> tuple[Dataset, int]:
    """One dataset: the matched captures of ``homes`` first, then every capture of ``current``.

    Image paths become absolute (the captures come from two folders); home ids get the
    home dataset's name as a prefix (``office_grid:x03_y02``) so ids stay unique. A
    ``heading_true`` column is filled from either side's truth (see :func:`true_headings_deg`).

    Returns
    -------
    merged : Dataset
    n_homes : int
        Captures ``0 .. n_homes - 1`` are the homes, the rest the current views.
    """
    counterpart = match_captures(homes, current, tolerance_m)
    h = homes.subset(np.flatnonzero(counterpart >= 0))
    parts = (h, current)
    prefix = homes.name if homes.name != current.name else "homes"

    def truth_text(d):
        th = true_headings_deg(d)
        if th is None:
            return [""] * len(d)
        return ["" if not np.isfinite(v) else repr(float(v)) for v in th]

    extra = {
        col: [v for d in parts for v in d.extra.get(col, [""] * len(d))]
        for col in dict.fromkeys([*h.extra, *current.extra])
        if col != "heading_true"
    }
    extra["heading_true"] = [v for d in parts for v in truth_text(d)]
    cat = np.concatenate
    merged = Dataset(
        root=current.root,
        ids=[f"{prefix}:{i}" for i in h.ids] + list(current.ids),
        images=[str(d.image_path(i).resolve()) for d in parts for i in range(len(d))],
        x=cat([h.x, current.x]),
        y=cat([h.y, current.y]),
        z=cat([h.z, current.z]),
        heading_deg=cat([h.heading_deg, current.heading_deg]),
        t=cat([h.t, current.t]),
        extra=extra,
        meta=current.meta,
    )
    return merged, len(h)


# --------------------------------------------------------------------------------------------
# The recipe
# --------------------------------------------------------------------------------------------
@dataclass
class EvaluateResult:
    """What :func:`run_evaluate` produced; ``metrics`` is the content of metrics.json."""

    out_dir: Path
    metrics: dict
    pairs_csv: Path
    report: Path | None


def default_out_dir(dataset_name: str) -> Path:
    return Path(f"{dataset_name}_eval")  # relative: printed paths read as the user typed them


def _heading_deltas(settings, dataset, poses, home, current, pair_data, spectra_fn):
    """Relative yaws through :func:`alvimg.align.align_pairs`, and the homes' reference heading.

    Returns ``(alignment, home_heading_rad)``; ``alignment.aligned`` is False where the
    evidence was too weak (those pairs get no direction from methods that need the rotation).
    """
    from alvimg.align import align_pairs, visual_compass

    mode = settings.align
    headings = None
    if mode in ("compass", "truth"):
        heading_deg = dataset.heading_deg if mode == "compass" else true_headings_deg(dataset)
        if heading_deg is None:
            raise DatasetError(
                f"{dataset.root / 'captures.csv'}: --align truth needs a heading_true column "
                f"(or heading_source=ground_truth in dataset.json)"
            )
        headings = np.deg2rad(heading_deg)
        used = np.unique(np.concatenate([home, current]))
        missing = [dataset.ids[i] for i in used if not np.isfinite(headings[i])]
        if missing:
            raise DatasetError(
                f"{dataset.root / 'captures.csv'}: --align {mode} needs a heading for every "
                f"capture; missing for {', '.join(missing[:5])}"
                + (" ..." if len(missing) > 5 else "")
                + " (try --align features or visual)"
            )
        ref = headings[home]
    else:
        ref = poses.heading_rad[home]
        if not np.all(np.isfinite(ref)):
            bad = sorted({dataset.ids[i] for i in home[~np.isfinite(ref)]})
            raise DatasetError(
                f"--align {mode}: the homes' reference heading is unknown for "
                f"{', '.join(bad[:5])}; --poses {settings.poses} gives no heading for them "
                f"(scoring needs one)"
            )

    def visual(h, c):
        needed = set(h.tolist()) | set(c.tolist())
        return visual_compass(spectra_fn(needed), h, c)

    yaw = model = inliers = None
    if pair_data:  # the pairs' verification, reported in every mode (matched methods use it)
        p = len(home)
        yaw, model, inliers = np.zeros(p), np.full(p, "", dtype=object), np.zeros(p, np.intp)
        for k, (h_i, c_i) in enumerate(zip(home, current, strict=True)):
            est = pair_data[(min(h_i, c_i), max(h_i, c_i))].estimate
            model[k], inliers[k] = est.model, est.n_inliers
            # Stored yaw is heading_i - heading_j for i < j; we want heading_cur - heading_home.
            yaw[k] = est.yaw_rad if c_i < h_i else -est.yaw_rad
    alignment = align_pairs(
        mode, home, current, settings.alignment, headings, yaw, model, inliers, visual
    )
    if mode != "features" and model is not None:
        alignment.model, alignment.n_inliers = model, inliers
    n_not = int((~alignment.aligned).sum())
    if n_not:
        a = settings.alignment
        why = [f"fewer than {a.min_inliers} feature inliers"] if mode == "features" else []
        if mode == "visual" or a.visual_fallback:
            why.append(f"a visual compass confidence under {a.visual_min_confidence:.2f}")
        logger.warning(
            "align %s: %d of %d pairs not aligned (%s); methods that need the rotation give no "
            "direction there (aligned=0 in pairs.csv)",
            mode,
            n_not,
            len(home),
            " and ".join(why),
        )
    return alignment, ref


def _match_arrays(home, current, pair_data):
    """Concatenated verified matches of every ordered pair: (pair, kp in home, kp in current)."""
    pair_idx, kh, kc = [], [], []
    for k, (h_i, c_i) in enumerate(zip(home, current, strict=True)):
        pm = pair_data[(min(h_i, c_i), max(h_i, c_i))]
        # Only verified matches: a pair whose verification failed has none (the methods that
        # need matches give no direction there rather than trust unverified ones).
        keep = pm.inliers if pm.estimate.ok else np.zeros(len(pm.matches), bool)
        m = pm.matches[keep]
        # Stored columns are (kp in i, kp in j) with i < j.
        a, b = (m[:, 0], m[:, 1]) if h_i < c_i else (m[:, 1], m[:, 0])
        pair_idx.append(np.full(len(m), k, dtype=np.intp))
        kh.append(a)
        kc.append(b)
    if not pair_idx:
        return (np.zeros(0, np.intp),) * 3
    return np.concatenate(pair_idx), np.concatenate(kh), np.concatenate(kc)


def _compass_metrics(psi_rad, dataset, home, current) -> dict:
    """Error of a method's own compass (relative yaw) against the true headings, if known."""
    true_deg = true_headings_deg(dataset)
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


def _pair_models(home, current, pair_data) -> tuple[np.ndarray, np.ndarray]:
    """Per ordered pair, the alignment model's ``home_from_current`` (P, 3, 3; NaN where none)
    and its unit translation towards home in the home frame (P, 3; zeros where none)."""
    p = len(home)
    rot = np.full((p, 3, 3), np.nan)
    trans = np.zeros((p, 3))
    for k, (h_i, c_i) in enumerate(zip(home, current, strict=True)):
        est = pair_data[(min(h_i, c_i), max(h_i, c_i))].estimate
        if not est.ok:
            continue
        # Stored: b ~ R a for (a, b) = (min, max); t = a's centre seen from b (b's frame).
        r, t = np.asarray(est.b_from_a, float), np.asarray(est.translation, float)
        if h_i < c_i:  # a = home, b = current
            rot[k], trans[k] = r.T, r.T @ t
        else:  # a = current, b = home
            rot[k], trans[k] = r, -t
    return rot, trans


HOMING_CACHE_VERSION = 1  # bump when the cached method results change meaning


def pairs_digest(pairs, content) -> str:
    """A content key of what homing methods read: every array of the PairSet, and
    ``content``, per capture its feature file's content key and image width (None where
    unused)."""
    import hashlib

    h = hashlib.sha256(repr(content).encode())
    for arr in (
        pairs.home,
        pairs.current,
        pairs.delta_rad,
        pairs.is_aligned,
        pairs.match_pair,
        pairs.match_home,
        pairs.match_current,
        pairs.home_from_current,
        pairs.translation_home,
    ):
        a = np.ascontiguousarray(np.zeros(0) if arr is None else arr)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def homing_cache_file(name: str, digest: str, cache_dir) -> Path:
    """The cache file of method ``name``'s answer for the pairs of :func:`pairs_digest`.

    The key also covers the method: its name, its signature with the default settings, and
    the source of its module and of the homing base.
    """
    import hashlib
    import inspect

    from alvimg.homing import METHODS
    from alvimg.homing import base as homing_base

    fn = METHODS[name]
    h = hashlib.sha256(f"{HOMING_CACHE_VERSION} {name} {digest}".encode())
    h.update(f"{fn.__qualname__}{inspect.signature(fn)}".encode())
    for module in dict.fromkeys([inspect.getmodule(fn), homing_base]):
        h.update(Path(module.__file__).read_bytes())
    return Path(cache_dir) / "homing" / f"{name}-{h.hexdigest()[:20]}.npz"


def _save_homing(path: Path, res) -> None:
    from alvimg.utils import atomic_path

    arrays = {
        "vectors": res.vectors,
        "n_used": res.n_used,
        "confidence": res.confidence,
        "answered": res.answered,
    }
    if res.vectors_current is not None:
        arrays["vectors_current"] = res.vectors_current
    arrays.update({f"extra_{k}": np.asarray(v) for k, v in res.extra.items()})
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)


def _load_homing(path: Path, n_pairs: int):
    """The cached HomingResult, or None (missing, damaged, or not of ``n_pairs`` pairs)."""
    from alvimg.homing import HomingResult

    if not path.is_file():
        return None
    try:
        with np.load(path) as f:  # reading every member checks its CRC
            d = {k: f[k] for k in f.files}
        res = HomingResult(
            d["vectors"],
            d["n_used"],
            d["confidence"],
            d["answered"].astype(bool),
            vectors_current=d.get("vectors_current"),
            extra={k[len("extra_") :]: v for k, v in d.items() if k.startswith("extra_")},
        )
    except Exception:  # a damaged cache file is simply redone
        return None
    shapes_ok = res.vectors.shape == (n_pairs, 3) and all(
        a.shape == (n_pairs,) for a in (res.n_used, res.confidence, res.answered)
    )
    return res if shapes_ok else None


def homing_result(name: str, pairs, cache_dir, digest: str, executor=None):
    """Method ``name``'s :class:`~alvimg.homing.HomingResult` for ``pairs``, cached on disk
    under their :func:`pairs_digest` ``digest``.

    A method that takes an ``executor`` (``epipolar``) solves its batches on it.
    """
    import inspect

    from alvimg.homing import METHODS

    path = homing_cache_file(name, digest, cache_dir)
    res = _load_homing(path, len(pairs))
    if res is None:
        fn = METHODS[name]
        takes_pool = executor is not None and "executor" in inspect.signature(fn).parameters
        res = fn(pairs, executor=executor) if takes_pool else fn(pairs)
        _save_homing(path, res)
    return res


def _panorama_store(dataset):
    """The dataset's grey panoramas for holistic methods, read once each when first needed."""
    from alvimg.homing import PanoramaStore
    from alvimg.loading import read_image

    return PanoramaStore(lambda i: read_image(dataset.image_path(i)), dataset.projection)


MIN_KEYPOINTS = 8  # a capture with fewer SIFT keypoints is skipped (blank panorama)


def _pair_prior(dataset, settings) -> np.ndarray | None:
    """Compass headings (rad, per capture) that guide pair verification, or None."""
    if not settings.alignment.guided or not np.isfinite(dataset.heading_deg).any():
        return None
    return np.deg2rad(dataset.heading_deg)


def pair_cache_dir(dataset, settings, cache_dir) -> Path:
    """The ``pairs-<hash>`` folder of a dataset under ``settings`` (the guiding headings too)."""
    from alvimg.align import pairs_dir

    return pairs_dir(
        cache_dir,
        settings.features,
        settings.matching,
        settings.alignment,
        _pair_prior(dataset, settings),
    )


def normalise_feature_scales(dataset, features) -> list[str]:
    """Bring keypoint sizes of panoramas of another width to the dataset's common width.

    Bearings do not depend on the image size, but keypoint diameters are in pixels and HiSS
    compares them across the two views: one 1024-wide image among 512-wide ones would look
    twice as close to everything. Sizes are rescaled in place to the most common width
    (pixels per radian of longitude are ``W / 2 pi`` in every projection). Returns the
    warnings (one line naming the odd images).
    """
    widths = np.array([f.width if f is not None else 0 for f in features])
    present = widths[widths > 0]
    if len(np.unique(present)) <= 1:
        return []
    values, counts = np.unique(present, return_counts=True)
    ref = int(values[np.argmax(counts)])
    odd = [i for i, w in enumerate(widths) if w and w != ref]
    for i in odd:
        features[i].size = features[i].size * np.float32(ref / widths[i])
    names = ", ".join(
        f"{dataset.ids[i]} ({features[i].width}x{features[i].height})" for i in odd[:5]
    )
    return [
        f"{len(odd)} panorama(s) differ in size from the others' width {ref}: {names}"
        + (" ..." if len(odd) > 5 else "")
        + f"; their keypoint scales are normalised to width {ref}"
    ]


@dataclass(frozen=True)
class FeaturesAndPairs:
    """What :func:`features_and_pairs` found."""

    features: list  # alvimg.features.Features or None, per capture
    problems: dict  # capture index -> message, for images that failed to load
    pair_data: dict  # (i, j) -> alignment.PairMatches, i < j, every pair of usable captures
    feature_keys: dict  # capture index -> content key of its feature file
    t_features: float  # seconds until the last feature file was ready
    t_match: float  # seconds from then until the last pair


class LazyPool:
    """A worker pool (:func:`alvimg.features.worker_pool`) forked at its first job.

    A rerun that finds everything in its caches submits nothing and forks nothing. Submit
    from the main thread only (a fork copies just the thread that forks).
    """

    def __init__(self, workers: int | None = None):
        self.workers = workers
        self._pool = None

    def submit(self, fn, *args, **kwargs):
        if self._pool is None:
            from alvimg.features import worker_pool

            self._pool = worker_pool(self.workers)
        return self._pool.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=cancel_futures)
            self._pool = None


def features_and_pairs(
    dataset,
    settings,
    cache_dir,
    workers=None,
    pair_ok=None,
    home=None,
    started=None,
    allowed=None,
    executor=None,
):
    """Features of every capture and the verified pairs between them, on one worker pool.

    Matching a pair starts as soon as both of its images have features, so the pool never
    drains between the two stages; extraction jobs are queued first and keep their order.
    Both stages use their usual caches (a rerun skips finished work; an interrupted run
    resumes).

    Parameters
    ----------
    dataset : alvimg.dataset.Dataset
    settings : EvaluateSettings (features, matching and alignment settings)
    cache_dir : the stage cache root
    workers : processes (default: every core)
    pair_ok : ndarray of bool (N,), optional
        Captures that take part in pairs (known position); None = no matching at all.
    home : int, optional
        Only pairs with this capture (``--home``); None = every pair.
    allowed : callable (i, j) -> bool, optional
        Only pairs i < j it accepts (e.g. cross-condition: a home with a current view).
    started : callable, optional
        Called once the workers are running (no process is forked after it) if they have any
        work, so it may start threads, e.g. to preload the report's imports meanwhile.
    executor : a ``concurrent.futures``-style executor to run on instead of a process pool
        of ``workers`` (:class:`LazyPool`, or ``alvimg.sweep.runner.DaskBackend.executor()``:
        a Dask cluster); the caller shuts it down (this function does only on an error).

    Returns
    -------
    FeaturesAndPairs
    """
    from concurrent.futures import FIRST_COMPLETED, wait
    from functools import partial

    from alvimg.align import PairCache, match_pairs_job, pair_jobs
    from alvimg.features import (
        Features,
        extract_to_cache,
        plan_dataset_features,
        worker_pool,
    )
    from alvimg.utils import progress

    t0 = time.perf_counter()
    plan = plan_dataset_features(dataset, settings.features, cache_dir)
    problems = dict(plan.problems)
    features: list = [None] * len(dataset)
    pair_data: dict = {}
    cache = None
    prior_rad = _pair_prior(dataset, settings)
    if pair_ok is not None:
        cache = PairCache(dataset, pair_cache_dir(dataset, settings, cache_dir), plan.keys)
    ready: list[int] = []  # captures with features that take part in pairs

    def new_pairs(i: int) -> list[tuple[int, int]]:
        """Load capture i's features; the uncached pairs it completes with earlier ones."""
        f = features[i] = Features.load(plan.files[i])
        if cache is None or len(f) < MIN_KEYPOINTS or not pair_ok[i]:
            return []
        todo = []
        for j in ready:
            pair = (min(i, j), max(i, j))
            if (home is not None and home not in pair) or (allowed and not allowed(*pair)):
                continue
            pm = cache.get(*pair, len(features[pair[0]]), len(features[pair[1]]))
            if pm is None:
                todo.append(pair)
            else:
                pair_data[pair] = pm
        ready.append(i)
        return todo

    extract = partial(extract_to_cache, projection=dataset.projection, settings=settings.features)
    match = partial(
        match_pairs_job, match_settings=settings.matching, align_settings=settings.alignment
    )
    feature_file = {i: str(path) for i, path in plan.files.items()}
    pending: dict = {}
    t_features = 0.0
    own_pool = executor is None
    pool = worker_pool(workers) if own_pool else executor  # worker_pool imports cv2

    def submit_pairs(pairs):
        prior = None if prior_rad is None else (lambda i, j: prior_rad[i] - prior_rad[j])
        for job in pair_jobs(pairs, feature_file.__getitem__, prior=prior):
            pending[pool.submit(match, job)] = ("pairs", None)

    def completions():
        nonlocal t_features
        while pending:
            done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for future in done:
                kind, i = pending.pop(future)
                if kind == "features":
                    err = future.result()
                    if err is not None:
                        problems[i] = err
                    else:
                        submit_pairs(new_pairs(i))
                    if not any(k == "features" for k, _ in pending.values()):
                        t_features = time.perf_counter() - t0
                else:
                    absorb(future)
                    cache.flush_every(FLUSH_S)
                yield kind

    def absorb(future):
        for a, b, pm in future.result():
            cache.add(a, b, pm)
            pair_data[(a, b)] = pm

    try:
        for i in plan.todo:
            pending[pool.submit(extract, plan.job(dataset, i))] = ("features", i)
        for i in sorted(plan.files):
            if i not in plan.todo and i not in problems:
                submit_pairs(new_pairs(i))
        if not plan.todo:  # every feature file was cached
            t_features = time.perf_counter() - t0
        if started is not None and pending:  # only while the workers have work to overlap
            started()
        for _ in progress(completions(), desc="features + match"):
            pass
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        # Keep the pairs that finished but were not collected yet (an interrupt loses only
        # the jobs in flight).
        for future, (kind, _) in pending.items():
            if kind == "pairs" and future.done() and not future.cancelled():
                if future.exception() is None:
                    absorb(future)
        raise
    finally:
        if cache is not None:
            cache.flush()
    if own_pool:
        pool.shutdown()
    return FeaturesAndPairs(
        features,
        problems,
        pair_data,
        dict(plan.keys),
        t_features,
        time.perf_counter() - t0 - t_features,
    )


def run_evaluate(
    source,
    settings: EvaluateSettings = EvaluateSettings(),
    out_dir: str | Path | None = None,
    cache_dir: str | Path | None = None,
    workers: int | None = None,
    executor=None,
) -> EvaluateResult:
    """Score homing over a dataset and write ``pairs.csv``, ``metrics.json`` and the report.

    Parameters
    ----------
    source : a dataset folder, its captures.csv, a folder of GPano photos, a Dataset, or a
        list of photo paths (see :func:`alvimg.loading.open_source`).
    settings : :class:`EvaluateSettings`.
    out_dir : output folder (default ``./<dataset name>_eval``).
    cache_dir : stage cache (default ``<out_dir>/.alvimg_cache``; inputs are never written).
    workers : processes for features and matching (default: every core).
    executor : run features and matching on this executor instead (a Dask cluster).
    """
    from alvimg.align import visual_compass_spectra
    from alvimg.homing import PairSet, world_bearings
    from alvimg.loading import open_source, read_image

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    dataset = source if isinstance(source, Dataset) else open_source(source)
    out_dir = Path(out_dir) if out_dir is not None else default_out_dir(dataset.name)
    n_homes = None  # cross-condition: captures 0 .. n_homes - 1 are the homes
    if settings.homes_from is not None:
        homes_source = open_source(settings.homes_from)
        dataset, n_homes = cross_dataset(dataset, homes_source, settings.same_spot_m)
    cache_dir = Path(cache_dir) if cache_dir is not None else out_dir / ".alvimg_cache"
    for folder, option in ((out_dir, "--out"), (cache_dir, "--cache")):
        if folder.exists() and not folder.is_dir():
            raise AlvimgError(f"{option} {folder}: exists and is not a folder")
    remove_stale_temporaries(out_dir, cache_dir)
    if len(dataset) < 2:
        raise DatasetError(
            f"{dataset.root}: only {len(dataset)} capture; homing needs at least two"
        )
    timings["load"] = time.perf_counter() - t0
    t = time.perf_counter()
    poses = load_poses(dataset, settings.poses, cache_dir)
    warnings: list[str] = []
    timings["poses"] = time.perf_counter() - t

    # -- features, and (pipelined on the same workers) match + verify ------------------------
    need_pairs = settings.align == "features" or any(m in MATCH_METHODS for m in settings.methods)
    home_only = None
    if settings.home is not None:
        home_id = settings.home
        if n_homes is not None and home_id not in dataset.ids[:n_homes]:
            home_id = next((c for c in dataset.ids[:n_homes] if c.endswith(f":{home_id}")), home_id)
        home_only = dataset.index(home_id)
    allowed = None if n_homes is None else (lambda i, j: i < n_homes <= j)
    preload = None
    if settings.figures:
        import threading

        from alvimg.report import preload as preload_report

        # matplotlib's import overlaps the workers instead of adding to the serial tail.
        preload = threading.Thread(target=preload_report, daemon=True)
    # One pool for features, matching and the methods that use one (forked when needed).
    pool = LazyPool(workers) if executor is None else executor
    try:
        found = features_and_pairs(
            dataset,
            settings,
            cache_dir,
            workers,
            poses.ok if need_pairs else None,
            home_only,
            started=preload.start if preload is not None else None,
            allowed=allowed,
            executor=pool,
        )
        features, problems, pair_data = found.features, found.problems, found.pair_data
        timings["features"], timings["match"] = found.t_features, found.t_match
        for i, msg in sorted(problems.items()):
            warnings.append(f"skipped {dataset.ids[i]}: {msg}")
        for i, f in enumerate(features):
            if f is not None and len(f) < MIN_KEYPOINTS:
                warnings.append(
                    f"skipped {dataset.ids[i]}: {dataset.image_path(i)}: only {len(f)} SIFT "
                    f"keypoints (featureless or blank panorama)"
                )
                features[i] = None
        warnings += normalise_feature_scales(dataset, features)
        usable = np.array([f is not None for f in features]) & poses.ok
        for i in np.flatnonzero(~poses.ok & np.array([f is not None for f in features])):
            warnings.append(f"left out {dataset.ids[i]}: no position from {poses.source}")
        for w in warnings:
            logger.warning(w)
        if usable.sum() < 2:
            raise DatasetError(
                f"{dataset.root}: {int(usable.sum())} usable capture(s) (with an image that has "
                f"features and a known position); homing needs at least two"
                + (f". First problem: {warnings[0]}" if warnings else "")
            )
        cap = np.flatnonzero(usable)
        home_cap = cap
        if n_homes is not None:
            home_cap, cap = cap[cap < n_homes], cap[cap >= n_homes]
            if not len(home_cap) or not len(cap):
                raise DatasetError(
                    f"--homes-from {settings.homes_from}: {len(home_cap)} usable home(s) and "
                    f"{len(cap)} usable current view(s); cross-condition scoring needs both"
                )
        if home_only is not None:
            if not usable[home_only]:
                raise DatasetError(
                    f"--home {settings.home}: that capture is not usable (see the warnings above)"
                )
            home_list = np.array([home_only])
        else:
            home_list = home_cap
        hh, cc = np.meshgrid(home_list, cap, indexing="ij")
        keep = hh != cc
        # Two captures at one place have no true bearing between them: such pairs are not scored
        # (in a cross-condition run: each home and the current view at its own spot).
        gap = np.linalg.norm(poses.xy[hh] - poses.xy[cc], axis=-1)
        same_place = keep & (gap < settings.same_spot_m)
        n_same_spot = int(same_place.sum())
        if n_same_spot and n_homes is None:
            example = f"{dataset.ids[hh[same_place][0]]} and {dataset.ids[cc[same_place][0]]}"
            warnings.append(
                f"left out {n_same_spot} of {int(keep.sum())} pair(s) whose two captures share one "
                f"position (closer than {settings.same_spot_m} m: no true bearing), e.g. {example}"
            )
            logger.warning(warnings[-1])
        keep &= ~same_place
        if not keep.any():
            raise DatasetError(
                f"{dataset.root}: no pair of usable captures at two different positions; homing "
                f"is scored against the bearing between them"
            )
        home, current = hh[keep], cc[keep]

        # -- align ------------------------------------------------------------------------------
        t = time.perf_counter()

        def spectra(needed):
            # Only the panoramas that the visual compass compares are read (a fallback needs few).
            images = [
                read_image(dataset.image_path(i)) if i in needed else None
                for i in range(len(dataset))
            ]
            blank = np.zeros_like(next(im for im in images if im is not None))
            return visual_compass_spectra(
                [blank if im is None else im for im in images],
                dataset.projection,
                settings.alignment,
            )

        alignment, home_heading = _heading_deltas(
            settings, dataset, poses, home, current, pair_data, spectra
        )
        # Not-aligned pairs keep a finite placeholder yaw; their methods' answers are masked below.
        delta = np.where(alignment.aligned, alignment.delta_rad, 0.0)
        status, model, n_inliers = alignment.status, alignment.model, alignment.n_inliers
        timings["align"] = time.perf_counter() - t

        # -- home + score -----------------------------------------------------------------------
        t = time.perf_counter()
        if need_pairs:
            mp, mh, mc = _match_arrays(home, current, pair_data)
        else:
            mp = mh = mc = np.zeros(0, np.intp)
        pairs = PairSet(home, current, delta, features, mp, mh, mc, aligned=alignment.aligned)
        if settings.align == "features":
            pairs.home_from_current, pairs.translation_home = _pair_models(home, current, pair_data)
        if any(m in IMAGE_METHODS for m in settings.methods):
            pairs.panoramas = _panorama_store(dataset)
        # What the methods' answers depend on besides the PairSet's arrays (homing_result).
        digest = pairs_digest(
            pairs,
            [
                None if f is None else (found.feature_keys.get(i), f.width)
                for i, f in enumerate(features)
            ],
        )
        # The current view's reference heading: what orientation-invariant methods answer in.
        if settings.align in ("compass", "truth"):
            cur_heading = home_heading + delta
        else:
            cur_heading = np.where(
                np.isfinite(poses.heading_rad[current]),
                poses.heading_rad[current],
                home_heading + delta,
            )
        truth = true_bearings(poses.xy, home, current)
        distance = np.linalg.norm(poses.xy[home] - poses.xy[current], axis=1)
        n_matches = pairs.matches_per_pair
        results, tables = {}, {}
        k_of_home = {int(h): k for k, h in enumerate(home_list)}
        rows_k = np.array([k_of_home[int(h)] for h in home], dtype=np.intp)
        for name in settings.methods:
            if name in MATCH_METHODS and not need_pairs:
                continue
            t_m = time.perf_counter()
            res = homing_result(name, pairs, cache_dir, digest, pool)
            timings[f"method_{name}"] = time.perf_counter() - t_m
            est, length = world_bearings(res, home_heading, cur_heading)
            valid = res.answered
            err = np.where(valid, angular_error(est, truth), np.nan)
            table = np.full((len(home_list), len(dataset)), np.nan)
            table[rows_k, current] = np.where(valid, est, np.nan)
            metrics = abstention_metrics(err, valid, home, distance)
            metrics["aae_per_home_deg"] = {
                dataset.ids[h]: v for h, v in metrics["aae_per_home_deg"].items()
            }
            if "psi_rad" in res.extra:  # the method's own compass, against the true headings
                metrics.update(_compass_metrics(res.extra["psi_rad"], dataset, home, current))
            results[name] = {
                "est": est,
                "err": err,
                "length": length,
                "used": res.n_used,
                "answered": valid,
                "confidence": res.confidence,
                "distance": distance,
                "metrics": metrics,
            }
            tables[name] = table
        rr_used = {}
        # The grid's spacing from the current views (cross-condition homes sit on top of them).
        spacing = median_spacing(poses.xy[cap]) if n_homes is not None and len(cap) >= 2 else None
        if len(cap) >= 3:
            starts = np.zeros((len(home_list), len(dataset)), bool)
            starts[rows_k, current] = True
            for name, res in results.items():
                rr, ca, rr_used = walk_agents(
                    poses.xy, home_list, tables[name], starts, settings.score, spacing_m=spacing
                )
                ids = [dataset.ids[h] for h in home_list]
                res["metrics"]["rr"] = float(rr.mean())
                res["metrics"]["ca"] = float(ca.mean())
                res["metrics"]["rr_per_home"] = dict(zip(ids, rr.tolist(), strict=True))
                res["metrics"]["ca_per_home"] = dict(zip(ids, ca.tolist(), strict=True))
        timings["home_score"] = time.perf_counter() - t
    finally:
        pool.shutdown()

    # -- outputs ----------------------------------------------------------------------------
    t = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    n_feat = np.array([0 if f is None else len(f) for f in features])
    rows = io.StringIO()
    writer = csv.writer(rows, lineterminator="\n")
    writer.writerow(
        [
            "method",
            "home",
            "current",
            "true_bearing_deg",
            "est_bearing_deg",
            "error_deg",
            "homing_length",
            "align",
            "delta_deg",
            "align_model",
            "align_inliers",
            "align_status",
            "aligned",
            "align_confidence",
            "n_features_home",
            "n_features_current",
            "n_matches",
            "n_used",
            "confidence",
            "answered",
        ]
    )
    for name, res in results.items():
        for k in range(len(home)):
            h, c = home[k], current[k]
            writer.writerow(
                [
                    name,
                    dataset.ids[h],
                    dataset.ids[c],
                    f"{np.rad2deg(truth[k]):.3f}",
                    f"{np.rad2deg(res['est'][k]):.3f}" if res["answered"][k] else "",
                    f"{np.rad2deg(res['err'][k]):.3f}" if res["answered"][k] else "",
                    f"{res['length'][k]:.6f}",
                    settings.align,
                    f"{np.rad2deg(delta[k]):.3f}" if alignment.aligned[k] else "",
                    model[k],
                    int(n_inliers[k]),
                    status[k],
                    int(alignment.aligned[k]),
                    f"{alignment.confidence[k]:.3f}",
                    int(n_feat[h]),
                    int(n_feat[c]),
                    int(n_matches[k]),
                    int(res["used"][k]),
                    f"{res['confidence'][k]:.4f}",
                    int(res["answered"][k]),
                ]
            )
    pairs_csv = atomic_write_text(out_dir / "pairs.csv", rows.getvalue())
    timings["write"] = time.perf_counter() - t
    metrics = {
        "dataset": {
            "name": dataset.name,
            "root": str(dataset.root),
            "n_captures": len(dataset),
            "n_used": int(len(cap)),
            "projection": dataset.projection.to_json(),
        },
        "homes_from": None
        if n_homes is None
        else {"root": str(Path(settings.homes_from)), "n_homes": int(len(home_list))},
        "n_same_spot": n_same_spot,
        "poses": poses.source,
        "align": settings.align,
        "method": settings.method,
        "homes": [dataset.ids[h] for h in home_list],
        "methods": {name: res["metrics"] for name, res in results.items()},
        "return_ratio": rr_used,
        "align_summary": _align_summary(settings.align, alignment),
        "warnings": warnings,
        "settings": asdict(settings),
        "cache_dir": str(cache_dir),
    }
    report = None
    if settings.figures:
        from alvimg.report import write_report

        t = time.perf_counter()
        if preload is not None and preload.ident is not None:  # it was started
            preload.join()
        report = write_report(
            out_dir,
            dataset,
            poses,
            home_list,
            home,
            current,
            results,
            metrics,
            settings,
            workers=default_workers() if workers is None else workers,
        )
        timings["report"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    metrics["timings_s"] = timings
    atomic_write_json(out_dir / "metrics.json", metrics)
    return EvaluateResult(out_dir, metrics, pairs_csv, report)


def _align_summary(mode, alignment) -> dict:
    status, model, n_inliers = alignment.status, alignment.model, alignment.n_inliers
    out = {
        "mode": mode,
        "n_pairs": int(len(status)),
        "n_aligned": int(alignment.aligned.sum()),
        "n_not_aligned": int((~alignment.aligned).sum()),
    }
    if mode == "features":
        out.update(
            {
                "n_rotation_model": int(np.sum(model == "rotation")),
                "n_essential_model": int(np.sum(model == "essential")),
                "n_guided_model": int(np.sum(model == "guided")),
                "n_fallback_visual": int(np.sum(status == "fallback:visual")),
                "median_inliers": float(np.median(n_inliers)) if len(n_inliers) else 0.0,
            }
        )
    elif mode == "visual":
        out["median_confidence"] = (
            float(np.median(alignment.confidence)) if len(status) else float("nan")
        )
    return out


def summary_text(metrics: dict) -> str:
    """The one-screen summary the CLI prints."""
    lines = [
        f"{metrics['dataset']['name']}: {metrics['dataset']['n_used']} captures, "
        f"{len(metrics['homes'])} home(s)"
        + (f" from {metrics['homes_from']['root']}" if metrics.get("homes_from") else "")
        + f", align={metrics['align']}, poses={metrics['poses']}",
        f"{'method':<13}{'AAE':>8}{'median':>9}{'<45':>7}{'<90':>7}{'RR':>7}{'CA':>7}"
        f"{'cover':>7}{'pairs':>7}",
    ]
    for name, m in metrics["methods"].items():
        star = "*" if name == metrics["method"] else " "
        rr, ca = m.get("rr", float("nan")), m.get("ca", float("nan"))
        lines.append(
            f"{star}{name:<12}{m['aae_deg']:>7.1f}°{m['median_deg']:>8.1f}°"
            f"{m['frac_under_45']:>7.2f}{m['frac_under_90']:>7.2f}{rr:>7.2f}{ca:>7.2f}"
            f"{m.get('coverage', 1.0):>7.2f}{m['n_pairs']:>7d}"
        )
    a = metrics["align_summary"]
    if a["mode"] == "features":
        lines.append(
            f"features alignment: {a['n_rotation_model']} rotation, {a['n_essential_model']} "
            f"essential, {a['n_guided_model']} compass-guided, {a['n_fallback_visual']} fell "
            f"back to a confident visual compass, {a['n_not_aligned']} not aligned; median "
            f"inliers {a['median_inliers']:.0f}"
        )
    elif a.get("n_not_aligned"):
        lines.append(f"{a['mode']} alignment: {a['n_not_aligned']} of {a['n_pairs']} not aligned")
    if metrics.get("n_same_spot"):
        lines.append(
            f"{metrics['n_same_spot']} pair(s) at the same spot (no true bearing) left out"
        )
    t = metrics.get("timings_s", {})
    lines.append("time: " + ", ".join(f"{k} {v:.2f}s" for k, v in t.items()))
    if metrics["warnings"]:
        lines.append(f"{len(metrics['warnings'])} warning(s); see metrics.json")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Condition x condition
# --------------------------------------------------------------------------------------------
@dataclass
class CrossTable:
    """:func:`run_cross_conditions`' table: rows are the homes' dataset, columns the currents'."""

    out_dir: Path
    names: list[str]  # the datasets, in the order given
    method: str  # the method the cells score
    aae_deg: np.ndarray  # (K, K) AAE of ``method``, homes from row k, current views from column j
    coverage: np.ndarray  # (K, K) fraction of pairs answered
    runs: dict[str, str]  # "homes/currents" -> that run's output folder

    def text(self) -> str:
        """The table as markdown (AAE, coverage in brackets)."""
        head = "| homes \\ current | " + " | ".join(self.names) + " |"
        lines = [f"{self.method} AAE (coverage), homes from the row's dataset:", "", head]
        lines.append("|---" * (len(self.names) + 1) + "|")
        for k, name in enumerate(self.names):
            cells = [
                f"{self.aae_deg[k, j]:.1f}° ({self.coverage[k, j]:.2f})"
                for j in range(len(self.names))
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        return "\n".join(lines)


def coverage_of(method_metrics: dict) -> float:
    """Fraction of pairs a method answered (``coverage`` where scoring gives it)."""
    if "coverage" in method_metrics:
        return float(method_metrics["coverage"])
    n = method_metrics["n_pairs"]
    return 1.0 - method_metrics.get("n_no_direction", 0) / n if n else float("nan")


def run_cross_conditions(
    sources,
    settings: EvaluateSettings = EvaluateSettings(),
    out_dir: str | Path | None = None,
    cache_dir: str | Path | None = None,
    workers: int | None = None,
) -> CrossTable:
    """Every dataset's homes against every dataset's current views (the diagonal: one dataset).

    Each run goes to ``<out>/<homes>__<current>/`` with the usual files; ``conditions.md``
    and ``conditions.json`` hold the table. All runs share one stage cache, so each image's
    features are extracted once.
    """
    from dataclasses import replace

    from alvimg.loading import open_source

    datasets = [s if isinstance(s, Dataset) else open_source(s) for s in sources]
    names: list[str] = []
    for d in datasets:
        name = d.name
        while name in names:
            name += "+"
        names.append(name)
    out_dir = Path(out_dir) if out_dir is not None else default_out_dir("conditions")
    cache_dir = Path(cache_dir) if cache_dir is not None else out_dir / ".alvimg_cache"
    k = len(datasets)
    aae, cov = np.full((k, k), np.nan), np.full((k, k), np.nan)
    runs = {}
    for r in range(k):
        for c in range(k):
            homes = None if r == c else str(datasets[r].root)
            res = run_evaluate(
                datasets[c],
                replace(settings, homes_from=homes),
                out_dir=out_dir / f"{names[r]}__{names[c]}",
                cache_dir=cache_dir,
                workers=workers,
            )
            m = res.metrics["methods"][settings.method]
            aae[r, c], cov[r, c] = m["aae_deg"], coverage_of(m)
            runs[f"{names[r]}/{names[c]}"] = str(res.out_dir)
    table = CrossTable(out_dir, names, settings.method, aae, cov, runs)
    atomic_write_text(
        out_dir / "conditions.md", "# Cross-condition homing\n\n" + table.text() + "\n"
    )
    atomic_write_json(
        out_dir / "conditions.json",
        {
            "method": settings.method,
            "align": settings.align,
            "names": names,
            "aae_deg": aae.tolist(),
            "coverage": cov.tolist(),
            "runs": runs,
        },
    )
    return table
