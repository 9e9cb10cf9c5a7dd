"""A furnished office built from boxes and quads with procedural textures.

The room is centred on the world origin (x east, y north, z up), ``room_size`` = (length along
x, depth along y, height). Furniture stands in a band along the walls (desks with chairs and
monitors, bookshelves full of books, filing cabinets, sideboards); the walls carry a door,
windows, posters, pictures and a whiteboard; the ceiling has tiles and light panels. The centre
of the room is kept free so that a capture grid fits with clearance. Every surface gets its own
seeded texture, so nothing repeats.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from alvimg.errors import AlvimgError
from alvimg.render import textures as tx
from alvimg.render.scene import Scene, SceneBuilder
from alvimg.sim.worlds import WallWorld
from alvimg.validate import FRACTION, POSITIVE, POSITIVE_METRES, Number, check_numbers, number_rules

FURNITURE = ("full", "none")
WALL_THICKNESS_M = 0.12  # between two rooms
DOORWAY_M = (1.0, 2.1)  # width and height of the doorway joining two rooms


@number_rules(
    room_size=POSITIVE_METRES,
    furniture_density=FRACTION,
    band=POSITIVE_METRES,
    texels_per_m=POSITIVE,
    seed=Number(whole=True),
    rooms=Number(lo=1, hi=6, whole=True),
)
@dataclass(frozen=True)
class OfficeSettings:
    """The furnished office's geometry and randomness."""

    room_size: tuple[float, float, float] = (7.0, 6.0, 2.7)  # x length, y depth, height, metres
    furniture_density: float = 0.85  # chance that each free slot along a wall gets furniture
    band: float = 1.3  # metres from each wall that furniture (with chairs) may occupy
    texels_per_m: float = 160.0  # texture resolution of large surfaces
    seed: int = 0  # same seed, same room
    # "full" (furniture, posters, textured walls and carpet) or "none" (an empty room with
    # plain paint, a plain floor and ceiling: little texture; door, windows and lamps stay).
    furniture: str = field(default="full", metadata={"omit_default": True})
    # rooms in a row along x, each room_size, joined by doorways in the walls between them
    rooms: int = field(default=1, metadata={"omit_default": True})

    def __post_init__(self) -> None:
        check_numbers(self, self.number_rules)
        if self.furniture not in FURNITURE:
            raise AlvimgError(f"furniture={self.furniture!r} must be one of {FURNITURE}")
        lx, ly, h = self.room_size
        if min(lx, ly) < 2 * self.band + 0.5 or h < 2.2:
            raise AlvimgError(
                f"office room_size={list(self.room_size)} is too small: each side must exceed "
                f"2 x band ({2 * self.band} m) + 0.5 m and the height 2.2 m"
            )


@dataclass
class _Wall:
    start: np.ndarray  # floor point at the wall's left end, seen from inside
    along: np.ndarray  # unit vector to the right, seen from inside
    normal: np.ndarray  # unit normal into the room
    length: float


