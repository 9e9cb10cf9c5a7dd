"""The settings of alignment: RANSAC and its thresholds, the compass-guided verification
passes and the visual compass's image size, in one frozen dataclass
(``EvaluateSettings.alignment``, written to metrics.json)."""

from __future__ import annotations

from dataclasses import dataclass

from alvimg.validate import (
    COUNT,
    FRACTION,
    LATITUDE,
    NON_NEGATIVE,
    POSITIVE_COUNT,
    Number,
    check_numbers,
    number_rules,
)


@number_rules(
    ransac_iterations=POSITIVE_COUNT,
    rotation_threshold_deg=Number(lo=0, lo_open=True, hi=180, unit="degrees"),
    epipolar_threshold_deg=Number(lo=0, lo_open=True, hi=90, unit="degrees"),
    min_inliers=Number(lo=3, whole=True),
    rotation_preference=NON_NEGATIVE,
    rotation_min_inliers=COUNT,
    guided_ratio=Number(lo=0, lo_open=True, hi=1),
    guided_threshold_deg=Number(lo=0, lo_open=True, hi=90, unit="degrees"),
    compass_tolerance_deg=Number(lo=0, hi=180, unit="degrees"),
    guided_below=COUNT,
    guided_gain=NON_NEGATIVE,
    guided_retry_ratio=FRACTION,
    loose_ratio=FRACTION,
    loose_chance_factor=NON_NEGATIVE,
    score_subset=POSITIVE_COUNT,
    seed=Number(whole=True),
    visual_width=Number(lo=16, hi=65536, whole=True, unit="pixels"),
    visual_lat_band_deg=LATITUDE,
    visual_min_confidence=FRACTION,
)
@dataclass(frozen=True)
class AlignSettings:
    """Rotation estimation settings (features mode) and the visual compass's image size."""

    ransac_iterations: int = 300  # hypotheses per model and pair
    rotation_threshold_deg: float = 1.0  # pure-rotation inlier: angle between R a and b
    epipolar_threshold_deg: float = 0.5  # essential inlier: angle of a bearing to its plane
    min_inliers: int = 12  # fewer inliers than this: the estimate fails (visible fallback)
    # A pure rotation wins where its GRIC is lower than the essential model's
    # (alvimg.geometry.model_select), which needs about this fraction of the essential
    # inliers to fit it (the rotation hypotheses are sized for it: rotation_hypotheses).
    rotation_preference: float = 0.8
    # GRIC's noise level is estimated per pair from the essential inliers, but not below
    # this (a render's matches are nearly exact): about a tenth of a pixel at 2048 px wide.
    gric_min_sigma_deg: float = 0.02
    # A pure rotation also needs this many inliers: on a wide baseline a handful of matches on
    # distant or repeated structure fit a rotation by chance (a real pair 2.4 m apart was
    # taken for a pure rotation on 16 inliers, 145 deg wrong); every office render pair that
    # is not a rotation has essential inliers, and the rotation model never won there.
    rotation_min_inliers: int = 40
    # Compass-guided verification (where headings are given): pairs whose unguided estimate
    # fails are matched again with a looser ratio and verified against the epipolar
    # constraint with the compass rotation (only the 2-DoF translation unknown).
    guided: bool = True
    guided_ratio: float = 0.9  # Lowe ratio of the guided second matching pass
    guided_threshold_deg: float = 3.0  # epipolar inlier angle under the compass rotation
    compass_tolerance_deg: float = 15.0  # a feature yaw this far from the compass is rejected
    # ... unless the images alone verified it on at least this many inliers (0 = off: the
    # compass always wins; alvimg.pairs.decide.images_decide). evaluate: 50, except
    # with --align compass (strict).
    decisive_inliers: int = 0
    # Also try the guided pass on verified pairs with fewer inliers than this (0 = off); it
    # replaces the estimate if it agrees on the yaw and has guided_gain x its inliers.
    # evaluate turns it on (EVALUATE_ALIGNMENT: below 100, guided_ratio 0.95; measured there).
    # Here, at 50 with ratio 0.9 (alv_matched AAE, compass / features): night views against
    # day homes (office_conditions/night x office_grid) 8.8 / 8.5 -> 7.3 / 7.2 deg; at 100
    # with 0.95: 6.7 / 6.7 (at 50 with 0.95: 6.7 / 6.7; the wide-baseline office 6.6 / 7.4
    # against 5.9 / 6.7 at 100), and 6.4 / 6.4 (wide 6.1 / 6.8) with a weak pair's yaw
    # searched near its own (``near_yaw_rad``, a third of the CPU). Not from descriptor chance:
    # random correspondences among the same 0.95-ratio candidates (every tenth night x grid
    # pair) meet the guided test 5 times a pair (median; real matches 33), and adding 4
    # chance inliers a pair to the unguided matches makes alv_matched worse (8.8 -> 10.9
    # deg), not better.
    # The gain of 1.25 keeps HiSS where the looser-ratio matches add only a few inliers: on
    # tests/test_adversarial.py's 2 x 2 grid of 256 px panoramas (22-39 inliers a pair), a
    # gain of 1 made HiSS 8.2 -> 9.6 deg (mean of 6 RANSAC seeds); at 1.25 nothing there is
    # replaced, while night x grid keeps its gain (7.34 deg compass against 7.28 at 1).
    # Off in this default, and in alvimg sweep's cells, which verify without the guided
    # passes (the compass is one of the quantities a sweep disturbs: tests/test_sweep.py
    # checks that a rotation the compass does not see is still seen by features alignment,
    # which a compass-guided pass would undo).
    guided_below: int = 0
    guided_gain: float = 1.25
    # A pair that still fails after the guided pass is tried once more at this stricter
    # ratio (0 = off): fewer candidates, among which RANSAC finds a small set of inliers that
    # the looser ratio buries. evaluate: 0.9 after 0.95, measured there (night x grid
    # coverage 0.973 -> 0.982, AAE unchanged; the wide-baseline chain 0.917 -> 0.925).
    guided_retry_ratio: float = 0.0
    # Last guided pass, on pairs that still fail: every mutual nearest neighbour up to this
    # ratio (1 = no ratio test; 0 = off), verified under the compass like the guided pass.
    # Among so many candidates chance matches meet the epipolar test too (it constrains one
    # angle per match), so the pass must find loose_chance_factor x the chance level of
    # inliers (candidates x sin(epipolar_threshold)) and at least min_inliers. Measured on
    # night x grid (epipolar threshold 1 deg): random correspondences among the same
    # bearings (3 permutations of each of the 93 pairs that failed) never exceeded 2.6 x the
    # chance level; at 3 x, 60 of the 93 pairs are answered (alv_matched 8.8 deg, compass)
    # and none of the 279 permuted ones; coverage 0.922 -> 0.966.
    loose_ratio: float = 1.0
    loose_chance_factor: float = 3.0
    score_subset: int = 200  # RANSAC ranks hypotheses on at most this many matches
    seed: int = 0  # RANSAC sampling seed (estimates are reproducible)
    visual_width: int = 512  # the visual compass resamples panoramas to this width
    visual_lat_band_deg: tuple[float, float] = (-20.0, 20.0)  # rows the visual compass uses
    # A visual-compass yaw counts as aligned only at this normalised correlation or above (on
    # office_grid's 1,190 pairs: NCC >= 0.3 on 16% of them, median yaw error 4.5 deg, 1% over
    # 15 deg; all pairs: median 19.8 deg). Below it the pair is not aligned (no direction).
    visual_min_confidence: float = 0.3
    # Features mode: try the visual compass where features fail. Off: on a low-texture render
    # with 0.6-3 m spacing the fallback pairs that passed visual_min_confidence were still
    # 28 deg off on average (28 pairs); abstaining is the honest answer there.
    visual_fallback: bool = False

    def __post_init__(self) -> None:
        check_numbers(self, self.number_rules)
