"""Online homing for a running robot: a home snapshot kept in memory, one direction per frame.

:class:`HomingAgent` extracts the home panorama's features once; each call on a current
panorama costs one feature extraction plus matching and a small RANSAC. It composes the
stages of :mod:`alvimg.features`, :mod:`alvimg.pairs`, :mod:`alvimg.align` and
:mod:`alvimg.homing`: the same code ``alvimg evaluate`` scores, run on one pair.

Alignment (``OnlineSettings.align``) gives ``delta = heading_current - heading_home``:

- ``compass``: both headings given by the caller (e.g. an IMU);
- ``features``: RANSAC rotation from matched SIFT bearings, falling back to the visual
  compass when it fails;
- ``visual``: the rotational image-difference compass;
- ``none``: delta = 0;
- ``auto`` (default): ``compass`` when both headings are known, else ``features``.

:func:`alvimg.replay.replay` runs an agent along a whole log or dataset.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from alvimg.align import align_pairs, visual_compass, visual_compass_spectra
from alvimg.alv import PARALLAX_T2, homing_direction, parallax_t2
from alvimg.bodymask import BodyMaskSettings, StaticVotes, mask_features
from alvimg.conventions import (
    Projection,
    wrap_2pi,
    wrap_pi,
)
from alvimg.errors import AlvimgError
from alvimg.evaluate import EVALUATE_ALIGNMENT, EVALUATE_FEATURES, EVALUATE_MATCHING
from alvimg.features import FeatureSettings, extract_features
from alvimg.geometry.settings import AlignSettings
from alvimg.homing import (
    IMAGE_METHODS,
    MATCH_METHODS,
    METHOD_INFO,
    METHODS,
    PanoramaStore,
)
from alvimg.pairs.cache import PairStore
from alvimg.pairs.decide import verification_settings
from alvimg.pairs.matching import MatchSettings
from alvimg.pairs.verify import match_and_verify
from alvimg.recipe import build_pairset

ONLINE_ALIGN = ("auto", "compass", "features", "visual", "none")


@dataclass(frozen=True)
class OnlineSettings:
    """How the agent extracts, aligns and homes.

    Features, matching and alignment are ``alvimg evaluate``'s (``EVALUATE_FEATURES``,
    ``EVALUATE_MATCHING``, ``EVALUATE_ALIGNMENT``: SIFT without the upsampled octave at
    contrast 0.016, every keypoint matched, the compass-guided passes where headings are
    given), except that panoramas narrower than ``upsample_below_px`` get SIFT's 2x-upsampled
    first octave back (:meth:`for_width`). The rule is one of SIFT's scale: the upsampled
    octave at W px samples as finely as octave 0 at 2W, so below 2048 px it restores the
    finest scale that octave 0 has at 2048, where on the real frames octave 0 does better.

    Measured with ``alvimg.replay.replay`` from every home, ``alv_layout``, features
    alignment (the dataset's headings passed, so the guided passes run: the garden's from
    ``alvimg poses``); mean error deg / coverage (AAE90: abstentions as 90), (a) the library's
    defaults (``FeatureSettings()`` etc.), (b) evaluate's, (c) these:

    ==================================  =================  =================  =================
    set (working width)                 (a)                (b)                (c)
    ==================================  =================  =================  =================
    rendered 3 x 3 grid (256 px)        2.02 / 1.00        2.18 / 0.99        1.90 / 1.00
    rendered 3 x 3 office (512 px)      2.00 / 1.00        2.06 / 1.00        1.95 / 1.00
    rendered 50-capture walk (512 px)   2.31 / 0.986       2.10 / 0.973       2.10 / 0.9996
    rendered street walk (1024 px)      1.44 / 1.00        1.50 / 1.00        1.38 / 1.00
    datasets/office_grid (1024 px)      2.07 / 0.997       2.11 / 0.999       2.05 / 1.00
    real garden walk, read at 512 px    5.7 / 0.90 (14.3)  3.6 / 0.75 (25.2)  2.8 / 0.93 (8.8)
    real garden walk, read at 1024 px   4.2 / 0.91 (12.0)  2.8 / 0.92 (9.7)   3.2 / 0.98 (5.2)
    real garden walk (2048 px)          16.3 / 0.82 (29.7) 2.7 / 0.97 (5.7)   2.7 / 0.97 (5.7)
    ==================================  =================  =================  =================

    (the garden against ``alvimg poses``; at 2048 px evaluate's settings with the upsampled
    octave err 6.3 / 0.94, AAE90 11.1). Under compass alignment (c) against (a): grid 1.95
    against 2.01, office 1.98 / 2.12, walk 1.91 / 2.53 (coverage 0.9996 / 0.986), street 1.05 /
    1.16, office_grid 1.80 / 1.88 (coverage 1.00 / 0.997), the garden (headings from ``alvimg
    poses``) 2.66 / 15.4 (0.97 / 0.82). Per frame, extraction + matching and homing (ms, min of 5, a loaded 2-core machine),
    (a) -> (c): 256 px 12 + 6 -> 14 + 3; 512 px 51 + 8 -> 59 + 10; 1024 px 169 + 12 -> 267 +
    45 (street: 2,041 keypoints against 1,134; every one matched); 2048 px 1171 + 19 -> 349
    + 65 (the garden: octave 0, a third of the extraction).

    The method is evaluate's headline, ``alv_layout`` (the matched ALV with its landmark
    layout's bias undone). Replayed from every home, under compass and under features
    alignment, it errs less than ``alv_matched`` on every set measured: mean 1.2-2.3 deg
    against 2.9-9.8 on the rendered sets above (library defaults); on the garden 2.7 against
    12.4 with evaluate's settings.
    """

    method: str = "alv_layout"  # homing method, a key of alvimg.homing.METHODS
    align: str = "auto"  # auto | compass | features | visual | none
    features: FeatureSettings = field(default_factory=lambda: EVALUATE_FEATURES)  # SIFT
    matching: MatchSettings = field(default_factory=lambda: EVALUATE_MATCHING)  # descriptors
    alignment: AlignSettings = field(default_factory=lambda: EVALUATE_ALIGNMENT)  # RANSAC
    # Panoramas narrower than this (at the working width, after features.max_width) are
    # detected with SIFT's 2x-upsampled first octave (first_octave=-1), so that the finest
    # SIFT scale is never coarser than octave 0's at this width (0 = never upsample).
    upsample_below_px: int = 2048
    # Camera-riding content, found over the frames the agent has seen (home and currents)
    # while features.auto_mask is on; a short history keeps each frame's cost bounded.
    body_mask: BodyMaskSettings = field(default_factory=lambda: BodyMaskSettings(max_frames=12))

    def __post_init__(self) -> None:
        if self.align not in ONLINE_ALIGN:
            raise AlvimgError(f"align={self.align!r} is not one of {', '.join(ONLINE_ALIGN)}")
        if self.method not in METHODS:
            raise AlvimgError(f"method={self.method!r} is not one of {', '.join(METHODS)}")
        if self.upsample_below_px < 0:
            raise AlvimgError(f"upsample_below_px={self.upsample_below_px} must be >= 0")

    def for_width(self, width_px: int) -> OnlineSettings:
        """These settings for panoramas ``width_px`` wide (the working width): SIFT's
        upsampled first octave where they are narrower than ``upsample_below_px``."""
        if width_px < self.upsample_below_px and self.features.first_octave == 0:
            return replace(self, features=replace(self.features, first_octave=-1))
        return self


@dataclass
class HomeDirection:
    """The homing direction for one current panorama.

    Bearings are compass-style: clockwise, radians in [0, 2 pi). ``bearing_robot_rad`` is
    measured from the robot's (camera's) forward direction, so 0 = straight ahead and
    pi/2 = to its right; ``bearing_world_rad`` from north, NaN when no absolute heading is
    known (neither the home's nor the current one).
    """

    bearing_world_rad: float  # homing direction, world frame (clockwise from north)
    bearing_robot_rad: float  # homing direction, robot frame (clockwise from forward)
    alv_length: float  # floor-plane length of the homing vector (unit bearings: no unit)
    delta_rad: float  # heading_current - heading_home used to align the views, [-pi, pi)
    heading_rad: float  # current heading implied (home heading + delta); NaN if unknown
    align: str  # alignment used: compass | features | visual | fallback:visual | not_aligned | none
    aligned: bool  # False: the alignment evidence was too weak, so there is no direction
    confidence: float  # features or visual alignment confidence in [0, 1]; NaN for the others
    method: str  # homing method
    n_features: int  # keypoints in the current panorama
    n_home_features: int  # keypoints in the home panorama
    n_matches: int  # descriptor matches (0 when the method and alignment need none)
    n_inliers: int  # matches that fit the rotation model (0 when not estimated)
    n_landmarks: float  # landmarks the homing method used
    seconds: float  # wall time of the call
    no_direction: str = ""  # why there is no direction (bearings NaN then); "" = answered
    parallax_t2: float = float("nan")  # alvimg.alv.parallax_t2 of the verified matches; NaN: none

    def to_json(self) -> dict:
        """A flat dict with degrees at the edge (``*_deg``) for files and the CLI."""
        out = {}
        for key, value in asdict(self).items():
            if key.endswith("_rad"):
                out[key[:-4] + "_deg"] = float(np.rad2deg(value)) if np.isfinite(value) else None
            else:
                out[key] = value
        return out

    @property
    def has_direction(self) -> bool:
        """False when there is no direction (``no_direction`` says why; bearings are NaN)."""
        return not self.no_direction

    def line(self) -> str:
        """One human-readable line: the direction (or why there is none), the rotation between
        the views (``turned``: heading_current - heading_home), and the fields the method
        and the alignment have (``|ALV|`` for the ALV methods, matches where there were)."""
        conf = f" conf {self.confidence:.2f}" if np.isfinite(self.confidence) else ""
        turned = f"turned {np.rad2deg(self.delta_rad):+.2f}°  " if self.aligned else ""
        parts = [f"{turned}align {self.align}{conf}", f"features {self.n_features}"]
        if self.n_matches:
            # Inliers exist only where a rotation was estimated (features alignment).
            inliers = f" ({self.n_inliers} inliers)" if self.n_inliers else ""
            parts.append(f"matches {self.n_matches}{inliers}")
        if self.no_direction:
            parts[1] += f" (home {self.n_home_features})"
            return f"home: no direction ({self.no_direction})  " + "  ".join(parts)
        world = (
            f"{np.rad2deg(self.bearing_world_rad):6.1f}° (world)"
            if np.isfinite(self.bearing_world_rad)
            else "   n/a  (world)"
        )
        head = f"home {world}  {np.rad2deg(self.bearing_robot_rad):6.1f}° (robot)"
        if self.method.startswith("alv"):  # the ALV methods' homing vector has a length
            head += f"  |ALV| {self.alv_length:.4f}"
        return f"{head}  " + "  ".join(parts)


def grey_image(
    image, projection: Projection | None = None, where: str = "image", max_width: int | None = None
):
    """A (H, W) uint8 grey panorama and an optional validity mask from a path or an array.

    Arrays may be grey ``(H, W)``, BGR ``(H, W, 3)`` or BGRA ``(H, W, 4)`` (alpha = mask), 8 or
    16 bit, converted by :func:`alvimg.loading.grey_from_array`; paths are read with
    :func:`alvimg.loading.read_image`.
    """
    from alvimg.loading import grey_from_array, read_image

    if isinstance(image, (str, Path)):
        from alvimg.loading import MAX_WIDTH

        return read_image(image, projection, keep_alpha=True, max_width=max_width or MAX_WIDTH)
    image, mask = grey_from_array(image, where)
    if projection is not None:
        projection.check_size(image.shape[1], image.shape[0], where=where)
    return image, mask


def _finite(value) -> float:
    return float(value) if value is not None and np.isfinite(value) else np.nan


class HomingAgent:
    """Holds a home snapshot and returns homing directions for current panoramas.

    Parameters
    ----------
    home : path or ndarray
        The home panorama (see :func:`grey_image`).
    home_heading_rad : float, optional
        Compass heading of the home panorama's centre column (radians). Without it, world
        bearings need the current heading, and compass alignment is impossible.
    projection : Projection
        The panoramas' projection (default full equirectangular, W = 2H).
    settings : OnlineSettings
        As asked; ``self.settings`` holds them for the home's width
        (:meth:`OnlineSettings.for_width`), with which every frame is extracted.
    home_features : alvimg.features.Features, optional
        The home's features when already extracted (e.g. from a dataset's feature cache),
        with ``settings.for_width(home_features.width).features``.

    Examples
    --------
    >>> agent = HomingAgent("home.png", home_heading_rad=0.0)          # doctest: +SKIP
    >>> r = agent.home_direction(frame_bgr, heading_rad=imu_heading)   # doctest: +SKIP
    >>> r.bearing_robot_rad    # turn this far clockwise, then drive   # doctest: +SKIP
    """

    def __init__(
        self,
        home,
        home_heading_rad: float | None = None,
        projection: Projection | None = None,
        settings: OnlineSettings | None = None,
        home_features=None,
    ) -> None:
        self.projection = projection or Projection()
        self.requested_settings = settings or OnlineSettings()
        self.settings = self.requested_settings
        # Camera-riding content: every frame seen (homes and currents) is compared with the
        # last few; once some stays put while the scene moves, it is masked in the home's and
        # the current's keypoints (alvimg.bodymask).
        self.body_votes = (
            StaticVotes(self.settings.body_mask, projection=self.projection)
            if self.settings.features.auto_mask
            else None
        )
        self.set_home(home, home_heading_rad, home_features)

    def set_home(self, home, heading_rad: float | None = None, features=None) -> None:
        """Store a new home snapshot (its features are extracted now, or given)."""
        grey, mask = (
            (None, None)
            if features is not None
            else grey_image(home, self.projection, "home image", self.settings.features.max_width)
        )
        width = features.width if features is not None else grey.shape[1]
        self.settings = self.requested_settings.for_width(width)
        self.home_features = (
            features
            if features is not None
            else extract_features(grey, self.projection, self.settings.features, mask=mask)
        )
        self.home_heading_rad = _finite(heading_rad)
        self._home_source = home
        self._home_grey = grey
        self._home_spectra = None
        if self.body_votes is not None and grey is not None:
            self.body_votes.add(grey)

    def _holistic_images(self, grey):
        """Loader of capture 0 (home) and 1 (current) grey panoramas for holistic methods."""

        def load(i: int) -> np.ndarray:
            if i == 1:
                if grey is None:
                    raise AlvimgError(f"method={self.settings.method} needs the current image")
                return grey()
            if self._home_grey is None:
                self._home_grey, _ = grey_image(self._home_source, self.projection, "home image")
            return self._home_grey

        return load

    def _spectra(self, grey) -> np.ndarray:
        return visual_compass_spectra([grey], self.projection, self.settings.alignment)

    def home_direction(self, image, heading_rad: float | None = None) -> HomeDirection:
        """The homing direction seen from a current panorama (path or array)."""
        t0 = time.perf_counter()
        grey, mask = grey_image(
            image, self.projection, "current image", self.settings.features.max_width
        )
        if self.body_votes is not None:
            self.body_votes.add(grey)
            body = self.body_votes.mask()
            if body.found:
                keep = body.keep_at(grey.shape[1], grey.shape[0])
                mask = keep if mask is None else mask & keep
        feats = extract_features(grey, self.projection, self.settings.features, mask=mask)
        return self.home_direction_from_features(feats, heading_rad, lambda: grey, t0)

    def body_mask(self):
        """The camera-riding content found so far (:class:`alvimg.bodymask.BodyMask`), or None
        with ``features.auto_mask`` off."""
        return None if self.body_votes is None else self.body_votes.mask()

    def home_direction_from_features(
        self, features, heading_rad: float | None = None, grey=None, t0: float | None = None
    ) -> HomeDirection:
        """As :meth:`home_direction`, for features already extracted (e.g. from a cache).

        ``grey`` is a callable returning the grey current panorama; it is called only when
        the visual compass is needed.
        """
        t0 = time.perf_counter() if t0 is None else t0
        s = self.settings
        heading_rad = _finite(heading_rad)
        home_f, cur_f = self.home_features, features
        body = self.body_mask()
        if body is not None and body.found:
            home_f = mask_features(home_f, body.keep)
        mode = self._mode(heading_rad)
        pair_data = None
        t2 = np.nan
        if mode == "features" or s.method in MATCH_METHODS:
            # a = home, b = current: b ~ R a, and R's yaw is heading_home - heading_current
            # (the compass prior, where both headings are known).
            # Under compass alignment, as under evaluate's --align compass, an estimate that
            # contradicts the compass is rejected however many inliers it has.
            pm = match_and_verify(
                home_f,
                cur_f,
                s.matching,
                verification_settings(mode, s.alignment),
                self.home_heading_rad - heading_rad,
            )
            pair_data = PairStore()
            pair_data.add(0, 1, pm)
            if pm.estimate.ok:
                verified = pm.matches[pm.inliers]
                t2 = parallax_t2(
                    home_f.bearings_cam[verified[:, 0]],
                    cur_f.bearings_cam[verified[:, 1]],
                    cur_f.width,
                )
        alignment = self._align(mode, heading_rad, pair_data, grey)
        aligned = bool(alignment.aligned[0])
        delta = float(wrap_pi(alignment.delta_rad[0])) if aligned else 0.0
        n_inliers = int(alignment.n_inliers[0]) if alignment.model[0] not in ("", "failed") else 0

        panoramas = None
        if s.method in IMAGE_METHODS:  # holistic: the two panoramas themselves
            panoramas = PanoramaStore(self._holistic_images(grey), self.projection)
        # evaluate's PairSet of this one pair (home 0, current 1): the same verified matches
        # and, with features alignment, the same models.
        pairs = build_pairset(
            mode,
            np.array([0]),
            np.array([1]),
            alignment,
            [home_f, cur_f],
            pair_data,
            panoramas,
        )
        res = METHODS[s.method](pairs)
        bearing_robot, length = _robot_bearing(res, delta)
        no_direction = self._why_no_direction(
            res, length, aligned, mode, n_inliers, home_f, cur_f, t2
        )
        if no_direction:
            bearing_robot = length = np.nan
        if np.isfinite(self.home_heading_rad):
            current_heading = float(wrap_2pi(self.home_heading_rad + delta))
        else:
            current_heading = heading_rad
        bearing_world = (
            float(wrap_2pi(bearing_robot + current_heading))
            if np.isfinite(current_heading) and np.isfinite(bearing_robot)
            else np.nan
        )
        return HomeDirection(
            bearing_world_rad=bearing_world,
            bearing_robot_rad=bearing_robot,
            alv_length=float(length),
            delta_rad=delta,
            heading_rad=_finite(current_heading),
            align=str(alignment.status[0]),
            aligned=aligned,
            confidence=float(alignment.confidence[0]) if mode in ("features", "visual") else np.nan,
            method=s.method,
            n_features=len(cur_f),
            n_home_features=len(home_f),
            n_matches=0 if pair_data is None else len(pair_data.get(0, 1).matches),
            n_inliers=n_inliers,
            n_landmarks=float(res.n_used[0]),
            seconds=time.perf_counter() - t0,
            no_direction=no_direction,
            parallax_t2=float(t2),
        )

    def _mode(self, heading_rad: float) -> str:
        """The alignment mode for a current heading (``auto`` resolved); compass needs both
        headings."""
        both = bool(np.isfinite(heading_rad) and np.isfinite(self.home_heading_rad))
        mode = self.settings.align
        if mode == "auto":
            mode = "compass" if both else "features"
        if mode == "compass" and not both:
            raise AlvimgError(
                "align=compass needs the home heading and the current heading "
                f"(home {np.rad2deg(self.home_heading_rad):.1f}, current "
                f"{np.rad2deg(heading_rad):.1f}°); try align=features or visual"
            )
        return mode

    def _align(self, mode: str, heading_rad: float, pair_data, grey):
        """The pair's :class:`~alvimg.align.PairAlignment` (home 0, current 1)."""
        yaw = model = n_in = None
        if pair_data is not None:
            pair = pair_data.oriented(0, 1)
            yaw = np.array([pair.delta_rad])
            model, n_in = np.array([pair.estimate.model]), np.array([pair.estimate.n_inliers])

        def visual(_h, _c):
            if grey is None:
                raise AlvimgError("the visual compass needs the current image")
            if self._home_spectra is None:
                home_grey = self._home_grey
                if home_grey is None:
                    home_grey, _ = grey_image(
                        self._home_source,
                        self.projection,
                        "home image",
                        self.settings.features.max_width,
                    )
                self._home_spectra = self._spectra(home_grey)
            cur = self._spectra(grey())
            rows = min(cur.shape[1], self._home_spectra.shape[1])
            spectra = np.concatenate([self._home_spectra[:, :rows], cur[:, :rows]])
            return visual_compass(spectra, [0], [1])

        headings = np.array([self.home_heading_rad, heading_rad])
        alignment = align_pairs(
            mode, [0], [1], self.settings.alignment, headings, yaw, model, n_in, visual=visual
        )
        if mode != "features" and model is not None:  # as evaluate reports it
            alignment.model, alignment.n_inliers = model, n_in
        return alignment

    def _why_no_direction(self, res, length, aligned, mode, n_inliers, home_f, cur_f, t2) -> str:
        """Why the method's answer is no direction, or "" (answered)."""
        s = self.settings
        if s.method not in IMAGE_METHODS and (len(home_f) == 0 or len(cur_f) == 0):
            which = "home" if len(home_f) == 0 else "current"
            return f"no keypoints in the {which} panorama: blank, dark or fully masked"
        if t2 <= PARALLAX_T2:  # NaN (not tested) is not
            return "no parallax: a pure rotation"
        if not aligned and METHOD_INFO[s.method].alignment:
            return (
                f"the alignment abstained: {n_inliers} feature inliers, too few to trust a rotation"
                if mode == "features"
                else "the alignment abstained: the visual compass is not confident"
            )
        used = res.n_used[0]
        if not (res.answered[0] and used > 0 and np.isfinite(length) and length > 0):
            # A method may say why itself (the holistic ones: no contrast, already at home).
            said = str(res.extra.get("no_direction", [""])[0])
            return said or (
                f"{s.method} found no landmark to home on"
                if used == 0
                else f"{s.method} abstained: its evidence from {used:.0f} landmarks failed "
                "its own test"
            )
        return ""


def _robot_bearing(res, delta: float) -> tuple[float, float]:
    """The homing bearing in the robot (current camera) frame and the vector's length."""
    if res.vectors_current is not None:  # orientation-invariant: found in the robot frame
        bearing, length = homing_direction(res.vectors_current[0])
        return float(wrap_2pi(bearing)), length
    bearing_home_frame, length = homing_direction(res.vectors[0])
    # Home camera frame -> robot frame: the current camera is turned by delta.
    return float(wrap_2pi(bearing_home_frame - delta)), length
