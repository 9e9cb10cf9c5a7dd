"""Conditions that real cameras and rooms impose, rendered with exact truth.

:class:`ConditionSettings` describes them; every random draw is seeded, so the same settings
give byte-identical images. Three groups:

- **camera**: a two-lens 360 camera (front and back lens centres ``lens_baseline_m`` apart along
  the camera's forward axis, y; the front lens renders longitudes within +-90 deg, the back
  lens the rest, so the stitching seams at +-90 deg carry parallax; the pose in captures.csv is
  the rig centre), per-capture auto-exposure, gamma and white-balance jitter, a global
  exposure, vignetting about each lens axis, horizontal motion blur (a yaw during the
  exposure), and a tripod/robot mask (a black band at the bottom). Sensor noise and JPEG are
  :class:`~alvimg.render.raycast.RenderSettings` ``noise_sd`` and the capture's
  ``jpeg_quality``.
- **light**: ``light="lamps"`` lights the scene with its ceiling lamps as point lights
  (inverse-square falloff, cosine emission downwards, hard shadows from embree occlusion
  rays) and, by day, with daylight through the windows (a point light inside each window);
  ``condition="night"`` turns the daylight off and darkens the window views.
- **scene**: chairs moved and turned and the door opened (``move_objects_m``; once for the
  whole dataset or per capture), and passers-by (human-sized textured cylinders) standing at
  different free spots in different captures.

:func:`plan_conditions` draws the per-capture truth (in the main process, so it can be written
to captures.csv and ``labels/conditions.json``); :func:`render_capture` renders one capture
under it. Lamp light is computed once per output pixel (at its first supersample's hit) and
multiplies the pixel's mean albedo; textures stay supersampled.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from alvimg.conventions import Projection, rotate_bearings_yaw
from alvimg.errors import AlvimgError
from alvimg.render import textures as tx
from alvimg.render.raycast import (
    Panorama,
    Raycaster,
    RenderSettings,
    camera_effects,
    clearance_ok,
    flat_light,
    ray_grid,
)
from alvimg.render.scene import Scene, SceneBuilder
from alvimg.validate import (
    FRACTION,
    NON_NEGATIVE,
    NON_NEGATIVE_METRES,
    Number,
    check_numbers,
    number_rules,
)

CAMERAS = ("single", "two-lens")
LIGHTS = ("flat", "lamps")
DAYLIGHT = ("day", "night")
MOVES = ("once", "per-capture")

# Light levels, chosen so that a lit office wall renders near the flat light's 0.75-1.0.
AMBIENT = {"day": 0.40, "night": 0.22}  # light reaching every surface (bounced light)
LAMP_POWER = 3.0  # radiant intensity of one ceiling lamp along its axis, per metre squared
WINDOW_POWER = 5.0  # the same for the daylight through one window
SHADOW_MIN = 0.04  # below this contribution a source's shadow is not traced (invisible)
NIGHT_WINDOW = 0.12  # window views at night keep this fraction of their brightness
PASSER_RADIUS_M = 0.2  # a passer-by's body cylinder
PASSER_MIN_DISTANCE_M = 1.0  # from the camera
# The operator who carries the camera on a short pole above the head (as the shared garden
# walk shows in the bottom ~15% of every frame): each part a vertical cylinder (radius, top
# below the camera, height, offset behind the camera's column; metres), the shoulders' top a
# textured quad. It turns with the camera, so it appears at the same pixels in every capture.
RIDER_PARTS = {
    "pole": (0.015, 0.05, 0.25, 0.0),
    "head": (0.11, 0.3, 0.25, 0.05),
    "body": (0.3, 0.55, 1.2, 0.08),
}


@number_rules(
    lens_baseline_m=NON_NEGATIVE_METRES,
    exposure_ev=Number(lo=-10, hi=10, unit="stops"),
    exposure_jitter_ev=Number(lo=0, unit="stops"),
    gamma_jitter=NON_NEGATIVE,
    white_balance_jitter=NON_NEGATIVE,
    vignetting=FRACTION,
    motion_blur_px=Number(lo=0, unit="pixels"),
    mask_deg=Number(lo=0, hi=90, hi_open=True, unit="degrees"),
    move_objects_m=NON_NEGATIVE_METRES,
    passers_by=Number(lo=0, hi=20, whole=True),
    seed=Number(whole=True),
)
@dataclass(frozen=True)
class ConditionSettings:
    """Camera, light and scene conditions of a rendered dataset; all draws are seeded."""

    camera: str = "single"  # "single" (one centre) or "two-lens" (front/back lens, stitched)
    lens_baseline_m: float = 0.03  # two-lens: distance between the lens centres, metres
    exposure_ev: float = 0.0  # global exposure, stops (+1 = twice as bright)
    exposure_jitter_ev: float = 0.0  # sd of per-capture auto-exposure, stops
    gamma_jitter: float = 0.0  # sd of per-capture gamma around 1 (output = input ** (1/gamma))
    white_balance_jitter: float = 0.0  # sd of per-capture log gain of each colour channel
    vignetting: float = 0.0  # brightness lost at 90 deg from the nearest lens axis, 0..1
    motion_blur_px: float = 0.0  # length of a horizontal motion blur, output pixels
    mask_deg: float = 0.0  # tripod/robot mask: a black band this many degrees above the nadir
    light: str = "flat"  # "flat" (fixed directional light) or "lamps" (lamps with shadows)
    condition: str = "day"  # "day" (daylight through the windows) or "night" (lamps only)
    move_objects_m: float = 0.0  # chairs moved up to this far (and turned), door opened
    moves: str = "once"  # "once" (one rearrangement for all captures) or "per-capture"
    passers_by: int = 0  # passers-by standing in the room in each capture
    rider: bool = False  # the operator below the camera (RIDER_PARTS), in every capture
    seed: int = 0  # seeds every draw above

    def __post_init__(self) -> None:
        for name, allowed in (
            ("camera", CAMERAS),
            ("light", LIGHTS),
            ("condition", DAYLIGHT),
            ("moves", MOVES),
        ):
            if getattr(self, name) not in allowed:
                raise AlvimgError(f"{name}={getattr(self, name)!r} must be one of {allowed}")
        check_numbers(self, self.number_rules)
        if self.condition == "night" and self.light != "lamps":
            raise AlvimgError(
                "condition='night' needs light='lamps' (at night the lamps are the only light)"
            )
        if self.camera == "single" and self.lens_baseline_m != ConditionSettings.lens_baseline_m:
            raise AlvimgError("lens_baseline_m applies to camera='two-lens' only")

    @property
    def is_default(self) -> bool:
        """True when nothing differs from a plain render (the classic code path is used)."""
        return self == ConditionSettings(seed=self.seed)

    @property
    def per_capture_scene(self) -> bool:
        return (
            self.passers_by > 0
            or self.rider
            or (self.move_objects_m > 0 and self.moves == "per-capture")
        )

    def to_json(self) -> dict:
        out = {"type": type(self).__name__} | dataclasses.asdict(self)
        if not self.rider:  # renders made before the rider existed keep their settings hash
            del out["rider"]
        return out


@dataclass
class CaptureConditions:
    """The exact conditions of one capture (the truth written next to the images)."""

    exposure_ev: float = 0.0  # total exposure, stops (global + this capture's jitter)
    gamma: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)  # gains of R, G, B
    moves: dict = field(default_factory=dict)  # group -> [dx, dy (metres), yaw (degrees)]
    door_deg: float = 0.0  # how far the door stands open, degrees
    passers_by: list = field(default_factory=list)  # [x, y, yaw_deg, look] per passer-by
    rider: tuple = ()  # (x, y, z, heading_deg) of the camera the rider carries, if any

    def csv_columns(self, settings: ConditionSettings) -> dict:
        """The captures.csv cells of this capture (only for conditions that are on)."""
        out: dict = {}
        if (
            settings.exposure_ev
            or settings.exposure_jitter_ev
            or settings.gamma_jitter
            or settings.white_balance_jitter
        ):
            out["exposure_ev"] = round(self.exposure_ev, 6)
            out["gamma"] = round(self.gamma, 6)
            out["wb_r"], out["wb_g"], out["wb_b"] = (round(g, 6) for g in self.white_balance)
        if settings.move_objects_m > 0:
            out["door_deg"] = round(self.door_deg, 3)
        if settings.passers_by:
            out["passers_by"] = ";".join(f"{p[0]:.3f}:{p[1]:.3f}" for p in self.passers_by)
        return out

    def key(self) -> str:
        """A string that identifies the scene changes (moved objects and passers-by)."""
        return repr((sorted(self.moves.items()), self.door_deg, self.passers_by, self.rider))


# --------------------------------------------------------------------------------------------
# Planning: per-capture truth
# --------------------------------------------------------------------------------------------
def plan_conditions(
    settings: ConditionSettings,
    raycaster: Raycaster,
    positions_xyz: np.ndarray,
    clearance: float,
    headings_rad: np.ndarray | None = None,
) -> list[CaptureConditions]:
    """Draw the conditions of every capture at ``positions_xyz`` ``(N, 3)``.

    ``headings_rad`` (N,), the cameras' true headings, places the rider (``settings.rider``).

    Moved chairs and the opened door keep ``clearance`` metres from every capture; passers-by
    stand on free floor, at least :data:`PASSER_MIN_DISTANCE_M` from their capture's camera and
    0.6 m from each other.
    """
    scene = raycaster.scene
    n = len(positions_xyz)
    if settings.light == "lamps" and scene.lamps_world is None:
        raise AlvimgError(
            "light='lamps' needs a scene with lamps (the office); this scene has none"
        )
    if settings.move_objects_m > 0 and not scene.groups:
        raise AlvimgError("move_objects_m needs a scene with movable objects (the office)")
    rng = np.random.default_rng([settings.seed, 9001])
    out = []
    once = _draw_moves(settings, scene, positions_xyz, clearance, rng)
    for k in range(n):
        r = np.random.default_rng([settings.seed, k, 9002])
        ev = settings.exposure_ev + settings.exposure_jitter_ev * r.standard_normal()
        gamma = float(np.clip(1.0 + settings.gamma_jitter * r.standard_normal(), 0.5, 2.0))
        wb = np.exp(settings.white_balance_jitter * r.standard_normal(3))
        wb = wb / np.exp(np.log(wb).mean())  # gains change colour, not brightness
        if settings.moves == "per-capture":
            moves, door = _draw_moves(settings, scene, positions_xyz, clearance, r)
        else:
            moves, door = once
        cc = CaptureConditions(float(ev), gamma, tuple(float(g) for g in wb), moves, door)
        cc.passers_by = _draw_passers(settings, raycaster, positions_xyz[k], cc, r)
        if settings.rider:
            if headings_rad is None:
                raise AlvimgError("rider=True needs the captures' headings")
            x, y, z = (round(float(c), 6) for c in positions_xyz[k])
            cc.rider = (x, y, z, round(float(np.rad2deg(headings_rad[k])), 6))
        out.append(cc)
    return out


def _draw_moves(settings, scene: Scene, positions_xyz, clearance, rng) -> tuple[dict, float]:
    if settings.move_objects_m <= 0:
        return {}, 0.0
    moves = {}
    for name in sorted(g for g in scene.groups if g != "door"):
        faces, pivot = scene.groups[name]
        for _ in range(50):
            r = settings.move_objects_m * np.sqrt(rng.uniform())
            a = rng.uniform(0, 2 * np.pi)
            move = [float(r * np.cos(a)), float(r * np.sin(a)), float(rng.uniform(-60, 60))]
            pts = _moved_points(scene, faces, pivot, move)
            if _keeps_clear(pts, positions_xyz, clearance):
                moves[name] = [round(v, 6) for v in move]
                break
    door = 0.0
    if scene.door is not None:
        faces, hinge = scene.groups["door"]
        for _ in range(50):
            deg = float(rng.uniform(30, 100))
            pts = _moved_points(scene, faces, hinge, [0.0, 0.0, scene.door["turn"] * deg])
            if _keeps_clear(pts, positions_xyz, clearance):
                door = round(deg, 3)
                break
    return moves, door


def _moved_points(scene: Scene, faces, pivot, move) -> np.ndarray:
    pts = scene.vertices[np.unique(scene.faces[faces])]
    return _transform(pts, pivot, move)


def _transform(points: np.ndarray, pivot, move) -> np.ndarray:
    """Turn ``points`` (n, 3) counter-clockwise by ``move[2]`` degrees about the vertical
    through ``pivot``, then shift by ``move[0], move[1]`` metres."""
    a = np.deg2rad(move[2])
    c, s = np.cos(a), np.sin(a)
    rel = points - pivot
    out = points.copy()
    out[:, 0] = pivot[0] + c * rel[:, 0] - s * rel[:, 1] + move[0]
    out[:, 1] = pivot[1] + s * rel[:, 0] + c * rel[:, 1] + move[1]
    return out


def _keeps_clear(points: np.ndarray, positions_xyz: np.ndarray, clearance: float) -> bool:
    lo, hi = points[:, :2].min(0) - clearance, points[:, :2].max(0) + clearance
    xy = positions_xyz[:, :2]
    inside = np.all((xy >= lo) & (xy <= hi), axis=1)
    return not inside.any()


def _draw_passers(settings, raycaster, position, cc, rng) -> list:
    if not settings.passers_by:
        return []
    x0, x1, y0, y1 = raycaster.scene.floor_xy
    chosen: list[list[float]] = []
    for _ in range(40):
        cand = np.column_stack([rng.uniform(x0, x1, 64), rng.uniform(y0, y1, 64)])
        far = np.hypot(*(cand - position[:2]).T) >= PASSER_MIN_DISTANCE_M
        cand = cand[far]
        if not len(cand):
            continue
        free = clearance_ok(raycaster, cand, 1.0, PASSER_RADIUS_M + 0.05)
        for p in cand[free]:
            if all(np.hypot(p[0] - q[0], p[1] - q[1]) >= 0.6 for q in chosen):
                look = len(chosen)
                chosen.append([round(float(p[0]), 4), round(float(p[1]), 4), 0.0, look])
                chosen[-1][2] = round(float(rng.uniform(0, 360)), 3)
            if len(chosen) == settings.passers_by:
                return chosen
    raise AlvimgError(
        f"found room for only {len(chosen)} of passers_by={settings.passers_by} on free floor "
        f"at least {PASSER_MIN_DISTANCE_M} m from the camera at ({position[0]:.2f}, "
        f"{position[1]:.2f})"
    )


# --------------------------------------------------------------------------------------------
# The scene of one capture
# --------------------------------------------------------------------------------------------
@lru_cache(maxsize=4)
def _looks(seed: int, n: int) -> tuple[np.ndarray, ...]:
    """Clothing textures of ``n`` passers-by (one per look), seeded."""
    rng = np.random.default_rng([seed, 9003])
    return tuple(tx.fabric(np.random.default_rng(rng.integers(2**63)), 192, 256) for _ in range(n))


def scene_for_capture(base: Scene, settings: ConditionSettings, cc: CaptureConditions) -> Scene:
    """``base`` with this capture's objects moved and passers-by added."""
    night = settings.condition == "night"
    if not cc.moves and not cc.door_deg and not cc.passers_by and not cc.rider and not night:
        return base
    vertices = base.vertices.copy()
    for name, move in cc.moves.items():
        faces, pivot = base.groups[name]
        idx = np.unique(base.faces[faces])
        vertices[idx] = _transform(base.vertices[idx], pivot, move)
    extra = SceneBuilder()
    materials = list(base.materials)
    if night:  # the window views go dark; the lamps stay lit
        materials = [
            dataclasses.replace(m, color=m.color * NIGHT_WINDOW) if m.name == "window" else m
            for m in materials
        ]
    if cc.door_deg and base.door is not None:
        faces, hinge = base.groups["door"]
        idx = np.unique(base.faces[faces])
        vertices[idx] = _transform(
            base.vertices[idx], hinge, [0, 0, base.door["turn"] * cc.door_deg]
        )
        # Behind the open door: a dark doorway into the corridor.
        dark = extra.material(color=(0.06, 0.06, 0.07), name="doorway")
        extra.quad(
            hinge + base.door["normal"] * 0.001, base.door["along"] * 0.9, (0, 0, 2.05), dark
        )
    looks = _looks(settings.seed, max(1, settings.passers_by))
    for x, y, yaw_deg, look in cc.passers_by:
        body = extra.material(texture=looks[int(look) % len(looks)], name="passer")
        # The yaw turns the clothing's pattern (the cylinder itself is symmetric).
        extra.cylinder((x, y, 0.0), PASSER_RADIUS_M, 1.45, body, phase_rad=np.deg2rad(yaw_deg))
        skin = extra.material(color=(0.78, 0.6, 0.48), name="skin")
        extra.cylinder((x, y, 1.47), 0.1, 0.24, skin, sides=8)
    if cc.rider:
        _add_rider(extra, settings.seed, *cc.rider)
    if not extra._tris:
        return dataclasses.replace(base, vertices=vertices, materials=materials)
    add = extra.build(floor_xy=base.floor_xy)
    nv = len(vertices)
    return dataclasses.replace(
        base,
        vertices=np.concatenate([vertices, add.vertices]),
        faces=np.concatenate([base.faces, add.faces + nv]),
        face_uv=np.concatenate([base.face_uv, add.face_uv]),
        face_material=np.concatenate([base.face_material, add.face_material + len(materials)]),
        materials=materials + add.materials,
    )


