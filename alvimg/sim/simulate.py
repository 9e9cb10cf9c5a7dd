"""The paper's wall-world homing simulator (Goldhoorn et al. 2007, sections 3-4).

A simulated robot in one of the four wall worlds of Table 1 (:mod:`alvimg.sim.worlds`) sees the wall
features through a 360-degree camera with a limited vertical field of view, computes the Average
Landmark Vector of what it sees, and steps along the homing vector ``ALV(here) - ALV(home)``
until it arrives or one of the paper's failure rules fires. The disturbances of Table 2 (noise,
removed features, fake features, panorama rotation) are applied before every projection.

Two engines compute exactly the same runs from the same seeds:

- :func:`simulate_run` - one run at a time, per-step numpy on a ``(N, 3)`` feature array, written
  as plainly as possible with the foundation's ALV functions; it can record the trajectory.
- :func:`simulate_runs` - many runs advanced in lockstep as one batch (``runs x features``
  arrays), finished runs dropped and queued runs admitted as slots free up, the batch chunked to
  bound memory. This is the engine of the study.

Every random number of a run comes from that run's own generator, drawn in the same order by
both engines (:func:`_draw_projection`), so a run's result does not depend on which worker
process it lands in. In float64 it does not depend on its batch either; in float32 (the study's
choice for speed) the sums over a batch's rows can round differently with the batch's shape
(``chunk_points``), and a run near a failure rule's threshold can then end differently: in the
10000-feature cell of ``--paper``, 45 of 80 runs ended elsewhere with ``chunk_points`` 262144
instead of the default 65536. The figures are reproducible for the same settings. All model
choices the paper leaves open are fields of :class:`SimSettings`, each with the reason for its
default.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import NamedTuple

import numpy as np

from alvimg.alv import average_landmark_vector, homing_direction, homing_vector
from alvimg.conventions import (
    PROJECTIONS,
    angles_from_bearings,
    rotate_bearings_yaw,
    xy_from_compass,
)
from alvimg.errors import AlvimgError
from alvimg.sim.worlds import WallWorld
from alvimg.validate import (
    COUNT,
    LATITUDE,
    METRES,
    NON_NEGATIVE_METRES,
    POSITIVE,
    POSITIVE_COUNT,
    POSITIVE_METRES,
    Number,
    check_numbers,
    number_rules,
)

# PROJECTIONS are the dataset's projection names (alvimg.conventions), the one vocabulary of
# every command: a cylindrical panorama keeps the floor-plane part of every ray at unit length,
# an equirectangular (spherical) one the whole ray.
# The spellings before 0.2; accepted with a deprecation warning.
LEGACY_PROJECTIONS = {"cylinder": "cylindrical", "sphere": "equirectangular"}
HOME_VIEWS = ("snapshot", "same_features")

# Why a run ended; the codes are what the runs CSV stores in its ``reason`` column.
REASONS = ("arrived", "iterations", "distance", "blind")
ARRIVED, ITERATIONS, DISTANCE, BLIND = range(4)


@number_rules(
    world=Number(lo=1, hi=4, whole=True),
    wall_length_m=POSITIVE_METRES,
    n_features=POSITIVE_COUNT,
    noise_sd_m=NON_NEGATIVE_METRES,
    n_fake=COUNT,
    n_removed=COUNT,
    max_rotation_rad=Number(lo=0, hi=math.pi, unit="radians"),
    depth_m=POSITIVE_METRES,
    wall_height_m=POSITIVE_METRES,
    roughness_m=NON_NEGATIVE_METRES,
    camera_height_m=METRES,
    max_iterations=POSITIVE_COUNT,
    max_distance_factor=POSITIVE,
    max_blind_steps=COUNT,
    vertical_fov_deg=LATITUDE,
    start_xy_m=METRES,
    goal_xy_m=METRES,
    gain=POSITIVE,
    max_step_m=NON_NEGATIVE_METRES,
    arrival_radius_m=POSITIVE_METRES,
    random_vector_m=POSITIVE_METRES,
    projection_radius_m=POSITIVE_METRES,
    stop_hv_m=NON_NEGATIVE_METRES,
)
@dataclass(frozen=True)
class SimSettings:
    """One simulated run's world, disturbances and model choices.

    The first block is Table 2 (bold defaults). The second block holds the choices the paper
    leaves open; each default is read from the paper's text, with the reason beside it:

    - ``projection="cylindrical"``: sec. 3 says the camera "captures a cylindrical projection of the
      features"; a feature is projected onto the unit cylinder around the camera, so its
      floor-plane part is a unit vector and depth is lost (sec. 2: "the depth is not known").
    - ``vertical_fov_deg=(-30, 30)``: sec. 3 says only that the field of view is "limited" in the
      vertical and 360 degrees around; a symmetric 60-degree strip is typical of the stitched and
      catadioptric panoramas of that time. With walls rising 1 m above and below the camera it
      hides the parts of nearby walls that are seen steeply, which is the paper's "visible ...
      depends on their closeness and their y-position (height)": a feature is visible exactly
      when its elevation angle lies inside the strip.
    - ``start_xy_m=(-1, -1)``, ``goal_xy_m=(1, 1)``: Fig. 2a shows start and goal as two points
      well inside world 1 on a diagonal; they are fixed in metres, so every world and wall length
      shares one ideal distance (2.83 m), and they lie near the room's centre, where sec. 4.2
      argues uniform fake features have no influence.
    - ``gain=1`` (step = homing vector, no cap): the paper reports the homing vector's length in
      metres and explains the failures of long rooms by homing vectors so short that the robot
      runs out of its 2000 iterations (sec. 4.4); both only make sense if the robot moves by the
      homing vector itself, so the step shrinks as the robot nears home.
    - ``arrival_radius_m=0.07``: the paper gives no arrival rule; a run arrives when the robot is
      within this radius of the goal. This is the one setting calibrated on a claim: among 0.02,
      0.03, 0.05, 0.07, 0.1, 0.15 and 0.2 m it is the value whose mean success rate over worlds
      1-4 with 50% of the features removed comes closest to the paper's 85% (sec. 5), measured
      with 20 runs per world and a seed (99) other than the study's (``alvimg simulate
      --parameters removed --values removed=0,500,950 --seed 99 --arrival-radius R``): 85%,
      against 76% at 0.05 m and 96% at 0.1 m; with 95% removed it then gives 41% (paper: mean
      37.5%). Homing vectors are noisy when features are removed, so the robot hovers around
      the goal; the radius decides how often it passes close enough.
    - ``random_vector_m=0.1``: sec. 4 "a random vector is used" without a length; 0.1 m is a
      small exploratory step, of the order of the homing vectors at the start of a run.
    - ``home_view="snapshot"``: the home ALV is one projection at the goal at the start of the
      run, disturbed like every other projection (noise, removals, fakes and rotation are drawn
      "before each projection"), as a robot stores its home snapshot. The alternative reading
      ``"same_features"`` evaluates eq. 2 with one feature set: every step the home ALV is
      recomputed from the same disturbed features as the current one (rotation excepted).
    - ``noise_accumulates=False``: sec. 4.1 adds noise "to the positions of the features before
      each projection", fresh each time; ``True`` is the alternative reading in which the noisy
      positions are kept, so the features drift as a random walk during the run.

    Three more readings are settings, off by default (docs/reproduction.md gives the study's
    figures under each; none reproduces clearly more claims):

    - ``projection_radius_m=1``: the features are projected onto a cylinder (sphere) of this
      radius, e.g. an image surface in other units; it scales the ALV, the homing vector and so
      the step, exactly like ``gain``, but also the reported homing-vector lengths.
    - ``scale_start_goal=False``: ``True`` reads Fig. 2a's start and goal as fractions of the
      5 x 5 m room, so they move apart with the wall length (x) and depth (y).
    - ``stop_hv_m=0``: a positive value ends a run, successfully, once the homing vector is
      shorter than this (the robot believes it is home); sec. 4 counts a run as successful
      when it breaks none of the three failure rules.
    """

    # -- Table 2 parameters (bold defaults) and Table 1 world -------------------------------
    world: int = 1  # Table 1 world: 1 all walls, 2 walls c+d, 3 walls a+c, 4 wall c
    wall_length_m: float = 5.0  # length of the x-direction walls a and c, metres
    n_features: int = 1000  # wall features per world, split equally among the present walls
    noise_sd_m: float = 0.0  # sd of Gaussian noise added to every feature before each projection
    n_fake: int = 0  # fake features drawn uniformly in the room volume before each projection
    n_removed: int = 0  # real features removed at random before each projection
    max_rotation_rad: float = 0.0  # each projection is rotated by a uniform angle in +-this
    # -- fixed by the paper ------------------------------------------------------------------
    depth_m: float = 5.0  # length of the y-direction walls b and d, metres
    wall_height_m: float = 2.0  # walls rise from the floor to this height, metres
    roughness_m: float = 0.001  # sd of each feature's offset from its wall plane, metres
    camera_height_m: float = 1.0  # camera height above the floor, metres
    max_iterations: int = 2000  # a run fails after this many steps without arriving
    max_distance_factor: float = 10.0  # a run fails once it drove this times the ideal distance
    max_blind_steps: int = 5  # a run fails when more consecutive steps than this had no vector
    # -- open choices (see the class docstring for each reason) ------------------------------
    projection: str = "cylindrical"  # "cylindrical" (unit cylinder) or "equirectangular" (sphere)
    vertical_fov_deg: tuple[float, float] = (-30.0, 30.0)  # visible elevation band, degrees
    start_xy_m: tuple[float, float] = (-1.0, -1.0)  # start position in the floor plane, metres
    goal_xy_m: tuple[float, float] = (1.0, 1.0)  # goal (home) position, metres
    gain: float = 1.0  # step = gain * floor part of the homing vector, metres per unit
    max_step_m: float = 0.0  # cap on one step's length, metres; 0 means no cap
    arrival_radius_m: float = 0.07  # a run arrives within this distance of the goal, metres
    random_vector_m: float = 0.1  # length of the random homing vector used when blind
    home_view: str = "snapshot"  # "snapshot" (one home projection) or "same_features" (eq. 2)
    noise_accumulates: bool = False  # noise moves the features for good (a random walk)
    # -- alternative readings (off by default; see docs/reproduction.md for their figures) ----
    projection_radius_m: float = 1.0  # radius of the projection cylinder (sphere), metres
    scale_start_goal: bool = False  # start and goal are given for the 5 x 5 m room, scaled
    stop_hv_m: float = 0.0  # a run also ends (successfully) once |homing vector| < this; 0 off

    def __post_init__(self) -> None:
        if self.projection in LEGACY_PROJECTIONS:
            new = LEGACY_PROJECTIONS[self.projection]
            warnings.warn(
                f"projection={self.projection!r} is deprecated; use {new!r}",
                DeprecationWarning,
                stacklevel=3,
            )
            object.__setattr__(self, "projection", new)
        if self.projection not in PROJECTIONS:
            raise AlvimgError(f"projection={self.projection!r} is not one of {PROJECTIONS}")
        if self.home_view not in HOME_VIEWS:
            raise AlvimgError(f"home_view={self.home_view!r} is not one of {HOME_VIEWS}")
        check_numbers(self, self.number_rules)
        lo, hi = self.vertical_fov_deg
        if not lo < hi or (self.projection == "cylindrical" and (lo <= -90 or hi >= 90)):
            raise AlvimgError(
                f"vertical_fov_deg={[lo, hi]} must satisfy -90 <= lo < hi <= 90 "
                "(strictly inside for a cylinder)"
            )
        checks = {
            "n_removed": self.n_removed <= self.n_features,
            "start_xy_m": self.start_xy_m != self.goal_xy_m,
        }
        for name, ok in checks.items():
            if not ok:
                raise AlvimgError(
                    f"simulation setting {name}={getattr(self, name)!r} is out of range"
                )
        self.room()  # validates the world and wall sizes

    def room(self) -> WallWorld:
        return WallWorld(
            world=self.world,
            wall_length=self.wall_length_m,
            depth=self.depth_m,
            wall_height=self.wall_height_m,
            roughness=self.roughness_m,
        )

    def start_goal_xy_m(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """The run's start and goal in metres (scaled with the room when ``scale_start_goal``)."""
        if not self.scale_start_goal:
            return self.start_xy_m, self.goal_xy_m
        kx, ky = self.wall_length_m / 5.0, self.depth_m / 5.0
        return tuple((x * kx, y * ky) for x, y in (self.start_xy_m, self.goal_xy_m))

    @property
    def ideal_distance_m(self) -> float:
        return math.dist(*self.start_goal_xy_m())

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> SimSettings:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise AlvimgError(f"unknown simulation settings {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


@dataclass
class RunResults:
    """Outcome of many runs, one array entry per run (in the order the runs were given).

    ``excess_m`` is driven minus ideal distance; ``mean_hv_m`` the mean floor-plane length of the
    homing vectors computed during the run (NaN when none was).
    """

    success: np.ndarray  # bool (R,)
    reason: np.ndarray  # int8 (R,), index into REASONS
    iterations: np.ndarray  # int (R,), steps taken
    driven_m: np.ndarray  # float (R,), path length
    ideal_m: np.ndarray  # float (R,), straight start-goal distance
    mean_hv_m: np.ndarray  # float (R,)
    final_xy_m: np.ndarray  # float (R, 2), position at the end of the run

    @property
    def excess_m(self) -> np.ndarray:
        return self.driven_m - self.ideal_m

    def __len__(self) -> int:
        return len(self.success)

    @classmethod
    def empty(cls, n: int) -> RunResults:
        return cls(
            success=np.zeros(n, bool),
            reason=np.zeros(n, np.int8),
            iterations=np.zeros(n, np.int64),
            driven_m=np.zeros(n),
            ideal_m=np.zeros(n),
            mean_hv_m=np.full(n, np.nan),
            final_xy_m=np.zeros((n, 2)),
        )

    @classmethod
    def concatenate(cls, parts: Sequence[RunResults]) -> RunResults:
        return cls(
            **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)}
        )


