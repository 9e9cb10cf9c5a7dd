"""Stage 1b, camera-riding content: the pixels that stay put while the scene moves.

A 360 camera carried on a pole sees the operator's head, shoulders and the pole; a robot's
camera sees the robot. That content moves *with the camera*: it is at the same pixels in every
frame, so its keypoints match as "no turn, no translation", whatever the camera did. This
stage finds it from the images alone and returns a keep-mask for :mod:`alvimg.features`.

Two rules vote, each per pixel of a downscaled panorama, and a pixel is on the camera where
either finds it. The *fine* rule (``width``, ``static_deg``) finds rigid content (a pole,
hands on it) to the pixel:

- A pixel of a frame is *informative* where a shift of ``static_deg`` changes its
  neighbourhood, in every direction, by more than ``texture_level`` grey levels (rms): there,
  "it did not move" can be told from "it is flat" (the sky, a white wall) and from the
  aperture problem (a horizontal edge, which a sideways shift leaves alike).
- In a pair of frames it *stayed put* where the two frames differ there by less than the frame
  differs from itself shifted by ``static_deg`` in its least-textured direction.
- A pair *moved* where at least ``min_moved_fraction`` of its informative pixels did not
  stay put (a camera standing still says nothing about what rides with it).
- Camera-riding content is where a pixel stayed put in at least ``min_static_fraction`` of the
  moved pairs in which it was informative (and at least ``min_pairs`` of them). The scene
  stays put at a pixel only by coincidence (a distant point when the camera did not turn, the
  point it moves towards), which a varied sequence does not repeat at the same pixel; content
  on the camera does it in every pair.

The *sway* rule (``sway_width``, ``sway_deg``) finds content that rides with the camera but
moves a few degrees against it (an operator's head and shoulders, a robot's body on a mount
that vibrates): the same test on coarser frames, where a pixel *stayed put* if the other
frame, at its best shift within ``sway_deg``, differs by less than half of what a shift of
twice ``sway_deg`` changes. A pair counts for it only where ``sway_min_moved_fraction`` of its
informative pixels moved by more than ``sway_deg``: a short forward step leaves distant
scenery within a few degrees, and such pairs say nothing about sway. Shifts are degrees on the
sphere (columns widen by ``1 / cos(latitude)``, for the fine rule too), since the body below a
carried camera sits near the nadir, where a small sway moves it across many columns. What
carries a camera reaches down from it, so of the sway rule's regions only those that reach the
bottom of the frame (or what the fine rule found) are kept: the facades ahead of a straight
walk down a street stay within a few degrees over short steps too, but lie apart from it.

The mask found is kept below ``max_lat_deg`` (a camera is carried on top of what carries it),
cleaned of specks below ``min_area``, widened by ``margin`` (SIFT's support reaches past a
keypoint's pixel), then resized to the panoramas (:meth:`BodyMask.keep_at`).

Limits: content on the camera is told from the scene only by the scene's motion at the same
pixels. A camera that never turns, among distant scenery, leaves that scenery at the same
pixels too (under pure translation a point at infinity does not move), so it would be masked
with the body, and so would a periodic texture that the translations shift by whole periods
(a rendered office ceiling on a 1 m grid at fixed headings: 11% of the frame; at random
headings nothing). A body that sways by more than ``sway_deg`` is not found, nor one under
exposure changes larger than its texture, nor an untextured part of it (a white shirt), nor
a swaying part apart from the rest that does not reach down. :func:`dataset_body_mask` runs it over a dataset
(cached on the images' content), :class:`StaticVotes` frame by frame (the online agent), and
:func:`apply_body_mask` writes the mask into an output folder and returns the feature settings
that use it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from alvimg import store
from alvimg.conventions import Projection
from alvimg.errors import AlvimgError
from alvimg.utils import atomic_path, file_digest, logger

BODYMASK_VERSION = 3
BODY_MASK_PNG = "body_mask.png"  # the keep-mask (white = keep) written into an output folder
_MAX_LAT_DEG = 80.0  # shifts that stand for degrees on the sphere stop widening here


@dataclass(frozen=True)
class _Level:
    """One "stayed put" rule (see the module docstring)."""

    width: int  # working width of the frames
    search_deg: float  # how far a pixel may move and still stay put (0: not at all)
    probe_deg: float  # the self-difference is measured at this shift
    ratio: float  # stayed put where the best difference is below this share of it
    min_moved_fraction: float  # a pair counts where this share of its pixels moved
    min_static_fraction: float  # content on the camera stayed put in this share of them


@dataclass(frozen=True)
class BodyMaskSettings:
    """How camera-riding content is found; their hash names the cache file."""

    width: int = 512  # working width of the fine rule (frames are downscaled to it)
    static_deg: float = 1.4  # moving less than this (2 px at 512, 4 px at 1024) is staying put
    texture_level: float = 6.0  # grey levels (rms) a probe shift must change to inform
    smooth_px: float = 2.0  # Gaussian window (working pixels) of the local differences
    # A pair counts if this share of its informative pixels moved: a camera standing still
    # moves a few percent (the garden walk's frames 01-02: 4.7%, wind and noise), a moving one
    # most of the scene, but where the body carries most of the texture (a rider on a
    # rendered room of blank walls) only 41-48% of the pixels move.
    min_moved_fraction: float = 0.25
    min_static_fraction: float = 0.5  # stayed put in this share of the moved pairs: on camera
    min_pairs: int = 3  # ... and informative in at least this many moved pairs
    min_area: float = 2e-4  # fraction of the frame: smaller specks are chance, not a body
    margin: float = 0.015  # the mask is widened by this fraction of the width
    # A dataset is sampled evenly down to this many frames (every pair of them is compared,
    # ~10 ms a pair): 48 took 6.8 of office_grid's 15 s cold evaluate (35 frames, 595 pairs).
    max_frames: int = 24
    # A camera is carried on top of what carries it (a pole, a robot), so its body is below
    # the horizon; above it, what stays put under a walk that hardly turns is the sky and
    # distant scenery (the clouds ahead of the garden walk). 90 = anywhere.
    max_lat_deg: float = 0.0
    # The sway rule, for content that rides with the camera but moves a few degrees against
    # it; an operator's head sways 2-4 degrees between the garden walk's frames.
    sway_deg: float = 6.0  # how far it may move on the sphere (0 = the rule is off)
    sway_width: int = 128  # its working width (2.8 degrees a pixel)
    # A pair counts for it where this share of its informative pixels moved by more than
    # sway_deg (pairs in which the scene itself hardly moved say nothing about sway).
    sway_min_moved_fraction: float = 0.5
    sway_min_static_fraction: float = 0.5  # within sway_deg in this share of those pairs

    def __post_init__(self) -> None:
        if not 32 <= self.width <= 4096:
            raise AlvimgError(f"width={self.width} must be in [32, 4096] pixels")
        if not 0.0 < self.static_deg < 30.0:
            raise AlvimgError(f"static_deg={self.static_deg} must be in (0, 30)")
        if self.sway_deg and not self.static_deg < self.sway_deg < 30.0:
            raise AlvimgError(f"sway_deg={self.sway_deg} must be 0 (off) or in (static_deg, 30)")
        if not 32 <= self.sway_width <= self.width:
            raise AlvimgError(f"sway_width={self.sway_width} must be in [32, width]")
        if not -90.0 < self.max_lat_deg <= 90.0:
            raise AlvimgError(f"max_lat_deg={self.max_lat_deg} must be in (-90, 90]")
        for name in (
            "min_moved_fraction",
            "min_static_fraction",
            "sway_min_moved_fraction",
            "sway_min_static_fraction",
        ):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise AlvimgError(f"{name}={getattr(self, name)} must be in (0, 1]")
        if self.min_pairs < 1 or self.max_frames < 2:
            raise AlvimgError(
                f"min_pairs={self.min_pairs} must be >= 1 and max_frames={self.max_frames} >= 2"
            )

    def levels(self) -> list[_Level]:
        """The rules applied: the fine one, then the sway one where ``sway_deg`` is set."""
        fine = _Level(
            self.width,
            0.0,
            self.static_deg,
            1.0,
            self.min_moved_fraction,
            self.min_static_fraction,
        )
        if not self.sway_deg:
            return [fine]
        # The best difference within sway_deg is held against half the change of a shift
        # twice as far: against the change at sway_deg itself, a texture finer than the shift
        # (which any shift decorrelates) would stay put by the toss of a coin.
        sway = _Level(
            self.sway_width,
            self.sway_deg,
            2.0 * self.sway_deg,
            0.5,
            self.sway_min_moved_fraction,
            self.sway_min_static_fraction,
        )
        return [fine, sway]


@dataclass
class BodyMask:
    """Camera-riding content found over a sequence of panoramas.

    Attributes
    ----------
    keep : ndarray of bool, shape (h, w)
        True = scene (keep), at the fine rule's resolution; :meth:`keep_at` resizes it.
    static_fraction : ndarray of float32, shape (h, w)
        Share of the counted pairs in which each pixel stayed put, the larger of the two
        rules' (the sway rule's resized); NaN where it was informative in fewer than
        ``min_pairs`` of them under both.
    n_frames, n_pairs : int
        Frames compared; pairs among them in which the scene moved.
    n_sway_pairs : int
        Pairs in which it moved by more than ``sway_deg`` (0: the sway rule is off).
    """

    keep: np.ndarray
    static_fraction: np.ndarray
    n_frames: int
    n_pairs: int
    n_sway_pairs: int = 0

    @property
    def fraction(self) -> float:
        """Share of the frame's pixels the mask removes (0 = nothing found)."""
        return float(1.0 - self.keep.mean()) if self.keep.size else 0.0

    @property
    def found(self) -> bool:
        return bool(self.fraction > 0.0)

    def keep_at(self, width: int, height: int) -> np.ndarray:
        """The keep-mask ``(height, width)`` at a panorama's resolution (nearest pixel)."""
        import cv2

        k = self.keep.astype(np.uint8)
        return cv2.resize(k, (int(width), int(height)), interpolation=cv2.INTER_NEAREST) > 0

    def summary(self) -> dict:
        """What metrics.json records of it."""
        return {
            "found": self.found,
            "fraction": round(self.fraction, 5),
            "n_frames": self.n_frames,
            "n_pairs": self.n_pairs,
            "n_sway_pairs": self.n_sway_pairs,
        }


