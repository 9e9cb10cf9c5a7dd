"""Capture layouts and one capture's rendering: scene + poses -> panoramas with truth.

:func:`plan_render` places captures (a grid, random free positions, or a CSV list), checks
that each keeps a clearance from everything in the scene, and draws their conditions;
:func:`render_job` renders one panorama (in a worker process, which builds the scene once
from its settings) with its labels (the walls' features per image; optional depth maps).
:mod:`alvimg.render.folder` turns them into a dataset folder per ``docs/CONVENTIONS.md``.
The same seed gives byte-identical files.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from alvimg.conventions import Projection, angles_from_bearings, rotate_bearings_yaw, wrap_2pi
from alvimg.dataset import COLUMN_RULES, csv_records, parse_number
from alvimg.errors import AlvimgError
from alvimg.render.conditions import (
    CaptureConditions,
    ConditionSettings,
    camera_pipeline,
    plan_conditions,
    render_capture,
    scene_for_capture,
)
from alvimg.render.office import OfficeSettings, office_scene
from alvimg.render.raycast import (
    Raycaster,
    RenderSettings,
    camera_effects,
    clearance_ok,
    render_panorama,
)
from alvimg.render.scene import Scene, load_mesh_scene
from alvimg.render.street import StreetSettings, street_scene
from alvimg.render.walls import WallsSettings, walls_scene
from alvimg.utils import (
    atomic_path,
    atomic_write_bytes,
    atomic_write_text,
    csv_cell,
)
from alvimg.validate import (
    DEGREES,
    METRES,
    NON_NEGATIVE_DEGREES,
    NON_NEGATIVE_METRES,
    POSITIVE_COUNT,
    POSITIVE_METRES,
    Number,
    check_numbers,
    number_rules,
)

LAYOUTS = ("grid", "random", "csv", "line")
HEADINGS = ("random", "fixed", "given", "travel")
IMAGE_FORMATS = ("jpg", "png")


@number_rules(
    max_texture_px=Number(lo=8, hi=65536, whole=True, unit="pixels"),
    floor_xy=METRES,
    camera_height=METRES,
)
@dataclass(frozen=True)
class MeshSettings:
    """A mesh file that trimesh loads, as a scene."""

    path: str  # glTF/GLB, OBJ+MTL, ...
    max_texture_px: int = 1024  # textures are downscaled to this size on a side
    floor_xy: tuple[float, float, float, float] | None = None  # capture area; None = bounds
    camera_height: float = 1.2  # default camera height above the lowest point, metres

    def __post_init__(self) -> None:
        # Settings are cache keys (one scene per process): keep them hashable.
        object.__setattr__(self, "path", str(self.path))
        check_numbers(self, self.number_rules)


SceneSettings = OfficeSettings | WallsSettings | MeshSettings | StreetSettings


@number_rules(
    nx=POSITIVE_COUNT,
    ny=POSITIVE_COUNT,
    spacing=POSITIVE_METRES,
    origin_xy=METRES,
    n_random=POSITIVE_COUNT,
    min_separation=NON_NEGATIVE_METRES,
    max_separation=POSITIVE_METRES,
    max_pair_distance=POSITIVE_METRES,
    step_jitter=Number(lo=0, hi=1, hi_open=True),
    sway=NON_NEGATIVE_METRES,
    turn_deg=NON_NEGATIVE_DEGREES,
    heading_deg=DEGREES,
    camera_height=METRES,
    clearance=NON_NEGATIVE_METRES,
    compass_noise_deg=NON_NEGATIVE_DEGREES,
    jpeg_quality=Number(lo=1, hi=100, whole=True),
    seed=Number(whole=True),
)
@dataclass(frozen=True)
class CaptureSettings:
    """Where the captures stand, which way they face, and how the files are written."""

    # "grid", "random" (free floor), "csv" (positions_csv) or "line": nx captures from
    # origin_xy along heading_deg, steps of spacing x U(1 - step_jitter, 1 + step_jitter)
    layout: str = "grid"
    nx: int = 7  # grid columns (along x)
    ny: int = 5  # grid rows (along y)
    spacing: float = 0.5  # grid spacing, metres
    origin_xy: tuple[float, float] | None = None  # grid centre, metres; None = scene's home
    n_random: int = 20  # number of random captures
    min_separation: float = 0.3  # metres between random captures
    # metres: each random capture lies within this of an earlier one (None = anywhere)
    max_separation: float | None = field(default=None, metadata={"omit_default": True})
    # metres: every pair of random captures at most this far apart (None = no bound): a
    # room-scale cluster in which each pair is min_separation to max_pair_distance apart
    max_pair_distance: float | None = field(default=None, metadata={"omit_default": True})
    step_jitter: float = field(default=0.5, metadata={"omit_default": True})  # line steps
    # metres, sd of a line capture's sideways offset from the line (a walker's sway)
    sway: float = field(default=0.0, metadata={"omit_default": True})
    positions_csv: str | None = None  # CSV with x, y (and optional id, heading, z) columns
    # "random", "fixed" (heading_deg), "given" (CSV heading column) or "travel": a line's
    # direction (heading_deg) plus Gaussian turns of sd turn_deg (the walker looks ahead)
    headings: str = "random"
    heading_deg: float = 0.0  # the fixed heading, degrees clockwise from north
    turn_deg: float = field(default=3.0, metadata={"omit_default": True})
    camera_height: float | None = None  # metres above the floor; None = the scene's default
    clearance: float = 0.35  # metres: no geometry this close around the camera's column
    compass_noise_deg: float = 2.0  # sd of the simulated compass's error, degrees
    image_format: str = "jpg"  # "jpg" or "png"
    jpeg_quality: int = 92  # 1..100
    depth: bool = False  # also write depth maps (depth/<id>.npy, float32 metres)
    seed: int = 0  # positions, headings, compass noise and camera noise

    def __post_init__(self) -> None:
        check_numbers(self, self.number_rules)
        if self.positions_csv is not None:
            object.__setattr__(self, "positions_csv", str(self.positions_csv))
        if self.layout not in LAYOUTS:
            raise AlvimgError(f"layout={self.layout!r} must be one of {LAYOUTS}")
        if self.headings not in HEADINGS:
            raise AlvimgError(f"headings={self.headings!r} must be one of {HEADINGS}")
        if self.headings == "given" and self.layout != "csv":
            raise AlvimgError("headings='given' needs layout='csv' with a heading column")
        if self.headings == "travel" and self.layout != "line":
            raise AlvimgError("headings='travel' needs layout='line'")
        if not 0 <= self.step_jitter < 1 or self.sway < 0 or self.turn_deg < 0:
            raise AlvimgError(
                f"step_jitter={self.step_jitter} must be in [0, 1), sway={self.sway} and "
                f"turn_deg={self.turn_deg} >= 0"
            )
        if self.layout == "csv" and not self.positions_csv:
            raise AlvimgError("layout='csv' needs positions_csv")
        if self.image_format not in IMAGE_FORMATS:
            raise AlvimgError(f"image_format={self.image_format!r} must be 'jpg' or 'png'")
        if self.max_separation is not None and self.max_separation <= self.min_separation:
            raise AlvimgError(
                f"min_separation={self.min_separation} must be >= 0 and below "
                f"max_separation={self.max_separation}"
            )
        if self.max_pair_distance is not None and not self.max_pair_distance > self.min_separation:
            raise AlvimgError(
                f"max_pair_distance={self.max_pair_distance} must be above "
                f"min_separation={self.min_separation}"
            )
        spacing = {
            "max_separation": self.max_separation,
            "max_pair_distance": self.max_pair_distance,
        }
        given = [f"{k}={v}" for k, v in spacing.items() if v is not None]
        if given and self.layout != "random":
            raise AlvimgError(
                f"{', '.join(given)} applies to layout='random' (not {self.layout!r})"
            )


@dataclass
class Capture:
    """One planned capture: where the camera stands and which way it faces."""

    id: str  # capture id, also the image's file stem
    x: float  # world frame, metres (east)
    y: float  # world frame, metres (north)
    z: float  # camera height in the world frame, metres
    heading_true_rad: float  # compass heading of the rendering camera, [0, 2 pi)
    heading_compass_rad: float  # the simulated compass reading (truth plus noise), [0, 2 pi)
    extra: dict = field(default_factory=dict)  # extra captures.csv columns (e.g. grid_i)
    conditions: CaptureConditions | None = None  # this capture's drawn conditions, if any


# --------------------------------------------------------------------------------------------
# Scenes (built once per process from their settings)
# --------------------------------------------------------------------------------------------
def build_scene(settings: SceneSettings) -> Scene:
    """The :class:`Scene` described by office, walls or mesh settings."""
    if isinstance(settings, OfficeSettings):
        return office_scene(settings)
    if isinstance(settings, WallsSettings):
        return walls_scene(settings)
    if isinstance(settings, StreetSettings):
        return street_scene(settings)
    if isinstance(settings, MeshSettings):
        scene = load_mesh_scene(settings.path, settings.max_texture_px, settings.floor_xy)
        scene.camera_height = settings.camera_height
        return scene
    raise AlvimgError(f"unknown scene settings {type(settings).__name__}")


# A few scenes per process (an office is ~25 MB of textures): a process that renders several
# scenes in turn (the test suite: 20 distinct scenes, 29 builds with 2 kept) builds each once.
@lru_cache(maxsize=8)
def _cached(settings: SceneSettings, engine: str) -> tuple[Scene, Raycaster]:
    scene = build_scene(settings)
    return scene, Raycaster(scene, engine)


# --------------------------------------------------------------------------------------------
# Layouts
# --------------------------------------------------------------------------------------------
def _grid(cs: CaptureSettings, scene: Scene) -> tuple[list[str], np.ndarray, list[dict]]:
    ox, oy = cs.origin_xy if cs.origin_xy is not None else scene.home_xy
    ids, xy, extra = [], [], []
    for j in range(cs.ny):
        for i in range(cs.nx):
            ids.append(f"x{i:02d}_y{j:02d}")
            xy.append(
                (ox + (i - (cs.nx - 1) / 2) * cs.spacing, oy + (j - (cs.ny - 1) / 2) * cs.spacing)
            )
            extra.append({"grid_i": i, "grid_j": j})
    return ids, np.array(xy), extra


def _random(
    cs: CaptureSettings, raycaster: Raycaster, camera_z: float, rng: np.random.Generator
) -> tuple[list[str], np.ndarray, list[dict]]:
    x0, x1, y0, y1 = raycaster.scene.floor_xy
    chosen: list[np.ndarray] = []
    for _ in range(200):
        cand = np.column_stack([rng.uniform(x0, x1, 256), rng.uniform(y0, y1, 256)])
        for p in cand[clearance_ok(raycaster, cand, camera_z, cs.clearance)]:
            gaps = [np.hypot(*(p - q)) for q in chosen]
            near = cs.max_separation is None or not gaps or min(gaps) <= cs.max_separation
            inside = cs.max_pair_distance is None or all(g <= cs.max_pair_distance for g in gaps)
            if near and inside and all(g >= cs.min_separation for g in gaps):
                chosen.append(p)
            if len(chosen) == cs.n_random:
                return (
                    [f"r{k:03d}" for k in range(cs.n_random)],
                    np.array(chosen),
                    [{} for _ in chosen],
                )
    apart = f"{cs.min_separation}" + (
        f"-{cs.max_separation}" if cs.max_separation is not None else ""
    )
    if cs.max_pair_distance is not None:
        apart += f" (every pair within {cs.max_pair_distance})"

    raise AlvimgError(
        f"found only {len(chosen)} of n_random={cs.n_random} free positions with clearance "
        f"{cs.clearance} m and separation {apart} m in floor {raycaster.scene.floor_xy}; "
        "ask for fewer (--n-random), a smaller --min-separation or --clearance"
    )


def _line(
    cs: CaptureSettings, scene: Scene, rng: np.random.Generator
) -> tuple[list[str], np.ndarray, list[dict]]:
    ox, oy = cs.origin_xy if cs.origin_xy is not None else scene.home_xy
    steps = cs.spacing * rng.uniform(1 - cs.step_jitter, 1 + cs.step_jitter, cs.nx - 1)
    along = np.concatenate([[0.0], np.cumsum(steps)])
    side = rng.normal(0.0, cs.sway, cs.nx) if cs.sway > 0 else np.zeros(cs.nx)
    th = np.deg2rad(cs.heading_deg)
    fwd, right = np.array([np.sin(th), np.cos(th)]), np.array([np.cos(th), -np.sin(th)])
    xy = np.array([ox, oy]) + along[:, None] * fwd + side[:, None] * right
    return [f"l{k:02d}" for k in range(cs.nx)], xy, [{"along_m": round(float(a), 4)} for a in along]


def _from_csv(cs: CaptureSettings) -> tuple[list[str], np.ndarray, list[dict]]:
    path = Path(cs.positions_csv)
    if not path.exists():
        raise AlvimgError(f"{path}: positions CSV not found")
    rows = csv_records(path)
    if not rows or not {"x", "y"} <= set(rows[0]):
        raise AlvimgError(f"{path}: needs a header with at least 'x' and 'y' columns")
    needed = ("x", "y", "heading") if cs.headings == "given" else ("x", "y")
    ids, xy, extra = [], [], []
    for k, row in enumerate(rows):
        # captures.csv's rules: finite metres and degrees, nothing missing where needed
        number = {
            c: parse_number(row.get(c) or "", path, k + 2, c, COLUMN_RULES[c])
            for c in ("x", "y", "z", "heading")
        }
        missing = [c for c in needed if math.isnan(number[c])]
        if missing:
            raise AlvimgError(f"{path}: line {k + 2}: no {' or '.join(missing)} ({row})")
        xy.append((number["x"], number["y"]))
        e = {"heading_deg": number["heading"]} if cs.headings == "given" else {}
        if not math.isnan(number["z"]):
            e["z"] = number["z"]
        ids.append(row.get("id") or f"p{k:03d}")
        extra.append(e)
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise AlvimgError(f"{path}: ids are not unique: {', '.join(dupes[:5])}")
    return ids, np.array(xy), extra


def _free_floor_hint(raycaster: Raycaster, camera_z: float, clearance: float) -> str:
    """Where free floor lies (sampled on a 40 x 40 grid), phrased as the fix to try."""
    x0, x1, y0, y1 = raycaster.scene.floor_xy
    gx, gy = np.meshgrid(np.linspace(x0, x1, 40), np.linspace(y0, y1, 40))
    cand = np.column_stack([gx.ravel(), gy.ravel()])
    free = cand[clearance_ok(raycaster, cand, camera_z, clearance)]
    if not len(free):
        return (
            f"no free floor found in {tuple(round(v, 2) for v in (x0, x1, y0, y1))} at camera "
            f"height {camera_z:.2f} m: give the floor area (--floor) or a lower --clearance"
        )
    centre = free[np.argmin(np.hypot(*(free - free.mean(0)).T))]
    lo, hi = free.min(0), free.max(0)
    return (
        f"free floor lies within x {lo[0]:.2f}..{hi[0]:.2f}, y {lo[1]:.2f}..{hi[1]:.2f} "
        f"(e.g. around {centre[0]:.2f} {centre[1]:.2f}): move the grid there with --origin, make "
        "it smaller (--nx, --ny, --spacing), lower --clearance, or use --layout random"
    )


def plan_captures(cs: CaptureSettings, raycaster: Raycaster) -> list[Capture]:
    """Positions, true headings and compass readings of every capture, checked for clearance."""
    scene = raycaster.scene
    rng = np.random.default_rng(cs.seed)
    height = scene.camera_height if cs.camera_height is None else cs.camera_height
    camera_z = scene.floor_z + height
    if cs.layout == "grid":
        ids, xy, extra = _grid(cs, scene)
    elif cs.layout == "random":
        ids, xy, extra = _random(cs, raycaster, camera_z, rng)
    elif cs.layout == "line":
        ids, xy, extra = _line(cs, scene, rng)
    else:
        ids, xy, extra = _from_csv(cs)
    zs = np.array([e.pop("z", camera_z) for e in extra], float)
    ok = np.zeros(len(ids), bool)
    for z in np.unique(zs):  # one batch of rays per camera height (usually one)
        same = zs == z
        ok[same] = clearance_ok(raycaster, xy[same], z, cs.clearance)
    if not ok.all():
        bad = [f"{ids[k]} at ({xy[k, 0]:.2f}, {xy[k, 1]:.2f})" for k in np.flatnonzero(~ok)[:5]]
        more = f" and {int((~ok).sum()) - 5} more" if (~ok).sum() > 5 else ""
        raise AlvimgError(
            f"{int((~ok).sum())} of {len(ids)} capture(s) lie outside the floor or within "
            f"clearance {cs.clearance} m of the scene: {', '.join(bad)}{more}; "
            f"{_free_floor_hint(raycaster, camera_z, cs.clearance)}"
        )
    n = len(ids)
    if cs.headings == "random":
        true = rng.uniform(0, 2 * np.pi, n)
    elif cs.headings == "fixed":
        true = np.full(n, np.deg2rad(cs.heading_deg))
    elif cs.headings == "travel":
        true = np.deg2rad(cs.heading_deg + rng.normal(0.0, cs.turn_deg, n))
    else:
        true = np.deg2rad([e.pop("heading_deg") for e in extra])
    true = wrap_2pi(true)
    compass = wrap_2pi(true + rng.normal(0.0, np.deg2rad(cs.compass_noise_deg), n))
    return [
        Capture(
            ids[k],
            float(xy[k, 0]),
            float(xy[k, 1]),
            float(zs[k]),
            float(true[k]),
            float(compass[k]),
            extra[k],
        )
        for k in range(n)
    ]


# --------------------------------------------------------------------------------------------
# Rendering one capture
# --------------------------------------------------------------------------------------------
def image_name(cs: CaptureSettings, capture_id: str) -> str:
    return f"images/{capture_id}.{cs.image_format}"


def encode_image(rgb_u8: np.ndarray, image_format: str, jpeg_quality: int) -> bytes:
    """JPEG or PNG bytes of an RGB uint8 image (written by OpenCV, so BGR order on disk)."""
    import cv2

    bgr = np.ascontiguousarray(rgb_u8[..., ::-1])
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if image_format == "jpg" else []
    ok, buf = cv2.imencode(f".{image_format}", bgr, params)
    if not ok:  # pragma: no cover - OpenCV always encodes a valid uint8 image
        raise AlvimgError(f"OpenCV could not encode a {image_format} image")
    return buf.tobytes()


def feature_labels(
    raycaster: Raycaster,
    features_world: np.ndarray,
    capture: Capture,
    projection: Projection,
    width: int,
    height: int,
    lens_baseline_m: float = 0.0,
) -> dict[str, np.ndarray]:
    """Where each 3-D feature ``(N, 3)`` appears in a capture's panorama, and whether it is seen.

    Returns per-feature arrays: ``u, v`` (fractional pixels, centres at +0.5 per the
    conventions), ``lon_deg, lat_deg`` (camera frame), ``bearing_deg`` (world compass),
    ``distance_m``, ``in_fov`` and ``visible`` (in the field of view and not occluded).
    With a two-lens camera (``lens_baseline_m`` > 0) each feature is seen from the lens whose
    half of the panorama its direction falls in (the front lens first); one that falls in
    neither (in the parallax gap at a seam) is out of view. Angles and distance are then
    those from that lens.
    """
    centre = np.array([capture.x, capture.y, capture.z])
    origin = np.broadcast_to(centre, features_world.shape)
    use_back = np.zeros(len(features_world), bool)
    if lens_baseline_m > 0:
        h = capture.heading_true_rad
        forward = 0.5 * lens_baseline_m * np.array([np.sin(h), np.cos(h), 0.0])
        front_cam = rotate_bearings_yaw(features_world - (centre + forward), -h)
        use_back = front_cam[:, 1] < 0
        origin = np.where(use_back[:, None], centre - forward, centre + forward)
    offset_world = features_world - origin
    distance = np.linalg.norm(offset_world, axis=1)
    dirs_world = offset_world / distance[:, None]
    # World -> camera is the inverse yaw rotation.
    dirs_cam = rotate_bearings_yaw(dirs_world, -capture.heading_true_rad)
    u, v, in_fov = projection.pixels_from_bearings(dirs_cam, width, height)
    in_fov = in_fov & ~(use_back & (dirs_cam[:, 1] >= 0))  # the back lens: the back half only
    lon, lat = angles_from_bearings(dirs_cam)
    hits = raycaster.cast(origin, dirs_world)
    # A feature is seen if the first surface along its ray is (within roughness) its own wall.
    unoccluded = hits.distance >= distance - 0.02
    return {
        "u": u,
        "v": v,
        "lon_deg": np.rad2deg(lon),
        "lat_deg": np.rad2deg(lat),
        "bearing_deg": np.rad2deg(wrap_2pi(capture.heading_true_rad + lon)),
        "distance_m": distance,
        "in_fov": in_fov,
        "visible": in_fov & unoccluded,
    }


def _labels_csv(labels: dict[str, np.ndarray]) -> str:
    cols = list(labels)
    lines = ["feature," + ",".join(cols)]
    n = len(labels[cols[0]])
    for k in range(n):
        cells = [str(k)]
        for c in cols:
            val = labels[c][k]
            cells.append(str(int(val)) if labels[c].dtype == bool else csv_cell(float(val), ".6f"))
        lines.append(",".join(cells))
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class CaptureJob:
    """One capture to render, with everything a worker process needs."""

    scene: SceneSettings
    render: RenderSettings
    capture: CaptureSettings
    root: str
    index: int
    conditions: ConditionSettings | None = None


_CONDITION_CASTERS: dict[tuple, Raycaster] = {}


def _condition_caster(job: CaptureJob, base: Scene, cc: CaptureConditions) -> Raycaster:
    """The raycaster of this capture's changed scene; kept while captures share it."""
    key = (job.scene, job.conditions, cc.key())
    if key not in _CONDITION_CASTERS:
        _CONDITION_CASTERS.clear()
        _CONDITION_CASTERS[key] = Raycaster(
            scene_for_capture(base, job.conditions, cc), job.render.engine
        )
    return _CONDITION_CASTERS[key]