class _Draw(NamedTuple):
    """The random disturbance of one projection (see :func:`_draw_projection`)."""

    noise: np.ndarray | None  # (3, N) standard normals, scaled by noise_sd_m
    removal_keys: np.ndarray | None  # (N,) uniform keys; the n_removed smallest are removed
    fakes: np.ndarray | None  # (3, n_fake) points in the room volume, metres
    rotation_rad: float  # panorama rotation


def _draw_into(rng: np.random.Generator, s: SimSettings, noise_out, keys_out, fakes_out):
    """Draw one projection's disturbances into buffers, in the one order both engines use.

    Fills ``noise_out`` (3, N) with standard normals when ``s`` has noise, ``keys_out`` (N,)
    with uniform removal keys when it removes features and ``fakes_out`` (3, n_fake) with
    uniform unit-cube points (see :func:`_scale_fakes`) when it adds fakes; returns the
    panorama rotation in radians. Removing the features with the ``n_removed`` smallest keys
    removes a uniformly random subset of that size; unlike ``Generator.choice`` the keys of
    many runs can then be partitioned in one call.
    """
    if s.noise_sd_m > 0:
        rng.standard_normal(out=noise_out)
    if s.n_removed:
        rng.random(out=keys_out)
    if s.n_fake:
        rng.random(out=fakes_out)
    a = s.max_rotation_rad
    return float(rng.uniform(-a, a)) if a else 0.0


