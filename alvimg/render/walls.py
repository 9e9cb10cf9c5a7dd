"""The paper's wall worlds as images: every feature a small dark blob on a light wall.

The walls and features come from :class:`alvimg.sim.worlds.WallWorld` and its ``sample_features``
with ``numpy.random.default_rng(seed)``, exactly as the simulator draws them, so the same
settings and seed give the same features in both. A blob is drawn where its feature meets the
wall's plane (the 1 mm roughness is far below a pixel); labels use the 3-D feature itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from alvimg.render.scene import Scene, SceneBuilder
from alvimg.sim.worlds import WallWorld
from alvimg.validate import (
    COUNT,
    NON_NEGATIVE_METRES,
    POSITIVE,
    POSITIVE_METRES,
    Number,
    check_numbers,
    number_rules,
)

WALL_GRAY = 225  # 8-bit wall colour
BLOB_GRAY = 25  # 8-bit colour of a feature blob


@number_rules(
    world=Number(lo=1, hi=4, whole=True),
    wall_length=POSITIVE_METRES,
    depth=POSITIVE_METRES,
    wall_height=POSITIVE_METRES,
    roughness=NON_NEGATIVE_METRES,
    n_features=COUNT,
    feature_radius=POSITIVE_METRES,
    texels_per_m=POSITIVE,
    seed=Number(whole=True),
)
@dataclass(frozen=True)
class WallsSettings:
    """One of the paper's worlds (Table 1) rendered as textured walls."""

    world: int = 1  # 1..4, which walls are present (Table 1)
    wall_length: float = 5.0  # metres, the x-direction walls (a, c)
    depth: float = 5.0  # metres, the y-direction walls (b, d)
    wall_height: float = 2.0  # metres
    roughness: float = 0.001  # metres, sd of each feature's offset from its wall
    n_features: int = 1000  # features spread equally over the present walls
    feature_radius: float = 0.04  # metres, radius of each dark blob on the wall
    texels_per_m: float = 250.0  # wall texture resolution
    seed: int = 0  # seeds numpy.random.default_rng for sample_features

    def __post_init__(self) -> None:
        check_numbers(self, self.number_rules)

    @property
    def wall_world(self) -> WallWorld:
        return WallWorld(self.world, self.wall_length, self.depth, self.wall_height, self.roughness)


def wall_features(settings: WallsSettings) -> np.ndarray:
    """The world's features ``(N, 3)`` in metres, as the simulator draws them."""
    return settings.wall_world.sample_features(
        settings.n_features, np.random.default_rng(settings.seed)
    )


def walls_scene(settings: WallsSettings | None = None) -> Scene:
    """Build a wall world with its features drawn as blobs; ``Scene.features`` holds them."""
    import cv2

    s = settings or WallsSettings()
    world = s.wall_world
    features = wall_features(s)
    b = SceneBuilder()
    tpm = s.texels_per_m
    shift = 4  # cv2 sub-pixel bits: blob centres to 1/16 texel
    for wall in world.walls():
        start, end = np.array(wall.start_xy), np.array(wall.end_xy)
        along = (end - start) / wall.length
        normal = np.array(wall.normal_xy)
        h_px, w_px = int(round(wall.height * tpm)), int(round(wall.length * tpm))
        tex = np.full((h_px, w_px, 3), WALL_GRAY, np.uint8)
        on_wall = np.abs((features[:, :2] - start) @ normal) < 0.05
        s_m = (features[on_wall, :2] - start) @ along
        z_m = features[on_wall, 2]
        # Texel centres sit at half-integers; row 0 is the top of the wall.
        cx = (s_m * tpm - 0.5) * (1 << shift)
        cy = ((wall.height - z_m) * tpm - 0.5) * (1 << shift)
        r = int(round(s.feature_radius * tpm * (1 << shift)))
        for x, y in zip(np.rint(cx).astype(int), np.rint(cy).astype(int), strict=True):
            cv2.circle(tex, (int(x), int(y)), r, (BLOB_GRAY,) * 3, -1, cv2.LINE_AA, shift)
        m = b.material(texture=tex, name=f"wall_{wall.name}")
        # Seen from inside the room, the wall runs from start (left) to end (right).
        b.quad(np.append(start, 0.0), np.append(end - start, 0.0), (0, 0, wall.height), m)
    hx, hy = world.half_extent_xy
    floor = b.material(color=(0.5, 0.5, 0.52), name="floor")
    b.quad((-hx, -hy, 0.0), (2 * hx, 0, 0), (0, 2 * hy, 0), floor)
    return b.build(
        floor_xy=(-hx, hx, -hy, hy),
        floor_z=0.0,
        home_xy=(0.0, 0.0),
        camera_height=1.0,
        background=np.array([0.75, 0.78, 0.82]),
        features=features,
        info={
            "scene": "walls",
            "world": s.world,
            "n_features": s.n_features,
            "feature_radius": s.feature_radius,
            "seed": s.seed,
        },
    )