def _add_rider(builder: SceneBuilder, seed: int, x, y, z, heading_deg) -> None:
    """The operator below a camera at (x, y, z) facing ``heading_deg``: the same pixels of it
    in every capture (its offsets, facets and clothing turn with the heading)."""
    heading = np.deg2rad(heading_deg)
    forward = np.array([np.sin(heading), np.cos(heading), 0.0])
    right = np.array([np.cos(heading), -np.sin(heading), 0.0])
    camera = np.array([x, y, z], float)
    clothes = builder.material(texture=_looks(seed + 1, 1)[0], name="rider")
    looks = {
        "pole": builder.material(color=(0.15, 0.15, 0.17), name="rider"),
        "head": builder.material(color=(0.25, 0.18, 0.12), name="rider"),
        "body": clothes,
    }
    for part, (radius, below, height, behind) in RIDER_PARTS.items():
        foot = camera - behind * forward - (0, 0, below + height)
        builder.cylinder(foot, radius, height, looks[part], sides=12, phase_rad=heading)
    radius, below, _, behind = RIDER_PARTS["body"]
    top = camera - behind * forward - (0, 0, below - 0.002)
    builder.quad(
        top - radius * (right + forward), 2 * radius * right, 2 * radius * forward, clothes
    )


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------
def render_capture(
    raycaster: Raycaster,
    position_world: np.ndarray,
    heading_rad: float,
    render: RenderSettings,
    settings: ConditionSettings,
    threads: int = 1,
) -> Panorama:
    """The linear panorama ``(H, W, 3)`` of one capture under ``settings``' camera and light.

    With ``camera="two-lens"`` each ray starts at its own lens centre (the front lens at
    ``+lens_baseline_m / 2`` along the camera's forward axis for longitudes within +-90 deg,
    the back lens at ``-lens_baseline_m / 2`` for the rest); the depth map is measured from it.
    ``threads`` > 1 renders bands of rows in threads (numpy and OpenCV release the GIL, embree
    does not); every pixel is computed alone, so the result does not depend on it.
    """
    s = render.supersample
    width, height = render.width, render.height
    rays_cam = ray_grid(render.projection, s * width, s * height)
    rays_world = rotate_bearings_yaw(rays_cam, heading_rad).astype(np.float32)
    centre = np.asarray(position_world, np.float32)
    if settings.camera == "two-lens":
        forward = np.array([np.sin(heading_rad), np.cos(heading_rad), 0.0], np.float32)
        side = np.where(rays_cam[:, 1] >= 0, 0.5, -0.5).astype(np.float32)[:, None]
        origins = centre + side * settings.lens_baseline_m * forward
    else:
        origins = np.broadcast_to(centre, rays_world.shape)
    per_row = s * width * s  # fine rays per output row, laid out (H, s, W, s)
    edges = np.linspace(0, height, max(1, int(threads)) + 1).astype(int)
    bands = [(r0, r1) for r0, r1 in zip(edges[:-1], edges[1:], strict=True) if r1 > r0]

    def band(rows):
        sl = slice(rows[0] * per_row, rows[1] * per_row)
        return _render_rows(
            raycaster, origins[sl], rays_world[sl], rows[1] - rows[0], render, settings
        )

    if len(bands) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(len(bands)) as pool:
            parts = list(pool.map(band, bands))
    else:
        parts = [band(bands[0])]
    rgb = np.concatenate([p[0] for p in parts])
    depth = np.concatenate([p[1] for p in parts])
    return Panorama(rgb=rgb, depth=depth)