def _scale_fakes(unit, length_m, depth_m, height_m) -> None:
    """Map unit-cube points ``(..., 3, F)`` in place into the room's volume (centred, metres)."""
    unit[..., 0, :] -= 0.5
    unit[..., 0, :] *= length_m
    unit[..., 1, :] -= 0.5
    unit[..., 1, :] *= depth_m
    unit[..., 2, :] *= height_m


def _draw_projection(rng: np.random.Generator, s: SimSettings) -> _Draw:
    """One projection's disturbances as a :class:`_Draw` (the plain engine's view)."""
    noise = np.empty((3, s.n_features)) if s.noise_sd_m > 0 else None
    keys = np.empty(s.n_features) if s.n_removed else None
    fakes = np.empty((3, s.n_fake)) if s.n_fake else None
    rotation = _draw_into(rng, s, noise, keys, fakes)
    if fakes is not None:
        _scale_fakes(fakes, s.wall_length_m, s.depth_m, s.wall_height_m)
    return _Draw(noise, keys, fakes, rotation)


def _present(keys: np.ndarray, n_removed: int) -> np.ndarray:
    """Which features survive removal: all but the ``n_removed`` smallest keys (last axis)."""
    kth = np.partition(keys, n_removed - 1, axis=-1)[..., n_removed - 1 : n_removed]
    return keys > kth