def _wrap_pad(x: np.ndarray, pad: int) -> np.ndarray:
    """``x`` (..., h, w) padded by ``pad`` columns of its opposite edge (the seam wraps)."""
    return np.concatenate([x[..., -pad:], x, x[..., :pad]], axis=-1)


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of one (h, w) float32 image, wrapping at the seam."""
    import cv2

    pad = int(np.ceil(3 * sigma)) + 1
    out = cv2.GaussianBlur(_wrap_pad(x, pad), (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    return out[:, pad:-pad]


def _shifted(x: np.ndarray, du, dv: int) -> np.ndarray:
    """``x`` (h, w) moved by ``du`` columns (an int, or one per row; wrapping) and ``dv`` rows
    (edge rows repeated)."""
    if np.ndim(du) == 0:
        y = np.roll(x, int(du), axis=1)
    else:
        cols = (np.arange(x.shape[1])[None, :] - du[:, None]) % x.shape[1]
        y = np.take_along_axis(x, cols, axis=1)
    if dv > 0:
        y = np.concatenate([np.repeat(y[:1], dv, axis=0), y[:-dv]], axis=0)
    elif dv < 0:
        y = np.concatenate([y[-dv:], np.repeat(y[-1:], -dv, axis=0)], axis=0)
    return y


def _columns_per_deg(width: int, height: int, projection: Projection) -> np.ndarray:
    """Columns that one degree on the sphere spans across each row, ``(height,)``.

    A degree of turn moves a pixel at latitude phi across ``1 / cos(phi)`` times the columns
    it does at the horizon (capped at ``_MAX_LAT_DEG``, where a column spans too little of the
    sphere to matter): the head and shoulders below a carried camera sit at -60 to -80
    degrees, where a 3-degree sway moves them by 6 to 17 degrees of longitude.
    """
    lat = projection.lat_from_row(np.arange(height), height)
    return width / 360.0 / np.maximum(np.cos(lat), np.cos(np.deg2rad(_MAX_LAT_DEG)))


def _rows_per_deg(height: int, projection: Projection) -> float:
    lo, hi = projection.vertical_fov_deg
    return height / (hi - lo)


def _probe_shifts(deg: float, width: int, height: int, projection: Projection) -> list:
    """Shifts of ``deg`` in eight directions (22.5 degrees apart, so that no edge is more
    than 11 degrees off one of them), as (columns per row, rows), at least a pixel."""
    du = np.rint(deg * _columns_per_deg(width, height, projection))
    du = np.clip(du, 1, width // 4).astype(np.intp)
    dv = max(1, int(round(deg * _rows_per_deg(height, projection))))
    half_u, half_v, zero = np.maximum(du // 2, 1), max(dv // 2, 1), np.zeros_like(du)
    return [
        (du, 0),
        (zero, dv),
        (du, dv),
        (du, -dv),
        (du, half_v),
        (du, -half_v),
        (half_u, dv),
        (half_u, -dv),
    ]


def _search_shifts(deg: float, width: int, height: int, projection: Projection) -> list:
    """Every whole-pixel shift within ``deg`` as (columns, rows, the runs of rows it applies
    to); only ``(0, 0)`` for ``deg = 0``.

    A turn about the vertical moves every row by the same columns; a turn about a horizontal
    axis moves a row near the pole across more (``_columns_per_deg``). Each row is searched
    over the columns that the larger of the two allows.
    """
    per_deg = _columns_per_deg(width, height, projection)
    reach = np.maximum(np.floor(deg * per_deg), np.floor(deg * width / 360.0))
    n_u = min(int(reach.max()), width // 4)
    n_v = int(np.floor(deg * _rows_per_deg(height, projection)))
    return [
        (i, j, _runs(abs(i) <= reach)) for i in range(-n_u, n_u + 1) for j in range(-n_v, n_v + 1)
    ]


def _runs(rows: np.ndarray) -> list[tuple[int, int]]:
    """The (start, stop) of each run of True in ``rows`` (bool (h,))."""
    edges = np.diff(np.concatenate([[0], rows.astype(np.int8), [0]]))
    starts, stops = np.nonzero(edges == 1)[0].tolist(), np.nonzero(edges == -1)[0].tolist()
    return list(zip(starts, stops, strict=True))


def _rows_searched(level: _Level, height: int, projection: Projection) -> np.ndarray:
    """The rows (bool (height,)) where a rule holds: all for the fine one; for one that
    searches, those within ``_MAX_LAT_DEG`` of the horizon (nearer the poles its shifts stop
    standing for degrees, and the bottom rows of a sphere, all one spot of floor, would read
    as staying put)."""
    if not level.search_deg:
        return np.ones(height, bool)
    lat = projection.lat_from_row(np.arange(height), height)
    return np.abs(lat) <= np.deg2rad(_MAX_LAT_DEG)


class _RuleVotes:
    """Per-pixel counts of "stayed put" under one rule (:class:`_Level`)."""

    def __init__(self, level: _Level, settings: BodyMaskSettings, projection: Projection):
        self.level = level
        self.settings = settings
        self.projection = projection
        self.frames: list[tuple[np.ndarray, np.ndarray]] = []  # (image, self-difference)
        self.informative_n: np.ndarray | None = None
        self.static_n: np.ndarray | None = None
        self.n_pairs = 0
        self._probes: list = []  # the shifts, set by the first frame's size
        self.rows_searched = np.ones(0, bool)  # the rows that take part, (h,)
        self._searches: list = []

    def _prepare(self, grey: np.ndarray, aspect: float) -> tuple[np.ndarray, np.ndarray]:
        """The working-size frame (float32) and its self-difference at the probe shift."""
        import cv2

        lv, s = self.level, self.settings
        height = max(8, int(round(lv.width * aspect)))
        small = cv2.resize(grey, (lv.width, height), interpolation=cv2.INTER_AREA)
        img = small.astype(np.float32)
        if not self._probes:
            self._probes = _probe_shifts(lv.probe_deg, lv.width, height, self.projection)
            self._searches = _search_shifts(lv.search_deg, lv.width, height, self.projection)
            self.rows_searched = _rows_searched(lv, height, self.projection)
        # Mean squared change of the neighbourhood under the probe shift in eight directions;
        # its minimum is what the least-textured direction allows.
        selfd = np.min(
            [_smooth((img - _shifted(img, du, dv)) ** 2, s.smooth_px) for du, dv in self._probes],
            axis=0,
        )
        return img, selfd

    def add(self, grey: np.ndarray, aspect: float) -> None:
        """Compare one grey panorama with the frames kept so far."""
        s = self.settings
        img, selfd = self._prepare(grey, aspect)
        if self.static_n is None:
            self.informative_n = np.zeros(img.shape, np.int32)
            self.static_n = np.zeros(img.shape, np.int32)
        floor = s.texture_level**2
        for other, other_selfd in self.frames:
            informative = (selfd > floor) & (other_selfd > floor) & self.rows_searched[:, None]
            best = np.full(img.shape, np.inf, np.float32)
            pad = int(np.ceil(3 * s.smooth_px)) + 1  # rows the smoothing reaches
            for du, dv, runs in self._searches:
                d = (img - _shifted(other, du, dv)) ** 2
                for start, stop in runs:  # smoothed only where this shift is searched
                    lo, hi = max(0, start - pad), min(len(d), stop + pad)
                    band = _smooth(np.ascontiguousarray(d[lo:hi]), s.smooth_px)
                    best[start:stop] = np.minimum(best[start:stop], band[start - lo : stop - lo])
            stayed = informative & (best < self.level.ratio * np.minimum(selfd, other_selfd))
            n_inf = int(informative.sum())
            if not n_inf or 1.0 - stayed.sum() / n_inf < self.level.min_moved_fraction:
                continue  # the scene hardly moved (or the pair is blank): no evidence
            self.informative_n += informative
            self.static_n += stayed
            self.n_pairs += 1
        self.frames.append((img, selfd))
        if len(self.frames) > s.max_frames:
            self.frames.pop(0)

    def static_fraction(self) -> np.ndarray:
        """Share of the counted pairs in which each pixel stayed put (NaN: too few)."""
        enough = self.informative_n >= self.settings.min_pairs
        share = self.static_n / np.maximum(self.informative_n, 1)
        return np.where(enough, share, np.nan).astype(np.float32)


class StaticVotes:
    """Per-pixel counts of "stayed put" over pairs of frames, built one frame at a time.

    Each new frame is compared with every frame kept so far (at most ``max_frames``, the
    oldest dropped first), so a dataset and a live sequence share one rule. Each rule of
    :meth:`BodyMaskSettings.levels` keeps its own counts; a pixel is on the camera where
    either finds it.

    Parameters
    ----------
    settings : BodyMaskSettings
    aspect : float, optional
        Height / width of the panoramas (default: the first frame's).
    projection : Projection, optional
        The panoramas' projection, which gives the rows' latitudes (default: full sphere).
    """

    def __init__(
        self,
        settings: BodyMaskSettings = BodyMaskSettings(),
        aspect: float | None = None,
        projection: Projection | None = None,
    ):
        self.settings = settings
        self.aspect = aspect
        self.projection = projection or Projection()
        self.rules = [_RuleVotes(lv, settings, self.projection) for lv in settings.levels()]
        self.n_seen = 0
        self._mask: BodyMask | None = None  # mask() of the votes so far, until the next add

    @property
    def n_pairs(self) -> int:
        """Pairs in which the scene moved (the fine rule's count)."""
        return self.rules[0].n_pairs

    def add(self, grey: np.ndarray) -> None:
        """Compare one grey panorama (H, W, uint8) with the frames kept so far."""
        if grey.ndim != 2:
            raise AlvimgError(f"{grey.shape=} but expected a (H, W) grey panorama")
        if self.aspect is None:
            self.aspect = grey.shape[0] / grey.shape[1]
        for rule in self.rules:
            rule.add(grey, self.aspect)
        self.n_seen += 1
        self._mask = None  # the votes changed

    def mask(self) -> BodyMask:
        """The camera-riding content found so far (nothing before two frames moved); computed
        once per new frame (the online agent asks for it more than once per frame)."""
        import cv2

        if self._mask is not None:
            return self._mask
        s = self.settings
        if self.rules[0].static_n is None:
            return BodyMask(np.ones((0, 0), bool), np.zeros((0, 0), np.float32), 0, 0)
        h, w = self.rules[0].static_n.shape
        found, fraction = [], np.full((h, w), np.nan, np.float32)
        for rule in self.rules:
            share = cv2.resize(rule.static_fraction(), (w, h), interpolation=cv2.INTER_NEAREST)
            with np.errstate(invalid="ignore"):
                found.append(share >= rule.level.min_static_fraction)
            fraction = np.fmax(fraction, share)
        above = self.projection.lat_from_row(np.arange(h), h) > np.deg2rad(s.max_lat_deg)
        for rule_found in found:
            rule_found[above] = False
        body = _without_specks(found[0], s)
        if len(found) > 1:
            rows = cv2.resize(self.rules[1].rows_searched.astype(np.uint8)[:, None], (1, h))
            bottom = int(np.nonzero(rows[:, 0])[0].max())
            body = body | _without_specks(_reaching_down(found[1], body, bottom), s)
        sway_pairs = self.rules[1].n_pairs if len(self.rules) > 1 else 0
        self._mask = BodyMask(~_widened(body, s), fraction, self.n_seen, self.n_pairs, sway_pairs)
        return self._mask


def _reaching_down(candidates: np.ndarray, seeds: np.ndarray, bottom: int) -> np.ndarray:
    """The regions of ``candidates`` (bool (h, w)) that reach row ``bottom`` or a seed,
    continued down to the last row below where they reach ``bottom``.

    What carries a camera reaches down from it (a pole to the hands, a robot's mast to its
    base), so its image reaches the bottom edge, or what the fine rule found on it; scenery
    that stays within a few degrees (ahead of a straight walk) lies nearer the horizon, apart
    from it. Regions wrap across the seam.
    """
    import cv2

    n, labels = cv2.connectedComponents(candidates.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[labels[bottom]] = True
    keep[labels[seeds]] = True
    across = np.unique(labels[:, [0, -1]][candidates[:, 0] & candidates[:, -1]], axis=0)
    for _ in range(len(across)):  # a region that crosses the seam is one region
        grown = keep.copy()
        grown[across[keep[across[:, 0]], 1]] = True
        grown[across[keep[across[:, 1]], 0]] = True
        if (grown == keep).all():
            break
        keep = grown
    keep[0] = False  # the background label
    found = keep[labels]
    found[bottom + 1 :] |= found[bottom]
    return found


def _without_specks(body: np.ndarray, settings: BodyMaskSettings) -> np.ndarray:
    """Body pixels (bool (h, w)) without the regions smaller than ``min_area``."""
    import cv2

    if not body.any():
        return body
    n, labels, stats, _ = cv2.connectedComponentsWithStats(body.astype(np.uint8), connectivity=8)
    big = stats[:, cv2.CC_STAT_AREA] >= max(1.0, settings.min_area * body.size)
    big[0] = False  # the background label
    return big[labels]


def _widened(body: np.ndarray, settings: BodyMaskSettings) -> np.ndarray:
    """Body pixels widened by ``margin`` (the seam wraps)."""
    import cv2

    radius = int(round(settings.margin * body.shape[1]))
    if not radius or not body.any():
        return body
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    padded = _wrap_pad(body.astype(np.uint8), radius)
    return cv2.dilate(padded, kernel)[:, radius:-radius] > 0


def detect_body_mask(
    greys, settings: BodyMaskSettings = BodyMaskSettings(), projection: Projection | None = None
) -> BodyMask:
    """Camera-riding content over a sequence of grey panoramas (pure array function).

    Parameters
    ----------
    greys : iterable of ndarray (H, W), uint8
        Panoramas of one camera, in one projection (sizes may differ; the first one's aspect
        is used). Every pair among them is compared.
    settings : BodyMaskSettings
    projection : Projection, optional
        Their projection (default: the full sphere).

    Returns
    -------
    BodyMask
    """
    votes = StaticVotes(settings, projection=projection)
    for grey in greys:
        votes.add(grey)
    return votes.mask()


def _sample(n: int, max_frames: int) -> np.ndarray:
    """At most ``max_frames`` indices of ``range(n)``, evenly spread."""
    if n <= max_frames:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, max_frames)).astype(int))


