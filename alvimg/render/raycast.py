"""Ray casting, texturing and shading of panoramas.

Rays come from :meth:`alvimg.conventions.Projection.pixel_grid_bearings` (the one source of
truth for pixel <-> bearing), rotated into the world by the camera heading. They are cast with
embree (``embreex``, the engine under trimesh's ``RayMeshIntersector``), or with trimesh's pure
numpy intersector when embree is missing. The hit's barycentric coordinates interpolate the face
corners' UVs; the base-colour texture is sampled bilinearly; a fixed directional light makes
faces of different orientation differ in brightness. Supersampling (``s x s`` rays per pixel,
whose centres average to the pixel centre exactly) anti-aliases.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from alvimg.conventions import Projection
from alvimg.errors import AlvimgError
from alvimg.render.scene import Scene
from alvimg.validate import FRACTION, Number, check_numbers, number_rules

# A light from the south-west, up high: every axis-aligned face orientation gets its own shade.
LIGHT_DIR_WORLD = np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76])
# A render's vertical extent (bottom, top latitude, degrees) where none is asked for: the whole
# sphere, or 45 degrees either side of the horizon for a cylinder (it cannot reach the poles).
DEFAULT_VERTICAL_FOV_DEG = {"equirectangular": (-90.0, 90.0), "cylindrical": (-45.0, 45.0)}


@number_rules(
    width=Number(lo=8, hi=65536, whole=True, unit="pixels"),
    supersample=Number(lo=1, hi=16, whole=True),
    shading=FRACTION,
    noise_sd=Number(lo=0, hi=255, unit="grey levels"),
    blur_sigma_px=Number(lo=0, hi=1000, unit="pixels"),
)
@dataclass(frozen=True)
class RenderSettings:
    """How one panorama is rendered (the camera pose is given per call)."""

    width: int = 1024  # image width in pixels; the height follows the projection's aspect
    projection: Projection = field(default_factory=Projection)  # pixel <-> bearing mapping
    supersample: int = 2  # s x s rays per pixel, averaged (anti-aliasing); 1 = off
    shading: float = 0.25  # strength of the directional light; 0 = flat albedo
    noise_sd: float = 0.0  # Gaussian camera noise, sd in 8-bit grey levels
    blur_sigma_px: float = 0.0  # Gaussian blur sd in output pixels (wraps at the seam)
    engine: str = "embree"  # "embree" (fast) or "trimesh" (pure numpy, slow; for checks)

    def __post_init__(self) -> None:
        check_numbers(self, self.number_rules)
        if self.engine not in ("embree", "trimesh"):
            raise AlvimgError(f"engine={self.engine!r} must be 'embree' or 'trimesh'")

    @property
    def height(self) -> int:
        return self.projection.height_for_width(self.width)


@dataclass
class Hits:
    """First hits of rays: face index (-1 = miss), distance and barycentrics (u, v)."""

    face: np.ndarray  # (N,) int64
    distance: np.ndarray  # (N,) float32, metres along the unit ray; inf on a miss
    bary_u: np.ndarray  # (N,) float32, weight of the face's corner 1
    bary_v: np.ndarray  # (N,) float32, weight of the face's corner 2


class Raycaster:
    """First-hit ray casting against a :class:`Scene`."""

    def __init__(self, scene: Scene, engine: str = "embree") -> None:
        self.scene = scene
        self.engine = engine
        self._normals = scene.face_normals.astype(np.float32)
        if engine == "embree":
            try:
                from embreex import mesh_construction, rtcore_scene
            except ImportError as exc:
                raise AlvimgError(
                    "fast rendering needs embree: pip install embreex (or use engine='trimesh')"
                ) from exc
            self._embree = rtcore_scene.EmbreeScene()
            mesh_construction.TriangleMesh(
                scene=self._embree,
                vertices=scene.vertices.astype(np.float32),
                indices=scene.faces.astype(np.int32),
            )
        elif engine == "trimesh":
            import trimesh

            try:
                import rtree  # noqa: F401
            except ImportError as exc:
                raise AlvimgError(
                    "engine='trimesh' needs rtree: pip install rtree (or use engine='embree')"
                ) from exc

            mesh = trimesh.Trimesh(scene.vertices, scene.faces, process=False)
            self._trimesh = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
        else:
            raise AlvimgError(f"engine={engine!r} must be 'embree' or 'trimesh'")

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """Cast rays ``(N, 3)`` from ``origins`` along unit ``directions`` (world frame)."""
        origins = np.ascontiguousarray(np.broadcast_to(origins, directions.shape), np.float32)
        directions = np.ascontiguousarray(directions, np.float32)
        if self.engine == "embree":
            res = self._embree.run(origins, directions, output=1)
            face = res["primID"].astype(np.int64)
            hit = face >= 0
            dist = np.where(hit, res["tfar"], np.inf).astype(np.float32)
            return Hits(face, dist, res["u"], res["v"])
        return self._cast_trimesh(origins, directions)

    def occluded(
        self, origins: np.ndarray, directions: np.ndarray, distances: np.ndarray
    ) -> np.ndarray:
        """Whether any surface lies along each ray ``(N, 3)`` before ``distances`` (N,) or a
        scalar, in units of each direction's length."""
        origins = np.ascontiguousarray(origins, np.float32)
        directions = np.ascontiguousarray(directions, np.float32)
        if self.engine == "embree":
            dists = np.ascontiguousarray(
                np.broadcast_to(np.asarray(distances, np.float32), len(origins))
            )
            return self._embree.run(origins, directions, dists=dists, query="OCCLUDED") != -1
        length = np.linalg.norm(directions, axis=1)
        hits = self._cast_trimesh(origins, directions / length[:, None])
        return hits.distance < distances * length

    def _cast_trimesh(self, origins, directions) -> Hits:
        n = len(origins)
        tri, ray, loc = self._trimesh.intersects_id(
            origins, directions, multiple_hits=False, return_locations=True
        )
        face = np.full(n, -1, np.int64)
        dist = np.full(n, np.inf, np.float32)
        bu = np.zeros(n, np.float32)
        bv = np.zeros(n, np.float32)
        if len(tri):
            import trimesh

            face[ray] = tri
            dist[ray] = np.linalg.norm(loc - origins[ray], axis=1)
            bary = trimesh.triangles.points_to_barycentric(self.scene.triangles[tri], loc)
            bu[ray], bv[ray] = bary[:, 1], bary[:, 2]
        return Hits(face, dist, bu, bv)

    def surface(self, hits: Hits, directions: np.ndarray):
        """What the rays hit: indices ``(n,)`` of the rays that hit, their albedo ``(n, 3)``,
        emissive flags ``(n,)`` and unit normals ``(n, 3)`` turned towards the viewer."""
        scene = self.scene
        hit = np.flatnonzero(hits.face >= 0)
        if len(hit) == len(hits.face):  # indoors every ray hits: no gathers needed
            face, bu, bv, d = hits.face, hits.bary_u[:, None], hits.bary_v[:, None], directions
        else:
            face = hits.face[hit]
            bu, bv = hits.bary_u[hit, None], hits.bary_v[hit, None]
            d = directions[hit]
        corner_uv = scene.face_uv[face]
        uv = (1 - bu - bv) * corner_uv[:, 0] + bu * corner_uv[:, 1] + bv * corner_uv[:, 2]
        mat = scene.face_material[face]
        albedo = np.empty((len(hit), 3), np.float32)
        emissive = np.zeros(len(hit), bool)
        # Group the rays by material. A stable sort of 16-bit keys is a radix sort, and the
        # groups start where the sorted keys change (np.unique would sort them again).
        if len(scene.materials) <= np.iinfo(np.int16).max:
            mat = mat.astype(np.int16)
        order = np.argsort(mat, kind="stable")
        sorted_mat = mat[order]
        starts = np.flatnonzero(np.concatenate(([True], sorted_mat[1:] != sorted_mat[:-1])))
        ids = sorted_mat[starts]
        ends = np.append(starts[1:], len(order))
        for m, a, b in zip(ids, starts, ends, strict=True):
            idx = order[a:b]
            material = scene.materials[m]
            if material.texture is not None:
                albedo[idx] = sample_bilinear(material.texture, uv[idx]) * material.color
            else:
                albedo[idx] = material.color
            emissive[idx] = material.emissive
        normal = self._normals[face]
        # Two-sided: turn every normal towards the viewer before lighting.
        facing = np.where(np.sum(normal * d, axis=1) > 0, -1.0, 1.0)[:, None]
        return hit, albedo, emissive, normal * facing

    def shade(self, hits: Hits, directions: np.ndarray, shading: float) -> np.ndarray:
        """Linear RGB ``(N, 3)`` in [0, 1] of the hits seen along ``directions``."""
        n = len(hits.face)
        rgb = np.empty((n, 3), np.float32)
        rgb[:] = self.scene.background
        if not (hits.face >= 0).any():
            return rgb
        hit, albedo, emissive, normal = self.surface(hits, directions)
        shaded = (albedo * flat_light(normal, emissive, shading)[:, None]).astype(
            np.float32, copy=False
        )
        if len(hit) == n:
            return shaded
        rgb[hit] = shaded
        return rgb


