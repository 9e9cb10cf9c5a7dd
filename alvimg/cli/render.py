"""``alvimg render walls|office|mesh OUT``: render a synthetic dataset folder with truth."""

from __future__ import annotations

import dataclasses
import time

import click

from alvimg.conventions import PROJECTIONS, Projection
from alvimg.render.capture import CaptureSettings
from alvimg.render.conditions import CAMERAS, DAYLIGHT, LIGHTS, MOVES, ConditionSettings
from alvimg.render.office import FURNITURE, OfficeSettings


def _default(cls, name: str):
    """The settings dataclass's own default of a field (so the CLI never restates it)."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    return f.default


def _conditions(fn):
    """Camera, light and scene conditions (:class:`ConditionSettings`), for every scene."""
    c = ConditionSettings
    options = [
        click.option(
            "--camera",
            type=click.Choice(CAMERAS),
            default=_default(c, "camera"),
            show_default=True,
            help="single: one centre; two-lens: front/back lenses --lens-baseline apart along "
            "the forward axis, stitched at +-90 deg (seams carry parallax).",
        ),
        click.option(
            "--lens-baseline",
            type=float,
            default=_default(c, "lens_baseline_m"),
            show_default=True,
            help="Two-lens: metres between the lens centres.",
        ),
        click.option(
            "--exposure",
            type=float,
            default=_default(c, "exposure_ev"),
            show_default=True,
            help="Global exposure, stops (+1 = twice as bright).",
        ),
        click.option(
            "--exposure-jitter",
            type=float,
            default=_default(c, "exposure_jitter_ev"),
            show_default=True,
            help="Per-capture auto-exposure sd, stops (>= 0).",
        ),
        click.option(
            "--gamma-jitter",
            type=float,
            default=_default(c, "gamma_jitter"),
            show_default=True,
            help="Per-capture gamma sd around 1.",
        ),
        click.option(
            "--wb-jitter",
            type=float,
            default=_default(c, "white_balance_jitter"),
            show_default=True,
            help="Per-capture white-balance sd (log gain per colour channel).",
        ),
        click.option(
            "--vignetting",
            type=float,
            default=_default(c, "vignetting"),
            show_default=True,
            help="Brightness lost 90 deg off each lens axis, 0-1.",
        ),
        click.option(
            "--motion-blur",
            type=float,
            default=_default(c, "motion_blur_px"),
            show_default=True,
            help="Horizontal motion blur length, pixels.",
        ),
        click.option(
            "--mask",
            "mask_deg",
            type=float,
            default=_default(c, "mask_deg"),
            show_default=True,
            help="Tripod/robot mask: a black band this many degrees above the nadir.",
        ),
        click.option(
            "--light",
            type=click.Choice(LIGHTS),
            default=_default(c, "light"),
            show_default=True,
            help="flat: a fixed directional light; lamps: the ceiling lamps (and daylight "
            "through the windows) with falloff and hard shadows.",
        ),
        click.option(
            "--condition",
            type=click.Choice(DAYLIGHT),
            default=_default(c, "condition"),
            show_default=True,
            help="day, or night (dark windows, lamps only; needs --light lamps).",
        ),
        click.option(
            "--move-objects",
            type=float,
            default=_default(c, "move_objects_m"),
            show_default=True,
            help="Move (and turn) chairs up to this many metres and open the door.",
        ),
        click.option(
            "--moves",
            type=click.Choice(MOVES),
            default=_default(c, "moves"),
            show_default=True,
            help="One rearrangement for the whole dataset, or a new one per capture.",
        ),
        click.option(
            "--passers-by",
            type=int,
            default=_default(c, "passers_by"),
            show_default=True,
            help="People standing in the room, at other spots in each capture.",
        ),
    ]
    for option in reversed(options):
        fn = option(fn)
    return fn


def _common(fn):
    """Options shared by every scene: layout, headings, camera, image and output."""
    options = [
        click.argument("out", type=click.Path(file_okay=False)),
        click.option(
            "--layout",
            type=click.Choice(["grid", "random", "csv"]),
            default="grid",
            show_default=True,
            help="Where the captures stand.",
        ),
        click.option("--nx", type=int, default=7, show_default=True, help="Grid columns (x)."),
        click.option("--ny", type=int, default=5, show_default=True, help="Grid rows (y)."),
        click.option(
            "--spacing", type=float, default=0.5, show_default=True, help="Grid spacing, metres."
        ),
        click.option(
            "--origin",
            type=(float, float),
            default=None,
            help="Grid centre X Y in metres (default: the scene's centre).",
        ),
        click.option(
            "--n-random",
            type=int,
            default=20,
            show_default=True,
            help="Number of random captures (--layout random).",
        ),
        click.option(
            "--min-separation",
            type=float,
            default=_default(CaptureSettings, "min_separation"),
            show_default=True,
            help="Random layout: metres at least between captures.",
        ),
        click.option(
            "--max-separation",
            type=float,
            default=_default(CaptureSettings, "max_separation"),
            help="Random layout: each capture within this many metres of an earlier one "
            "(room scale: --min-separation 0.6 --max-separation 3).",
        ),
        click.option(
            "--positions",
            type=click.Path(dir_okay=False),
            default=None,
            help="CSV with x, y [, id, heading, z] columns (--layout csv).",
        ),
        click.option(
            "--headings",
            type=click.Choice(["random", "fixed", "given"]),
            default="random",
            show_default=True,
            help="Random, fixed (--heading-deg) or given by the positions CSV.",
        ),
        click.option(
            "--heading-deg",
            type=float,
            default=0.0,
            show_default=True,
            help="The fixed heading, degrees clockwise from north.",
        ),
        click.option(
            "--camera-height",
            type=float,
            default=None,
            help="Metres above the floor (default: the scene's: walls 1.0, office and mesh 1.2).",
        ),
        click.option(
            "--clearance",
            type=float,
            default=0.35,
            show_default=True,
            help="Metres kept free of geometry around each capture.",
        ),
        click.option(
            "--compass-noise",
            type=float,
            default=2.0,
            show_default=True,
            help="Simulated compass error sd, degrees (heading column).",
        ),
        click.option(
            "--width",
            type=int,
            default=1024,
            show_default=True,
            help="Image width, pixels; the height follows the projection.",
        ),
        click.option(
            "--projection",
            type=click.Choice(PROJECTIONS),
            default="equirectangular",
            show_default=True,
            help="Panorama projection (cylindrical: rows linear in tan(elevation)).",
        ),
        click.option(
            "--vfov",
            type=(float, float),
            default=None,
            help="Bottom and top latitude, degrees (default -90 90, cylindrical "
            "-45 45; narrower equirectangular gives a partial strip).",
        ),
        click.option(
            "--supersample",
            type=int,
            default=2,
            show_default=True,
            help="s x s rays per pixel (anti-aliasing).",
        ),
        click.option(
            "--noise",
            type=float,
            default=0.0,
            show_default=True,
            help="Camera noise sd, 8-bit grey levels.",
        ),
        click.option(
            "--blur", type=float, default=0.0, show_default=True, help="Gaussian blur sd, pixels."
        ),
        click.option(
            "--format",
            "image_format",
            type=click.Choice(["jpg", "png"]),
            default="jpg",
            show_default=True,
        ),
        click.option(
            "--quality", type=int, default=92, show_default=True, help="JPEG quality, 1-100."
        ),
        click.option("--depth", "depth_maps", is_flag=True, help="Also write depth/<id>.npy."),
        click.option(
            "--seed",
            type=int,
            default=0,
            show_default=True,
            help="Seeds the scene, the layout, the headings and all noise.",
        ),
        click.option(
            "-j",
            "--workers",
            type=int,
            default=None,
            help="Worker processes (default: one per core).",
        ),
        click.option(
            "--overwrite",
            is_flag=True,
            help="Replace OUT when it holds anything but a render with these settings "
            "(its earlier images are removed).",
        ),
    ]
    fn = _conditions(fn)
    for option in reversed(options):
        fn = option(fn)
    return fn


def _run(scene_settings, opts: dict) -> None:
    from alvimg.render import CaptureSettings, RenderSettings, render_dataset

    if opts["vfov"] is None:
        vfov = (-90.0, 90.0) if opts["projection"] == "equirectangular" else (-45.0, 45.0)
    else:
        vfov = opts["vfov"]
    projection = Projection(opts["projection"], vfov)
    capture = CaptureSettings(
        layout=opts["layout"],
        nx=opts["nx"],
        ny=opts["ny"],
        spacing=opts["spacing"],
        origin_xy=opts["origin"],
        n_random=opts["n_random"],
        min_separation=opts["min_separation"],
        max_separation=opts["max_separation"],
        positions_csv=opts["positions"],
        headings=opts["headings"],
        heading_deg=opts["heading_deg"],
        camera_height=opts["camera_height"],
        clearance=opts["clearance"],
        compass_noise_deg=opts["compass_noise"],
        image_format=opts["image_format"],
        jpeg_quality=opts["quality"],
        depth=opts["depth_maps"],
        seed=opts["seed"],
    )
    render = RenderSettings(
        width=opts["width"],
        projection=projection,
        supersample=opts["supersample"],
        noise_sd=opts["noise"],
        blur_sigma_px=opts["blur"],
    )
    conditions = ConditionSettings(
        camera=opts["camera"],
        lens_baseline_m=opts["lens_baseline"],
        exposure_ev=opts["exposure"],
        exposure_jitter_ev=opts["exposure_jitter"],
        gamma_jitter=opts["gamma_jitter"],
        white_balance_jitter=opts["wb_jitter"],
        vignetting=opts["vignetting"],
        motion_blur_px=opts["motion_blur"],
        mask_deg=opts["mask_deg"],
        light=opts["light"],
        condition=opts["condition"],
        move_objects_m=opts["move_objects"],
        moves=opts["moves"],
        passers_by=opts["passers_by"],
        seed=opts["seed"],
    )
    t0 = time.perf_counter()
    root = render_dataset(
        opts["out"],
        scene_settings,
        capture,
        render,
        workers=opts["workers"],
        conditions=conditions,
        overwrite=opts["overwrite"],
    )
    from alvimg.dataset import load_dataset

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
      alvimg render office out/office --nx 7 --ny 5 --spacing 0.5
      alvimg render office out/night --light lamps --condition night
      alvimg render office out/real --camera two-lens --exposure-jitter 0.5 --mask 20 \\
          --passers-by 1 --move-objects 0.5 --layout random --min-separation 0.6 \\
          --max-separation 3
      alvimg render office out/empty --furniture none
      alvimg render office out/flat --rooms 3 --layout random --n-random 30
      alvimg render walls out/walls --world 2 --n-features 1000 --layout random
      python tools/make_house_mesh.py house.glb
      alvimg render mesh house.glb out/house --nx 3 --ny 3
    """


