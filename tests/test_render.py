"""Tests of alvimg.render against known truth: projected points, rotations, labels, textures."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from shared_data import SMALL_HOUSE

from alvimg.conventions import Projection, rotate_bearings_yaw
from alvimg.dataset import load_dataset
from alvimg.errors import AlvimgError
from alvimg.render import (
    CaptureSettings,
    MeshSettings,
    OfficeSettings,
    Raycaster,
    RenderSettings,
    SceneBuilder,
    WallsSettings,
    build_scene,
    clearance_ok,
    load_mesh_scene,
    make_test_dataset,
    render_dataset,
    render_panorama,
    walls_scene,
)
from alvimg.render.raycast import LIGHT_DIR_WORLD

PROJECTIONS = [
    Projection(),
    Projection("equirectangular", (-40.0, 50.0)),
    Projection("cylindrical", (-45.0, 45.0)),
]


def _room(builder: SceneBuilder, half=4.0, height=3.0, color=(0.1, 0.1, 0.1)) -> None:
    dark = builder.material(color=color)
    builder.box((0, 0, height / 2), (2 * half, 2 * half, height), dark)


def _facing_quad(builder, center, camera, size, material) -> None:
    """A square of side ``size`` centred on ``center``, facing ``camera`` (vertical)."""
    center, camera = np.asarray(center, float), np.asarray(camera, float)
    d = center - camera
    d[2] = 0
    d /= np.linalg.norm(d)
    right = np.array([d[1], -d[0], 0.0]) * size  # the viewer's right, looking along d
    up = np.array([0.0, 0.0, size])
    builder.quad(center - right / 2 - up / 2, right, up, material)


def _expected_pixel(point, camera, heading_rad, projection, width, height):
    b_world = (np.asarray(point) - camera) / np.linalg.norm(np.asarray(point) - camera)
    b_cam = rotate_bearings_yaw(b_world, -heading_rad)
    u, v, visible = projection.pixels_from_bearings(b_cam, width, height)
    assert visible
    return float(u), float(v)


@pytest.mark.parametrize("projection", PROJECTIONS, ids=["equirect", "partial", "cylindrical"])
@pytest.mark.parametrize("heading_deg", [0.0, 137.0])
def test_known_point_lands_on_its_pixel(projection, heading_deg):
    camera = np.array([0.4, -0.3, 1.1])
    marker = np.array([-1.2, 1.9, 1.5])  # 2.2 m away, 10 degrees up
    b = SceneBuilder()
    _room(b)
    _facing_quad(b, marker, camera, 0.06, b.material(color=(1, 1, 1), emissive=True))
    scene = b.build(floor_xy=(-4, 4, -4, 4))
    rs = RenderSettings(width=256, projection=projection, supersample=4)
    heading = np.deg2rad(heading_deg)
    pano = render_panorama(Raycaster(scene), camera, heading, rs)
    gray = pano.rgb.mean(axis=2) - 0.1 * 0.75
    weight = np.where(gray > 0.05, gray, 0.0)
    vv, uu = np.mgrid[: rs.height, : rs.width]
    u_found = (weight * uu).sum() / weight.sum()
    v_found = (weight * vv).sum() / weight.sum()
    u_exp, v_exp = _expected_pixel(marker, camera, heading, projection, rs.width, rs.height)
    assert abs(u_found - u_exp) < 0.3 and abs(v_found - v_exp) < 0.3, (
        (u_found, v_found),
        (u_exp, v_exp),
    )
    # The depth map holds the distance along the ray.
    d = pano.depth[int(round(v_exp)), int(round(u_exp))]
    assert d == pytest.approx(np.linalg.norm(marker - camera), abs=0.01)


def test_heading_quarter_turn_shifts_a_quarter_width():
    scene = build_scene(OfficeSettings(seed=1))
    caster = Raycaster(scene)
    rs = RenderSettings(width=256, supersample=1)
    pos = np.array([0.2, 0.1, 1.2])
    a = render_panorama(caster, pos, np.deg2rad(30.0), rs).rgb
    b = render_panorama(caster, pos, np.deg2rad(120.0), rs).rgb
    # Turning right by 90 degrees moves the world a quarter width to the left in the image.
    shifted = np.roll(a, -rs.width // 4, axis=1)
    close = np.abs(shifted - b).max(axis=2) < 2 / 255
    assert close.mean() > 0.995
    assert np.abs(a - b).max(axis=2).mean() > 0.05  # and the unshifted images do differ


def test_faces_of_different_orientation_differ_in_brightness():
    b = SceneBuilder()
    _room(b, color=(0.8, 0.8, 0.8))
    caster = Raycaster(b.build(floor_xy=(-4, 4, -4, 4)))
    dirs = np.array([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
    hits = caster.cast(np.array([[0.0, 0.0, 1.5]]), dirs)
    rgb = caster.shade(hits, dirs.astype(np.float32), shading=0.25)
    levels = rgb[:, 0]
    assert len(np.unique(np.round(levels, 4))) == 6
    # Brightest is the face whose normal (towards the viewer) is closest to the light.
    assert np.argmax(levels) == np.argmax(-dirs @ LIGHT_DIR_WORLD)


def _quadrant_texture(n=64) -> np.ndarray:
    tex = np.zeros((n, n, 3), np.uint8)
    h = n // 2
    tex[:h, :h] = (255, 0, 0)  # top-left red
    tex[:h, h:] = (0, 255, 0)  # top-right green
    tex[h:, :h] = (0, 0, 255)  # bottom-left blue
    tex[h:, h:] = (255, 255, 255)  # bottom-right white
    return tex


def _quad_glb(path: Path, center, camera, size) -> None:
    import trimesh
    from PIL import Image

    center, camera = np.asarray(center, float), np.asarray(camera, float)
    d = center - camera
    d[2] = 0
    d /= np.linalg.norm(d)
    right = np.array([d[1], -d[0], 0.0]) * size
    up = np.array([0.0, 0.0, size])
    o = center - right / 2 - up / 2
    verts = np.array([o, o + right, o + right + up, o + up])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    material = trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.fromarray(_quadrant_texture()), baseColorFactor=[255] * 4
    )
    mesh = trimesh.Trimesh(
        verts,
        [[0, 1, 2], [0, 2, 3]],
        process=False,
        visual=trimesh.visual.TextureVisuals(uv=uv, material=material),
    )
    mesh.export(path)


@pytest.mark.parametrize("source", ["builder", "glb"])
def test_textured_quad_renders_its_texture_upright(tmp_path, source):
    camera = np.array([0.0, 0.0, 1.0])
    center = np.array([1.2, 1.6, 1.0])  # 2 m away, at eye height
    size = 0.8
    if source == "builder":
        b = SceneBuilder()
        _facing_quad(b, center, camera, size, b.material(texture=_quadrant_texture()))
        scene = b.build(floor_xy=(-1, 1, -1, 1))
    else:
        path = tmp_path / "quad.glb"
        _quad_glb(path, center, camera, size)
        scene = load_mesh_scene(path)
    rs = RenderSettings(width=720, supersample=2, shading=0.0)
    pano = render_panorama(Raycaster(scene), camera, 0.3, rs).rgb
    d = center - camera
    right = np.array([d[1], -d[0], 0.0]) / np.hypot(d[0], d[1])
    expect = {(-1, 1): (1, 0, 0), (1, 1): (0, 1, 0), (-1, -1): (0, 0, 1), (1, -1): (1, 1, 1)}
    for (sx, sz), rgb in expect.items():
        p = center + right * sx * size / 4 + np.array([0, 0, sz * size / 4])
        u, v = _expected_pixel(p, camera, 0.3, rs.projection, rs.width, rs.height)
        got = pano[int(round(v)), int(round(u))]
        np.testing.assert_allclose(got, rgb, atol=0.02, err_msg=f"quadrant {(sx, sz)}")
    # Rays that miss everything see the background.
    np.testing.assert_allclose(pano[0, 0], scene.background, atol=1e-6)


def test_wall_features_found_by_sift_near_their_labels(tmp_path):
    ws = WallsSettings(world=1, n_features=160, feature_radius=0.05, seed=4)
    cs = CaptureSettings(
        layout="csv",
        positions_csv=str(_csv(tmp_path, "x,y\n0.3,-0.4\n")),
        headings="fixed",
        heading_deg=30.0,
        image_format="png",
        seed=1,
    )
    root = render_dataset(tmp_path / "walls", ws, cs, RenderSettings(width=1024), workers=1)
    ds = load_dataset(root)
    import csv

    with (root / "labels" / f"{ds.ids[0]}.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 160
    uv = np.array([[float(r["u"]), float(r["v"])] for r in rows])
    visible = np.array([r["visible"] == "1" for r in rows])
    dist = np.array([float(r["distance_m"]) for r in rows])
    assert visible.all()  # world 1 is a closed convex room: every feature is in view
    img = cv2.imread(str(ds.image_path(0)), cv2.IMREAD_GRAYSCALE)
    kps = cv2.SIFT_create().detect(img, None)
    # OpenCV's pixel (i, j) centre is our index (u, v), but its SIFT detects on an image
    # upsampled x2 and halves the coordinates, which puts keypoints 0.25 px down and right.
    pts = np.array([k.pt for k in kps]) - 0.25
    # Features not too far (blob >= ~3 px wide) and not squashed near the poles.
    target = visible & (dist < 4.0) & (np.abs(uv[:, 1] - img.shape[0] / 2) < img.shape[0] / 4)
    nearest = np.min(np.linalg.norm(uv[target, None, :] - pts[None, :, :], axis=2), axis=1)
    # Most blobs are found (some merge with a neighbour or sit on the wall's edge), and where
    # found, within a fraction of a pixel of the label.
    assert np.mean(nearest < 1.5) > 0.75, np.percentile(nearest, [50, 90])
    assert np.median(nearest) < 0.3


def _csv(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "positions.csv"
    path.write_text(text)
    return path


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    a = make_test_dataset(tmp_path / "a", nx=2, ny=2, width=128, seed=5)
    b = make_test_dataset(tmp_path / "b", nx=2, ny=2, width=128, seed=5)
    c = make_test_dataset(tmp_path / "c", nx=2, ny=2, width=128, seed=6)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for rel in files:
        if rel.name == "dataset.json":
            continue  # names its own folder
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / "images/x00_y00.jpg").read_bytes() != (c / "images/x00_y00.jpg").read_bytes()


def test_make_test_dataset_follows_the_conventions(tmp_path):
    proj = Projection("cylindrical", (-40.0, 40.0))
    root = make_test_dataset(
        tmp_path / "w",
        scene="walls",
        nx=3,
        ny=2,
        spacing=0.4,
        width=200,
        projection=proj,
        compass_noise_deg=0.0,
        seed=2,
    )
    ds = load_dataset(root)
    assert len(ds) == 6 and ds.projection == proj
    h = proj.height_for_width(200)
    assert cv2.imread(str(ds.image_path(0))).shape == (h, 200, 3)
    np.testing.assert_allclose(sorted(set(np.round(ds.x, 6))), [-0.4, 0.0, 0.4])
    np.testing.assert_allclose(sorted(set(np.round(ds.y, 6))), [-0.2, 0.2])
    # No compass noise: the compass equals the truth.
    np.testing.assert_allclose(ds.heading_deg, np.array(ds.extra["heading_true"], float), atol=1e-6)
    assert ds.meta.home in ds.ids and (root / "labels" / "features.csv").exists()


def test_compass_noise_has_the_requested_spread(tmp_path):
    scene = walls_scene(WallsSettings(n_features=10))
    from alvimg.render.capture import plan_captures

    cs = CaptureSettings(nx=15, ny=15, spacing=0.2, compass_noise_deg=2.0, seed=3)
    caps = plan_captures(cs, Raycaster(scene))
    err = np.rad2deg(
        np.angle(np.exp(1j * np.array([c.heading_compass_rad - c.heading_true_rad for c in caps])))
    )
    assert 1.7 < err.std() < 2.3 and abs(err.mean()) < 0.4


def test_captures_keep_clear_of_furniture(tmp_path):
    b = SceneBuilder()
    _room(b)
    wood = b.material(color=(0.6, 0.4, 0.2))
    b.box((1.0, 1.0, 0.5), (0.6, 0.6, 1.0), wood)  # a cabinet
    b.box((-1.5, 0.0, 0.72), (1.2, 0.7, 0.04), wood)  # a floating table top
    caster = Raycaster(b.build(floor_xy=(-4, 4, -4, 4)))
    xy = np.array(
        [
            [1.0, 1.0],  # inside the cabinet
            [1.0, 1.5],  # 0.2 m from its side
            [-1.5, 0.0],  # under the table top (its edge is 0.35 m away horizontally)
            [0.0, -1.0],  # free
            [3.8, 0.0],  # 0.2 m from the wall
            [4.5, 0.0],  # outside the room
        ]
    )
    np.testing.assert_array_equal(
        clearance_ok(caster, xy, 1.2, 0.3), [False, False, False, True, False, False]
    )
    caster = Raycaster(build_scene(OfficeSettings(seed=0)))
    with pytest.raises(AlvimgError, match="clearance"):
        render_dataset(
            tmp_path / "bad",
            OfficeSettings(seed=0),
            CaptureSettings(nx=2, ny=1, spacing=5.0),
            RenderSettings(width=64),
            workers=1,
        )
    from alvimg.render.capture import plan_captures

    caps = plan_captures(
        CaptureSettings(layout="random", n_random=12, min_separation=0.3, clearance=0.4), caster
    )
    xy = np.array([[c.x, c.y] for c in caps])
    assert clearance_ok(caster, xy, 1.2, 0.4).all()
    gaps = np.linalg.norm(xy[:, None] - xy[None], axis=2) + np.eye(len(xy)) * 9
    assert gaps.min() >= 0.3


def test_csv_layout_with_given_headings_and_errors(tmp_path):
    path = _csv(tmp_path, "id,x,y,heading\nhome,0,0,10\nfar,1.0,0.5,250\n")
    cs = CaptureSettings(
        layout="csv",
        positions_csv=str(path),
        headings="given",
        compass_noise_deg=0.0,
        image_format="png",
    )
    root = render_dataset(
        tmp_path / "csv",
        WallsSettings(n_features=50),
        cs,
        RenderSettings(width=64, supersample=1),
        workers=1,
    )
    ds = load_dataset(root)
    assert ds.ids == ["home", "far"]
    np.testing.assert_allclose(np.array(ds.extra["heading_true"], float), [10.0, 250.0])
    bad = _csv(tmp_path, "x,y\n0,zero\n")
    with pytest.raises(AlvimgError, match="positions.csv: line 2"):
        render_dataset(
            tmp_path / "bad",
            WallsSettings(n_features=5),
            CaptureSettings(layout="csv", positions_csv=str(bad)),
            workers=1,
        )
    twice = _csv(tmp_path, "id,x,y\na,0,0\nb,0.5,0\na,0,0.5\n")
    with pytest.raises(AlvimgError, match="positions.csv: ids are not unique: a$"):
        render_dataset(
            tmp_path / "twice",
            WallsSettings(n_features=5),
            CaptureSettings(layout="csv", positions_csv=str(twice)),
            workers=1,
        )


def test_resume_skips_finished_images(tmp_path):
    root = make_test_dataset(tmp_path / "r", nx=2, ny=1, width=64)
    img = root / "images" / "x00_y00.jpg"
    img.write_bytes(b"sentinel")  # a finished image is not rendered again
    make_test_dataset(tmp_path / "r", nx=2, ny=1, width=64)
    assert img.read_bytes() == b"sentinel"
    with pytest.raises(AlvimgError, match="other settings"):  # new settings: ask first
        make_test_dataset(tmp_path / "r", nx=2, ny=1, width=80)
    make_test_dataset(tmp_path / "r", nx=2, ny=1, width=80, overwrite=True)
    assert img.read_bytes() != b"sentinel"


@pytest.mark.skipif(not SMALL_HOUSE.exists(), reason="shared/scenes/small_house.glb not present")
def test_small_house_renders_with_textures():
    settings = MeshSettings(str(SMALL_HOUSE), max_texture_px=256, floor_xy=(1, 5, -3, 2))
    scene = build_scene(settings)
    caster = Raycaster(scene)
    assert clearance_ok(caster, np.array([[3.0, -0.5]]), 1.2, 0.3)[0]
    pano = render_panorama(
        caster, np.array([3.0, -0.5, 1.2]), 0.0, RenderSettings(width=256, supersample=1)
    )
    hit = np.isfinite(pano.depth)
    assert hit.mean() > 0.99  # indoors: every ray hits a wall, floor or ceiling
    assert np.nanmax(pano.depth[hit]) < 25
    # Textured, not flat: many distinct colours and local contrast.
    img = np.rint(pano.rgb * 255).astype(np.uint8)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 2000
    assert cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.CV_64F).std() > 5


def test_cli_render_walls_end_to_end_and_bad_input(tmp_path):
    from click.testing import CliRunner

    from alvimg.cli import cli

    runner = CliRunner()
    out = tmp_path / "walls"
    res = runner.invoke(
        cli,
        [
            "-q",
            "render",
            "walls",
            "-o",
            str(out),
            "--world",
            "2",
            "--nx",
            "2",
            "--ny",
            "2",
            "--width",
            "128",
            "--n-features",
            "100",
            "--projection",
            "cylindrical",
            "--vertical-fov",
            "-30",
            "30",
            "--depth",
            "--format",
            "png",
            "--workers",
            "1",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "wrote 4 captures" in res.output
    ds = load_dataset(out)
    assert ds.projection == Projection("cylindrical", (-30.0, 30.0))
    assert set(ds.meta.labels) >= {"features", "per_capture", "depth"}
    depth = np.load(out / "depth" / f"{ds.ids[0]}.npy")
    assert depth.shape == (ds.projection.height_for_width(128), 128)
    res = runner.invoke(cli, ["render", "mesh", str(tmp_path / "missing.glb"), "-o", str(out)])
    assert res.exit_code == 2 and "missing.glb: mesh file not found" in res.output
    assert "Traceback" not in res.output


def test_camera_effects_blur_wraps_at_the_seam_and_noise_is_seeded():
    from alvimg.render.raycast import camera_effects

    rgb = np.zeros((32, 64, 3), np.float32)
    rgb[:, 0] = 1.0  # a bright column on the left edge
    blurred = camera_effects(rgb, RenderSettings(width=64, blur_sigma_px=1.5), None)
    assert blurred[:, -1].mean() > 40 and blurred[:, -1].mean() == pytest.approx(
        blurred[:, 1].mean(), abs=1
    )  # the blur crosses the 360-degree seam symmetrically
    assert blurred.astype(float).sum() == pytest.approx(255 * 32 * 3, rel=0.02)  # energy kept
    noisy = RenderSettings(width=64, noise_sd=4.0)
    a = camera_effects(rgb + 0.5, noisy, np.random.default_rng(1)).astype(float)
    b = camera_effects(rgb + 0.5, noisy, np.random.default_rng(1)).astype(float)
    assert np.array_equal(a, b) and 3.5 < np.std(a[:, 5:-5] - 128) < 4.5


def test_jpeg_quality_trades_size(tmp_path):
    from alvimg.render.capture import encode_image

    img = np.random.default_rng(0).integers(0, 255, (64, 128, 3), dtype=np.uint8)
    sizes = [len(encode_image(img, "jpg", q)) for q in (30, 95)]
    assert sizes[0] < sizes[1]
    png = cv2.imdecode(np.frombuffer(encode_image(img, "png", 0), np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(png[..., ::-1], img)  # lossless, RGB order preserved


def test_feature_labels_visibility_and_field_of_view():
    from alvimg.render.capture import Capture, feature_labels

    b = SceneBuilder()
    _room(b)
    b.box((0.0, 2.0, 1.0), (0.4, 0.4, 0.4), b.material())  # hides the feature behind it
    caster = Raycaster(b.build(floor_xy=(-4, 4, -4, 4)))
    features = np.array(
        [
            [2.0, 4.0, 1.0],  # on the north wall, in the open
            [0.0, 4.0, 1.0],  # on the north wall, behind the box
            [-1.0, 4.0, 2.9],  # high on the wall (25 degrees up): outside a +-20 degree strip
        ]
    )
    cap = Capture("c", 0.0, 0.0, 1.0, np.deg2rad(20.0), np.deg2rad(21.0))
    proj = Projection("cylindrical", (-20.0, 20.0))
    lab = feature_labels(caster, features, cap, proj, 400, proj.height_for_width(400))
    np.testing.assert_array_equal(lab["in_fov"], [True, True, False])
    np.testing.assert_array_equal(lab["visible"], [True, False, False])
    np.testing.assert_allclose(lab["distance_m"][:2], [np.hypot(2, 4), 4.0])
    np.testing.assert_allclose(
        lab["bearing_deg"][:2], [np.rad2deg(np.arctan2(2, 4)), 0.0], atol=1e-9
    )
    # Longitude is measured from the camera's forward direction (heading_true = 20 deg).
    np.testing.assert_allclose(lab["lon_deg"][1], -20.0, atol=1e-9)
    assert lab["u"][1] == pytest.approx(((-20.0 + 180) / 360) * 400 - 0.5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_default_office_fits_a_7x5_grid_at_half_a_metre(seed):
    from alvimg.render.capture import plan_captures

    caster = Raycaster(build_scene(OfficeSettings(seed=seed)))
    caps = plan_captures(CaptureSettings(nx=7, ny=5, spacing=0.5, clearance=0.35), caster)
    assert len(caps) == 35


def test_textures_are_seeded_and_never_repeat():
    from alvimg.render import textures as tx

    for fn in (tx.wallpaper, tx.wood, tx.carpet, tx.book_spines, tx.poster, tx.picture):
        a = fn(np.random.default_rng(7), 96, 160)
        assert a.shape == (96, 160, 3) and a.dtype == np.uint8
        np.testing.assert_array_equal(a, fn(np.random.default_rng(7), 96, 160))
        b = fn(np.random.default_rng(8), 96, 160)
        assert np.abs(a.astype(int) - b).mean() > 5, fn.__name__  # another seed, another image
        # No tiling inside one texture either: the left and right halves differ.
        assert np.abs(a[:, :80].astype(int) - a[:, 80:]).mean() > 5, fn.__name__
        assert a.std() > 8, fn.__name__  # texture, not a flat colour
