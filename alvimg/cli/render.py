"""``alvimg render walls|office|street|mesh -o OUT``: render a synthetic dataset folder with truth.

Every option fills the settings field it is named after (:class:`CaptureSettings`,
:class:`RenderSettings`, :class:`ConditionSettings` and the scene's settings), with the
library's default, so the command builds each as ``Settings(**options)``.
"""

from __future__ import annotations

import time

import click

from alvimg.cli.common import (
    NumberType,
    deprecated,
    number,
    output_path,
    resolve_workers,
    setting,
    take,
    vertical_fov,
    vertical_fov_option,
    workers_option,
)
from alvimg.conventions import PROJECTIONS, Projection
from alvimg.render.capture import HEADINGS, IMAGE_FORMATS, LAYOUTS, CaptureSettings, MeshSettings
from alvimg.render.conditions import CAMERAS, DAYLIGHT, LIGHTS, MOVES, ConditionSettings
from alvimg.render.office import FURNITURE, OfficeSettings
from alvimg.render.raycast import DEFAULT_VERTICAL_FOV_DEG, RenderSettings
from alvimg.render.street import StreetSettings
from alvimg.render.walls import WallsSettings
from alvimg.validate import LATITUDE

_FOV_DEFAULTS = ", ".join(
    f"{' '.join(f'{a:g}' for a in fov)} {kind}" for kind, fov in DEFAULT_VERTICAL_FOV_DEG.items()
)


def _options(fn, options):
    for option in reversed(options):
        fn = option(fn)
    return fn


def _conditions(fn):
    """Camera, light and scene conditions (:class:`ConditionSettings`), for every scene."""
    c = ConditionSettings
    return _options(
        fn,
        [
            setting(
                c,
                "camera",
                "--camera",
                type=click.Choice(CAMERAS),
                help="single: one centre; two-lens: front/back lenses --lens-baseline apart "
                "along the forward axis, stitched at +-90 deg (seams carry parallax).",
            ),
            setting(
                c,
                "lens_baseline_m",
                "--lens-baseline",
                type=float,
                help="Two-lens: metres between the lens centres.",
            ),
            setting(
                c,
                "exposure_ev",
                "--exposure",
                type=float,
                help="Global exposure, stops (+1 = twice as bright).",
            ),
            setting(
                c,
                "exposure_jitter_ev",
                "--exposure-jitter",
                type=float,
                help="Per-capture auto-exposure sd, stops (>= 0).",
            ),
            setting(
                c,
                "gamma_jitter",
                "--gamma-jitter",
                type=float,
                help="Per-capture gamma sd around 1.",
            ),
            setting(
                c,
                "white_balance_jitter",
                "--wb-jitter",
                type=float,
                help="Per-capture white-balance sd (log gain per colour channel).",
            ),
            setting(
                c,
                "vignetting",
                "--vignetting",
                type=float,
                help="Brightness lost 90 deg off each lens axis, 0-1.",
            ),
            setting(
                c,
                "motion_blur_px",
                "--motion-blur",
                type=float,
                help="Horizontal motion blur length, pixels.",
            ),
            setting(
                c,
                "mask_deg",
                "--mask-deg",
                type=float,
                help="Tripod/robot mask: a black band this many degrees above the nadir "
                "(evaluate's --mask is a mask image).",
            ),
            click.option(
                "--mask",
                "old_mask_deg",
                type=number(ConditionSettings, "mask_deg"),
                default=None,
                hidden=True,
                help="Use --mask-deg.",
            ),
            setting(
                c,
                "light",
                "--light",
                type=click.Choice(LIGHTS),
                help="flat: a fixed directional light; lamps: the ceiling lamps (and daylight "
                "through the windows) with falloff and hard shadows.",
            ),
            setting(
                c,
                "condition",
                "--condition",
                type=click.Choice(DAYLIGHT),
                help="day, or night (dark windows, lamps only; needs --light lamps).",
            ),
            setting(
                c,
                "move_objects_m",
                "--move-objects",
                type=float,
                help="Move (and turn) chairs up to this many metres and open the door.",
            ),
            setting(
                c,
                "moves",
                "--moves",
                type=click.Choice(MOVES),
                help="One rearrangement for the whole dataset, or a new one per capture.",
            ),
            setting(
                c,
                "passers_by",
                "--passers-by",
                type=int,
                help="People standing in the room, at other spots in each capture.",
            ),
            setting(
                c,
                "rider",
                "--rider",
                help="The operator carrying the camera (pole, head, shoulders) below it in "
                "every capture, turning with it.",
            ),
        ],
    )


