"""Make ``datasets/office_conditions``: the office_grid captures under other conditions.

Usage::

    python tools/make_office_conditions.py [--out datasets/office_conditions] [--workers 2]

Each condition is a dataset folder with office_grid's scene, frame, positions, true headings
and compass readings (``tools/make_office_grid.py``'s settings, reused; checked against
``datasets/office_grid/captures.csv``), rendered by :func:`alvimg.render.render_dataset` with
:class:`alvimg.render.ConditionSettings`:

- ``night``: lamps at night (ceiling lamps with falloff and hard shadows, windows dark);
- ``moved``: chairs moved (up to 0.5 m) and turned, the door opened, two passers-by standing
  at other spots in every capture;
- ``two_lens``: a two-lens 360 camera (lenses 3 cm apart, stitched at +-90 deg) with
  per-capture auto-exposure, gamma and white-balance jitter, vignetting and a tripod mask.

Rerunning reproduces every file byte for byte (and skips images already on disk).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from alvimg.render import ConditionSettings, render_dataset
from alvimg.utils import atomic_write_text

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_office_grid import CAPTURE as GRID_CAPTURE  # noqa: E402
from make_office_grid import RENDER, SCENE  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# office_grid's captures at a lower JPEG quality, so that all of them fit the size budget.
CAPTURE = dataclasses.replace(GRID_CAPTURE, jpeg_quality=82)
CONDITIONS = {
    "night": (
        ConditionSettings(light="lamps", condition="night", seed=3),
        "lamps at night: the ceiling lamps are the only light (inverse-square falloff, "
        "hard shadows), the windows are dark",
    ),
    "moved": (
        ConditionSettings(move_objects_m=0.5, passers_by=2, seed=3),
        "chairs moved up to 0.5 m and turned up to 60 deg, the door opened, and two "
        "passers-by standing at other spots in every capture",
    ),
    "two_lens": (
        ConditionSettings(
            camera="two-lens",
            lens_baseline_m=0.03,
            exposure_jitter_ev=0.5,
            gamma_jitter=0.08,
            white_balance_jitter=0.05,
            vignetting=0.3,
            mask_deg=20.0,
            seed=3,
        ),
        "a two-lens 360 camera (lens centres 3 cm apart along the forward axis, stitched at "
        "+-90 deg), auto-exposure jitter 0.5 stops sd, gamma jitter 0.08 sd, white-balance "
        "jitter 0.05 sd, vignetting 0.3 and a 20 deg tripod mask at the bottom",
    ),
}

README = """# office_conditions: office_grid's captures under other conditions, with exact truth

**Synthetic.** Rendered by alvimg's own ray caster from the same procedurally generated office
as `datasets/office_grid` (`OfficeSettings(room_size={room}, furniture_density={density},
seed={seed})`), at the same {n} positions, with the same true headings and the same simulated
compass readings (`heading`, {noise} deg sd), in the same world frame. Only the conditions
differ, so any capture here can be homed to any capture of office_grid (same ids), e.g.
`alvimg evaluate datasets/office_conditions/night --homes-from datasets/office_grid`.

| folder | condition | captures.csv extra columns |
|---|---|---|
{rows}