@render.command("walls")
@click.option(
    "--world",
    type=click.IntRange(1, 4),
    default=1,
    show_default=True,
    help="The paper's world (Table 1): 1 all walls, 2 c+d, 3 a+c, 4 c.",
)
@click.option(
    "--wall-length",
    type=float,
    default=5.0,
    show_default=True,
    help="Length of walls a and c (x), metres.",
)
@click.option(
    "--room-depth",
    type=float,
    default=5.0,
    show_default=True,
    help="Length of walls b and d (y), metres.",
)
@click.option(
    "--n-features",
    type=int,
    default=1000,
    show_default=True,
    help="Features (dark blobs) spread equally over the present walls.",
)
@click.option(
    "--feature-radius",
    type=float,
    default=0.04,
    show_default=True,
    help="Radius of each dark blob, metres.",
)
@click.option(
    "--roughness",
    type=float,
    default=0.001,
    show_default=True,
    help="Feature offset sd from the wall plane, metres.",
)
@_common
def walls(world, wall_length, room_depth, n_features, feature_radius, roughness, **opts):
    """The paper's wall worlds; labels every feature's pixel in every image."""
    from alvimg.render import WallsSettings

    _run(
        WallsSettings(
            world=world,
            wall_length=wall_length,
            depth=room_depth,
            n_features=n_features,
            feature_radius=feature_radius,
            roughness=roughness,
            seed=opts["seed"],
        ),
        opts,
    )