def _render_one(job: CaptureJob, cap: Capture) -> str:
    scene, caster = _cached(job.scene, job.render.engine)
    root = Path(job.root)
    rs, cs = job.render, job.capture
    rng = np.random.default_rng([cs.seed, job.index])
    position = np.array([cap.x, cap.y, cap.z])
    if job.conditions is None:
        pano = render_panorama(caster, position, cap.heading_true_rad, rs)
        img = camera_effects(pano.rgb, rs, rng)
    else:
        caster = _condition_caster(job, scene, cap.conditions)
        pano = render_capture(caster, position, cap.heading_true_rad, rs, job.conditions)
        img = camera_pipeline(pano.rgb, rs, job.conditions, cap.conditions, rng)
    if cs.depth:
        with atomic_path(root / "depth" / f"{cap.id}.npy") as tmp:
            np.save(tmp, pano.depth.astype(np.float32))
    if scene.features is not None:
        baseline = (
            job.conditions.lens_baseline_m
            if job.conditions is not None and job.conditions.camera == "two-lens"
            else 0.0
        )
        labels = feature_labels(
            caster, scene.features, cap, rs.projection, rs.width, rs.height, baseline
        )
        atomic_write_text(root / "labels" / f"{cap.id}.csv", _labels_csv(labels))
    # The image last: its presence marks the capture as finished for a resumed run.
    atomic_write_bytes(
        root / image_name(cs, cap.id), encode_image(img, cs.image_format, cs.jpeg_quality)
    )
    return cap.id


def render_job(args: tuple[CaptureJob, Capture]) -> str:
    """Render one capture into its dataset folder (a picklable worker function)."""
    return _render_one(*args)


def plan_render(scene, capture, render, conditions) -> tuple[Scene, list[Capture]]:
    """The scene and its captures, with each capture's drawn conditions."""
    scene_obj, caster = _cached(scene, render.engine)
    captures = plan_captures(capture, caster)
    if conditions is not None:
        xyz = np.array([[c.x, c.y, c.z] for c in captures])
        headings = np.array([c.heading_true_rad for c in captures])
        drawn = plan_conditions(conditions, caster, xyz, capture.clearance, headings)
        for c, cc in zip(captures, drawn, strict=True):
            c.conditions = cc
            c.extra.update(cc.csv_columns(conditions))
    return scene_obj, captures


__all__ = [
    "Capture",
    "CaptureSettings",
    "CaptureJob",
    "MeshSettings",
    "build_scene",
    "clearance_ok",
    "feature_labels",
    "plan_captures",
    "plan_render",
    "render_job",
]