Each folder is a dataset per `docs/CONVENTIONS.md`: `images/` ({w} x {h} equirectangular JPEG,
quality {q}), `captures.csv` (true `x`, `y`, `z`, `heading_true`, compass `heading`, plus the
condition's truth per capture), `dataset.json` (`provenance.conditions` holds the condition
settings, `labels.conditions` names `labels/conditions.json`, the exact per-capture truth: total
exposure, gamma, white-balance gains, every moved object's shift and turn, the door angle and
every passer-by's position), `render.json` (all settings and their hash).

How the conditions are rendered (`alvimg.render.conditions`):
- `night`: each ceiling lamp is a point light 2 cm below its panel, emitting with a cosine lobe
  downwards, falling off with the squared distance; shadows are embree occlusion rays from
  every pixel's surface point to every lamp; an ambient term stands for bounced light; window
  views are darkened to {night_window} of their brightness.
- `moved`: each chair is shifted by up to 0.5 m and turned by up to 60 deg about its centre
  (keeping {clear} m from every capture), the door is opened by 30-100 deg about its hinge
  (a dark doorway behind it), and two passers-by (cylinders 0.4 m wide and 1.71 m tall with
  seeded clothing textures) stand on free floor at least 1 m from the camera, at other spots
  in every capture. The chairs and door are moved once for the whole folder.
- `two_lens`: rays with longitudes within +-90 deg start at the front lens, 1.5 cm ahead of the
  rig centre along the camera's forward axis; the others at the back lens, 1.5 cm behind; the
  pose in captures.csv is the rig centre. Then per capture: exposure 2^ev, white-balance gains
  (geometric mean 1), vignetting 1 - 0.3 (a / 90 deg)^2 at angle a from the nearest lens axis,
  gamma, Gaussian sensor noise ({nsd} grey levels) and the black mask below -70 deg latitude.

## How it was made
```
python tools/make_office_conditions.py --out datasets/office_conditions
```
alvimg {version}. The same command reproduces every file here byte for byte, this README
included; on a rerun it finds the images done and renders nothing.
"""


def check_same_captures(folder: Path, grid_csv: Path) -> None:
    """The rendered captures stand where office_grid's do, with the same headings."""

    def rows(path):
        with path.open(newline="", encoding="utf-8") as fh:
            return {r["id"]: r for r in csv.DictReader(fh)}

    ours, grid = rows(folder / "captures.csv"), rows(grid_csv)
    if set(ours) != set(grid):
        raise SystemExit(f"{folder}: capture ids differ from {grid_csv}")
    for cid, r in grid.items():
        a = np.array([float(r[k]) for k in ("x", "y", "z", "heading", "heading_true")])
        b = np.array([float(ours[cid][k]) for k in ("x", "y", "z", "heading", "heading_true")])
        if not np.allclose(a, b, atol=1e-9):
            raise SystemExit(f"{folder}: capture {cid} differs from {grid_csv}: {b} vs {a}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "datasets" / "office_conditions"))
    ap.add_argument("--grid", default=str(ROOT / "datasets" / "office_grid" / "captures.csv"))
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--only", nargs="*", default=None, help="render only these conditions")
    args = ap.parse_args()
    out = Path(args.out)
    rows = []
    for name, (conditions, text) in CONDITIONS.items():
        folder = out / name
        if args.only is None or name in args.only:
            t0 = time.perf_counter()
            render_dataset(
                folder,
                SCENE,
                CAPTURE,
                RENDER,
                workers=args.workers,
                name=f"office_conditions/{name}",
                description=f"office_grid's 7 x 5 grid rendered under a condition: {text}.",
                conditions=conditions,
            )
            check_same_captures(folder, Path(args.grid))
            size = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
            print(f"{folder}: {size / 1e6:.1f} MB, {time.perf_counter() - t0:.1f} s")
        extra = []
        if (folder / "captures.csv").exists():
            with (folder / "captures.csv").open(newline="", encoding="utf-8") as fh:
                header = next(csv.reader(fh))
            base = {"id", "image", "x", "y", "z", "heading", "heading_true", "grid_i", "grid_j"}
            extra = [c for c in header if c not in base]
        cols = ", ".join(f"`{c}`" for c in extra) or "none"
        rows.append(f"| `{name}` | {text} | {cols} |")

    from alvimg import __version__
    from alvimg.render.conditions import NIGHT_WINDOW

    c = CAPTURE
    atomic_write_text(
        out / "README.md",
        README.format(
            room=SCENE.room_size,
            density=SCENE.furniture_density,
            seed=SCENE.seed,
            n=c.nx * c.ny,
            noise=c.compass_noise_deg,
            rows="\n".join(rows),
            w=RENDER.width,
            h=RENDER.height,
            q=c.jpeg_quality,
            night_window=NIGHT_WINDOW,
            clear=c.clearance,
            nsd=RENDER.noise_sd,
            version=__version__,
        ),
    )
    total = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(f"{out}: {total / 1e6:.1f} MB in all")


if __name__ == "__main__":
    main()