def _render_rows(raycaster, origins, rays_world, height, render, settings):
    """RGB ``(height, W, 3)`` and depth ``(height, W)`` of a band of output rows."""
    s, width = render.supersample, render.width
    hits = raycaster.cast(origins, rays_world)
    hit, albedo, emissive, normal = raycaster.surface(hits, rays_world)
    depth = hits.distance.reshape(height, s, width, s).min(axis=(1, 3))
    if settings.light == "flat":
        rgb = np.empty((len(rays_world), 3), np.float32)
        rgb[:] = raycaster.scene.background
        rgb[hit] = albedo * flat_light(normal, emissive, render.shading)[:, None]
        rgb = rgb.reshape(height, s, width, s, 3).mean(axis=(1, 3))
        return rgb.astype(np.float32), depth
    # Lit and self-lit (emissive, background) parts averaged apart: the light multiplies the
    # first once per output pixel.
    lit = np.zeros((len(rays_world), 3), np.float32)
    glow = np.zeros((len(rays_world), 3), np.float32)
    glow[hits.face < 0] = raycaster.scene.background
    lit[hit[~emissive]] = albedo[~emissive]
    glow[hit[emissive]] = albedo[emissive]
    lit = lit.reshape(height, s, width, s, 3).mean(axis=(1, 3))
    glow = glow.reshape(height, s, width, s, 3).mean(axis=(1, 3))
    light = _lamp_light(raycaster, hits, origins, rays_world, hit, normal, height, render, settings)
    rgb = lit * light.reshape(height, width, 1) + glow
    return rgb.astype(np.float32), depth


