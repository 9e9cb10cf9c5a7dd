"""Make ``datasets/garden_walk`` from the GoPro MAX raw frames of its source (no download).

Usage::

    python tools/make_garden_walk.py RAW_DIR [--out datasets/garden_walk] [--licenses DIR]

``RAW_DIR`` is a folder holding the source's two equi-angular cubemap (EAC) tracks of every
frame, as the repository ``trek-view/max2sphere`` at commit
``1a764b60018f57b1943489fa698002681af0fadc`` has them under ``testframes/5-6k/``:
``track0/GS018421_{1..10}.jpg`` and ``track5/GS018421_{1..10}.jpg`` (4096 x 1344 each). This
tool cannot download them: fetch that commit yourself and give its ``testframes/5-6k``
folder. ``--licenses`` names a folder with ``LICENSE-MIT.txt`` (the licence at that commit)
and ``LICENSE-Apache-2.0.txt`` (the repository's later licence) to copy beside the images
(default: the ones already in ``--out``).

Each frame is converted with :func:`alvimg.loading_eac.read_gopro_eac` at 4096 x 2048, then
downscaled (Lanczos) to 2048 x 1024 and written as JPEG quality 92; ``captures.csv`` (ids and
images only: no positions, no headings), ``dataset.json`` and ``README.md`` are written too.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from alvimg.errors import AlvimgError
from alvimg.utils import atomic_path, atomic_write_text

SOURCE_REPO = "trek-view/max2sphere"
SOURCE_COMMIT = "1a764b60018f57b1943489fa698002681af0fadc"
FRAMES = range(1, 11)
RENDER_WIDTH, WIDTH, QUALITY = 4096, 2048, 92
LICENSES = ("LICENSE-MIT.txt", "LICENSE-Apache-2.0.txt")

README = """# garden_walk: 10 real 360 photos along a garden (GoPro MAX)

**Real photographs**, not renders: {n} equirectangular panoramas, {w} x {h} JPEG (quality {q}),
in `images/`, made from {n} consecutive frames of a GoPro MAX 5.6K `.360` video shot while
walking from a house patio down a lawn (England, overcast).

## What is in the images
- Upright, horizon on the middle row, 2:1. Image centre = the camera's front; the heading at
  which each was shot is unknown.
- The camera was carried on a short pole above the operator's head: the bottom ~15% of every
  frame shows the operator's head, shoulders and the pole. That content moves *with the
  camera* (it matches at the same pixels in every frame), as a robot's own body does in a
  robot's 360 camera.
- `frame_01` and `frame_02` are taken from one spot (no parallax): a camera standing still.
  From `frame_02` on the camera moves forward and slightly left (roughly 1 m per frame; the
  scale is unknown), turning at most ~6 deg a step.
- No positions, no compass, no GPS: `captures.csv` holds only `id` and `image`. Poses come
  from the images (`alvimg poses datasets/garden_walk`), so any score against them is
  measured against a truth recovered from the same images (see `docs/real_images.md`).

## Source and licence
- Repository `{repo}`, commit `{commit}` ("initial commit"), files
  `testframes/5-6k/track0/GS018421_{{1..10}}.jpg` and `testframes/5-6k/track5/GS018421_{{1..10}}.jpg`:
  the two raw EAC video tracks of each frame, 4096 x 1344. `frame_NN` is frame `NN`.
- Licence: the repository's. At that commit it is MIT, "Copyright (c) 2021 Trek View
  Limited" (`LICENSE-MIT.txt`, kept here as the licence requires); the repository's later
  licence is Apache-2.0 (`LICENSE-Apache-2.0.txt`, for reference). The frames were committed
  by the repository's owner with no separate statement: the repository-wide grant covers them.
- Conversion: `tools/make_garden_walk.py RAW_DIR` (alvimg's own GoPro MAX EAC loader,
  `alvimg.loading_eac`: track 0 = left|front|right, track 5 = down|back|top turned 90 deg,
  the lens overlap blended linearly), rendered at {rw} x {rh} and downscaled (Lanczos) to
  {w} x {h}.