def dataset_body_mask(
    dataset,
    settings: BodyMaskSettings = BodyMaskSettings(),
    cache_dir: str | os.PathLike | None = None,
    indices=None,
) -> BodyMask:
    """:func:`detect_body_mask` over a dataset's images, cached on their content.

    Parameters
    ----------
    dataset : alvimg.dataset.Dataset
    settings : BodyMaskSettings
    cache_dir : the stage cache root; the result is kept in ``bodymask-<hash>.npz`` there,
        keyed by the settings and every sampled image's bytes. None = no cache.
    indices : captures to use (default: all); sampled down to ``max_frames``.

    Unreadable images are skipped (the features stage reports them).
    """
    from alvimg.loading import read_image

    idx = np.arange(len(dataset)) if indices is None else np.asarray(list(indices), int)
    idx = idx[_sample(len(idx), settings.max_frames)]
    paths, digests = [], []
    for i in idx:
        path = dataset.image_path(int(i))
        try:
            digests.append(file_digest(path))
        except OSError:
            continue
        paths.append(path)
    # The projection gives the rows' latitudes, and so the shifts.
    inputs = [dataset.projection.to_json(), *digests]
    cache_key = store.key("bodymask", BODYMASK_VERSION, settings, inputs, length=16)
    cache_file = None if cache_dir is None else Path(cache_dir) / f"bodymask-{cache_key}.npz"
    if cache_file is not None:
        cached = store.load_npz(cache_file, cache_key, BODYMASK_VERSION)
        if cached is not None:
            return BodyMask(
                cached["keep"],
                cached["static_fraction"],
                int(cached["n_frames"]),
                int(cached["n_pairs"]),
                int(cached["n_sway_pairs"]),
            )
    votes = StaticVotes(settings, projection=dataset.projection)
    for path in paths:
        try:
            # Decoded near the working width (JPEGs at a reduced scale), then resized.
            grey = read_image(path, dataset.projection, max_width=2 * settings.width)
        except AlvimgError:
            continue
        votes.add(grey)
    found = votes.mask()
    if cache_file is not None:
        store.save_npz(
            cache_file,
            cache_key,
            BODYMASK_VERSION,
            keep=found.keep,
            static_fraction=found.static_fraction,
            n_frames=found.n_frames,
            n_pairs=found.n_pairs,
            n_sway_pairs=found.n_sway_pairs,
        )
    logger.info(
        "body mask: %.1f%% of the frame over %d frames (%d moved pairs, %d beyond the sway)",
        100 * found.fraction,
        found.n_frames,
        found.n_pairs,
        found.n_sway_pairs,
    )
    return found