def _lamp_light(raycaster, hits, origins, rays, hit, normal, height, render, settings):
    """Light ``(height * W,)`` of each output pixel of a band of rows: ambient plus lamps (and windows by day),
    shadowed, at the pixel's first supersample's hit (1 where that ray hit nothing).

    A source whose unshadowed contribution at a point is below :data:`SHADOW_MIN` (a few
    percent of a lit wall's light) is added without a shadow ray: its shadow could not be seen.
    """
    s, width = render.supersample, render.width
    scene = raycaster.scene
    # Fine rays are laid out (H, s, W, s); output pixel (i, j) takes its ray (i, 0, j, 0).
    rows = np.arange(height)[:, None] * (s * width * s)
    rep = (rows + np.arange(width)[None, :] * s).reshape(-1)
    slot = np.full(len(rays), -1, np.int64)
    slot[hit] = np.arange(len(hit))
    rep_slot = slot[rep]
    ok = np.flatnonzero(rep_slot >= 0)
    k = rep_slot[ok]
    p = origins[hit[k]] + rays[hit[k]] * hits.distance[hit[k], None]
    n = np.ascontiguousarray(normal[k], np.float32)
    ambient = AMBIENT[settings.condition] * flat_light(n, np.zeros(len(n), bool), render.shading)
    total = ambient.astype(np.float32)
    sources = [
        (lamp - (0, 0, 0.02), np.array([0, 0, -1.0]), LAMP_POWER) for lamp in scene.lamps_world
    ]
    if settings.condition == "day" and scene.windows_world is not None:
        sources += [(c + 0.3 * nrm, nrm, WINDOW_POWER) for c, nrm in scene.windows_world]
    start = p + n * np.float32(2e-3)
    for pos, axis, power in sources:
        vec = pos.astype(np.float32) - p
        dist2 = np.einsum("ij,ij->i", vec, vec)
        # power * cos(surface) * cos(source) / d^2, with both cosines as dot products over d.
        contrib = (np.float32(power) * np.einsum("ij,ij->i", n, vec)) * -(
            vec @ axis.astype(np.float32)
        )
        contrib /= dist2 * dist2
        lit = contrib > 0
        test = np.flatnonzero(lit & (contrib > SHADOW_MIN))
        if len(test):
            # Unnormalised directions: the lamp lies at t = 1; stop just short of it.
            lit[test[raycaster.occluded(start[test], vec[test], np.float32(0.998))]] = False
        total += np.where(lit, contrib, np.float32(0))
    light = np.ones(height * width, np.float32)
    light[ok] = total
    return light