def _common(fn):
    """Options shared by every scene: output, layout, headings, camera, image."""
    c, r = CaptureSettings, RenderSettings
    fn = _conditions(fn)
    return _options(
        fn,
        [
            click.argument(
                "old_out", metavar="[OUT]", type=click.Path(file_okay=False), required=False
            ),
            click.option(
                "-o",
                "--out",
                type=click.Path(file_okay=False),
                default=None,
                help="The dataset folder to write (a positional OUT still works, deprecated).",
            ),
            setting(
                c,
                "layout",
                "--layout",
                type=click.Choice(LAYOUTS),
                help="Where the captures stand; line: --nx captures from --origin along "
                "--heading-deg, steps of --spacing x (1 +- --step-jitter).",
            ),
            setting(c, "nx", "--nx", type=int, help="Grid columns (x)."),
            setting(c, "ny", "--ny", type=int, help="Grid rows (y)."),
            setting(c, "spacing", "--spacing", type=float, help="Grid or line spacing, metres."),
            setting(
                c,
                "step_jitter",
                "--step-jitter",
                help="Line layout: each step is --spacing x U(1 - this, 1 + this).",
            ),
            setting(
                c,
                "sway",
                "--sway",
                help="Line layout: sd of each capture's sideways offset, metres.",
            ),
            setting(
                c,
                "origin_xy",
                "--origin",
                type=(float, float),
                metavar="X Y",
                help="Grid centre X Y in metres [default: the scene's centre].",
            ),
            setting(
                c,
                "n_random",
                "--n-random",
                type=int,
                help="Number of random captures (--layout random).",
            ),
            setting(
                c,
                "min_separation",
                "--min-separation",
                type=float,
                help="Random layout: metres at least between captures.",
            ),
            setting(
                c,
                "max_separation",
                "--max-separation",
                type=float,
                help="Random layout: each capture within this many metres of an earlier one "
                "(room scale: --min-separation 0.6 --max-separation 3).",
            ),
            setting(
                c,
                "max_pair_distance",
                "--max-pair-distance",
                type=float,
                help="Random layout: every pair of captures at most this many metres apart "
                "(a room-scale cluster: --min-separation 0.6 --max-pair-distance 3).",
            ),
            setting(
                c,
                "positions_csv",
                "--positions",
                type=click.Path(dir_okay=False),
                help="CSV with x, y [, id, heading, z] columns (--layout csv).",
            ),
            setting(
                c,
                "headings",
                "--headings",
                type=click.Choice(HEADINGS),
                help="Random, fixed (--heading-deg), given by the positions CSV, or travel: "
                "along the line (--heading-deg) with turns of sd --turn-deg.",
            ),
            setting(
                c,
                "turn_deg",
                "--turn-deg",
                help="Travel headings: sd of each capture's turn from the line, degrees.",
            ),
            setting(
                c,
                "heading_deg",
                "--heading-deg",
                type=float,
                help="The fixed heading, degrees clockwise from north.",
            ),
            setting(
                c,
                "camera_height",
                "--camera-height",
                type=float,
                help="Metres above the floor [default: the scene's: walls 1.0, office and "
                f"mesh {MeshSettings.camera_height:g}].",
            ),
            setting(
                c,
                "clearance",
                "--clearance",
                type=float,
                help="Metres kept free of geometry around each capture.",
            ),
            setting(
                c,
                "compass_noise_deg",
                "--compass-noise",
                type=float,
                help="Simulated compass error sd, degrees (heading column).",
            ),
            setting(
                r,
                "width",
                "--width",
                type=int,
                help="Image width, pixels; the height follows the projection.",
            ),
            click.option(
                "--projection",
                type=click.Choice(PROJECTIONS),
                default=Projection().kind,
                show_default=True,
                help="Panorama projection (cylindrical: rows linear in tan(elevation)).",
            ),
            vertical_fov_option(
                "Latitude of the bottom and top image edges, degrees; a narrower "
                f"equirectangular gives a partial strip [default: {_FOV_DEFAULTS}]."
            ),
            click.option(
                "--vfov",
                "old_vfov",
                type=NumberType(LATITUDE),
                nargs=2,
                hidden=True,
                help="Use --vertical-fov.",
            ),
            setting(
                r,
                "supersample",
                "--supersample",
                type=int,
                help="s x s rays per pixel (anti-aliasing).",
            ),
            setting(
                r, "noise_sd", "--noise", type=float, help="Camera noise sd, 8-bit grey levels."
            ),
            setting(r, "blur_sigma_px", "--blur", type=float, help="Gaussian blur sd, pixels."),
            setting(
                c,
                "image_format",
                "--format",
                type=click.Choice(IMAGE_FORMATS),
                help="Image file format.",
            ),
            setting(c, "jpeg_quality", "--quality", type=int, help="JPEG quality, 1-100."),
            setting(c, "depth", "--depth", help="Also write depth/<id>.npy."),
            setting(
                c,
                "seed",
                "--seed",
                type=int,
                help="Seeds the scene, the layout, the headings and all noise.",
            ),
            workers_option(),
            click.option(
                "--overwrite",
                is_flag=True,
                help="Replace OUT's captures.csv and dataset.json when it holds anything but a "
                "render with these settings; only the files an earlier render recorded "
                "writing are removed (never a user's photos).",
            ),
        ],
    )


