"""Synthetic panoramas with exact truth: the paper's walls, a furnished office, any mesh.

Stages, one module each:

- :mod:`alvimg.render.scene` - the :class:`Scene` triangle soup, its builder, mesh loading
- :mod:`alvimg.render.textures` - seeded procedural textures (no third-party images)
- :mod:`alvimg.render.office` - the furnished office
- :mod:`alvimg.render.walls` - the paper's wall worlds with blob features
- :mod:`alvimg.render.raycast` - embree ray casting, texturing, shading, projections
- :mod:`alvimg.render.conditions` - camera, light and scene conditions (two-lens camera,
  auto-exposure, lamps with shadows, night, moved objects, passers-by)
- :mod:`alvimg.render.capture` - capture layouts, rendering one capture, its labels
- :mod:`alvimg.render.folder` - the dataset folder: resume, --overwrite, tables
- :mod:`alvimg.render.rider` - a textured body riding with the camera, painted into a dataset

Typical use::

    from alvimg.render import OfficeSettings, CaptureSettings, RenderSettings, render_dataset
    render_dataset("out/office", OfficeSettings(seed=1), CaptureSettings(nx=7, ny=5))
"""

from alvimg.render.capture import (
    Capture,
    CaptureSettings,
    MeshSettings,
    build_scene,
    clearance_ok,
    feature_labels,
    plan_captures,
)
from alvimg.render.conditions import CaptureConditions, ConditionSettings
from alvimg.render.folder import make_test_dataset, render_dataset
from alvimg.render.office import OfficeSettings, office_scene
from alvimg.render.raycast import Panorama, Raycaster, RenderSettings, render_panorama
from alvimg.render.scene import Material, Scene, SceneBuilder, load_mesh_scene
from alvimg.render.walls import WallsSettings, wall_features, walls_scene

__all__ = [
    "Capture",
    "CaptureConditions",
    "CaptureSettings",
    "ConditionSettings",
    "Material",
    "MeshSettings",
    "OfficeSettings",
    "Panorama",
    "Raycaster",
    "RenderSettings",
    "Scene",
    "SceneBuilder",
    "WallsSettings",
    "build_scene",
    "clearance_ok",
    "feature_labels",
    "load_mesh_scene",
    "make_test_dataset",
    "office_scene",
    "plan_captures",
    "render_dataset",
    "render_panorama",
    "wall_features",
    "walls_scene",
]