def camera_pipeline(
    rgb: np.ndarray,
    render: RenderSettings,
    settings: ConditionSettings,
    cc: CaptureConditions,
    rng: np.random.Generator,
) -> np.ndarray:
    """Exposure, white balance, vignetting, motion blur, gamma, then blur, noise and 8-bit
    quantisation (:func:`~alvimg.render.raycast.camera_effects`), then the mask: uint8 RGB."""
    import cv2

    height, width = rgb.shape[:2]
    gain = (2.0**cc.exposure_ev) * np.asarray(cc.white_balance, np.float32)
    img = rgb * gain.astype(np.float32)
    if settings.vignetting > 0:
        img = img * _vignette(render.projection, width, height, settings.vignetting)[..., None]
    if settings.motion_blur_px > 0:
        k = max(1, int(round(settings.motion_blur_px)))
        padded = np.pad(img, ((0, 0), (k, k), (0, 0)), mode="wrap")
        img = cv2.blur(padded, (k, 1), borderType=cv2.BORDER_REFLECT)[:, k:-k]
    img = np.clip(img, 0.0, 1.0)
    if cc.gamma != 1.0:
        img = img ** np.float32(1.0 / cc.gamma)
    out = camera_effects(img.astype(np.float32), render, rng)
    if settings.mask_deg > 0:
        out[_mask_rows(render.projection, width, height, settings.mask_deg)] = 0
    return out


@lru_cache(maxsize=8)
def _vignette(projection: Projection, width: int, height: int, strength: float) -> np.ndarray:
    """Per-pixel gain ``(H, W)``: 1 on each lens axis (camera +-y), ``1 - strength`` at 90 deg."""
    bearings = projection.pixel_grid_bearings(width, height)
    off_axis = np.arccos(np.clip(np.abs(bearings[..., 1]), 0.0, 1.0)) / (np.pi / 2)
    return (1.0 - strength * off_axis**2).astype(np.float32)


def _mask_rows(projection: Projection, width: int, height: int, mask_deg: float) -> np.ndarray:
    """Rows ``(k,)`` whose latitude lies within ``mask_deg`` of the nadir."""
    bearings = projection.pixel_grid_bearings(1, height)[:, 0]
    lat_deg = np.rad2deg(np.arcsin(np.clip(bearings[:, 2], -1, 1)))
    return np.flatnonzero(lat_deg < -90.0 + mask_deg)


__all__ = [
    "CAMERAS",
    "DAYLIGHT",
    "LIGHTS",
    "MOVES",
    "CaptureConditions",
    "ConditionSettings",
    "camera_pipeline",
    "plan_conditions",
    "render_capture",
    "scene_for_capture",
]