"""


def _captures_csv() -> str:
    rows = [f"frame_{k:02d},images/frame_{k:02d}.jpg" for k in FRAMES]
    return "id,image\n" + "\n".join(rows) + "\n"


def _dataset_json() -> dict:
    return {
        "projection": "equirectangular",
        "vertical_fov_deg": [-90.0, 90.0],
        "name": "garden_walk",
        "description": (
            "10 real GoPro MAX 360 photos walking down a garden (operator in view, frames 01 "
            "and 02 from one spot); no positions or headings: poses from the images."
        ),
        "home": "frame_01",
        "provenance": {
            "source": f"github.com/{SOURCE_REPO}@{SOURCE_COMMIT} testframes/5-6k",
            "generator": "tools/make_garden_walk.py (alvimg.loading_eac.read_gopro_eac)",
            "render_width": RENDER_WIDTH,
            "width": WIDTH,
            "jpeg_quality": QUALITY,
            "licence": "MIT, Copyright (c) 2021 Trek View Limited (LICENSE-MIT.txt)",
        },
    }


def write_metadata(out: Path) -> None:
    """``captures.csv``, ``dataset.json`` and ``README.md`` of the dataset in ``out``."""
    atomic_write_text(out / "captures.csv", _captures_csv())
    atomic_write_text(out / "dataset.json", json.dumps(_dataset_json(), indent=2) + "\n")
    atomic_write_text(
        out / "README.md",
        README.format(
            n=len(FRAMES),
            w=WIDTH,
            h=WIDTH // 2,
            q=QUALITY,
            rw=RENDER_WIDTH,
            rh=RENDER_WIDTH // 2,
            repo=SOURCE_REPO,
            commit=SOURCE_COMMIT,
        ),
    )


def make(raw: Path, out: Path, licenses: Path | None) -> None:
    import cv2
    from PIL import Image

    from alvimg.loading_eac import read_gopro_eac

    tracks = [
        (raw / "track0" / f"GS018421_{k}.jpg", raw / "track5" / f"GS018421_{k}.jpg") for k in FRAMES
    ]
    missing = [str(p) for pair in tracks for p in pair if not p.is_file()]
    if missing:
        raise AlvimgError(
            f"{raw}: missing raw frames ({', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}); "
            f"give the testframes/5-6k folder of {SOURCE_REPO} at {SOURCE_COMMIT}"
        )
    (out / "images").mkdir(parents=True, exist_ok=True)
    for k, (t0, t5) in zip(FRAMES, tracks, strict=True):
        pano = read_gopro_eac(t0, t5, RENDER_WIDTH)
        small = cv2.resize(pano, (WIDTH, WIDTH // 2), interpolation=cv2.INTER_LANCZOS4)
        target = out / "images" / f"frame_{k:02d}.jpg"
        with atomic_path(target) as tmp:
            Image.fromarray(small).save(tmp, format="JPEG", quality=QUALITY)
        print(f"wrote {target}")
    if licenses is not None:
        for name in LICENSES:
            src = licenses / name
            if not src.is_file():
                raise AlvimgError(f"{src}: licence file not found (--licenses)")
            shutil.copyfile(src, out / name)
    for name in LICENSES:
        if not (out / name).is_file():
            raise AlvimgError(f"{out / name}: the licence must travel with the images (--licenses)")
    write_metadata(out)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="It cannot download: RAW_DIR must already hold the source's track0/ and track5/ "
        f"frames ({SOURCE_REPO} at {SOURCE_COMMIT[:12]}, testframes/5-6k).",
    )
    ap.add_argument("raw", type=Path, help="folder with track0/ and track5/ GS018421_N.jpg")
    ap.add_argument("--out", type=Path, default=Path("datasets/garden_walk"))
    ap.add_argument("--licenses", type=Path, default=None, help="folder with the licence files")
    args = ap.parse_args()
    try:
        make(args.raw, args.out, args.licenses)
    except AlvimgError as exc:
        raise SystemExit(f"error: {exc}") from None


if __name__ == "__main__":
    main()
