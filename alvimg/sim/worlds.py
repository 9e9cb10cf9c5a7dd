"""The paper's wall worlds (Goldhoorn et al. 2007, Table 1), shared by the simulator and renderer.

The room is centred on the origin of the world frame (x east, y north, z up). Walls are named
clockwise from the north, as seen from above:

====  ========  ======================  ==========================
wall  side      runs along              length
====  ========  ======================  ==========================
a     north     x (y = +depth / 2)      ``wall_length`` (default 5 m)
b     east      y (x = +length / 2)     ``depth`` (5 m)
c     south     x (y = -depth / 2)      ``wall_length``
d     west      y (x = -length / 2)     ``depth``
====  ========  ======================  ==========================

Table 1: world 1 has all four walls; world 2 ("2 sided, I") walls c and d, which are *adjacent*
(south and west); world 3 ("2 sided, II") walls a and c, which are *opposite* (north and south);
world 4 ("1 sided") wall c only. The paper's wall-length parameter changes the x-direction walls
(a and c), so a long room stretches east-west and the one-wall world keeps its long wall.

Walls are 2 m high, rise from the floor (z = 0), and are "rough": each feature sits off the
wall's plane by a Gaussian offset of ``roughness`` (1 mm) standard deviation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from alvimg.errors import AlvimgError

WORLD_WALLS = {1: "abcd", 2: "cd", 3: "ac", 4: "c"}
WORLD_DESCRIPTIONS = {
    1: "all walls",
    2: "2 sided, I (adjacent)",
    3: "2 sided, II (opposite)",
    4: "1 sided",
}


@dataclass(frozen=True)
class Wall:
    """One wall: a vertical rectangle from ``start`` to ``end`` on the floor, ``height`` tall."""

    name: str  # "a".."d"
    start_xy: tuple[float, float]  # floor-plane end points, metres
    end_xy: tuple[float, float]
    height: float  # metres
    normal_xy: tuple[float, float]  # unit normal pointing into the room

    @property
    def length(self) -> float:
        return float(np.hypot(self.end_xy[0] - self.start_xy[0], self.end_xy[1] - self.start_xy[1]))


@dataclass(frozen=True)
class WallWorld:
    """A room of the paper: which walls are present and how big it is."""

    world: int = 1  # 1..4, Table 1
    wall_length: float = 5.0  # metres, the x-direction walls (a, c)
    depth: float = 5.0  # metres, the y-direction walls (b, d)
    wall_height: float = 2.0  # metres
    roughness: float = 0.001  # metres, sd of each feature's offset from the wall plane

    def __post_init__(self) -> None:
        if self.world not in WORLD_WALLS:
            raise AlvimgError(f"world={self.world} must be one of {sorted(WORLD_WALLS)}")
        if self.wall_length <= 0 or self.depth <= 0 or self.wall_height <= 0:
            raise AlvimgError(
                f"wall sizes must be positive: wall_length={self.wall_length}, "
                f"depth={self.depth}, wall_height={self.wall_height}"
            )

    @property
    def half_extent_xy(self) -> tuple[float, float]:
        return self.wall_length / 2.0, self.depth / 2.0

    def walls(self) -> list[Wall]:
        hx, hy = self.half_extent_xy
        h = self.wall_height
        every = {
            "a": Wall("a", (-hx, hy), (hx, hy), h, (0.0, -1.0)),
            "b": Wall("b", (hx, hy), (hx, -hy), h, (-1.0, 0.0)),
            "c": Wall("c", (hx, -hy), (-hx, -hy), h, (0.0, 1.0)),
            "d": Wall("d", (-hx, -hy), (-hx, hy), h, (1.0, 0.0)),
        }
        return [every[name] for name in WORLD_WALLS[self.world]]

    def sample_features(self, n_features: int, rng: np.random.Generator) -> np.ndarray:
        """Feature positions ``(n_features, 3)`` drawn uniformly on the present walls.

        The features are split equally among the walls (the first walls get one more when
        ``n_features`` does not divide evenly), uniform along each wall and in height, and
        offset from the wall's plane by Gaussian roughness. Same ``rng`` state, same features.
        """
        walls = self.walls()
        counts = np.full(len(walls), n_features // len(walls))
        counts[: n_features % len(walls)] += 1
        wall_index = np.repeat(np.arange(len(walls)), counts)
        start = np.array([w.start_xy for w in walls])[wall_index]
        end = np.array([w.end_xy for w in walls])[wall_index]
        normal = np.array([w.normal_xy for w in walls])[wall_index]
        along = rng.random(n_features)[:, None]
        z = rng.random(n_features) * self.wall_height
        offset = rng.normal(0.0, self.roughness, n_features)[:, None] if self.roughness else 0.0
        xy = start + along * (end - start) + offset * normal
        return np.column_stack([xy, z])

    def sample_volume(self, n_points: int, rng: np.random.Generator) -> np.ndarray:
        """Points ``(n_points, 3)`` uniform in the room's volume (length x depth x height)."""
        hx, hy = self.half_extent_xy
        u = rng.random((n_points, 3))
        return np.column_stack(
            [(u[:, 0] - 0.5) * 2 * hx, (u[:, 1] - 0.5) * 2 * hy, u[:, 2] * self.wall_height]
        )
