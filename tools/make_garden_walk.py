"""Make ``datasets/garden_walk`` from the GoPro MAX raw frames of its source (no download).

Usage::

    python tools/make_garden_walk.py RAW_DIR [--out DIR] [--name NAME] [--licenses DIR]

``RAW_DIR`` is a folder holding the source's two equi-angular cubemap (EAC) tracks of every
frame of one video, ``track0/<VIDEO>_<N>.jpg`` and ``track5/<VIDEO>_<N>.jpg``, as the
repository ``trek-view/max2sphere`` at commit ``1a764b60018f57b1943489fa698002681af0fadc``
has them under ``testframes/5-6k/`` (``GS018421_{1..10}``, 5.6K tracks of 4096 x 1344: the
shipped set) and ``testframes/3k/`` (``GS018423_N``, 3K tracks of 2272 x 736). Every frame
found becomes capture ``frame_NN`` (``NN`` = its number ``N``), in the order of ``N``. This
tool cannot download them: fetch that commit yourself and give one of those folders.
``--out`` defaults to ``datasets/garden_walk`` for the shipped video and to
``datasets/<video>_<mode>`` (``datasets/gs018423_3k``) for any other, so that converting the
3K frames never overwrites the shipped set. ``--licenses`` names a folder with
``LICENSE-MIT.txt`` (the licence at that commit) and ``LICENSE-Apache-2.0.txt`` (the
repository's later licence) to copy beside the images (default: the ones already in
``--out``, else the shipped ``datasets/garden_walk``'s: one repository, one licence).

Each frame is converted with :func:`alvimg.loading_eac.read_gopro_eac` at 4096 x 2048, then
downscaled (Lanczos) to 2048 x 1024 and written as JPEG quality 92; ``captures.csv`` (ids and
images only: no positions, no headings), ``dataset.json`` and ``README.md`` are written too.
The README describes what the images show only for the shipped set; for any other video it
says what was converted and leaves the content (standing still, turns) to ``alvimg poses``.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from alvimg.errors import AlvimgError
from alvimg.loading_eac import EAC_LAYOUTS, EacLayout, eac_layout
from alvimg.utils import atomic_path, atomic_write_text

SOURCE_REPO = "trek-view/max2sphere"
SOURCE_COMMIT = "1a764b60018f57b1943489fa698002681af0fadc"
RENDER_WIDTH, WIDTH, QUALITY = 4096, 2048, 92
LICENSES = ("LICENSE-MIT.txt", "LICENSE-Apache-2.0.txt")
_FRAME_NAME = re.compile(r"^(?P<video>.+)_(?P<n>\d+)\.jpe?g$", re.IGNORECASE)


@dataclass(frozen=True)
class RawVideo:
    """The raw frames of one GoPro MAX video: ``track0/<video>_<n>.jpg`` (and ``track5/``)."""

    folder: str  # where the source keeps them, e.g. "testframes/5-6k"
    video: str  # the file-name stem before "_<n>", e.g. "GS018421"
    frames: tuple[int, ...]  # the frame numbers n, ascending
    layout: EacLayout
    # The file name of each frame (the same in track0/ and track5/); not part of its identity.
    file_names: tuple[str, ...] = field(default=(), compare=False)


# The shipped datasets/garden_walk.
SHIPPED = RawVideo("testframes/5-6k", "GS018421", tuple(range(1, 11)), EAC_LAYOUTS[0])
# Where the source keeps each video mode's test frames.
SOURCE_FOLDERS = {"5.6K": "testframes/5-6k", "3K": "testframes/3k"}

README = """# {name}: {n} real 360 photos along a garden (GoPro MAX)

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

{source}"""

README_OTHER = """# {name}: {n} real 360 photos (GoPro MAX {mode})

**Real photographs**, not renders: {n} equirectangular panoramas, {w} x {h} JPEG (quality {q}),
in `images/`, made from {n} frames of a GoPro MAX {mode} `.360` video.

## What is in the images
- Upright, horizon on the middle row, 2:1. Image centre = the camera's front; the heading at
  which each was shot is unknown.
- This README was written by the converting tool, which does not look at the content:
  `alvimg poses` finds and reports standing still (same-spot captures) and masks content
  that rides with the camera (the operator, a pole).
