"""A renderable scene: one triangle soup with per-corner UVs and a material per face.

Every scene the renderer knows (the paper's walls, the furnished office, any mesh that trimesh
loads) becomes a :class:`Scene`, so ray casting, texturing, shading and labels have one code
path. Coordinates are world-frame metres (x east, y north, z up).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from alvimg.errors import AlvimgError


@dataclass
class Material:
    """Surface appearance: a base-colour texture sampled by UV, or a flat colour."""

    color: np.ndarray = field(
        default_factory=lambda: np.ones(3)
    )  # RGB in [0, 1], multiplies texture
    texture: np.ndarray | None = None  # (h, w, 3) uint8 RGB, row 0 at UV v = 1
    emissive: bool = False  # lights and window views: not shaded
    name: str = ""


@dataclass
class Scene:
    """Triangles with materials, plus where a camera may stand.

    Attributes
    ----------
    vertices : ndarray of shape (V, 3), float64, world metres
    faces : ndarray of shape (F, 3), int64, indices into ``vertices``
    face_uv : ndarray of shape (F, 3, 2), float32, UV of each face corner
    face_material : ndarray of shape (F,), int32, index into ``materials``
    materials : list of Material
    floor_xy : (xmin, xmax, ymin, ymax)
        The floor area in which captures may be placed (subject to clearance).
    floor_z : float
        Floor height, metres; camera heights are measured from it.
    home_xy : (x, y)
        A central free floor position; capture grids are centred on it by default.
    camera_height : float
        Default camera height above the floor, metres.
    background : ndarray of shape (3,)
        RGB in [0, 1] seen by rays that hit nothing.
    features : ndarray of shape (N, 3) or None
        Point landmarks with known positions (the walls scene), for labels.
    info : dict
        How the scene was made (settings, source file), for provenance.
    lamps_world : ndarray of shape (L, 3) or None
        Ceiling lamp centres, world metres: point lights for ``light="lamps"``.
    windows_world : ndarray of shape (K, 2, 3) or None
        Per window its centre and unit normal into the room: daylight sources.
    groups : dict
        Movable objects: name -> ``(faces, pivot_xyz)``, the indices ``(n,)`` of the object's
        faces and the world point it turns about (a chair's centre, a door's hinge).
    door : dict or None
        The door that ``move_objects`` opens: ``hinge`` (3,), ``along`` (3,) unit vector from
        the hinge along the closed leaf, ``normal`` (3,) into the room, ``turn`` (+1 or -1: the
        sign of a counter-clockwise yaw that swings the leaf into the room).
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_uv: np.ndarray
    face_material: np.ndarray
    materials: list[Material]
    floor_xy: tuple[float, float, float, float]
    floor_z: float = 0.0
    home_xy: tuple[float, float] = (0.0, 0.0)
    camera_height: float = 1.2
    background: np.ndarray = field(default_factory=lambda: np.array([0.55, 0.6, 0.68]))
    features: np.ndarray | None = None
    info: dict = field(default_factory=dict)
    lamps_world: np.ndarray | None = None
    windows_world: np.ndarray | None = None
    groups: dict = field(default_factory=dict)
    door: dict | None = None

    @property
    def triangles(self) -> np.ndarray:
        """Corner positions ``(F, 3, 3)``."""
        return self.vertices[self.faces]

    @property
    def face_normals(self) -> np.ndarray:
        """Unit normals ``(F, 3)`` (orientation arbitrary: shading is two-sided)."""
        tri = self.triangles
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.where(length > 0, length, 1.0)