def _kept(keys: np.ndarray, n_removed: int) -> np.ndarray:
    """Indices ``(..., N - n_removed)`` of the surviving features (in no particular order)."""
    return np.argpartition(keys, n_removed - 1, axis=-1)[..., n_removed:]


def _random_vector(rng: np.random.Generator, s: SimSettings) -> np.ndarray:
    """The random floor-plane homing vector of a blind step with no previous vector."""
    angle = rng.uniform(0.0, 2.0 * np.pi)
    return s.random_vector_m * xy_from_compass(angle)


def _features(rng: np.random.Generator, s: SimSettings) -> np.ndarray:
    """The run's real features ``(N, 3)``, re-drawn uniformly on the walls for every run."""
    return s.room().sample_features(s.n_features, rng)


def _step(hv_xy: np.ndarray, s: SimSettings) -> np.ndarray:
    """Floor-plane steps ``(..., 2)`` for homing vectors ``(..., 2)``: gain, then the cap."""
    step = s.gain * hv_xy
    if s.max_step_m > 0:
        length = np.linalg.norm(step, axis=-1, keepdims=True)
        step = step * np.minimum(1.0, s.max_step_m / np.maximum(length, 1e-300))
    return step


# ------------------------------------------------------------------------------------------
# The plain engine: one run, per-step numpy
# ------------------------------------------------------------------------------------------
def _project_plain(features: np.ndarray, cam_xy: np.ndarray, draw: _Draw, s: SimSettings):
    """ALV ``(3,)`` (world frame, rotated) of one disturbed projection, or None if blind."""
    points = features if draw.noise is None else features + s.noise_sd_m * draw.noise.T
    present = np.ones(len(points), bool)
    if draw.removal_keys is not None:
        present = _present(draw.removal_keys, s.n_removed)
    if draw.fakes is not None:
        points = np.vstack([points, draw.fakes.T])
        present = np.concatenate([present, np.ones(draw.fakes.shape[1], bool)])
    cam = np.array([cam_xy[0], cam_xy[1], s.camera_height_m])
    rays_in_world = points - cam
    _, lat = angles_from_bearings(rays_in_world)
    lo, hi = np.deg2rad(s.vertical_fov_deg)
    visible = present & (lat >= lo) & (lat <= hi)
    if not visible.any():
        return None
    if s.projection == "cylindrical":
        scale = np.hypot(rays_in_world[:, 0], rays_in_world[:, 1])
    else:
        scale = np.linalg.norm(rays_in_world, axis=1)
    alv = average_landmark_vector(rays_in_world / scale[:, None], mask=visible)
    return rotate_bearings_yaw(s.projection_radius_m * alv, draw.rotation_rad)