def flat_light(normal_facing: np.ndarray, emissive: np.ndarray, shading: float) -> np.ndarray:
    """The fixed directional light ``(n,)`` on surfaces with viewer-facing normals ``(n, 3)``."""
    lambert = normal_facing @ LIGHT_DIR_WORLD.astype(np.float32)
    light = (1.0 - shading) + shading * lambert
    return np.where(emissive, 1.0, light)


def sample_bilinear(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples ``(N, 3)`` in [0, 1] of an RGB uint8 texture at UVs ``(N, 2)``.

    UV (0, 0) is the bottom-left corner of the image, (1, 1) the top-right (OBJ/glTF as loaded by
    trimesh); texel centres sit at half-integers. UVs outside [0, 1] repeat.
    """
    import cv2

    h, w = texture.shape[:2]
    outside = (uv < 0) | (uv > 1)
    if outside.any():
        uv = np.where(outside, np.mod(uv, 1.0), uv)
    # cv2.remap wants 2-D maps smaller than 32767 on a side: fold the samples into rows, the
    # tail padded with zeros.
    n = len(uv)
    cols = 4096
    rows = max(1, -(-n // cols))
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n] = uv[:, 0] * w - 0.5
    my[:n] = (1.0 - uv[:, 1]) * h - 0.5
    mx, my = mx.reshape(rows, cols), my.reshape(rows, cols)
    out = cv2.remap(texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1, texture.shape[2])[:n, :3].astype(np.float32) / 255.0


@lru_cache(maxsize=8)
def ray_grid(projection: Projection, width: int, height: int) -> np.ndarray:
    bearings = projection.pixel_grid_bearings(width, height).reshape(-1, 3)
    bearings.setflags(write=False)
    return bearings


def _yaw_rotated_float32(rays_cam: np.ndarray, heading_rad: float) -> np.ndarray:
    """``rotate_bearings_yaw(rays_cam, heading_rad).astype(np.float32)`` for rays ``(N, 3)``,
    the same float64 arithmetic written straight into the float32 result."""
    c, s = np.cos(np.float64(heading_rad)), np.sin(np.float64(heading_rad))
    x, y = rays_cam[:, 0], rays_cam[:, 1]
    out = np.empty(rays_cam.shape, np.float32)
    out[:, 0] = c * x + s * y
    out[:, 1] = -s * x + c * y
    out[:, 2] = rays_cam[:, 2]
    return out


def _over_subrays(fine: np.ndarray, ufunc) -> np.ndarray:
    """``ufunc`` accumulated over each pixel's s x s rays of ``fine`` ``(H, s, W, s, ...)``,
    row-major (the first ray, then ``ufunc(acc, ray)`` for the others), without a strided
    reduction."""
    s = fine.shape[1]
    out = fine[:, 0, :, 0].copy()
    for i in range(s):
        for j in range(s):
            if i or j:
                ufunc(out, fine[:, i, :, j], out=out)
    return out


def _pixel_mean(fine: np.ndarray) -> np.ndarray:
    """``fine.mean(axis=(1, 3))`` of supersampled rays ``(H, s, W, s, C)``, float32.

    For s <= 4 the sums run in numpy's own order for this reduction (row-major over the
    s x s rays, in float32, then one division by s * s), so the result is bit for bit that of
    ``mean``, without its strided reduction.
    """
    s = fine.shape[1]
    if s > 4 or fine.dtype != np.float32:
        return fine.mean(axis=(1, 3))
    out = _over_subrays(fine, np.add)
    np.true_divide(out, np.intp(s * s), out=out, casting="unsafe")
    return out


@dataclass
class Panorama:
    """A rendered panorama before quantisation."""

    rgb: np.ndarray  # (H, W, 3) float32 linear RGB in [0, 1]
    depth: np.ndarray  # (H, W) float32 metres: nearest hit among the pixel's rays; inf = none


def render_panorama(
    raycaster: Raycaster,
    position_world: np.ndarray,
    heading_rad: float,
    settings: RenderSettings,
) -> Panorama:
    """Render the panorama seen from ``position_world`` (3,) with compass heading ``heading_rad``.

    The fine ray grid of ``s*W x s*H`` pixels is this projection's own pixel grid at ``s`` times
    the size, so each output pixel's ``s x s`` rays average to its centre exactly.
    """
    s = settings.supersample
    width, height = settings.width, settings.height
    rays_cam = ray_grid(settings.projection, s * width, s * height)
    rays_world = _yaw_rotated_float32(rays_cam, heading_rad)
    origin = np.asarray(position_world, np.float32)
    hits = raycaster.cast(origin[None, :], rays_world)
    rgb = raycaster.shade(hits, rays_world, settings.shading)
    rgb = _pixel_mean(rgb.reshape(height, s, width, s, 3))
    # The nearest hit of each pixel's s x s rays (a minimum: the same in any order).
    depth = _over_subrays(hits.distance.reshape(height, s, width, s), np.minimum)
    return Panorama(rgb=rgb.astype(np.float32), depth=depth)


def camera_effects(
    rgb: np.ndarray, settings: RenderSettings, rng: np.random.Generator
) -> np.ndarray:
    """Blur, camera noise and 8-bit quantisation: float RGB ``(H, W, 3)`` -> uint8 RGB."""
    import cv2

    img = rgb * 255.0
    if settings.blur_sigma_px > 0:
        k = int(np.ceil(3 * settings.blur_sigma_px)) + 1
        # The panorama wraps in longitude: pad with the other side before blurring.
        padded = np.pad(img, ((0, 0), (k, k), (0, 0)), mode="wrap")
        padded = np.pad(padded, ((k, k), (0, 0), (0, 0)), mode="reflect")
        img = cv2.GaussianBlur(padded, (0, 0), settings.blur_sigma_px)[k:-k, k:-k]
    if settings.noise_sd > 0:
        img = img + rng.normal(0.0, settings.noise_sd, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def clearance_ok(
    raycaster: Raycaster, xy: np.ndarray, camera_z: float, clearance: float
) -> np.ndarray:
    """Which floor positions ``(N, 2)`` keep ``clearance`` from all geometry.

    From each position, horizontal rays in 24 directions at six heights between the floor and
    just above the camera must travel at least ``clearance``, and a ray straight down from the
    camera must land on the floor (not on a table, nor outside the building).
    """
    scene = raycaster.scene
    xy = np.atleast_2d(np.asarray(xy, float))
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    dirs = np.column_stack([np.sin(ang), np.cos(ang), np.zeros_like(ang)])
    heights = np.linspace(scene.floor_z + 0.05, camera_z + 0.1, 6)
    origins = np.concatenate(
        [
            np.column_stack([np.repeat(xy, len(ang), 0), np.full(len(xy) * len(ang), z)])
            for z in heights
        ]
    )
    hits = raycaster.cast(origins, np.tile(dirs, (len(xy) * len(heights), 1)))
    near = hits.distance.reshape(len(heights), len(xy), len(ang)).min(axis=(0, 2))
    down = raycaster.cast(
        np.column_stack([xy, np.full(len(xy), camera_z)]), np.tile([0.0, 0.0, -1.0], (len(xy), 1))
    )
    on_floor = np.abs(down.distance - (camera_z - scene.floor_z)) < 0.03
    x0, x1, y0, y1 = scene.floor_xy
    inside = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
    return (near >= clearance) & on_floor & inside