- No positions, no compass, no GPS: `captures.csv` holds only `id` and `image`. Poses come
  from the images (`alvimg poses`), so any score against them is measured against a truth
  recovered from the same images (see alvimg's `docs/real_images.md`).

{source}"""

SOURCE = """## Source and licence
- Repository `{repo}`, commit `{commit}` ("initial commit"), files
  `{folder}/track0/{video}_{{{frames}}}.jpg` and `{folder}/track5/{video}_{{{frames}}}.jpg`:
  the two raw EAC video tracks of each frame, {tw} x {th}. `frame_NN` is frame `NN`.
- Licence: the repository's. At that commit it is MIT, "Copyright (c) 2021 Trek View
  Limited" (`LICENSE-MIT.txt`, kept here as the licence requires); the repository's later
  licence is Apache-2.0 (`LICENSE-Apache-2.0.txt`, for reference). The frames were committed
  by the repository's owner with no separate statement: the repository-wide grant covers them.
- Conversion: `tools/make_garden_walk.py RAW_DIR` (alvimg's own GoPro MAX EAC loader,
  `alvimg.loading_eac`: track 0 = left|front|right, track 5 = down|back|top turned 90 deg,
  the lens overlap blended linearly), rendered at {rw} x {rh} and downscaled (Lanczos) to
  {w} x {h}.
"""


def _frames_text(frames: tuple[int, ...]) -> str:
    """``1..10`` for a run of consecutive numbers, else ``1,3,4``."""
    if frames == tuple(range(frames[0], frames[-1] + 1)) and len(frames) > 1:
        return f"{frames[0]}..{frames[-1]}"
    return ",".join(str(k) for k in frames)


def find_raw_video(raw: Path) -> RawVideo:
    """The one video whose frames ``RAW_DIR/track0/<video>_<n>.jpg`` (and ``track5/``) hold.

    Every track must be a GoPro MAX track of one layout; an error names what is wrong.
    """
    from PIL import Image

    where = f"give the testframes/5-6k or testframes/3k folder of {SOURCE_REPO} at {SOURCE_COMMIT}"
    found = {}
    for path in sorted((raw / "track0").glob("*")):
        m = _FRAME_NAME.match(path.name)
        if m:
            found.setdefault(m["video"], {})[int(m["n"])] = path.name
    if not found:
        raise AlvimgError(f"{raw}: missing raw frames (no track0/<VIDEO>_<N>.jpg); {where}")
    if len(found) > 1:
        raise AlvimgError(
            f"{raw / 'track0'}: frames of {len(found)} videos ({', '.join(sorted(found))}); "
            "give a folder with one video's frames"
        )
    ((video, names),) = found.items()
    frames = tuple(sorted(names))
    layout = None
    for k in frames:
        for track in ("track0", "track5"):
            path = raw / track / names[k]
            if not path.is_file():
                raise AlvimgError(f"{raw}: missing raw frames ({path}); {where}")
            with Image.open(path) as im:
                size = im.size
            this = eac_layout(*size, where=str(path))
            if layout is not None and this != layout:
                raise AlvimgError(
                    f"{path}: a {this.name} track ({size[0]}x{size[1]}) among {layout.name} "
                    f"tracks ({layout.width}x{layout.height}); give one video's frames"
                )
            layout = this
    file_names = tuple(names[k] for k in frames)
    return RawVideo(SOURCE_FOLDERS[layout.name], video, frames, layout, file_names)


def _captures_csv(video: RawVideo) -> str:
    rows = [f"frame_{k:02d},images/frame_{k:02d}.jpg" for k in video.frames]
    return "id,image\n" + "\n".join(rows) + "\n"


def _dataset_json(video: RawVideo, name: str) -> dict:
    if video == SHIPPED:
        description = (
            "10 real GoPro MAX 360 photos walking down a garden (operator in view, frames 01 "
            "and 02 from one spot); no positions or headings: poses from the images."
        )
    else:
        description = (
            f"{len(video.frames)} real GoPro MAX {video.layout.name} 360 photos ({video.video}, "
            f"frames {_frames_text(video.frames)}); no positions or headings: poses from the "
            "images."
        )
    return {
        "projection": "equirectangular",
        "vertical_fov_deg": [-90.0, 90.0],
        "name": name,
        "description": description,
        "home": f"frame_{video.frames[0]:02d}",
        "provenance": {
            "source": f"github.com/{SOURCE_REPO}@{SOURCE_COMMIT} {video.folder}",
            "generator": "tools/make_garden_walk.py (alvimg.loading_eac.read_gopro_eac)",
            "render_width": RENDER_WIDTH,
            "width": WIDTH,
            "jpeg_quality": QUALITY,
            "licence": "MIT, Copyright (c) 2021 Trek View Limited (LICENSE-MIT.txt)",
        },
    }


def write_metadata(out: Path, video: RawVideo = SHIPPED, name: str = "garden_walk") -> None:
    """``captures.csv``, ``dataset.json`` and ``README.md`` of the dataset in ``out``."""
    atomic_write_text(out / "captures.csv", _captures_csv(video))
    atomic_write_text(out / "dataset.json", json.dumps(_dataset_json(video, name), indent=2) + "\n")
    sizes = dict(w=WIDTH, h=WIDTH // 2, q=QUALITY, rw=RENDER_WIDTH, rh=RENDER_WIDTH // 2)
    source = SOURCE.format(
        repo=SOURCE_REPO,
        commit=SOURCE_COMMIT,
        folder=video.folder,
        video=video.video,
        frames=_frames_text(video.frames),
        tw=video.layout.width,
        th=video.layout.height,
        **sizes,
    )
    template = README if video == SHIPPED else README_OTHER
    text = template.format(
        name=name, n=len(video.frames), mode=video.layout.name, source=source, **sizes
    )
    atomic_write_text(out / "README.md", text)


def default_out(video: RawVideo) -> Path:
    """``datasets/garden_walk`` for the shipped video, else ``datasets/<video>_<mode>`` (e.g.
    ``datasets/gs018423_3k``): another video never overwrites the shipped set."""
    if video == SHIPPED:
        return Path("datasets/garden_walk")
    return Path("datasets") / f"{video.video}_{video.layout.name}".lower().replace(".", "_")


def _licence_folder(licenses: Path | None, out: Path) -> Path:
    """Where the licence files are copied from: ``--licenses``, else ``out`` when it holds
    them, else the shipped ``datasets/garden_walk`` (the same repository and commit, so the
    same licence). Checked before any frame is converted."""
    shipped = Path(__file__).resolve().parents[1] / "datasets" / "garden_walk"
    for folder in [licenses] if licenses is not None else [out, shipped]:
        missing = [folder / n for n in LICENSES if not (folder / n).is_file()]
        if not missing:
            return folder
    raise AlvimgError(
        f"{missing[0]}: licence file not found; the licence must travel with the images "
        "(--licenses DIR with " + " and ".join(LICENSES) + ")"
    )


def make(raw: Path, out: Path | None, licenses: Path | None, name: str | None = None) -> RawVideo:
    """Convert every frame of the video in ``raw`` into the dataset ``out`` (default
    :func:`default_out`; named ``name``, default the folder's name); returns what was found."""
    import cv2
    from PIL import Image

    from alvimg.loading_eac import read_gopro_eac

    video = find_raw_video(raw)
    out = out if out is not None else default_out(video)
    licence_folder = _licence_folder(licenses, out)
    print(
        f"{raw}: {len(video.frames)} frames of {video.video} "
        f"(GoPro MAX {video.layout.name}, {video.layout.width}x{video.layout.height} tracks) "
        f"to {out}"
    )
    (out / "images").mkdir(parents=True, exist_ok=True)
    for k, file_name in zip(video.frames, video.file_names, strict=True):
        pano = read_gopro_eac(raw / "track0" / file_name, raw / "track5" / file_name, RENDER_WIDTH)
        small = cv2.resize(pano, (WIDTH, WIDTH // 2), interpolation=cv2.INTER_LANCZOS4)
        target = out / "images" / f"frame_{k:02d}.jpg"
        with atomic_path(target) as tmp:
            Image.fromarray(small).save(tmp, format="JPEG", quality=QUALITY)
        print(f"wrote {target}")
    for licence in LICENSES:
        if licence_folder.resolve() != out.resolve():
            shutil.copyfile(licence_folder / licence, out / licence)
    write_metadata(out, video, name or out.resolve().name)
    return video


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="It cannot download: RAW_DIR must already hold the source's track0/ and track5/ "
        f"frames ({SOURCE_REPO} at {SOURCE_COMMIT[:12]}, testframes/5-6k or testframes/3k).",
    )
    ap.add_argument("raw", type=Path, help="folder with track0/ and track5/ <VIDEO>_<N>.jpg")
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help="dataset folder (default: datasets/garden_walk for the shipped 5.6K video, "
        "else datasets/<video>_<mode>, e.g. datasets/gs018423_3k)",
    )
    ap.add_argument("--name", default=None, help="dataset name (default: --out's folder name)")
    ap.add_argument(
        "--licenses",
        type=Path,
        default=None,
        help="folder with the licence files (default: --out's, else datasets/garden_walk's)",
    )
    args = ap.parse_args()
    try:
        make(args.raw, args.out, args.licenses, args.name)
    except AlvimgError as exc:
        raise SystemExit(f"error: {exc}") from None


if __name__ == "__main__":
    main()