class SceneBuilder:
    """Collects textured quads and boxes into a :class:`Scene`."""

    def __init__(self) -> None:
        self._tris: list[np.ndarray] = []
        self._uvs: list[np.ndarray] = []
        self._mats: list[np.ndarray] = []
        self.materials: list[Material] = []
        self.groups: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._n_faces = 0

    def begin_group(self) -> int:
        """Start recording a movable object; returns the face count so far (its first face)."""
        return self._n_faces

    def end_group(self, name: str, first_face: int, pivot_xyz) -> None:
        """Name the faces added since :meth:`begin_group` as one object turning about a pivot."""
        faces = np.arange(first_face, self._n_faces)
        self.groups[name] = (faces, np.asarray(pivot_xyz, float))

    def material(self, texture=None, color=(1.0, 1.0, 1.0), emissive=False, name="") -> int:
        self.materials.append(Material(np.asarray(color, float), texture, emissive, name))
        return len(self.materials) - 1

    def quad(self, origin, edge_u, edge_v, material: int, uv_rect=(0.0, 0.0, 1.0, 1.0)) -> None:
        """A parallelogram ``origin + s * edge_u + t * edge_v`` for s, t in [0, 1].

        UV (s, t) maps into ``uv_rect`` = (u0, v0, u1, v1) of the material's texture, so the
        texture's top row lies along the ``t = 1`` edge. To read a texture the right way round
        from the side a viewer stands on, ``edge_u`` points to the viewer's right and ``edge_v``
        up.
        """
        o, eu, ev = (np.asarray(a, float) for a in (origin, edge_u, edge_v))
        corners = np.array([o, o + eu, o + eu + ev, o + ev])
        u0, v0, u1, v1 = uv_rect
        uv = np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]])
        self._tris.append(corners[[[0, 1, 2], [0, 2, 3]]])
        self._uvs.append(uv[[[0, 1, 2], [0, 2, 3]]])
        self._mats.append(np.full(2, material))
        self._n_faces += 2

    def box(self, center, size, materials) -> None:
        """An axis-aligned box; ``materials`` is one index or a dict by face name.

        Face names: "+x", "-x", "+y", "-y", "+z", "-z". Each side face is mapped so that its
        texture reads upright from outside.
        """
        c = np.asarray(center, float)
        sx, sy, sz = (float(s) for s in size)
        lo = c - np.array([sx, sy, sz]) / 2
        x0, y0, z0 = lo
        x1, y1, z1 = lo + np.array([sx, sy, sz])
        ex, ey, ez = np.array([sx, 0, 0]), np.array([0, sy, 0]), np.array([0, 0, sz])
        faces = {
            # (origin, right, up) as seen from outside the box
            "-y": ((x0, y0, z0), ex, ez),
            "+y": ((x1, y1, z0), -ex, ez),
            "+x": ((x1, y0, z0), ey, ez),
            "-x": ((x0, y1, z0), -ey, ez),
            "+z": ((x0, y0, z1), ex, ey),
            "-z": ((x0, y1, z0), ex, -ey),
        }
        for name, (o, eu, ev) in faces.items():
            mat = materials[name] if isinstance(materials, dict) else materials
            self.quad(o, eu, ev, mat)

    def triangles(self, corners, uvs, material: int) -> None:
        """Raw triangles: corners ``(n, 3, 3)`` world metres, UVs ``(n, 3, 2)``."""
        corners = np.asarray(corners, float).reshape(-1, 3, 3)
        self._tris.append(corners)
        self._uvs.append(np.asarray(uvs, float).reshape(-1, 3, 2))
        self._mats.append(np.full(len(corners), material))
        self._n_faces += len(corners)

    def cylinder(
        self, center_bottom, radius: float, height: float, material: int, sides=12, phase_rad=0.0
    ) -> None:
        """A vertical closed cylinder; the texture wraps once around it (u, starting at compass
        angle ``phase_rad``) and runs from bottom to top (v)."""
        c = np.asarray(center_bottom, float)
        a = np.linspace(0, 2 * np.pi, sides + 1) + phase_rad
        ring = np.column_stack([np.sin(a), np.cos(a), np.zeros_like(a)]) * radius
        lo, hi = c + ring, c + ring + (0, 0, height)
        u = 1 - (a - phase_rad) / (2 * np.pi)
        for k in range(sides):
            self.quad(
                lo[k + 1],
                lo[k] - lo[k + 1],
                hi[k + 1] - lo[k + 1],
                material,
                (u[k + 1], 0.0, u[k], 1.0),
            )
        top = c + (0, 0, height)
        centre_uv = np.full((sides, 2), 0.5)
        self.triangles(
            np.stack([np.repeat(top[None], sides, 0), hi[:-1], hi[1:]], axis=1),
            np.stack([centre_uv, centre_uv, centre_uv], axis=1),
            material,
        )

    def build(self, **scene_kw) -> Scene:
        tris = np.concatenate(self._tris).reshape(-1, 3)
        n = len(tris) // 3
        return Scene(
            vertices=tris,
            faces=np.arange(3 * n).reshape(n, 3),
            face_uv=np.concatenate(self._uvs).astype(np.float32),
            face_material=np.concatenate(self._mats).astype(np.int32),
            materials=self.materials,
            groups=dict(self.groups),
            **scene_kw,
        )