class _Office:
    def __init__(
        self,
        settings: OfficeSettings,
        builder: SceneBuilder | None = None,
        rng: np.random.Generator | None = None,
        offset_x: float = 0.0,
        openings: dict[int, tuple[float, float]] | None = None,
    ) -> None:
        self.s = settings
        self.rng = np.random.default_rng(settings.seed) if rng is None else rng
        self.b = SceneBuilder() if builder is None else builder
        self.offset_x = offset_x  # this room's centre along x (several rooms)
        self.openings = openings or {}  # wall index -> (s0, s1): a doorway to the next room
        self.lamps: list[np.ndarray] = []
        self.windows: list[np.ndarray] = []

    # -- texture helpers -------------------------------------------------------------------
    def _size_px(self, w_m: float, h_m: float, density: float | None = None) -> tuple[int, int]:
        d = density or self.s.texels_per_m
        return (int(np.clip(h_m * d, 16, 2048)), int(np.clip(w_m * d, 16, 2048)))

    def _child(self) -> np.random.Generator:
        return np.random.default_rng(self.rng.integers(2**63))

    def mat(self, fn, w_m: float, h_m: float, density: float | None = None, **kw) -> int:
        h, w = self._size_px(w_m, h_m, density)
        return self.b.material(texture=fn(self._child(), h, w, **kw), name=fn.__name__)

    def textured_box(self, center, size, fn, density=None, **kw) -> None:
        """A box whose six faces each get their own texture from ``fn``, sized to the face."""
        sx, sy, sz = size
        dims = {
            "+x": (sy, sz),
            "-x": (sy, sz),
            "+y": (sx, sz),
            "-y": (sx, sz),
            "+z": (sx, sy),
            "-z": (sx, sy),
        }
        faces = {k: self.mat(fn, w, h, density, **kw) for k, (w, h) in dims.items()}
        self.b.box(center, size, faces)

    # -- geometry helpers ------------------------------------------------------------------
    @staticmethod
    def _oriented(wall: _Wall, width: float, depth: float, height: float):
        """Box size in world axes for a box ``width`` along the wall, ``depth`` into the room."""
        if abs(wall.along[0]) > 0.5:
            return (width, depth, height)
        return (depth, width, height)

    @staticmethod
    def _at(wall: _Wall, s: float, off: float, z: float) -> np.ndarray:
        """World point ``s`` metres along the wall, ``off`` into the room, at height z."""
        p = wall.start + wall.along * s + wall.normal * off
        return np.array([p[0], p[1], z])

    @staticmethod
    def _front(wall: _Wall) -> str:
        """The box face name that faces into the room from this wall."""
        n = wall.normal
        if abs(n[0]) > 0.5:
            return "+x" if n[0] > 0 else "-x"
        return "+y" if n[1] > 0 else "-y"

    def wall_quad(
        self,
        wall: _Wall,
        s: float,
        z: float,
        width: float,
        height: float,
        material: int,
        off: float = 0.004,
    ) -> None:
        """A flat item on a wall (poster, picture), readable from inside the room."""
        o = self._at(wall, s, off, z)
        self.b.quad(o, np.append(wall.along, 0) * width, np.array([0, 0, height]), material)

    # -- the room --------------------------------------------------------------------------
    def walls(self) -> list[_Wall]:
        """North, east, south, west: the paper's world-1 walls of this room's size."""
        lx, ly, h = self.s.room_size
        out = []
        for w in WallWorld(1, wall_length=lx, depth=ly, wall_height=h).walls():
            start, end = np.array(w.start_xy), np.array(w.end_xy)
            along = (end - start) / w.length
            start = start + (self.offset_x, 0.0)
            out.append(_Wall(start, along, np.array(w.normal_xy), w.length))
        return out

    def shell(self) -> None:
        lx, ly, h = self.s.room_size
        hx, hy = lx / 2, ly / 2
        bare = self.s.furniture == "none"
        paint = tx.random_color(self.rng, 190, 235) if bare else None
        for k, wall in enumerate(self.walls()):
            if bare:
                m = self.mat(tx.plain, wall.length, h, 40, color=paint, noise=0.03)
            else:
                m = self.mat(tx.wallpaper, wall.length, h)
            o = np.append(wall.start, 0.0)
            along = np.append(wall.along, 0)
            if k in self.openings:
                self.wall_with_doorway(wall, m, *self.openings[k])
                continue
            self.b.quad(o, along * wall.length, (0, 0, h), m)
            # Skirting board
            c = self._at(wall, wall.length / 2, 0.01, 0.05)
            self.textured_box(c, self._oriented(wall, wall.length - 0.02, 0.02, 0.1), tx.wood)
        if bare:
            floor = self.mat(tx.plain, lx, ly, 40, color=(150, 140, 128), noise=0.04)
            ceiling = self.mat(tx.plain, lx, ly, 40, color=(235, 235, 230), noise=0.02)
        else:
            floor = self.mat(tx.carpet, lx, ly)
            ceiling = self.mat(tx.ceiling_tiles, lx, ly, tile_px=int(0.6 * self.s.texels_per_m))
        ox = self.offset_x
        self.b.quad((ox - hx, -hy, 0), (lx, 0, 0), (0, ly, 0), floor)
        # Seen from below: right is east when facing north with the head tilted up.
        self.b.quad((ox - hx, hy, h), (lx, 0, 0), (0, -ly, 0), ceiling)
        # Light panels on a grid
        for x in ox + np.arange(-hx + 1.0, hx - 0.5, 2.0):
            for y in np.arange(-hy + 1.0, hy - 0.5, 2.0):
                lamp = self.b.material(
                    texture=tx.plain(self._child(), 32, 64, (250, 248, 235), 0.02),
                    emissive=True,
                    name="lamp",
                )
                self.b.quad((x, y + 0.3, h - 0.01), (1.2, 0, 0), (0, -0.6, 0), lamp)
                self.lamps.append(np.array([x + 0.6, y, h - 0.01]))

    def wall_with_doorway(self, wall: _Wall, material: int, s0: float, s1: float) -> None:
        """A wall quad with a doorway from ``s0`` to ``s1`` metres along it (texture continuous),
        its skirting either side, and a frame round the opening."""
        h = self.s.room_size[2]
        length, top = wall.length, DOORWAY_M[1]
        o = np.append(wall.start, 0.0)
        along = np.append(wall.along, 0)
        self.b.quad(o, along * s0, (0, 0, h), material, (0, 0, s0 / length, 1))
        self.b.quad(
            o + along * s1, along * (length - s1), (0, 0, h), material, (s1 / length, 0, 1, 1)
        )
        self.b.quad(
            o + along * s0 + (0, 0, top),
            along * (s1 - s0),
            (0, 0, h - top),
            material,
            (s0 / length, top / h, s1 / length, 1),
        )
        for a, b in ((0.01, s0), (s1, length - 0.01)):
            c = self._at(wall, (a + b) / 2, 0.01, 0.05)
            self.textured_box(c, self._oriented(wall, b - a, 0.02, 0.1), tx.wood)
        frame = self.mat(tx.wood, 1.2, 2.2)
        for a, z0, w, hgt in ((s0 - 0.05, 0, 0.05, top + 0.05), (s1, 0, 0.05, top + 0.05),
                              (s0 - 0.05, top, s1 - s0 + 0.1, 0.05)):  # fmt: skip
            c = self._at(wall, a + w / 2, 0.01, z0 + hgt / 2)
            self.b.box(c, self._oriented(wall, w, 0.02, hgt), frame)

    # -- furniture -------------------------------------------------------------------------
    def desk(self, wall: _Wall, s: float, width: float) -> None:
        depth, top_z = 0.75, 0.74
        wood_top = tx.wood(self._child(), *self._size_px(width, depth, 220))
        top = self.b.material(
            texture=tx.paper_clutter(self._child(), *wood_top.shape[:2], wood_top), name="desk"
        )
        c = self._at(wall, s + width / 2, depth / 2 + 0.02, top_z - 0.02)
        size = self._oriented(wall, width, depth, 0.04)
        side = self.mat(tx.wood, width, 0.1)
        faces = {k: side for k in ("+x", "-x", "+y", "-y", "-z")} | {"+z": top}
        self.b.box(c, size, faces)
        for end in (0.03, width - 0.03):  # side panels as legs
            c = self._at(wall, s + end, depth / 2 + 0.02, (top_z - 0.04) / 2)
            self.textured_box(c, self._oriented(wall, 0.04, depth - 0.05, top_z - 0.04), tx.wood)
        c = self._at(wall, s + width / 2, 0.08, 0.45)  # modesty panel
        self.textured_box(c, self._oriented(wall, width - 0.1, 0.02, 0.5), tx.wood)
        # Monitor on a stand
        ms = s + width * self.rng.uniform(0.3, 0.7)
        c = self._at(wall, ms, 0.25, top_z + 0.12)
        self.textured_box(c, self._oriented(wall, 0.06, 0.06, 0.24), tx.metal)
        screen = self.mat(tx.screen, 0.55, 0.34, 300)
        dark = self.b.material(color=(0.08, 0.08, 0.09), name="plastic")
        faces = {k: dark for k in ("+x", "-x", "+y", "-y", "+z", "-z")}
        faces[self._front(wall)] = screen
        c = self._at(wall, ms, 0.3, top_z + 0.42)
        self.b.box(c, self._oriented(wall, 0.56, 0.04, 0.35), faces)
        # Some books or a box on the desk
        if self.rng.random() < 0.7:
            bs = s + width * (0.1 if ms > s + width / 2 else 0.7)
            self.book_row(wall, bs, width * 0.2, 0.2, top_z, 0.25)
        self.chair(wall, s + width / 2 + self.rng.uniform(-0.15, 0.15), depth + 0.25)

    def chair(self, wall: _Wall, s: float, off: float) -> None:
        first = self.b.begin_group()
        self._chair(wall, s, off)
        n_chairs = sum(name.startswith("chair") for name in self.b.groups)
        self.b.end_group(f"chair{n_chairs}", first, self._at(wall, s, off + 0.1, 0.0))

    def _chair(self, wall: _Wall, s: float, off: float) -> None:
        seat_z = 0.47
        self.textured_box(
            self._at(wall, s, off, seat_z), self._oriented(wall, 0.48, 0.46, 0.08), tx.fabric
        )
        self.textured_box(
            self._at(wall, s, off + 0.24, seat_z + 0.33),
            self._oriented(wall, 0.46, 0.06, 0.5),
            tx.fabric,
        )
        self.textured_box(
            self._at(wall, s, off, seat_z / 2),
            self._oriented(wall, 0.06, 0.06, seat_z - 0.04),
            tx.metal,
        )
        self.textured_box(
            self._at(wall, s, off, 0.04), self._oriented(wall, 0.55, 0.55, 0.05), tx.metal
        )

    def book_row(
        self, wall: _Wall, s: float, width: float, depth: float, z0: float, height: float
    ) -> None:
        spines = self.mat(tx.book_spines, width, height, 400)
        pages = self.b.material(
            texture=tx.plain(self._child(), 16, 64, (225, 215, 190), 0.1), name="pages"
        )
        faces = {k: pages for k in ("+x", "-x", "+y", "-y", "+z", "-z")}
        faces[self._front(wall)] = spines
        c = self._at(wall, s + width / 2, 0.03 + depth / 2, z0 + height / 2)
        self.b.box(c, self._oriented(wall, width, depth, height), faces)

    def bookshelf(self, wall: _Wall, s: float, width: float) -> None:
        depth, height = 0.36, float(self.rng.uniform(1.7, 2.1))
        n_levels = int(height // 0.38)
        for end in (0.01, width - 0.01):
            c = self._at(wall, s + end, depth / 2, height / 2)
            self.textured_box(c, self._oriented(wall, 0.02, depth, height), tx.wood)
        c = self._at(wall, s + width / 2, 0.01, height / 2)
        self.textured_box(c, self._oriented(wall, width, 0.01, height), tx.wood)
        level_h = height / n_levels
        for k in range(n_levels + 1):
            z = k * level_h
            c = self._at(wall, s + width / 2, depth / 2, min(z + 0.01, height - 0.01))
            self.textured_box(c, self._oriented(wall, width - 0.04, depth, 0.02), tx.wood)
            if k < n_levels and self.rng.random() < 0.9:
                fill = self.rng.uniform(0.55, 0.95) * (width - 0.06)
                start = s + 0.03 + self.rng.uniform(0, width - 0.06 - fill)
                self.book_row(
                    wall,
                    start,
                    fill,
                    depth * 0.75,
                    z + 0.02,
                    min(level_h - 0.05, self.rng.uniform(0.2, 0.32)),
                )

    def cabinet(self, wall: _Wall, s: float, width: float) -> None:
        depth, height = 0.6, float(self.rng.uniform(0.9, 1.35))
        drawers = int(round(height / 0.32))
        front = self.mat(tx.metal, width, height, 200, drawers=drawers)
        body = self.mat(tx.metal, width, height)
        faces = {k: body for k in ("+x", "-x", "+y", "-y", "+z", "-z")}
        faces[self._front(wall)] = front
        c = self._at(wall, s + width / 2, depth / 2 + 0.02, height / 2)
        self.b.box(c, self._oriented(wall, width, depth, height), faces)
        if self.rng.random() < 0.6:  # a box file or plant pot on top
            self.textured_box(
                self._at(wall, s + width / 2, 0.3, height + 0.12),
                self._oriented(wall, width * 0.5, 0.3, 0.24),
                tx.poster,
                300,
            )

    def sideboard(self, wall: _Wall, s: float, width: float) -> None:
        depth, height = 0.45, 0.8
        self.textured_box(
            self._at(wall, s + width / 2, depth / 2 + 0.02, height / 2),
            self._oriented(wall, width, depth, height),
            tx.wood,
            200,
        )
        for k in range(int(self.rng.integers(1, 4))):
            w = self.rng.uniform(0.15, 0.4)
            h = self.rng.uniform(0.1, 0.35)
            pos = s + self.rng.uniform(0.1, max(0.11, width - w - 0.1))
            fn = (tx.poster, tx.metal, tx.fabric)[k % 3]
            self.textured_box(
                self._at(wall, pos + w / 2, 0.25, height + h / 2),
                self._oriented(wall, w, 0.25, h),
                fn,
                300,
            )

    def door(self, wall: _Wall, s: float) -> None:
        door = self.mat(tx.wood, 0.9, 2.05, 200, grain_along_u=False)
        first = self.b.begin_group()
        c = self._at(wall, s + 0.45, 0.02, 1.025)
        self.b.box(c, self._oriented(wall, 0.9, 0.04, 2.05), door)
        frame = self.mat(tx.wood, 1.1, 2.2)
        for z0, hgt, a, w in (
            (0, 2.15, -0.05, 0.05),
            (0, 2.15, 0.9, 0.05),
            (2.05, 0.1, -0.05, 1.0),
        ):
            c = self._at(wall, s + a + w / 2, 0.03, z0 + hgt / 2)
            self.b.box(c, self._oriented(wall, w, 0.06, hgt), frame)
        handle = self.b.material(color=(0.75, 0.75, 0.7), name="steel")
        c = self._at(wall, s + 0.8, 0.08, 1.0)
        self.b.box(c, self._oriented(wall, 0.14, 0.04, 0.03), handle)
        # The leaf and its handle swing about the hinge at the leaf's left edge, into the room.
        # The frame's boxes sit between them in build order, so keep only the leaf and handle.
        faces = np.arange(first, self.b._n_faces)
        leaf = np.concatenate([faces[:12], faces[-12:]])
        hinge = self._at(wall, s, 0.0, 0.0)
        turn = float(np.sign(wall.along[0] * wall.normal[1] - wall.along[1] * wall.normal[0]))
        if "door" in self.b.groups:  # several rooms: the first room's door is the movable one
            return
        self.b.groups["door"] = (leaf, hinge)
        self.door_info = {
            "hinge": hinge,
            "along": np.append(wall.along, 0.0),
            "turn": turn,
            "normal": np.append(wall.normal, 0.0),
        }

    def window(self, wall: _Wall, s: float, width: float, sill: float, height: float) -> None:
        view = self.b.material(
            texture=tx.window_view(self._child(), *self._size_px(width, height, 200)),
            emissive=True,
            name="window",
        )
        self.wall_quad(wall, s, sill, width, height, view, off=0.002)
        centre = self._at(wall, s + width / 2, 0.002, sill + height / 2)
        self.windows.append(np.array([centre, np.append(wall.normal, 0.0)]))
        frame = self.mat(tx.plain, width + 0.1, 0.1, None, color=(235, 235, 232))
        for a, z, w, h in (
            (-0.05, sill - 0.05, width + 0.1, 0.05),
            (-0.05, sill + height, width + 0.1, 0.05),
            (-0.05, sill, 0.05, height),
            (width, sill, 0.05, height),
        ):
            c = self._at(wall, s + a + w / 2, 0.03, z + h / 2)
            self.b.box(c, self._oriented(wall, w, 0.06, h), frame)
        c = self._at(wall, s + width / 2, 0.1, sill - 0.07)  # window sill board
        self.textured_box(c, self._oriented(wall, width + 0.2, 0.2, 0.03), tx.wood)

    # -- composition -----------------------------------------------------------------------
    def furnish(self) -> None:
        rng = self.rng
        walls = self.walls()
        door_wall = int(rng.integers(4))
        while door_wall in self.openings:  # the door and the doorways take different walls
            door_wall = (door_wall + 1) % 4
        window_wall = (door_wall + 2) % 4
        if window_wall in self.openings:  # windows on an outer wall: north or south
            window_wall = 0 if door_wall == 2 else 2
        for k, wall in enumerate(walls):
            blocked: list[tuple[float, float]] = []  # spans where nothing may stand
            low_only: list[tuple[float, float]] = []  # spans where only low furniture fits
            if k in self.openings:
                s0, s1 = self.openings[k]
                blocked.append((s0 - 0.3, s1 + 0.3))
            if k == door_wall:
                ds = float(rng.uniform(0.4, wall.length - 1.4))
                self.door(wall, ds)
                blocked.append((ds - 0.1, ds + 1.0))
            if k == window_wall:
                n_win = max(1, int(wall.length // 2.6))
                for i in range(n_win):
                    ws = (i + 0.5) * wall.length / n_win - 0.65
                    self.window(wall, ws, 1.3, 0.95, 1.35)
                    low_only.append((ws - 0.1, ws + 1.4))
            if self.s.furniture == "full":
                tall = self.fill_wall(wall, blocked, low_only)
                self.decorate(wall, blocked + tall + low_only)

    def fill_wall(self, wall: _Wall, blocked, low_only) -> list[tuple[float, float]]:
        """Furniture along one wall; returns the spans of tall pieces (no posters above)."""
        rng = self.rng
        tall = []
        s = 0.05 + 0.1 * rng.random()
        # Each corner belongs to the wall that starts there: stop a band short of the end.
        end = wall.length - self.s.band
        while s < end - 0.4:
            kind = str(rng.choice(["desk", "desk", "bookshelf", "cabinet", "sideboard"]))
            width = {
                "desk": rng.uniform(1.2, 1.6),
                "bookshelf": rng.uniform(0.7, 1.1),
                "cabinet": rng.uniform(0.45, 0.6),
                "sideboard": rng.uniform(0.9, 1.5),
            }[kind]
            width = float(min(width, end - s))
            span = (s, s + width)
            if width < 0.4 or any(_overlap(span, b) for b in blocked):
                s += 0.25
                continue
            if kind in ("bookshelf", "cabinet") and any(_overlap(span, b) for b in low_only):
                kind = "sideboard"
            if kind == "desk" and width < 1.0:
                kind, width = "cabinet", min(width, 0.6)
                span = (s, s + width)
            if rng.random() < self.s.furniture_density:
                getattr(self, kind)(wall, s, width)
                if kind in ("bookshelf", "cabinet"):
                    tall.append(span)
            s += width + rng.uniform(0.05, 0.35)
        return tall

    def decorate(self, wall: _Wall, blocked) -> None:
        """Posters, pictures and a whiteboard on the upper wall, away from door and windows."""
        rng = self.rng
        h = self.s.room_size[2]
        s = 0.3
        while s < wall.length - 0.6:
            kind = rng.choice(["poster", "picture", "whiteboard", "gap"], p=[0.4, 0.3, 0.1, 0.2])
            w = {"poster": 0.6, "picture": rng.uniform(0.5, 1.0), "whiteboard": 1.6, "gap": 0.4}[
                kind
            ]
            hgt = {
                "poster": 0.85,
                "picture": w * rng.uniform(0.6, 1.0),
                "whiteboard": 1.0,
                "gap": 0,
            }[kind]
            span = (s, s + w)
            if (
                kind != "gap"
                and s + w < wall.length - 0.3
                and not any(_overlap(span, b) for b in blocked)
            ):
                z = float(np.clip(rng.uniform(1.25, 1.6), 1.0, h - hgt - 0.15))
                fn = {"poster": tx.poster, "picture": tx.picture, "whiteboard": tx.whiteboard}[kind]
                self.wall_quad(wall, s, z, w, hgt, self.mat(fn, w, hgt, 300))
            s += w + rng.uniform(0.15, 0.5)

    def build(self) -> Scene:
        self.shell()
        self.furnish()
        lx, ly, h = self.s.room_size
        door = getattr(self, "door_info", None)
        return self.b.build(
            floor_xy=(-lx / 2, lx / 2, -ly / 2, ly / 2),
            floor_z=0.0,
            home_xy=(0.0, 0.0),
            lamps_world=np.array(self.lamps) if self.lamps else None,
            windows_world=np.array(self.windows) if self.windows else None,
            door=door,
            info={
                "scene": "office",
                "room_size": list(self.s.room_size),
                "furniture_density": self.s.furniture_density,
                "furniture": self.s.furniture,
                "seed": self.s.seed,
            },
        )


def _overlap(a: tuple[float, float], b: tuple[float, float]) -> bool:
    return a[0] < b[1] and b[0] < a[1]


def office_scene(settings: OfficeSettings | None = None) -> Scene:
    """Build the furnished office (see the module docstring) as a :class:`Scene`.

    With ``rooms`` > 1 the rooms stand in a row along x, ``WALL_THICKNESS_M`` apart, each
    furnished from its own seeded generator, joined by a doorway (``DOORWAY_M``, at a seeded
    place) in each wall between two of them; the first room is centred on the origin.
    """
    settings = settings or OfficeSettings()
    if settings.rooms == 1:
        return _Office(settings).build()
    return _building(settings)


def _building(settings: OfficeSettings) -> Scene:
    lx, ly, h = settings.room_size
    pitch = lx + WALL_THICKNESS_M
    rng = np.random.default_rng([settings.seed, 1000])
    width = DOORWAY_M[0]
    # World y of each doorway's two edges; the east wall (1) runs north to south from
    # y = ly / 2, the west wall (3) south to north from y = -ly / 2.
    doorways = [
        float(rng.uniform(-ly / 2 + 0.8, ly / 2 - 0.8 - width)) for _ in range(settings.rooms - 1)
    ]
    builder = SceneBuilder()
    rooms = []
    for k in range(settings.rooms):
        openings = {}
        if k < settings.rooms - 1:
            y0 = doorways[k]
            openings[1] = (ly / 2 - y0 - width, ly / 2 - y0)
        if k > 0:
            y0 = doorways[k - 1]
            openings[3] = (y0 + ly / 2, y0 + ly / 2 + width)
        room = _Office(
            settings, builder, np.random.default_rng([settings.seed, k]), k * pitch, openings
        )
        room.shell()
        room.furnish()
        rooms.append(room)
    # The passages through the walls: floor, lintel and two sides.
    wood = builder.material(texture=tx.wood(rng, 64, 256), name="passage")
    for k, y0 in enumerate(doorways):
        x0, top = k * pitch + lx / 2, DOORWAY_M[1]
        t = WALL_THICKNESS_M
        builder.quad((x0, y0, 0.0), (t, 0, 0), (0, width, 0), wood)
        builder.quad((x0, y0 + width, top), (t, 0, 0), (0, -width, 0), wood)
        builder.quad((x0 + t, y0, 0.0), (-t, 0, 0), (0, 0, top), wood)
        builder.quad((x0, y0 + width, 0.0), (t, 0, 0), (0, 0, top), wood)
    door = getattr(rooms[0], "door_info", None)
    lamps = [p for r in rooms for p in r.lamps]
    windows = [w for r in rooms for w in r.windows]
    return builder.build(
        floor_xy=(-lx / 2, (settings.rooms - 1) * pitch + lx / 2, -ly / 2, ly / 2),
        floor_z=0.0,
        home_xy=(0.0, 0.0),
        lamps_world=np.array(lamps) if lamps else None,
        windows_world=np.array(windows) if windows else None,
        door=door,
        info={
            "scene": "office",
            "rooms": settings.rooms,
            "room_size": list(settings.room_size),
            "furniture_density": settings.furniture_density,
            "furniture": settings.furniture,
            "seed": settings.seed,
        },
    )