def simulate_run(settings: SimSettings, seed, record_path: bool = False):
    """Simulate one run, one step at a time.

    Parameters
    ----------
    settings : SimSettings
    seed : int or sequence of int
        Seed of the run's own generator (``numpy.random.default_rng(seed)``).
    record_path : bool
        Also return the robot's positions.

    Returns
    -------
    result : RunResults
        Of length 1.
    path_xy_m : ndarray of shape (iterations + 1, 2)
        Only when ``record_path``: start, every position after a step, in metres.
    """
    s = settings
    rng = np.random.default_rng(seed)
    features = _features(rng, s)
    start_xy, goal_xy = s.start_goal_xy_m()
    goal = np.array(goal_xy)
    snapshot = s.home_view == "snapshot"

    def drawn():
        nonlocal features
        draw = _draw_projection(rng, s)
        if s.noise_accumulates and draw.noise is not None:
            features = features + s.noise_sd_m * draw.noise.T
            draw = draw._replace(noise=None)
        return draw

    home = None
    if snapshot:
        draw = drawn()  # first: it may move the features
        home = _project_plain(features, goal, draw, s)
    pos = np.array(start_xy)
    path = [pos.copy()]
    prev_hv = None
    blind = iterations = 0
    driven = 0.0
    hv_lengths = []
    reason = None
    while reason is None:
        if np.hypot(*(pos - goal)) <= s.arrival_radius_m:
            reason = ARRIVED
            break
        if iterations >= s.max_iterations:
            reason = ITERATIONS
            break
        draw = drawn()
        alv = _project_plain(features, pos, draw, s)
        if not snapshot:  # eq. 2 with one feature set: home seen through the same disturbance
            home = _project_plain(features, goal, draw._replace(rotation_rad=0.0), s)
        if alv is None or home is None:
            blind += 1
            if blind > s.max_blind_steps:
                reason = BLIND
                break
            hv_xy = prev_hv if prev_hv is not None else _random_vector(rng, s)
        else:
            blind = 0
            hv = homing_vector(alv, home)
            hv_lengths.append(float(homing_direction(hv)[1]))
            if hv_lengths[-1] < s.stop_hv_m:  # the robot believes it is home
                reason = ARRIVED
                break
            hv_xy = hv[:2]
            prev_hv = hv_xy if np.any(hv_xy) else None
        step = _step(hv_xy, s)
        pos = pos + step
        driven += float(np.hypot(*step))
        iterations += 1
        path.append(pos.copy())
        if driven > s.max_distance_factor * s.ideal_distance_m:
            reason = DISTANCE
    res = RunResults(
        success=np.array([reason == ARRIVED]),
        reason=np.array([reason], np.int8),
        iterations=np.array([iterations]),
        driven_m=np.array([driven]),
        ideal_m=np.array([s.ideal_distance_m]),
        mean_hv_m=np.array([np.mean(hv_lengths) if hv_lengths else np.nan]),
        final_xy_m=pos[None].copy(),
    )
    return (res, np.array(path)) if record_path else res


# ------------------------------------------------------------------------------------------
# The batched engine: many runs in lockstep
# ------------------------------------------------------------------------------------------
# Settings that every run of one batch must share (they fix array shapes or the update rule);
# the rest (world, room size, noise, rotation, start, goal) may differ from run to run.
_SHARED = (
    "n_features",
    "n_fake",
    "n_removed",
    "camera_height_m",
    "projection",
    "vertical_fov_deg",
    "gain",
    "max_step_m",
    "arrival_radius_m",
    "random_vector_m",
    "max_iterations",
    "max_distance_factor",
    "max_blind_steps",
    "home_view",
    "noise_accumulates",
    "projection_radius_m",
    "stop_hv_m",
)


def shared_key(s: SimSettings) -> tuple:
    # Noisy runs batch apart: noise costs a pass over every row of the batch.
    return (*(getattr(s, name) for name in _SHARED), s.noise_sd_m > 0)


# Points per kernel call: the temporaries of a block stay in the CPU cache (measured on the
# dev machine: float64 runs at ~125 M points/s in 16k-point blocks, ~65 M/s in 64k ones).
_BLOCK_POINTS = 16384