def write_mask_png(path: str | os.PathLike, keep: np.ndarray) -> Path:
    """Write a keep-mask (bool (H, W)) as an 8-bit PNG, white = keep, atomically."""
    import cv2

    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), keep.astype(np.uint8) * 255):
            raise AlvimgError(f"{path}: cannot write the mask image")
    return Path(path)


def panorama_size(dataset, max_width: int) -> tuple[int, int]:
    """(width, height) of the dataset's first readable panorama after ``max_width``."""
    from alvimg.loading import image_size

    for i in range(len(dataset)):
        try:
            width, height = image_size(dataset.image_path(i))
        except (OSError, AlvimgError):
            continue
        if max_width and width > max_width:
            height, width = int(round(height * max_width / width)), max_width
        return width, height
    raise AlvimgError(f"{dataset.root}: no readable panorama to size the body mask")


def apply_body_mask(
    dataset,
    features,
    out_dir: str | os.PathLike,
    cache_dir: str | os.PathLike | None = None,
    settings: BodyMaskSettings = BodyMaskSettings(),
    indices=None,
):
    """Find camera-riding content and return the feature settings that mask it.

    With ``features.auto_mask`` off, nothing is done. Otherwise the mask is found over the
    dataset (:func:`dataset_body_mask`); when it removes anything, ``<out_dir>/body_mask.png``
    (white = keep, at the panoramas' resolution) is written, combined with ``features.mask``
    if one is given, and the returned settings point at it (its content keys the feature
    cache). A dataset without such content gets its settings back unchanged.

    Parameters
    ----------
    dataset : alvimg.dataset.Dataset
    features : alvimg.features.FeatureSettings
    out_dir : where ``body_mask.png`` goes.
    cache_dir : the stage cache root (None = no cache).
    indices : captures that take part (default: all).

    Returns
    -------
    features : FeatureSettings (with ``mask`` set where a body was found)
    body : BodyMask or None (None when ``auto_mask`` is off)
    """
    from alvimg.features import load_mask

    if not features.auto_mask:
        return features, None
    body = dataset_body_mask(dataset, settings, cache_dir, indices)
    if not body.found:
        return features, body
    width, height = panorama_size(dataset, features.max_width)
    keep = body.keep_at(width, height)
    if features.mask:
        keep &= load_mask(features.mask, width, height)
    path = write_mask_png(Path(out_dir) / BODY_MASK_PNG, keep)
    return replace(features, mask=str(path.resolve())), body


def mask_features(features, keep: np.ndarray):
    """The keypoints of ``features`` whose pixel ``keep`` (bool (h, w), any size) keeps.

    For features extracted before a mask was known (the online agent's home snapshot).
    """
    from alvimg.features import Features

    h, w = keep.shape
    cols = np.clip(((features.uv[:, 0] + 0.5) * w / features.width).astype(np.intp), 0, w - 1)
    rows = np.clip(((features.uv[:, 1] + 0.5) * h / features.height).astype(np.intp), 0, h - 1)
    ok = keep[rows, cols]
    return Features(
        features.uv[ok],
        features.bearings_cam[ok],
        features.descriptors[ok],
        features.size[ok],
        features.response[ok],
        features.width,
        features.height,
        dict(features.meta),
    )


__all__ = [
    "BODY_MASK_PNG",
    "BodyMask",
    "BodyMaskSettings",
    "StaticVotes",
    "apply_body_mask",
    "dataset_body_mask",
    "detect_body_mask",
    "mask_features",
    "panorama_size",
    "write_mask_png",
]
