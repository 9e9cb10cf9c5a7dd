"""``run_evaluate``: the recipe that scores homing over a dataset, composed of the stages.

load -> poses (the truth) -> features + match + verify (:mod:`alvimg.pairs`) -> align
(:mod:`alvimg.align`) -> home, every method (:mod:`alvimg.homing`, cached by
:mod:`alvimg.homing.run`) -> score (:mod:`alvimg.scoring`) -> ``pairs.csv``,
``metrics.json``, ``report.md`` + figures (:mod:`alvimg.report`). With ``homes_from``, the
homes come from another dataset (:mod:`alvimg.homes_from`); the table of every condition
against every other is :mod:`alvimg.cross_conditions`; the run in words (the alignment
summary, the printed summary) is :mod:`alvimg.summary`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from alvimg import store
from alvimg.align import ALIGN_MODES
from alvimg.bodymask import apply_body_mask
from alvimg.compass_health import compass_health
from alvimg.dataset import Dataset
from alvimg.earlier_run import check_earlier_run
from alvimg.errors import AlvimgError, DatasetError
from alvimg.features import FeatureSettings
from alvimg.geometry.settings import AlignSettings
from alvimg.homes_from import cross_dataset
from alvimg.homing import (
    DEFAULT_METHODS,
    GEOMETRIC_METHODS,
    IMAGE_METHODS,
    MATCH_METHODS,
    METHODS,
    resolve_methods,
)
from alvimg.pairs.matching import MatchSettings
from alvimg.pairs.pipeline import (
    MIN_KEYPOINTS,
    FeaturesAndPairs,
    PairSelection,
    features_and_pairs,
    normalise_feature_scales,
)
from alvimg.pairs.regraph import reverify_under_graph
from alvimg.pairs.select import SelectionSettings, select_run_pairs
from alvimg.pairs_csv import write_pairs_csv
from alvimg.parallel import LazyPool, default_workers
from alvimg.recipe import (
    ScoringTruth,
    WalkGrid,
    align_scored_pairs,
    build_pairset,
    current_headings,
    not_aligned_warning,
    runnable,
    score_methods,
)
from alvimg.scoring import ScoreSettings
from alvimg.store import cache_root
from alvimg.summary import align_summary
from alvimg.truth import (
    Poses,
    median_spacing,
    poses_for_dataset,
    position_sd_m,
    true_headings_deg,
)
from alvimg.utils import (
    StageTimer,
    atomic_write_json,
    logger,
    progress,
    remove_stale_temporaries,
)
from alvimg.validate import POSITIVE_METRES, check_numbers, number_rules

# evaluate's defaults, measured on office_grid and a second rendered office (seed 11), both
# 1024 x 512: SIFT without its upsampled octave at a lower contrast threshold (about 900
# coarser keypoints instead of 1,900; a third of the extraction time and of the matching)
# homes as well or better with alv_matched, with compass and with feature alignment, once the
# essential-matrix threshold allows for the coarser keypoints' localisation (0.5 -> 1 deg).
# Where headings are given, every pair with fewer than 100 inliers is also matched at a
# looser ratio (0.95) and verified under the compass (AlignSettings.guided_below): more of the
# landmarks two views share are matched, and the matched ALV is the better for it. Measured
# with tools/bench_conditions.py (alv_matched AAE, compass / features; off -> on): office_grid
# 4.77 / 4.39 -> 4.27 / 3.91 deg; night views against office_grid homes 8.77 / 8.49 ->
# 6.45 / 6.42; the wide-baseline furnished office 7.48 / 8.05 -> 6.11 / 6.89; no case worse.
# A pair that fails the guided pass at 0.95 is tried again at 0.9 (guided_retry_ratio):
# night x grid coverage 0.973 -> 0.982 at the same AAE, the wide chain 0.917 -> 0.925.
# It costs about 0.6 s of CPU on office_grid's 595 pairs (matching and verification 3.7 ->
# 4.3 s single-threaded), about 1 s in tools/bench_evaluate.py's cold run (11.5-11.7 ->
# 12.5-12.6 s CPU over the processes, measured in turn in one window).
# A pair verified by the images alone on 50 inliers or more keeps its rotation where the
# compass disagrees (alvimg.pairs.decide.images_decide; not under --align compass). On the
# 5 x 4 render at 512 px (alvimg render office --nx 5 --ny 4 --width 512 --seed 7) with a
# compass of 3 deg noise and 6 of 20 captures 25-40 deg off, under --align both: 110 pairs
# kept their rotation against the compass (29 inliers and up: the weaker ones after the
# second round under the pair graph's headings), at most 0.72 deg from the true yaw.
EVALUATE_FEATURES = FeatureSettings(first_octave=0, contrast_threshold=0.016)
# Every extracted keypoint is matched (the extractor keeps the strongest 3000): capping the
# matching at MatchSettings' 1500 threw away half of a real 2048 px panorama's keypoints. On
# the garden walk (real, forward, scored against alvimg poses; --align features) coverage
# 0.89 -> 0.93, alv_matched AAE 14.9 -> 12.5 deg, median inliers 116 -> 182; 8000 keypoints
# extracted and matched: 0.95, not taken (2.7 x the matching CPU). office_grid's renders have
# under 1000 keypoints a panorama: their figures are unchanged.
EVALUATE_MATCHING = MatchSettings(max_features=0)
EVALUATE_ALIGNMENT = AlignSettings(
    epipolar_threshold_deg=1.0,
    guided_below=100,
    guided_ratio=0.95,
    guided_retry_ratio=0.9,
    decisive_inliers=50,  # alvimg.pairs.decide.images_decide (not with --align compass)
)


@number_rules(same_spot_m=POSITIVE_METRES)
@dataclass(frozen=True)
class EvaluateSettings:
    """Everything that determines the results of ``alvimg evaluate``; written to metrics.json."""

    align: str = "both"  # both | compass | visual | features | none | truth
    # The headline homing method. alv_layout (the matched ALV, its landmark layout's bias
    # undone) since it beat alv_matched in every case measured: garden walk AAE 12.5 -> 2.7
    # deg, office_grid 3.9 -> 1.3, every row of tools/bench_conditions.py (docs/conditions.md).
    method: str = "alv_layout"
    methods: tuple[str, ...] = DEFAULT_METHODS  # methods scored side by side ("all" = every one)
    home: str | None = None  # one home capture id; None = every capture is a home in turn
    poses: str = "given"  # given (captures.csv) | colmap | path of a poses.csv
    field_home: str | None = None  # home drawn in the vector-field figure (default: central)
    features: FeatureSettings = field(default_factory=lambda: EVALUATE_FEATURES)  # SIFT
    matching: MatchSettings = field(default_factory=lambda: EVALUATE_MATCHING)  # descriptors
    alignment: AlignSettings = field(default_factory=lambda: EVALUATE_ALIGNMENT)  # rotations
    score: ScoreSettings = field(default_factory=ScoreSettings)  # return-ratio agent
    figures: bool = True  # write the report's figures
    homes_from: str | None = None  # take the homes from this dataset (cross-condition)
    same_spot_m: float = 0.05  # homes_from pairing tolerance; closer pairs are left out
    selection: SelectionSettings = field(default_factory=SelectionSettings)  # the pairs scored

    def __post_init__(self) -> None:
        if self.align not in ALIGN_MODES:
            raise AlvimgError(f"--align {self.align!r} is not one of {', '.join(ALIGN_MODES)}")
        if self.method not in METHODS:  # one method: 'all' and 'default' belong to --methods
            raise AlvimgError(
                f"--method {self.method!r} is not a homing method; one of: {', '.join(METHODS)}"
            )
        methods = resolve_methods((self.method, *resolve_methods(self.methods)))
        object.__setattr__(self, "methods", methods)
        check_numbers(self, self.number_rules)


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
            position_sd_m=position_sd_m(dataset),
        )
    if poses == "colmap":
        try:
            from alvimg.poses import ensure_poses
        except ImportError as exc:
            raise AlvimgError(f"--poses colmap needs alvimg.poses ({exc})") from None
        own = poses_cache_folder(cache_dir, [dataset.root])
        return poses_for_dataset(ensure_poses(dataset.root, own), dataset)
    return poses_for_dataset(poses, dataset)


def poses_cache_folder(cache_dir, roots) -> Path:
    """The folder of the COLMAP run over the datasets ``roots`` (one, or several reconstructed
    jointly) in the stage cache.

    The cache folder is shared by every dataset: each dataset's (or joint set's) COLMAP run
    gets a folder of its own in it (the poses stage checks its content), so that two datasets
    never take turns overwriting one reconstruction or resume from each other's matches.
    """
    folder = store.key("poses-folder", 1, None, [str(Path(r).resolve()) for r in roots], "", 10)
    return Path(cache_dir) / f"poses-{folder}"


@dataclass
class EvaluateResult:
    """What :func:`run_evaluate` produced; ``metrics`` is the content of metrics.json."""

    out_dir: Path
    metrics: dict
    pairs_csv: Path
    report: Path | None


def default_out_dir(dataset_name: str) -> Path:
    return Path(f"{dataset_name}_eval")  # relative: printed paths read as the user typed them


@dataclass(frozen=True)
class ScoredPairs:
    """The ordered (home, current) pairs a run scores, and what was left out."""

    home_list: np.ndarray  # (K,) capture indices of the homes
    current_list: np.ndarray  # (N,) capture indices of the usable current views
    home: np.ndarray  # (P,) home capture of each pair
    current: np.ndarray  # (P,) current capture of each pair
    n_same_spot: int  # pairs left out: both captures at one spot (no true bearing)


def _open(source, settings, out_dir, cache_dir):
    """The dataset (merged with the homes' for ``homes_from``), its homes count and folders."""
    from alvimg.loading import open_source

    dataset = source if isinstance(source, Dataset) else open_source(source)
    out_dir = Path(out_dir) if out_dir is not None else default_out_dir(dataset.name)
    n_homes = None  # cross-condition: captures 0 .. n_homes - 1 are the homes
    cache_dir = cache_root(cache_dir)
    for folder, option in ((out_dir, "--out"), (cache_dir, "--cache")):
        if folder.exists() and not folder.is_dir():
            raise AlvimgError(f"{option} {folder}: exists and is not a folder")
    remove_stale_temporaries(out_dir, cache_dir)
    joint = None  # --homes-from with --poses colmap: both datasets' poses in one frame
    if settings.homes_from is not None:
        homes_source = open_source(settings.homes_from)
        if settings.poses == "colmap":
            try:
                from alvimg.poses.joint import joint_poses
            except ImportError as exc:
                raise AlvimgError(f"--poses colmap needs alvimg.poses ({exc})") from None
            folder = poses_cache_folder(cache_dir, [homes_source.root, dataset.root])
            joint = joint_poses(homes_source, dataset, folder)
        dataset, n_homes = cross_dataset(
            dataset, homes_source, settings.same_spot_m, all_homes=joint is not None
        )
    if len(dataset) < 2:
        raise DatasetError(
            f"{dataset.root}: only {len(dataset)} capture; homing needs at least two"
        )
    return dataset, n_homes, out_dir, cache_dir, joint


def _only_home(settings, dataset, n_homes) -> int | None:
    """The capture index of ``--home`` (a cross-condition home also by its own id), or None."""
    if settings.home is None:
        return None
    home_id = settings.home
    if n_homes is not None and home_id not in dataset.ids[:n_homes]:
        home_id = next((c for c in dataset.ids[:n_homes] if c.endswith(f":{home_id}")), home_id)
    return dataset.index(home_id)


def _usable(found: FeaturesAndPairs, dataset, poses, warnings: list[str]) -> np.ndarray:
    """Captures with features (enough keypoints; scales normalised) and a known position."""
    features = found.features
    for i, msg in sorted(found.problems.items()):
        warnings.append(f"skipped {dataset.ids[i]}: {msg}")
    for i, f in enumerate(features):
        if f is not None and len(f) < MIN_KEYPOINTS:
            warnings.append(
                f"skipped {dataset.ids[i]}: {dataset.image_path(i)}: only {len(f)} SIFT "
                f"keypoints (featureless or blank panorama)"
            )
            features[i] = None
    warnings += normalise_feature_scales(dataset, features)
    has_features = np.array([f is not None for f in features])
    for i in np.flatnonzero(~poses.ok & has_features):
        warnings.append(f"left out {dataset.ids[i]}: no position from {poses.source}")
    for w in warnings:
        logger.warning(w)
    usable = has_features & poses.ok
    if usable.sum() < 2:
        raise DatasetError(
            f"{dataset.root}: {int(usable.sum())} usable capture(s) (with an image that has "
            f"features and a known position); homing needs at least two"
            + (f". First problem: {warnings[0]}" if warnings else "")
        )
    return usable


def _scored_pairs(
    settings, dataset, poses, usable, n_homes, home_only, warnings, chosen=None
) -> ScoredPairs:
    """Every home with every other usable capture (cross-condition: with every current view),
    or the ``chosen`` pairs (``settings.selection``) of usable captures, leaving out pairs at
    one spot."""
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
    if chosen is None:
        hh, cc = np.meshgrid(home_list, cap, indexing="ij")
    else:  # the homes and current views that have selected pairs of usable captures
        hh, cc = (a[usable[chosen[0]] & usable[chosen[1]]] for a in chosen)
        if home_only is not None and not len(hh):
            raise DatasetError(f"--home {settings.home}: no selected pair with that home")
        home_list, cap = np.unique(hh), np.unique(cc)
    keep = hh != cc
    # Two captures at one place have no true bearing between them: such pairs are not scored
    # (in a cross-condition run: each home and the current view at its own spot).
    gap = np.linalg.norm(poses.xy[hh] - poses.xy[cc], axis=-1)
    same_place = keep & (gap < settings.same_spot_m)
    if poses.spot is not None:  # a camera that stood still (poses.csv's same_spot)
        same_place |= keep & (poses.spot[hh] == poses.spot[cc]) & (poses.spot[hh] != "")
    n_same_spot = int(same_place.sum())
    if n_same_spot and n_homes is None:
        example = f"{dataset.ids[hh[same_place][0]]} and {dataset.ids[cc[same_place][0]]}"
        warnings.append(
            f"left out {n_same_spot} of {int(keep.sum())} pair(s) whose two captures share one "
            f"position (closer than {settings.same_spot_m} m, or one spot in the poses file: no "
            f"true bearing), e.g. {example}"
        )
        logger.warning(warnings[-1])
    keep &= ~same_place
    if not keep.any():
        raise DatasetError(
            f"{dataset.root}: no pair of usable captures at two different positions; homing "
            f"is scored against the bearing between them"
        )
    return ScoredPairs(home_list, cap, hh[keep], cc[keep], n_same_spot)


def _align(settings, dataset, poses, sp: ScoredPairs, pair_data):
    """The pairs' alignment (:func:`alvimg.recipe.align_scored_pairs`), reading panoramas
    only if needed; the not-aligned pairs' warning is logged."""
    from alvimg.align import visual_compass_spectra
    from alvimg.loading import read_image

    def spectra(needed):
        # Only the panoramas that the visual compass compares are read (a fallback needs few).
        images = [None] * len(dataset)
        for i in progress(sorted(needed), total=len(needed), desc="visual compass"):
            images[i] = read_image(dataset.image_path(i))
        blank = np.zeros_like(next(im for im in images if im is not None))
        return visual_compass_spectra(
            [blank if im is None else im for im in images], dataset.projection, settings.alignment
        )

    alignment, ref = align_scored_pairs(
        settings.align,
        settings.alignment,
        dataset,
        poses,
        sp.home,
        sp.current,
        pair_data,
        spectra,
        settings.poses,
    )
    warning = not_aligned_warning(settings.align, alignment, settings.alignment)
    if warning:
        logger.warning(warning)
    return alignment, ref


def _pair_set(settings, dataset, sp: ScoredPairs, alignment, found, need_pairs):
    """The :class:`~alvimg.homing.PairSet` every method answers, and its content digest."""
    from alvimg.homing.run import pairs_digest, panorama_store

    panoramas = (
        panorama_store(dataset) if any(m in IMAGE_METHODS for m in settings.methods) else None
    )
    pairs = build_pairset(
        settings.align,
        sp.home,
        sp.current,
        alignment,
        found.features,
        found.pair_data if need_pairs else None,
        panoramas,
    )
    # What the methods' answers depend on besides the PairSet's arrays.
    content = [
        None if f is None else (found.feature_keys.get(i), f.width)
        for i, f in enumerate(found.features)
    ]
    return pairs, pairs_digest(pairs, content)


def _score_methods(settings, dataset, poses, sp, pairs, digest, home_heading, n_homes, ctx):
    """Every method's answers and scores: name -> MethodScores, and the RR walk's settings."""
    from alvimg.homing.run import start_homing_result

    cur_heading = current_headings(
        settings.align,
        home_heading,
        pairs.delta_rad,
        poses.heading_rad[sp.current],
        dataset.heading_deg,
    )
    truth = ScoringTruth.of(poses, sp.home_list, sp.home, sp.current, true_headings_deg(dataset))
    walk = None
    if len(sp.current_list) >= 3:
        # The grid's spacing from the current views (cross-condition homes sit on top of them).
        spacing = median_spacing(poses.xy[sp.current_list]) if n_homes is not None else None
        walk = WalkGrid(poses.xy, sp.home_list, sp.current, spacing)
    # Methods that run on the workers (epipolar) start first; the others are computed and
    # scored here meanwhile. A method's time is what it kept this loop waiting.
    return score_methods(
        runnable(settings.methods, ctx.need_pairs),
        lambda name: start_homing_result(name, pairs, ctx.cache_dir, digest, ctx.pool),
        home_heading,
        cur_heading,
        truth,
        walk,
        settings.score,
        ids=dataset.ids,
        clock=lambda name: ctx.timer(f"method_{name}"),
    )


@dataclass(frozen=True)
class _Run:
    """What the stages of one run share: its timer, cache, pool and whether pairs are matched."""

    timer: StageTimer
    cache_dir: Path
    pool: object
    need_pairs: bool


def scoring_headings(settings: EvaluateSettings, dataset: Dataset, poses: Poses) -> str:
    """Where the homes' headings come from, which turn each answer into a world bearing to
    score: compass error there enters every score, so the summary says which they are."""
    if settings.align == "compass":
        return "the heading column (the compass, as --align compass aligns with it)"
    if settings.align == "truth":
        return "the true headings (--align truth)"
    if settings.align == "both" and np.isfinite(dataset.heading_deg).any():
        return "the pair graph (anchored to the heading column's mean)"
    if settings.poses != "given":
        made_by = " (COLMAP)" if settings.poses == "colmap" else ""
        return f"{poses.source}{made_by}"
    if "heading_true" in dataset.extra:
        return "the heading_true column (ground truth)"
    if true_headings_deg(dataset) is not None:
        return "the heading column (ground truth: heading_source in dataset.json)"
    return "the heading column (a compass: no heading_true column, so its error enters every score)"


def _truth_summary(poses: Poses, truth_sd_deg: np.ndarray, methods: list[str]) -> dict:
    """metrics.json's ``truth``: where it came from, how sure it is, what it cannot check."""
    known = truth_sd_deg[np.isfinite(truth_sd_deg)]
    geometric = [m for m in methods if m in GEOMETRIC_METHODS]
    return {
        "source": poses.source,
        "recovered_from_images": poses.recovered_from_images,
        "length_unit": poses.length_unit,  # "m", or "spacing": the capture spacing (no scale)
        # Against poses recovered from these images' own matches a geometric method agrees
        # with the structure from motion that made them: self-consistency, not accuracy.
        "self_consistency_only": geometric if poses.recovered_from_images else [],
        "bearing_sd": "reconstruction covariance"
        if poses.pair_sd_deg
        else "position_sd"
        if poses.position_sd_m is not None
        else None,
        "n_pairs_with_sd": int(len(known)),
        "bearing_sd_deg_median": float(np.median(known)) if len(known) else None,
        "bearing_sd_deg_p90": float(np.percentile(known, 90)) if len(known) else None,
    }


def _metrics(
    settings, dataset, poses, sp, n_homes, scores, rr_used, alignment, warnings, cache_dir
):
    """The content of ``metrics.json`` (timings are added at the end of the run)."""
    return {
        "dataset": {
            "name": dataset.name,
            "root": str(dataset.root),
            "n_captures": len(dataset),
            "n_used": int(len(sp.current_list)),
            "projection": dataset.projection.to_json(),
        },
        "homes_from": None
        if n_homes is None
        else {"root": str(Path(settings.homes_from)), "n_homes": int(len(sp.home_list))},
        "n_same_spot": sp.n_same_spot,
        "pair_selection": {
            **asdict(settings.selection),
            "description": settings.selection.describe(),
            "n_pairs": int(len(sp.home)),
            "n_homes": int(len(sp.home_list)),
        },
        "poses": poses.source,
        "scoring_headings": scoring_headings(settings, dataset, poses),
        "align": settings.align,
        "method": settings.method,
        "homes": [dataset.ids[h] for h in sp.home_list],
        "methods": {name: s.metrics for name, s in scores.items()},
        "return_ratio": rr_used,
        "align_summary": align_summary(
            settings.align, alignment, settings.alignment.compass_tolerance_deg
        ),
        "compass_health": None
        if alignment.graph is None
        else compass_health(
            dataset.ids,
            np.deg2rad(dataset.heading_deg),
            alignment.graph,
            np.concatenate([sp.home, sp.current]),
        ),
        "warnings": warnings,
        "settings": asdict(settings),
        "cache_dir": str(cache_dir),
    }


def run_evaluate(
    source,
    settings: EvaluateSettings = EvaluateSettings(),
    out_dir: str | Path | None = None,
    cache_dir: str | Path | None = None,
    workers: int | None = None,
    executor=None,
    overwrite: bool = False,
) -> EvaluateResult:
    """Score homing over a dataset and write ``pairs.csv``, ``metrics.json`` and the report.

    Parameters
    ----------
    source : a dataset folder, its captures.csv, a folder of GPano photos, a Dataset, or a
        list of photo paths (see :func:`alvimg.loading.open_source`).
    settings : :class:`EvaluateSettings`.
    out_dir : output folder (default ``./<dataset name>_eval``).
    cache_dir : stage cache (default :func:`alvimg.store.cache_root`: the user's cache folder,
        shared by every output folder; inputs are never written).
    workers : processes for features, matching and epipolar (default: every core).
    executor : run those on this executor instead (a Dask cluster).
    overwrite : replace an earlier run in ``out_dir`` made of other inputs or settings (without
        it that is an error; a rerun of the same run resumes).
    """
    timer = StageTimer()
    with timer("load"):
        dataset, n_homes, out_dir, cache_dir, joint = _open(source, settings, out_dir, cache_dir)
        if not overwrite:
            check_earlier_run(out_dir, dataset, settings)
        # Camera-riding content (an operator, a robot's body) is masked like a black band.
        requested_mask = settings.features.mask
        features, body = apply_body_mask(dataset, settings.features, out_dir, cache_dir)
        settings = replace(settings, features=features)
    with timer("poses"):
        poses = joint if joint is not None else load_poses(dataset, settings.poses, cache_dir)
    warnings: list[str] = []
    need_pairs = settings.align in ("features", "both") or any(
        m in MATCH_METHODS for m in settings.methods
    )
    home_only = _only_home(settings, dataset, n_homes)
    chosen = None  # the selected pairs, matched and scored instead of every pair
    if settings.selection.active:
        chosen = select_run_pairs(
            settings.selection, dataset, poses.xy, poses.ok, n_homes, home_only
        )
    preload = None
    if settings.figures:
        import threading

        from alvimg.report import preload as preload_report

        # matplotlib's import overlaps the workers instead of adding to the serial tail.
        preload = threading.Thread(target=preload_report, daemon=True)
    # One pool for features, matching and the methods that use one (forked when needed).
    pool = LazyPool(workers) if executor is None else executor
    ctx = _Run(timer, cache_dir, pool, need_pairs)
    try:
        if chosen is not None:  # only the selected pairs' captures are read
            indices = np.unique(np.concatenate(chosen)).tolist()
        elif n_homes is not None and home_only is not None:
            # One cross-condition home: the other homes' images are not read.
            indices = [home_only, *range(n_homes, len(dataset))]
        else:
            indices = None
        reading = PairSelection(
            poses.ok if need_pairs else None,
            home_only,
            None if n_homes is None else (lambda i, j: i < n_homes <= j),
            indices,
            chosen,
        )
        found = features_and_pairs(
            dataset,
            settings,
            cache_dir,
            reading,
            workers,
            executor=pool,
            started=preload.start if preload is not None else None,
        )
        timer.add("features", found.t_features)
        timer.add("match", found.t_match)
        usable = _usable(found, dataset, poses, warnings)
        sp = _scored_pairs(settings, dataset, poses, usable, n_homes, home_only, warnings, chosen)
        if settings.align in ("features", "both"):
            with timer("match"):  # undecided pairs again, under the pair graph's rotation
                reverify_under_graph(
                    dataset, settings, cache_dir, found.pair_data, sp.home, sp.current, pool
                )
        with timer("align"):
            alignment, home_heading = _align(settings, dataset, poses, sp, found.pair_data)
        with timer("home_score"):
            pairs, digest = _pair_set(settings, dataset, sp, alignment, found, need_pairs)
            scores, rr_used = _score_methods(
                settings, dataset, poses, sp, pairs, digest, home_heading, n_homes, ctx
            )
    finally:
        pool.shutdown()
    with timer("write"):
        out_dir.mkdir(parents=True, exist_ok=True)
        truth_sd = poses.bearing_sd_deg(dataset.ids, sp.home, sp.current)
        pairs_csv = write_pairs_csv(
            out_dir / "pairs.csv", dataset, settings.align, sp, pairs, alignment, scores, truth_sd
        )
    metrics = _metrics(
        settings, dataset, poses, sp, n_homes, scores, rr_used, alignment, warnings, cache_dir
    )
    # The settings above hold the mask in effect (body_mask.png where one was found); the
    # user's own --mask is kept here, so a rerun is recognised as the same run.
    metrics["body_mask"] = None if body is None else {**body.summary(), "mask": requested_mask}
    metrics["truth"] = _truth_summary(poses, truth_sd, list(scores))
    report = None
    if settings.figures:
        from alvimg.report import ReportData, write_report

        with timer("report"):
            if preload is not None and preload.ident is not None:  # it was started
                preload.join()
            data = ReportData(
                dataset, poses, sp.home_list, sp.home, sp.current, scores, metrics, settings
            )
            report = write_report(
                out_dir, data, workers=default_workers() if workers is None else workers
            )
    timer.add("total", timer.elapsed())
    metrics["timings_s"] = timer.seconds
    atomic_write_json(out_dir / "metrics.json", metrics)
    return EvaluateResult(out_dir, metrics, pairs_csv, report)
