"""An outdoor street: building facades 10-30 m away, textured ground near, open sky above.

The case that a forward walk outdoors poses to alignment (issue 20): most matched landmarks are
distant facades, whose parallax over a 1-3 m step is a few degrees or less, while the ground
and the kerb-side objects near the camera carry the translation. The street runs along +y
(north) from ``y = 0``; facades of buildings of seeded widths and heights line both sides at
``x = +-street_width / 2``, one building closes each end, and parked boxes (cars, bins) and
posts stand along both kerbs. Rays that hit nothing see the sky (``Scene.background``), which
has no texture, as a real overcast sky has none. Capture with ``CaptureSettings(layout="line",
headings="travel")`` for a walk along the street's centre line.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from alvimg.errors import AlvimgError
from alvimg.render import textures as tx
from alvimg.render.scene import Scene, SceneBuilder
from alvimg.validate import (
    COUNT,
    METRES,
    NON_NEGATIVE,
    POSITIVE,
    POSITIVE_METRES,
    Number,
    check_numbers,
    number_rules,
)

SKY_RGB = (0.78, 0.82, 0.88)  # overcast


@number_rules(
    length=POSITIVE_METRES,
    street_width=Number(lo=4, lo_open=True, unit="metres"),
    kerb_objects=COUNT,
    texels_per_m=POSITIVE,
    ground_texels_per_m=POSITIVE,
    ground_detail=NON_NEGATIVE,
    camera_height=METRES,
    seed=Number(whole=True),
)
@dataclass(frozen=True)
class StreetSettings:
    """A straight street between two rows of buildings."""

    length: float = 40.0  # metres along +y, from y = 0
    street_width: float = 20.0  # metres between the two rows of facades
    building_height: tuple[float, float] = (6.0, 16.0)  # metres, drawn per building
    building_width: tuple[float, float] = (5.0, 12.0)  # metres along the street
    kerb_objects: int = 16  # boxes and posts along the kerbs (near landmarks)
    texels_per_m: float = 40.0  # facade texture resolution
    ground_texels_per_m: float = 60.0
    ground_detail: float = 1.0  # patches and paving joints on the ground (0 = bare asphalt)
    camera_height: float = 1.7  # metres: a camera held above a walker's head
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("building_height", "building_width"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 2 or not 0 < value[0] <= value[1]:
                raise AlvimgError(f"{name}={value} must be (lo, hi) metres with 0 < lo <= hi")
            object.__setattr__(self, name, value)
        check_numbers(self, self.number_rules)


def street_scene(settings: StreetSettings | None = None) -> Scene:
    """Build the street (see the module docstring) as a :class:`Scene`."""
    s = settings or StreetSettings()
    rng = np.random.default_rng([s.seed, 20])
    b = SceneBuilder()
    half = s.street_width / 2
    margin = 12.0  # buildings before the start and past the end of the walk
    y0, y1 = -margin, s.length + margin

    def textured(fn, w_m, h_m, density, **kw) -> int:
        h_px = int(np.clip(h_m * density, 16, 4096))
        w_px = int(np.clip(w_m * density, 16, 4096))
        child = np.random.default_rng(rng.integers(2**63))
        return b.material(texture=fn(child, h_px, w_px, **kw), name=fn.__name__)

    for side in (-1.0, 1.0):
        y = y0
        while y < y1:
            width = min(rng.uniform(*s.building_width), y1 - y)
            height = rng.uniform(*s.building_height)
            m = textured(tx.facade, width, height, s.texels_per_m, texels_per_m=s.texels_per_m)
            # Seen from the street: on the east side (+x) "right" runs south, on the west north.
            start = (side * half, y + width if side > 0 else y, 0.0)
            b.quad(start, (0, -side * width, 0), (0, 0, height), m)
            y += width
    for end_y, facing in ((y1, -1.0), (y0, 1.0)):  # the buildings closing the street
        height = rng.uniform(*s.building_height)
        m = textured(tx.facade, s.street_width, height, s.texels_per_m, texels_per_m=s.texels_per_m)
        start = (-facing * half, end_y, 0.0)
        b.quad(start, (facing * s.street_width, 0, 0), (0, 0, height), m)
    floor = textured(
        tx.ground,
        s.street_width,
        y1 - y0,
        s.ground_texels_per_m,
        texels_per_m=s.ground_texels_per_m,
        width_m=s.street_width,
        detail=s.ground_detail,
    )
    b.quad((-half, y0, 0.0), (s.street_width, 0, 0), (0, y1 - y0, 0), floor)
    for k in range(s.kerb_objects):  # alternate sides, spread along the whole street
        side = -1.0 if k % 2 else 1.0
        y = rng.uniform(y0 + 2, y1 - 2)
        x = side * rng.uniform(half - 6.0, half - 3.5)
        if rng.random() < 0.6:  # a parked car or a skip
            size = (rng.uniform(1.6, 2.0), rng.uniform(2.5, 4.5), rng.uniform(1.2, 1.7))
            m = textured(tx.metal, size[1], size[2], 80.0)
            b.box((x, y, size[2] / 2), size, m)
        else:  # a post with a poster
            m = textured(tx.poster, 1.0, 3.0, 80.0)
            b.cylinder((x, y, 0.0), 0.15, 3.0, m, sides=10)
    return b.build(
        floor_xy=(-half, half, y0, y1),
        floor_z=0.0,
        home_xy=(0.0, 0.0),
        camera_height=s.camera_height,
        background=np.array(SKY_RGB),
        info={
            "scene": "street",
            "length": s.length,
            "street_width": s.street_width,
            "building_height": list(s.building_height),
            "seed": s.seed,
        },
    )