def _bearing_sums(px, py, pz, cam_xy, s: SimSettings, present=None):
    """Sums of the floor-plane parts of the projected rays and the visible count, per run.

    Parameters
    ----------
    px, py, pz : ndarray of shape (B, M), float64 or float32
        Point coordinates in the world frame, metres; the arithmetic runs in their dtype.
    cam_xy : ndarray of shape (B, 2)
        Camera floor positions, metres (the camera is ``camera_height_m`` above the floor).
    present : ndarray of bool, shape (B, M), optional
        Points not removed.

    Returns
    -------
    sum_x, sum_y : ndarray of shape (B,)
    count : ndarray of shape (B,)
    """
    rows = max(1, _BLOCK_POINTS * (8 // px.dtype.itemsize) // max(px.shape[1], 1))
    if len(px) <= rows:
        return _bearing_sums_block(px, py, pz, cam_xy, s, present)
    parts = [
        _bearing_sums_block(
            px[i : i + rows],
            py[i : i + rows],
            pz[i : i + rows],
            cam_xy[i : i + rows],
            s,
            None if present is None else present[i : i + rows],
        )
        for i in range(0, len(px), rows)
    ]
    return tuple(np.concatenate(p) for p in zip(*parts, strict=True))


@functools.lru_cache(maxsize=64)
def _fov_limits(vertical_fov_deg: tuple[float, float], dtype: np.dtype) -> tuple:
    """The visible band's tangent limits ``(lo, hi)`` as ``dtype`` scalars.

    ``x <= hi`` against these gives the same answer for every ``x`` of ``dtype`` as against
    the float64 tangents (``hi`` is the largest ``dtype`` value not above the float64 one,
    ``lo`` the smallest not below), without casting the whole array up to float64.
    """
    lo64, hi64 = np.tan(np.deg2rad(vertical_fov_deg))
    lo, hi = dtype.type(lo64), dtype.type(hi64)
    if hi > hi64:
        hi = np.nextafter(hi, dtype.type(-np.inf))
    if lo < lo64:
        lo = np.nextafter(lo, dtype.type(np.inf))
    return lo, hi


def _bearing_sums_block(px, py, pz, cam_xy, s: SimSettings, present=None):
    """:func:`_bearing_sums` of one cache-sized block of rows."""
    cam_xy = cam_xy.astype(px.dtype, copy=False)  # float32 batches stay float32
    dx = px - cam_xy[:, :1]
    dy = py - cam_xy[:, 1:]
    dz = pz - s.camera_height_m
    inv = dx * dx
    tmp = np.multiply(dy, dy)
    inv += tmp
    if s.projection == "equirectangular":
        tan_elev = np.divide(dz, np.sqrt(inv, out=tmp), out=tmp)
        inv += dz * dz
    np.sqrt(inv, out=inv)
    np.divide(1.0, inv, out=inv)  # 1 / distance to the cylinder (or sphere) surface
    if s.projection == "cylindrical":
        tan_elev = np.multiply(dz, inv, out=dz)
    lo, hi = _fov_limits(s.vertical_fov_deg, px.dtype)
    visible = tan_elev <= hi
    visible &= np.greater_equal(tan_elev, lo, out=np.empty_like(visible))
    if present is not None:
        visible &= present
    inv *= visible
    return (
        np.einsum("ij,ij->i", dx, inv).astype(np.float64, copy=False),
        np.einsum("ij,ij->i", dy, inv).astype(np.float64, copy=False),
        np.count_nonzero(visible, axis=1),
    )


class _Batch:
    """The state of the active runs of one batch; rows are runs, every row is still running."""

    _ARRAYS = (
        "rows",
        "fx",
        "fy",
        "fz",
        "pos",
        "goal",
        "home",
        "home_ok",
        "prev",
        "has_prev",
        "blind",
        "iterations",
        "driven",
        "limit",
        "hv_sum",
        "hv_count",
        "noise_sd",
        "max_rot",
        "room",
        "reason",
    )

    def __init__(self, s0: SimSettings, max_rows: int, dtype="float64"):
        self.s0 = s0
        self.max_rows = max_rows
        self.dtype = np.dtype(dtype)  # of the feature arrays and the projection arithmetic
        self.rows = np.zeros(0, np.int64)  # index of each run in the caller's list
        self.fx = self.fy = self.fz = np.zeros((0, s0.n_features), self.dtype)  # features, m
        self.pos = self.goal = self.home = self.prev = np.zeros((0, 2))  # floor vectors
        self.home_ok = self.has_prev = np.zeros(0, bool)
        self.blind = self.iterations = self.hv_count = np.zeros(0, np.int64)
        self.driven = self.limit = self.hv_sum = np.zeros(0)  # limit: factor x ideal distance
        self.noise_sd = self.max_rot = np.zeros(0)  # per-run disturbance sizes
        self.room = np.zeros((0, 3))  # per-run room length, depth and height (fakes), metres
        self.reason = np.zeros(0, np.int8)  # -1 while running, else why the run ended
        self.settings: list[SimSettings] = []
        self.rngs: list[np.random.Generator] = []
        self._buffers: dict[str, np.ndarray] = {}  # see _scratch

    def __len__(self) -> int:
        return len(self.rows)

    def _scratch(self, name: str, shape: tuple, dtype=np.float64) -> np.ndarray:
        """A reusable buffer of ``shape`` (rows first); its contents are undefined."""
        buf = self._buffers.get(name)
        if buf is None or buf.shape[0] < shape[0] or buf.shape[1:] != shape[1:]:
            rows = max(shape[0], self.max_rows)
            buf = self._buffers[name] = np.empty((rows, *shape[1:]), dtype)
        return buf[: shape[0]]

    def alvs(self, cam_xy, draw, rotate: bool = True):
        """Disturbed ALV floor parts ``(B, 2)`` and visible counts ``(B,)`` of every row.

        ``draw`` is :meth:`draw`'s ``(noise, keys, fakes, rotation)`` or None (undisturbed).
        """
        noise, keys, fakes, rotation = draw if draw is not None else (None,) * 4
        fx, fy, fz = self.fx, self.fy, self.fz
        if noise is not None:
            sd = self.noise_sd[:, None]
            noisy = []
            for k, f in enumerate((fx, fy, fz)):
                # f + (sd * noise).astype(dtype), in a reused buffer: the product is rounded to
                # the feature dtype exactly as astype rounds it.
                buf = self._scratch(f"noisy{k}", f.shape, self.dtype)
                np.multiply(sd, noise[:, k], out=buf, casting="same_kind")
                noisy.append(np.add(f, buf, out=buf))
            fx, fy, fz = noisy
        present = None
        k = self.s0.n_removed
        if k > self.s0.n_features // 2:  # few survive: gather them rather than mask
            kept = _kept(keys, k)
            fx, fy, fz = (np.take_along_axis(a, kept, axis=1) for a in (fx, fy, fz))
        elif k:
            present = _present(keys, k)
        sx, sy, count = _bearing_sums(fx, fy, fz, cam_xy, self.s0, present)
        if fakes is not None:
            f = fakes
            if fakes.dtype != self.dtype:
                f = self._scratch("fakes_cast", fakes.shape, self.dtype)
                f[...] = fakes  # the same rounding as astype
            fsx, fsy, fcount = _bearing_sums(f[:, 0], f[:, 1], f[:, 2], cam_xy, self.s0)
            sx, sy, count = sx + fsx, sy + fsy, count + fcount
        total = np.maximum(count, 1) / self.s0.projection_radius_m
        ax, ay = sx / total, sy / total
        if not rotate or rotation is None:
            return np.stack([ax, ay], axis=1), count
        c, sn = np.cos(rotation), np.sin(rotation)
        # The same yaw rotation as conventions.rotate_bearings_yaw.
        return np.stack([c * ax + sn * ay, -sn * ax + c * ay], axis=1), count

    def draw(self):
        """One projection's disturbances for every row, drawn straight into batch buffers.

        Returns ``(noise (B, 3, N), keys (B, N), fakes (B, 3, F) in metres, rotation (B,))``
        with None for what no row has, or None when no row is disturbed at all.
        """
        s0 = self.s0
        any_noise, any_rot = bool(self.noise_sd.any()), bool(self.max_rot.any())
        if not (s0.n_removed or s0.n_fake or any_noise or any_rot):
            return None
        n = len(self)
        # The buffers are reused from step to step (fresh large arrays cost page faults); no
        # draw outlives the step that made it.
        noise = self._scratch("noise", (n, 3, s0.n_features)) if any_noise else None
        keys = self._scratch("keys", (n, s0.n_features)) if s0.n_removed else None
        fakes = self._scratch("fakes", (n, 3, s0.n_fake)) if s0.n_fake else None
        if noise is not None and not bool(self.noise_sd.all()):
            noise[self.noise_sd == 0] = 0.0  # rows without noise are not drawn
        rotation = np.array(
            [
                _draw_into(
                    self.rngs[j],
                    self.settings[j],
                    None if noise is None else noise[j],
                    None if keys is None else keys[j],
                    None if fakes is None else fakes[j],
                )
                for j in range(n)
            ]
        )
        if fakes is not None:
            _scale_fakes(fakes, *(self.room[:, k, None] for k in range(3)))
        if noise is not None and s0.noise_accumulates:  # the noise moves the features for good
            sd = self.noise_sd[:, None]
            for k, f in enumerate((self.fx, self.fy, self.fz)):
                f += (sd * noise[:, k]).astype(self.dtype, copy=False)
            noise = None
        return noise, keys, fakes, rotation if any_rot else None

    def admit(self, rows: Sequence[int], settings: Sequence[SimSettings], seeds) -> None:
        """Start new runs: draw their features, take the home snapshot, append them."""
        new = _Batch(self.s0, 0, self.dtype)
        new.rows = np.asarray(rows, np.int64)
        new.settings = [settings[r] for r in rows]
        new.rngs = [np.random.default_rng(seeds[r]) for r in rows]
        feats = np.stack([_features(g, s) for g, s in zip(new.rngs, new.settings, strict=True)])
        new.fx, new.fy, new.fz = (
            np.ascontiguousarray(feats[:, :, k], dtype=self.dtype) for k in range(3)
        )
        n = len(rows)
        ends = np.array([s.start_goal_xy_m() for s in new.settings]).reshape(-1, 2, 2)
        new.pos, new.goal = ends[:, 0].copy(), ends[:, 1].copy()
        new.limit = np.array([s.max_distance_factor * s.ideal_distance_m for s in new.settings])
        new.noise_sd = np.array([s.noise_sd_m for s in new.settings])
        new.max_rot = np.array([s.max_rotation_rad for s in new.settings])
        new.room = np.array([(s.wall_length_m, s.depth_m, s.wall_height_m) for s in new.settings])
        new.home, new.home_ok = np.zeros((n, 2)), np.zeros(n, bool)
        if self.s0.home_view == "snapshot":
            new.home, count = new.alvs(new.goal, new.draw())
            new.home_ok = count > 0
        new.prev, new.has_prev = np.zeros((n, 2)), np.zeros(n, bool)
        new.blind, new.iterations, new.hv_count = (np.zeros(n, np.int64) for _ in range(3))
        new.driven, new.hv_sum = np.zeros(n), np.zeros(n)
        # A start within the arrival radius has arrived before its first step.
        arrived = np.hypot(*(new.pos - new.goal).T) <= self.s0.arrival_radius_m
        new.reason = np.where(arrived, ARRIVED, -1).astype(np.int8)
        for name in self._ARRAYS:
            setattr(self, name, np.concatenate([getattr(self, name), getattr(new, name)]))
        self.settings += new.settings
        self.rngs += new.rngs

    def step(self) -> None:
        """Project, compute the homing vectors, move every row once, apply the run rules."""
        s0 = self.s0
        draw = self.draw()
        alv, count = self.alvs(self.pos, draw)
        if s0.home_view == "same_features":
            self.home, home_count = self.alvs(self.goal, draw, rotate=False)
            self.home_ok = home_count > 0
        seen = (count > 0) & self.home_ok
        hv = alv - self.home
        hv_len = np.hypot(hv[:, 0], hv[:, 1])
        self.hv_sum += np.where(seen, hv_len, 0.0)
        self.hv_count += seen
        self.blind = np.where(seen, 0, self.blind + 1)
        reason = self.reason
        if s0.stop_hv_m > 0:  # the robot believes it is home
            reason[seen & (hv_len < s0.stop_hv_m)] = ARRIVED
        reason[self.blind > s0.max_blind_steps] = BLIND
        if not seen.all():
            # Blind steps reuse the previous vector, or draw a random one (rare: a Python loop).
            for i in np.flatnonzero(~seen & (reason < 0)):
                hv[i] = (
                    self.prev[i]
                    if self.has_prev[i]
                    else _random_vector(self.rngs[i], self.settings[i])
                )
            new_prev = seen & np.any(hv != 0, axis=1)
            self.prev[new_prev] = hv[new_prev]
            self.has_prev[seen] = new_prev[seen]
        else:
            self.prev = hv
            self.has_prev = np.any(hv != 0, axis=1)
        go = reason < 0
        step = _step(hv, s0) * go[:, None]  # rows that just failed stand still
        self.pos = self.pos + step
        self.driven = self.driven + np.hypot(step[:, 0], step[:, 1])
        self.iterations += go
        reason[go & (self.driven > self.limit)] = DISTANCE
        go = reason < 0
        arrived = np.hypot(*(self.pos - self.goal).T) <= s0.arrival_radius_m
        reason[go & arrived] = ARRIVED
        reason[go & ~arrived & (self.iterations >= s0.max_iterations)] = ITERATIONS

    def finish(self, out: RunResults) -> None:
        """Write the rows whose run has ended into ``out`` and drop them from the batch."""
        done = self.reason >= 0
        if not done.any():
            return
        r = self.rows[done]
        out.success[r] = self.reason[done] == ARRIVED
        out.reason[r] = self.reason[done]
        out.iterations[r] = self.iterations[done]
        out.driven_m[r] = self.driven[done]
        out.final_xy_m[r] = self.pos[done]
        with np.errstate(invalid="ignore", divide="ignore"):
            out.mean_hv_m[r] = self.hv_sum[done] / self.hv_count[done]
        keep = ~done
        for name in self._ARRAYS:
            setattr(self, name, getattr(self, name)[keep])
        idx = np.flatnonzero(keep)
        self.settings = [self.settings[i] for i in idx]
        self.rngs = [self.rngs[i] for i in idx]


def _batch_rows(s: SimSettings, chunk_points: int) -> int:
    """How many runs one batch holds so that runs x points stays near ``chunk_points``."""
    return max(1, chunk_points // (s.n_features + s.n_fake))


def _simulate_group(settings, seeds, rows, out: RunResults, chunk_points: int, dtype) -> None:
    """Run ``rows`` (all with one :func:`shared_key`) in lockstep, writing into ``out``."""
    s0 = settings[rows[0]]
    batch = _Batch(s0, _batch_rows(s0, chunk_points), dtype)
    queue = list(rows)
    while queue or len(batch):
        free = batch.max_rows - len(batch)
        # Refill in chunks (each admission copies the batch) but never let it run dry.
        if queue and (free >= max(1, batch.max_rows // 4) or len(batch) < batch.max_rows // 4):
            batch.admit(queue[:free], settings, seeds)
            del queue[:free]
            batch.finish(out)  # runs that start at the goal
        if len(batch):
            batch.step()
            batch.finish(out)


def simulate_runs(
    settings: Sequence[SimSettings],
    seeds: Sequence,
    chunk_points: int = 65536,
    dtype: str = "float64",
) -> RunResults:
    """Simulate many runs in lockstep batches; the same results as :func:`simulate_run`.

    Parameters
    ----------
    settings : sequence of SimSettings, length R
        One per run; runs that share the shape-defining settings (feature counts, projection,
        step rule, limits) are batched together, the others (world, room, noise, rotation,
        start, goal) may differ within a batch.
    seeds : sequence of length R
        Each run's seed (an int or a sequence of ints for ``numpy.random.default_rng``).
    chunk_points : int
        Bound on runs x points held in one batch; bounds memory (about 100 bytes a point).
    dtype : {"float64", "float32"}
        Of the feature arrays and the projection arithmetic. ``"float64"`` reproduces
        :func:`simulate_run` to rounding. ``"float32"`` runs the projections several times
        faster and gives the same outcomes up to float32 rounding of the bearings (about 1e-7
        relative; positions, ALVs, steps and all random draws stay float64).

    Returns
    -------
    RunResults
        One entry per run, in the given order.
    """
    if len(settings) != len(seeds):
        raise AlvimgError(f"{len(settings)} settings but {len(seeds)} seeds")
    if dtype not in ("float64", "float32"):
        raise AlvimgError(f"dtype={dtype!r} must be 'float64' or 'float32'")
    out = RunResults.empty(len(settings))
    out.ideal_m[:] = [s.ideal_distance_m for s in settings]
    groups: dict[tuple, list[int]] = {}
    for i, s in enumerate(settings):
        groups.setdefault(shared_key(s), []).append(i)
    for rows in groups.values():
        _simulate_group(settings, seeds, rows, out, chunk_points, dtype)
    return out
