"""Make ``datasets/office_grid``: a 7 x 5 capture grid in the furnished office, with exact truth.

Usage::

    python tools/make_office_grid.py [--out datasets/office_grid] [--workers 2]

Renders with alvimg's own renderer (:func:`alvimg.render.render_dataset`), then writes the
folder's README. Rerunning with the same settings reproduces the files byte for byte (and skips
images already on disk).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from alvimg.render import CaptureSettings, OfficeSettings, RenderSettings, render_dataset
from alvimg.utils import atomic_write_text

SCENE = OfficeSettings(room_size=(7.0, 6.0, 2.7), furniture_density=0.85, seed=3)
CAPTURE = CaptureSettings(
    layout="grid",
    nx=7,
    ny=5,
    spacing=0.5,
    origin_xy=(0.0, 0.0),
    headings="random",
    camera_height=1.2,
    clearance=0.35,
    compass_noise_deg=2.0,
    image_format="jpg",
    jpeg_quality=90,
    seed=3,
)
RENDER = RenderSettings(width=1024, supersample=2, noise_sd=1.5, blur_sigma_px=0.0)

README = """# office_grid: synthetic panoramas of a furnished office, with exact truth

**Synthetic.** Every image was rendered by alvimg's own ray caster (`alvimg.render`), from a
procedurally generated office; no photographs or third-party images are involved. Positions and
headings are exact (up to the float formatting in `captures.csv`).

## What it is
- {n} equirectangular panoramas, {w} x {h} pixels, JPEG quality {q}, in `images/`.
- A {nx} x {ny} grid at {spacing} m spacing centred on the room's centre (0, 0): x from
  {x0} to {x1} m (east), y from {y0} to {y1} m (north); camera {z} m above the floor.
- Headings are uniformly random per capture (seeded).
- `captures.csv` columns: `id`, `image`, `x`, `y`, `z` (true, metres, world frame x east, y north,
  z up), `heading` = a **simulated compass**: the true heading plus Gaussian noise of
  {noise} deg sd, `heading_true` = the exact heading of the rendering camera (degrees clockwise
  from north), `grid_i`, `grid_j` (column and row of the grid).
- `dataset.json`: projection, `home` = `{home}` (the grid centre), `heading_source` = compass, and
  `provenance` with every setting used. `render.json`: the same settings and their hash.
- Conventions: `docs/CONVENTIONS.md` of the project (pixel centres at +0.5, image centre =
  camera forward, longitude positive to the right, heading clockwise from north).

## The scene
A {lx} m (x) x {ly} m (y) x {lh} m room, built from boxes and quads by `alvimg.render.office`
(`OfficeSettings(room_size={room}, furniture_density={density}, seed={seed})`): desks with
chairs, monitors and papers, bookshelves with book spines, filing cabinets, sideboards with
boxes, a door, windows with a view, posters and a whiteboard with text (OpenCV fonts), framed
pictures, carpet, ceiling tiles and light panels. Every surface has its own seeded procedural
texture (nothing tiles), made by `alvimg.render.textures`. Furniture stays within {band} m of
the walls; every capture keeps at least {clear} m from all geometry (checked by ray casting).

## Rendering
Embree ray casting (embreex), {ss} x {ss} supersampling per pixel, bilinear texture sampling, a
fixed directional light (faces of different orientation differ in brightness), emissive lamps
and windows, Gaussian camera noise of {nsd} grey levels, no blur.

## How it was made
```
python tools/make_office_grid.py --out datasets/office_grid
```
alvimg {version}; settings hash `{hash}`. The same command reproduces every file here byte for
byte, this README included; on a rerun it finds the images done and renders nothing.
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="datasets/office_grid")
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args()
    out = Path(args.out)
    t0 = time.perf_counter()
    render_dataset(
        out,
        SCENE,
        CAPTURE,
        RENDER,
        workers=args.workers,
        name="office_grid",
        description="Synthetic 7 x 5 grid of equirectangular panoramas in a furnished "
        "office rendered by alvimg, with exact poses and a simulated "
        "compass (2 deg sd).",
    )
    seconds = time.perf_counter() - t0

    import json

    from alvimg import __version__
    from alvimg.dataset import load_dataset

    ds = load_dataset(out)
    state = json.loads((out / "render.json").read_text())
    c = CAPTURE
    atomic_write_text(
        out / "README.md",
        README.format(
            n=len(ds),
            w=RENDER.width,
            h=RENDER.height,
            q=c.jpeg_quality,
            nx=c.nx,
            ny=c.ny,
            spacing=c.spacing,
            x0=ds.x.min(),
            x1=ds.x.max(),
            y0=ds.y.min(),
            y1=ds.y.max(),
            z=c.camera_height,
            noise=c.compass_noise_deg,
            home=ds.meta.home,
            lx=SCENE.room_size[0],
            ly=SCENE.room_size[1],
            lh=SCENE.room_size[2],
            room=SCENE.room_size,
            density=SCENE.furniture_density,
            seed=SCENE.seed,
            band=SCENE.band,
            clear=c.clearance,
            ss=RENDER.supersample,
            nsd=RENDER.noise_sd,
            version=__version__,
            hash=state["hash"],
        ),
    )
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(f"{out}: {len(ds)} captures, {size / 1e6:.1f} MB, {seconds:.1f} s")


if __name__ == "__main__":
    main()