def _run(scene_settings, opts: dict) -> None:
    """Render with the scene's settings and the options left in ``opts`` (every common one)."""
    from alvimg.dataset import load_dataset
    from alvimg.render import render_dataset

    out = output_path(opts.pop("out"), opts.pop("old_out"), "render")
    kind = opts.pop("projection")
    fov = vertical_fov(opts.pop("vertical_fov_deg"), opts.pop("old_vfov"))
    projection = Projection(kind, fov or DEFAULT_VERTICAL_FOV_DEG[kind])
    workers, overwrite = resolve_workers(opts.pop("workers")), opts.pop("overwrite")
    old_mask = opts.pop("old_mask_deg")
    if old_mask is not None:  # render's --mask was degrees, evaluate's an image: renamed
        deprecated("--mask DEG", "--mask-deg DEG")
        opts["mask_deg"] = old_mask
    render = RenderSettings(projection=projection, **take(opts, RenderSettings))
    # One seed for the scene, the layout, the conditions and the noise.
    conditions = ConditionSettings(
        seed=opts["seed"], **take(opts, ConditionSettings, exclude=("seed",))
    )
    capture = CaptureSettings(**opts)
    t0 = time.perf_counter()
    root = render_dataset(
        out,
        scene_settings,
        capture,
        render,
        workers=workers,
        conditions=conditions,
        overwrite=overwrite,
    )
    ds = load_dataset(root)
    click.echo(
        f"wrote {len(ds)} captures ({render.width}x{render.height} {projection.kind}) "
        f"to {root} in {time.perf_counter() - t0:.1f} s"
    )


@click.group()
def render() -> None:
    """Render synthetic panoramas with exact poses (and labels) into a dataset folder.

    \b
    Examples:
      alvimg render office -o out/office --nx 7 --ny 5 --spacing 0.5
      alvimg render office -o out/night --light lamps --condition night
      alvimg render office -o out/real --camera two-lens --exposure-jitter 0.5 --mask-deg 20 \\
          --passers-by 1 --move-objects 0.5 --layout random --min-separation 0.6 \\
          --max-separation 3
      alvimg render office -o out/empty --furniture none
      alvimg render office -o out/flat --rooms 3 --layout random --n-random 30
      alvimg render walls -o out/walls --world 2 --n-features 1000 --layout random
      alvimg render street -o out/street --layout line --headings travel --nx 8 --rider
      alvimg render office -o out/strip --projection cylindrical --vertical-fov -30 30
      python tools/make_house_mesh.py house.glb
      alvimg render mesh house.glb -o out/house --nx 3 --ny 3
    """