@render.command("office")
@click.option(
    "--room",
    type=(float, float, float),
    default=(7.0, 6.0, 2.7),
    show_default=True,
    help="Room length (x), depth (y) and height, metres.",
)
@click.option(
    "--furniture-density",
    type=float,
    default=_default(OfficeSettings, "furniture_density"),
    show_default=True,
    help="Chance that each slot along a wall gets furniture.",
)
@click.option(
    "--furniture",
    type=click.Choice(FURNITURE),
    default=_default(OfficeSettings, "furniture"),
    show_default=True,
    help="full, or none: an empty, low-texture room (plain paint; door, windows, lamps).",
)
@click.option(
    "--rooms",
    type=int,
    default=_default(OfficeSettings, "rooms"),
    show_default=True,
    help="Rooms in a row along x (each --room), joined by doorways; the first is centred "
    "on the origin (use --layout random to spread captures over all).",
)
@_common
def office(room, furniture_density, furniture, rooms, **opts):
    """A furnished office with procedural textures."""
    _run(
        OfficeSettings(
            room_size=tuple(room),
            furniture_density=furniture_density,
            furniture=furniture,
            rooms=rooms,
            seed=opts["seed"],
        ),
        opts,
    )


@render.command("mesh")
@click.argument("mesh_path", type=click.Path(dir_okay=False))
@click.option(
    "--floor",
    type=(float, float, float, float),
    default=None,
    help="Capture area XMIN XMAX YMIN YMAX, metres (default: the mesh's bounds).",
)
@click.option(
    "--max-texture",
    type=int,
    default=1024,
    show_default=True,
    help="Downscale textures to this many pixels on a side.",
)
@_common
def mesh(mesh_path, floor, max_texture, **opts):
    """Any textured mesh that trimesh loads (glTF/GLB, OBJ+MTL)."""
    from alvimg.render import MeshSettings

    height = opts["camera_height"]
    if height is None:
        height = MeshSettings.camera_height  # the dataclass default
    _run(
        MeshSettings(
            path=mesh_path,
            max_texture_px=max_texture,
            floor_xy=tuple(floor) if floor else None,
            camera_height=height,
        ),
        opts,
    )
