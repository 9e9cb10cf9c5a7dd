"""The evaluate recipe's shared steps, one copy for every caller: ``alvimg evaluate``
(:mod:`alvimg.evaluate`), the sweep's cells (:mod:`alvimg.sweep.cells`) and the online agent
(:mod:`alvimg.online`).

- :func:`align_scored_pairs`: the relative yaw of every (home, current) pair and the homes'
  reference heading, through :func:`alvimg.align.align_pairs` (``both``:
  :func:`alvimg.pairs.both.align_both` over the pair graph);
- :func:`build_pairset`: the :class:`~alvimg.homing.PairSet` every method answers, from the
  features, the verified pairs (read home-first) and the alignment;
- :func:`score_methods`: each method's answers as world bearings, scored against the truth
  (errors, abstention, distance bands, the return-ratio walk).

A sweep cell with no disturbance therefore scores what ``evaluate`` scores, by construction.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np

from alvimg.align import PairAlignment, align_pairs, visual_compass
from alvimg.conventions import angular_error
from alvimg.dataset import TRAVEL_SOURCE
from alvimg.errors import DatasetError
from alvimg.homing import MATCH_METHODS, PairSet, world_bearings
from alvimg.pairs.both import (
    align_both,
    pair_estimates,
    pair_graph,
    pair_models_used,
    travel_directions,
)
from alvimg.pairs.decide import compass_anchored, compass_disagreement_rad, images_decide
from alvimg.pairs.pipeline import match_arrays, pair_models
from alvimg.scoring import (
    MethodScores,
    ScoreSettings,
    abstention_metrics,
    compass_metrics,
    walk_pairs,
)
from alvimg.truth import true_bearings, true_headings_deg


def align_scored_pairs(
    mode: str,
    alignment_settings,
    dataset,
    poses,
    home,
    current,
    pair_data,
    spectra_fn,
    poses_name="",
) -> tuple[PairAlignment, np.ndarray]:
    """Relative yaws of the pairs by alignment ``mode``, and the homes' reference heading.

    Parameters
    ----------
    mode : an ``--align`` mode (:data:`alvimg.align.ALIGN_MODES`)
    alignment_settings : alvimg.geometry.settings.AlignSettings
    dataset : alvimg.dataset.Dataset (headings, ids, for messages)
    poses : alvimg.truth.Poses (the scoring truth's reference headings)
    home, current : ndarray of int, shape (P,)
    pair_data : alvimg.pairs.cache.PairStore or None
        The verified pairs; their model and inliers are reported in every mode.
    spectra_fn : callable (set of capture indices) -> visual-compass spectra of every capture
        (only those asked for need be real images).
    poses_name : the ``--poses`` option, for messages.

    Returns
    -------
    alignment : PairAlignment
        ``aligned`` is False where the evidence was too weak (those pairs get no direction
        from methods that need the rotation; see :func:`not_aligned_warning`). Where pairs
        were verified, it carries each pair's disagreement with the compass, whether its
        images decide, and the rotation average over the pair graph (not under the strict
        compass: its pairs that disagree with the compass were verified again under it, so
        none can say it is off).
    home_heading_rad : ndarray of shape (P,)
        Under ``both``, the graph's world heading (anchored to the compass) where it has one.
    """
    column = np.deg2rad(dataset.heading_deg)  # the compass, NaN where none
    both = mode == "both" and compass_anchored(mode, dataset.heading_deg)
    if mode == "both" and not both:
        mode = "features"  # no heading column: the images alone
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
        if not both and not np.all(np.isfinite(ref)):
            bad = sorted({dataset.ids[i] for i in home[~np.isfinite(ref)]})
            raise DatasetError(
                f"--align {mode}: the homes' reference heading is unknown for "
                f"{', '.join(bad[:5])}; --poses {poses_name} gives no heading for them "
                f"(scoring needs one)"
            )

    def visual(h, c):
        needed = set(h.tolist()) | set(c.tolist())
        return visual_compass(spectra_fn(needed), h, c)

    yaw = model = inliers = None
    if pair_data:  # the pairs' verification, reported in every mode (matched methods use it)
        yaw, model, inliers = pair_estimates(pair_data, home, current)
    graph = None
    if pair_data and np.isfinite(column).any() and mode != "compass":
        order = np.argsort(dataset.t, kind="stable") if np.isfinite(dataset.t).all() else None
        travel = travel_directions(
            pair_data, np.arange(len(dataset)) if order is None else order, alignment_settings
        )
        graph = pair_graph(
            len(dataset),
            home,
            current,
            yaw,
            model,
            inliers,
            column,
            alignment_settings,
            travel,
            "travel" if dataset.meta.heading_source == TRAVEL_SOURCE else "auto",
        )
    if both:
        alignment = align_both(
            home, current, alignment_settings, column, yaw, model, inliers, graph
        )
        ref = np.where(np.isfinite(graph.heading_rad[home]), graph.heading_rad[home], ref)
        return alignment, ref
    alignment = align_pairs(
        mode, home, current, alignment_settings, headings, yaw, model, inliers, visual
    )
    if model is not None:
        if mode != "features":
            alignment.model, alignment.n_inliers = model, inliers
        alignment.compass_disagreement_rad = compass_disagreement_rad(
            home, current, yaw, model, column
        )
        alignment.images_decide = images_decide(model, inliers, alignment_settings)
        alignment.graph = graph
    return alignment, ref


def not_aligned_warning(mode: str, alignment: PairAlignment, alignment_settings) -> str | None:
    """The one-line warning about pairs the alignment abstained on, or None."""
    n_not = int((~alignment.aligned).sum())
    if not n_not:
        return None
    a = alignment_settings
    why = [f"fewer than {a.min_inliers} feature inliers"] if mode == "features" else []
    if mode == "both":
        why = ["no verified rotation of their own and no heading from the pair graph"]
    if mode == "visual" or a.visual_fallback:
        why.append(f"a visual compass confidence under {a.visual_min_confidence:.2f}")
    return (
        f"align {mode}: {n_not} of {len(alignment.aligned)} pairs not aligned "
        f"({' and '.join(why)}); methods that need the rotation give no direction there "
        f"(aligned=0 in pairs.csv)"
    )


def build_pairset(
    mode: str, home, current, alignment: PairAlignment, features, pair_data=None, panoramas=None
) -> PairSet:
    """The PairSet every method answers.

    Parameters
    ----------
    mode : the alignment mode (``features``: the models' full rotations and translations join
        the PairSet, as the epipolar method uses them; ``both``: the rotations only where
        the alignment took the pair's own, :func:`~alvimg.pairs.both.pair_models_used`)
    home, current : ndarray of int, shape (P,)
    alignment : PairAlignment of those pairs; not-aligned pairs keep a finite placeholder
        yaw, and their methods' answers are masked.
    features : list of Features or None, per capture
    pair_data : alvimg.pairs.cache.PairStore, optional
        The verified pairs (None: no matches; methods that need them are not run).
    panoramas : alvimg.homing.PanoramaStore, optional (holistic methods)
    """
    delta = np.where(alignment.aligned, alignment.delta_rad, 0.0)
    if pair_data is not None:
        mp, mh, mc = match_arrays(home, current, pair_data)
    else:
        mp = mh = mc = np.zeros(0, np.intp)
    pairs = PairSet(home, current, delta, features, mp, mh, mc, aligned=alignment.aligned)
    if mode in ("features", "both") and pair_data is not None:
        pairs.home_from_current, pairs.translation_home = pair_models(home, current, pair_data)
        if mode == "both":
            pairs.home_from_current, pairs.translation_home = pair_models_used(
                alignment, pairs.home_from_current, pairs.translation_home
            )
    pairs.panoramas = panoramas
    return pairs


def current_headings(mode: str, home_heading, delta, reference_current, heading_deg) -> np.ndarray:
    """The current views' reference heading (rad, (P,)): what orientation-invariant methods
    answer in. Where world bearings hang on the heading column ``heading_deg``
    (:func:`~alvimg.pairs.decide.compass_anchored`: compass, truth, ``both`` with a
    heading column) the home's plus the alignment's yaw; otherwise the truth's own heading
    where known."""
    if compass_anchored(mode, heading_deg):
        return home_heading + delta
    ref = np.asarray(reference_current, dtype=float)
    return np.where(np.isfinite(ref), ref, home_heading + delta)


@dataclass(frozen=True)
class WalkGrid:
    """Where the return-ratio agents walk (:func:`alvimg.scoring.walk_pairs`: memory and
    time in the scored pairs, not homes x captures)."""

    xy: np.ndarray  # (G, 2) positions of the grid's captures (metres)
    homes: np.ndarray  # (K,) grid index of each home
    current: np.ndarray  # (P,) grid index of each pair's current view
    spacing_m: float | None = None  # the grid spacing (None: from xy)


@dataclass(frozen=True)
class ScoringTruth:
    """What the methods' answers are scored against, per pair."""

    home_list: np.ndarray  # (K,) capture index of each home
    home: np.ndarray  # (P,) home capture of each pair
    current: np.ndarray  # (P,) current capture of each pair
    truth_rad: np.ndarray  # (P,) true compass bearing towards home
    distance_m: np.ndarray  # (P,) distance between the pair's captures
    true_heading_deg: np.ndarray | None = None  # per capture, for a method's own compass

    @classmethod
    def of(cls, poses, home_list, home, current, true_heading_deg=None) -> ScoringTruth:
        """The truth of pairs ``(home, current)`` from the poses (positions)."""
        return cls(
            np.asarray(home_list),
            home,
            current,
            true_bearings(poses.xy, home, current),
            np.linalg.norm(poses.xy[home] - poses.xy[current], axis=1),
            true_heading_deg,
        )


def score_methods(
    names,
    start,
    home_heading,
    cur_heading,
    truth: ScoringTruth,
    walk: WalkGrid | None,
    score_settings: ScoreSettings | None = None,
    ids=None,
    clock=None,
) -> tuple[dict[str, MethodScores], dict]:
    """Every method's answers as world bearings, scored.

    Parameters
    ----------
    names : the methods, in order
    start : callable name -> (callable () -> HomingResult)
        Starts a method (e.g. on a worker pool) and returns what waits for its answer; all
        are started before the first is waited for.
    home_heading, cur_heading : ndarray (P,), reference headings (rad)
    truth : ScoringTruth
    walk : WalkGrid, or None for no return-ratio walk (rr, ca NaN)
    ids : capture ids, for the per-home entries (None: no per-home entries)
    clock : callable name -> context manager timing a method's work (start and answer)

    Returns
    -------
    scores : dict name -> MethodScores
        ``metrics``: :func:`~alvimg.scoring.abstention_metrics`, ``rr`` and ``ca``, and a
        method's own compass against ``truth.true_heading_deg`` where it has one.
    walk_used : the walk's step, radius and limit (empty without a walk)
    """
    clock = clock or (lambda name: contextlib.nullcontext())
    score_settings = ScoreSettings() if score_settings is None else score_settings
    home, current = truth.home, truth.current
    k_of_home = {int(h): k for k, h in enumerate(truth.home_list)}
    rows_k = np.array([k_of_home[int(h)] for h in home], dtype=np.intp)
    finish = {}
    for name in names:
        with clock(name):
            finish[name] = start(name)
    scores, rr_used = {}, {}
    for name in names:
        with clock(name):
            res = finish[name]()
            est, length = world_bearings(res, home_heading, cur_heading)
            valid = res.answered
            err = np.where(valid, angular_error(est, truth.truth_rad), np.nan)
            metrics = abstention_metrics(err, valid, home, truth.distance_m)
            if ids is None:
                metrics.pop("aae_per_home_deg")
            else:
                per_home = metrics["aae_per_home_deg"]
                metrics["aae_per_home_deg"] = {ids[h]: v for h, v in per_home.items()}
            if "psi_rad" in res.extra:  # the method's own compass, against the true headings
                metrics.update(
                    compass_metrics(res.extra["psi_rad"], truth.true_heading_deg, home, current)
                )
            if walk is not None:
                rr, ca, rr_used = walk_pairs(
                    walk.xy,
                    walk.homes,
                    rows_k,
                    walk.current,
                    np.where(valid, est, np.nan),
                    score_settings,
                    walk.spacing_m,
                )
                metrics["rr"] = float(rr.mean())
                metrics["ca"] = float(ca.mean())
                if ids is not None:
                    home_ids = [ids[h] for h in truth.home_list]
                    metrics["rr_per_home"] = dict(zip(home_ids, rr.tolist(), strict=True))
                    metrics["ca_per_home"] = dict(zip(home_ids, ca.tolist(), strict=True))
            scores[name] = MethodScores(
                est,
                err,
                length,
                res.n_used,
                valid,
                res.confidence,
                truth.truth_rad,
                truth.distance_m,
                metrics,
            )
    return scores, rr_used


def runnable(names, need_pairs: bool) -> list[str]:
    """The methods that run: those needing matches only where pairs were matched."""
    return [n for n in names if need_pairs or n not in MATCH_METHODS]
