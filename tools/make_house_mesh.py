"""Write a textured mesh of the furnished office (a GLB) for ``alvimg render mesh``.

Usage::

    python tools/make_house_mesh.py house.glb [--seed 3] [--max-texture 512]

The office of :mod:`alvimg.render.office` (7 m x 6 m x 2.7 m, centred on the origin, floor at
z = 0) as one mesh per material with PNG textures, so the README's mesh example runs from a
fresh clone without any third-party file:

    alvimg render mesh house.glb -o house --nx 2 --ny 2 --width 256
"""

from __future__ import annotations

import argparse
from pathlib import Path

from alvimg.render import OfficeSettings, build_scene
from alvimg.render.scene import export_glb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", help="the .glb file to write")
    ap.add_argument("--seed", type=int, default=3, help="the office's seed")
    ap.add_argument("--furniture", choices=("full", "none"), default="full")
    ap.add_argument("--max-texture", type=int, default=512, help="texture size limit, pixels")
    args = ap.parse_args()
    scene = build_scene(OfficeSettings(seed=args.seed, furniture=args.furniture))
    path = export_glb(scene, args.out, args.max_texture)
    print(f"wrote {path} ({len(scene.faces)} triangles, {Path(path).stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