# --------------------------------------------------------------------------------------------
# Meshes from files
# --------------------------------------------------------------------------------------------
def load_mesh_scene(
    path: str | Path,
    max_texture_px: int = 1024,
    floor_xy: tuple[float, float, float, float] | None = None,
) -> Scene:
    """Any mesh or scene that trimesh loads (glTF/GLB, OBJ+MTL, PLY, ...) as a :class:`Scene`.

    Base-colour textures are sampled by UV (downscaled to at most ``max_texture_px`` on a side
    to bound memory); meshes without textures use their material or face colours.
    ``floor_xy`` defaults to the mesh's bounding box in x, y; the floor height to its lowest z.
    """
    try:
        import trimesh
    except ImportError as exc:  # pragma: no cover - trimesh is a hard dependency
        raise AlvimgError("rendering meshes needs trimesh: pip install trimesh") from exc
    path = Path(path)
    if not path.exists():
        raise AlvimgError(f"{path}: mesh file not found")
    try:
        loaded = trimesh.load(str(path))
    except Exception as exc:
        raise AlvimgError(f"{path}: trimesh could not load it ({exc})") from None
    geoms = loaded.dump() if isinstance(loaded, trimesh.Scene) else [loaded]
    geoms = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if not geoms:
        raise AlvimgError(f"{path}: contains no triangles")

    verts, faces, uvs, mats, materials = [], [], [], [], []
    texture_cache: dict[int, np.ndarray] = {}
    offset = 0
    for g in geoms:
        material, uv = _material_of(g, max_texture_px, texture_cache)
        materials.append(material)
        verts.append(np.asarray(g.vertices, float))
        faces.append(np.asarray(g.faces, np.int64) + offset)
        corner_uv = uv[g.faces] if uv is not None else np.zeros((len(g.faces), 3, 2))
        uvs.append(corner_uv.astype(np.float32))
        mats.append(np.full(len(g.faces), len(materials) - 1, np.int32))
        offset += len(g.vertices)
    vertices = np.concatenate(verts)
    lo, hi = vertices.min(0), vertices.max(0)
    if floor_xy is None:
        floor_xy = (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
    return Scene(
        vertices=vertices,
        faces=np.concatenate(faces),
        face_uv=np.concatenate(uvs),
        face_material=np.concatenate(mats),
        materials=materials,
        floor_xy=tuple(float(a) for a in floor_xy),
        floor_z=float(lo[2]),
        home_xy=((floor_xy[0] + floor_xy[1]) / 2, (floor_xy[2] + floor_xy[3]) / 2),
        info={"scene": "mesh", "source": str(path), "n_faces": int(sum(len(f) for f in faces))},
    )


def _material_of(geom, max_texture_px: int, cache: dict) -> tuple[Material, np.ndarray | None]:
    """The :class:`Material` and per-vertex UVs ``(V, 2)`` (or None) of a trimesh geometry."""
    visual = geom.visual
    name = getattr(getattr(visual, "material", None), "name", "") or ""
    if visual.kind == "texture":
        mat = visual.material
        image = getattr(mat, "baseColorTexture", None)
        if image is None:
            image = getattr(mat, "image", None)
        factor = getattr(mat, "baseColorFactor", None)
        if factor is None:
            factor = getattr(mat, "diffuse", None)
        color = (np.asarray(factor, float)[:3] / 255.0) if factor is not None else np.ones(3)
        uv = visual.uv
        if image is not None and uv is not None:
            key = id(image)
            if key not in cache:
                cache[key] = _texture_array(image, max_texture_px)
            return Material(color, cache[key], False, name), np.asarray(uv, float)
        return Material(color, None, False, name), None
    # Vertex or face colours: use the mean face colour as a flat colour per geometry.
    try:
        colors = np.asarray(visual.face_colors, float)[:, :3] / 255.0
        color = colors.mean(axis=0)
    except Exception:
        color = np.full(3, 0.7)
    return Material(color, None, False, name), None


def _texture_array(image, max_px: int) -> np.ndarray:
    import cv2

    arr = np.asarray(image.convert("RGB"))
    h, w = arr.shape[:2]
    scale = min(1.0, max_px / max(h, w))
    if scale < 1.0:
        arr = cv2.resize(
            arr, (max(1, int(w * scale)), max(1, int(h * scale))), interpolation=cv2.INTER_AREA
        )
    return np.ascontiguousarray(arr)


def export_glb(scene: Scene, path: str | Path, max_texture_px: int = 512) -> Path:
    """Write ``scene`` as a binary glTF (one mesh per material, textures as PNG) for trimesh,
    Blender or :func:`load_mesh_scene`; textures are downscaled to ``max_texture_px``.

    Emissive flags are not kept: a loaded copy shades lamps and windows like any surface.
    """
    import trimesh
    from PIL import Image

    path = Path(path)
    meshes = []
    for m in np.unique(scene.face_material):
        faces = np.flatnonzero(scene.face_material == m)
        corners = scene.vertices[scene.faces[faces]].reshape(-1, 3)
        uv = scene.face_uv[faces].reshape(-1, 2).astype(float)
        material = scene.materials[m]
        factor = [*(np.clip(material.color, 0, 1) * 255).round().astype(int), 255]
        image = None
        if material.texture is not None:
            image = Image.fromarray(
                _texture_array(Image.fromarray(material.texture), max_texture_px)
            )
        pbr = trimesh.visual.material.PBRMaterial(
            name=material.name or f"m{m}", baseColorTexture=image, baseColorFactor=factor
        )
        meshes.append(
            trimesh.Trimesh(
                corners,
                np.arange(len(corners)).reshape(-1, 3),
                visual=trimesh.visual.TextureVisuals(uv=uv, material=pbr),
                process=False,
            )
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Scene(meshes).export(str(path))
    return path