@render.command("walls")
@setting(
    WallsSettings,
    "world",
    "--world",
    type=click.IntRange(1, 4),
    help="The paper's world (Table 1): 1 all walls, 2 c+d, 3 a+c, 4 c.",
)
@setting(
    WallsSettings,
    "wall_length",
    "--wall-length",
    type=float,
    help="Length of walls a and c (x), metres.",
)
# WallsSettings.depth is the room's; --depth (CaptureSettings.depth) asks for depth maps.
@click.option(
    "--room-depth",
    "room_depth",
    type=number(WallsSettings, "depth"),
    default=WallsSettings.depth,
    show_default=True,
    help="Length of walls b and d (y), metres.",
)
@setting(
    WallsSettings,
    "n_features",
    "--n-features",
    type=int,
    help="Features (dark blobs) spread equally over the present walls.",
)
@setting(
    WallsSettings,
    "feature_radius",
    "--feature-radius",
    type=float,
    help="Radius of each dark blob, metres.",
)
@setting(
    WallsSettings,
    "roughness",
    "--roughness",
    type=float,
    help="Feature offset sd from the wall plane, metres.",
)
@_common
def walls(room_depth, **opts):
    """The paper's wall worlds; labels every feature's pixel in every image."""
    scene = take(opts, WallsSettings, exclude=("depth", "seed"))
    _run(WallsSettings(depth=room_depth, seed=opts["seed"], **scene), opts)


@render.command("office")
@setting(
    OfficeSettings,
    "room_size",
    "--room",
    type=(float, float, float),
    metavar="X Y Z",
    help="Room length (x), depth (y) and height, metres.",
)
@setting(
    OfficeSettings,
    "furniture_density",
    "--furniture-density",
    type=float,
    help="Chance that each slot along a wall gets furniture.",
)
@setting(
    OfficeSettings,
    "furniture",
    "--furniture",
    type=click.Choice(FURNITURE),
    help="full, or none: an empty, low-texture room (plain paint; door, windows, lamps).",
)
@setting(
    OfficeSettings,
    "rooms",
    "--rooms",
    type=int,
    help="Rooms in a row along x (each --room), joined by doorways; the first is centred "
    "on the origin (use --layout random to spread captures over all).",
)
@_common
def office(**opts):
    """A furnished office with procedural textures."""
    scene = take(opts, OfficeSettings, exclude=("seed",))
    _run(OfficeSettings(seed=opts["seed"], **scene), opts)


@render.command("street")
@setting(StreetSettings, "length", "--length", type=float, help="Street length (y), metres.")
@setting(
    StreetSettings,
    "street_width",
    "--street-width",
    type=float,
    help="Metres between the two rows of facades.",
)
@setting(
    StreetSettings,
    "ground_detail",
    "--ground-detail",
    type=float,
    help="Patches and paving joints on the ground (0 = bare asphalt, weakly textured).",
)
@setting(
    StreetSettings,
    "kerb_objects",
    "--kerb-objects",
    type=int,
    help="Parked boxes and posts along the kerbs (the near landmarks).",
)
@_common
def street(**opts):
    """A street between building facades 10-30 m away, textured ground, open sky.

    \b
    A forward walk down its centre line:
      alvimg render street -o out/street --layout line --headings travel --nx 8 --spacing 2
    """
    scene = take(opts, StreetSettings, exclude=("seed", "camera_height"))
    _run(StreetSettings(seed=opts["seed"], **scene), opts)


@render.command("mesh")
@click.argument("path", metavar="MESH", type=click.Path(dir_okay=False))
@setting(
    MeshSettings,
    "floor_xy",
    "--floor",
    type=(float, float, float, float),
    metavar="XMIN XMAX YMIN YMAX",
    help="Capture area, metres [default: the mesh's bounds].",
)
@setting(
    MeshSettings,
    "max_texture_px",
    "--max-texture",
    type=int,
    help="Downscale textures to this many pixels on a side.",
)
@_common
def mesh(path, floor_xy, max_texture_px, **opts):
    """Any textured mesh that trimesh loads (glTF/GLB, OBJ+MTL)."""
    height = opts["camera_height"]
    _run(
        MeshSettings(
            path=path,
            max_texture_px=max_texture_px,
            floor_xy=floor_xy,
            camera_height=MeshSettings.camera_height if height is None else height,
        ),
        opts,
    )
