"""Tests of alvimg.render.conditions against known truth: lens centres, lamp light and shadows,
camera response, moved objects, passers-by, layouts, and the CLI's options and errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.cli import cli
from alvimg.conventions import rotate_bearings_yaw
from alvimg.dataset import load_dataset
from alvimg.errors import AlvimgError
from alvimg.render import (
    CaptureSettings,
    ConditionSettings,
    OfficeSettings,
    Raycaster,
    RenderSettings,
    SceneBuilder,
    render_dataset,
)
from alvimg.render.capture import _cached, plan_captures
from alvimg.render.conditions import (
    AMBIENT,
    LAMP_POWER,
    NIGHT_WINDOW,
    PASSER_MIN_DISTANCE_M,
    PASSER_RADIUS_M,
    CaptureConditions,
    camera_pipeline,
    plan_conditions,
    render_capture,
    scene_for_capture,
)
from alvimg.render.folder import _settings_json
from alvimg.render.raycast import flat_light
from alvimg.utils import settings_hash

ROOT = Path(__file__).resolve().parents[1]
SMALL = RenderSettings(width=256, supersample=1)


def _office(seed=1, furniture="full"):
    return _cached(OfficeSettings(seed=seed, furniture=furniture), "embree")


def _marker_scene(markers, size=0.05):
    """A dark room with small bright squares at ``markers``, each facing the origin."""
    b = SceneBuilder()
    b.box((0, 0, 1.5), (8, 8, 3), b.material(color=(0.05, 0.05, 0.05)))
    white = b.material(color=(1, 1, 1), emissive=True)
    for m in markers:
        m = np.asarray(m, float)
        d = m.copy()
        d[2] = 0
        d /= np.linalg.norm(d)
        right = np.array([d[1], -d[0], 0.0]) * size
        up = np.array([0, 0, size])
        b.quad(m - right / 2 - up / 2, right, up, white)
    return b.build(floor_xy=(-4, 4, -4, 4))


def _centroid(rgb):
    gray = rgb.mean(axis=2)
    w = np.where(gray > 0.5, gray, 0)
    vv, uu = np.mgrid[: rgb.shape[0], : rgb.shape[1]]
    return (w * uu).sum() / w.sum(), (w * vv).sum() / w.sum()


@pytest.mark.parametrize("lon_deg", [60.0, 150.0])
def test_two_lens_camera_sees_from_each_lens_centre(lon_deg):
    centre, heading, baseline = np.array([0.0, 0.0, 1.2]), np.deg2rad(20.0), 0.3
    bearing = np.deg2rad(20.0 + lon_deg)
    marker = centre + 0.9 * np.array([np.sin(bearing), np.cos(bearing), 0.0])
    caster = Raycaster(_marker_scene([marker]))
    rs = RenderSettings(width=512, supersample=2)
    cond = ConditionSettings(camera="two-lens", lens_baseline_m=baseline)
    pano = render_capture(caster, centre, heading, rs, cond)
    u, v = _centroid(pano.rgb)
    front = abs(lon_deg) < 90
    forward = np.array([np.sin(heading), np.cos(heading), 0.0])
    lens = centre + (0.5 if front else -0.5) * baseline * forward
    d = rotate_bearings_yaw((marker - lens) / np.linalg.norm(marker - lens), -heading)
    u_exp, v_exp, _ = rs.projection.pixels_from_bearings(d, rs.width, rs.height)
    assert abs(u - u_exp) < 0.3 and abs(v - v_exp) < 0.3
    # ... and not from the rig centre: the lens offset moves the marker by whole pixels.
    d0 = rotate_bearings_yaw((marker - centre) / np.linalg.norm(marker - centre), -heading)
    u0, _, _ = rs.projection.pixels_from_bearings(d0, rs.width, rs.height)
    assert abs(u - u0) > 5
    # The depth map is measured from the lens that saw it.
    assert pano.depth[int(v_exp), int(u_exp)] == pytest.approx(np.linalg.norm(marker - lens), 0.02)


def test_single_camera_conditions_path_matches_the_plain_render():
    scene, caster = _office()
    pos = np.array([0.2, 0.1, 1.2])
    from alvimg.render import render_panorama

    plain = render_panorama(caster, pos, 0.7, SMALL).rgb
    same = render_capture(caster, pos, 0.7, SMALL, ConditionSettings(exposure_jitter_ev=0.1)).rgb
    np.testing.assert_array_equal(plain, same)


def test_lamp_light_falls_off_with_distance_and_angle():
    rs = RenderSettings(width=256, supersample=1)
    cond = ConditionSettings(light="lamps", condition="night")
    b = SceneBuilder()
    b.quad((-3, -3, 0), (6, 0, 0), (0, 6, 0), b.material(color=(0.5, 0.5, 0.5)))
    lamp = np.array([1.0, 0.0, 2.5])
    scene = b.build(floor_xy=(-3, 3, -3, 3), lamps_world=(lamp + (0, 0, 0.02))[None])
    camera = np.array([0.0, 0.0, 1.2])
    pano = render_capture(Raycaster(scene), camera, 0.0, rs, cond)
    bearings = rs.projection.pixel_grid_bearings(rs.width, rs.height)
    p = camera + bearings * pano.depth[..., None]
    floor = np.flatnonzero(
        (np.abs(p[..., 2]) < 1e-3).ravel() & (np.abs(p[..., :2]) < 2.9).all(-1).ravel()
    )
    assert len(floor) > 1000
    p = p.reshape(-1, 3)[floor]
    vec = lamp - p
    d2 = (vec**2).sum(1)
    # A floor facing up, a lamp facing down: both cosines are the height over the distance.
    direct = LAMP_POWER * vec[:, 2] ** 2 / d2**2
    ambient = AMBIENT["night"] * flat_light(np.array([[0, 0, 1.0]]), np.zeros(1, bool), 0.25)[0]
    got = pano.rgb.reshape(-1, 3)[floor, 0]
    np.testing.assert_allclose(got, 0.5 * (ambient + direct), rtol=1e-3)
    assert direct.max() / direct.min() > 10  # a real falloff over the floor


def test_shadow_of_an_occluder_is_ambient_only():
    rs = RenderSettings(width=256, supersample=1)
    cond = ConditionSettings(light="lamps", condition="night")
    b = SceneBuilder()
    grey = b.material(color=(0.5, 0.5, 0.5))
    b.quad((-3, -3, 0), (6, 0, 0), (0, 6, 0), grey)
    b.box((0.0, 1.0, 1.5), (0.6, 0.6, 0.02), grey)  # a plate right under the lamp
    scene = b.build(floor_xy=(-3, 3, -3, 3), lamps_world=np.array([[0.0, 1.0, 2.52]]))
    camera = np.array([0.0, -0.5, 1.2])
    pano = render_capture(Raycaster(scene), camera, 0.0, rs, cond)
    bearings = rs.projection.pixel_grid_bearings(rs.width, rs.height)
    p = camera + bearings * pano.depth[..., None]
    on_floor = np.abs(p[..., 2]) < 1e-3
    # The square plate's shadow is a square reaching 0.3 m * 2.5 / 1.0 = 0.75 m from the
    # lamp's foot along x and y.
    r = np.maximum(np.abs(p[..., 0]), np.abs(p[..., 1] - 1.0))
    under = on_floor & (r < 0.7)
    beside = on_floor & (r > 0.8) & (r < 1.3)
    assert under.sum() > 5 and beside.sum() > 50
    ambient = AMBIENT["night"] * flat_light(np.array([[0, 0, 1.0]]), np.zeros(1, bool), 0.25)[0]
    np.testing.assert_allclose(pano.rgb[under][:, 0], 0.5 * ambient, rtol=1e-4)
    assert (pano.rgb[beside][:, 0] > 0.5 * ambient + 0.05).all()


def test_night_darkens_the_windows_and_day_lights_the_room():
    scene, _ = _office(seed=3)
    rs = RenderSettings(width=256, supersample=1)
    pos = np.array([0.0, 0.0, 1.2])
    out = {}
    for name in ("day", "night"):
        cond = ConditionSettings(light="lamps", condition=name)
        caster = Raycaster(scene_for_capture(scene, cond, CaptureConditions()))
        out[name] = render_capture(caster, pos, 0.0, rs, cond)
    # Which pixels see a window: hit the window material in the base scene.
    bearings = rs.projection.pixel_grid_bearings(rs.width, rs.height).reshape(-1, 3)
    hits = Raycaster(scene).cast(pos[None, :], bearings.astype(np.float32))
    names = np.array([m.name for m in scene.materials])
    window = (hits.face >= 0) & (names[scene.face_material[np.maximum(hits.face, 0)]] == "window")
    assert window.sum() > 50
    day, night = (out[k].rgb.reshape(-1, 3) for k in ("day", "night"))
    np.testing.assert_allclose(night[window], day[window] * NIGHT_WINDOW, rtol=1e-4, atol=1e-6)
    walls = ~window & (hits.face >= 0)
    assert day[walls].mean() > night[walls].mean()


def test_camera_pipeline_exposure_white_balance_vignetting_mask_and_blur():
    rs = RenderSettings(width=64)
    h = rs.height
    rgb = np.full((h, 64, 3), 0.25, np.float32)
    rng = np.random.default_rng(0)
    one_stop = CaptureConditions(exposure_ev=1.0)
    out = camera_pipeline(rgb, rs, ConditionSettings(exposure_ev=1.0), one_stop, rng)
    assert (out == 128).all()  # 0.25 * 2 * 255 = 127.5 -> 128
    wb = CaptureConditions(white_balance=(1.2, 1.0, 0.8))
    out = camera_pipeline(rgb, rs, ConditionSettings(white_balance_jitter=0.1), wb, rng)
    assert tuple(out[0, 0]) == (76, 64, 51)
    out = camera_pipeline(rgb, rs, ConditionSettings(vignetting=0.4), CaptureConditions(), rng)
    row = out[h // 2, :, 0].astype(float)
    lon = (np.arange(64) + 0.5) / 64 * 360 - 180
    off_axis = np.minimum(np.abs(lon), 180 - np.abs(lon)) / 90  # from the nearest lens axis
    np.testing.assert_allclose(row, 64 * (1 - 0.4 * off_axis**2), atol=0.51)
    out = camera_pipeline(rgb, rs, ConditionSettings(mask_deg=30.0), CaptureConditions(), rng)
    lat = 90 - (np.arange(h) + 0.5) / h * 180
    assert (out[lat < -60] == 0).all() and (out[lat > -60] == 64).all()
    spike = np.zeros((h, 64, 3), np.float32)
    spike[:, 0] = 1.0  # a bright column at the seam spreads to both sides, wrapping
    out = camera_pipeline(spike, rs, ConditionSettings(motion_blur_px=3), CaptureConditions(), rng)
    lit = np.flatnonzero(out[h // 2, :, 0] > 0)
    assert sorted(lit) == [0, 1, 63]
    gamma = CaptureConditions(gamma=2.0)
    out = camera_pipeline(rgb, rs, ConditionSettings(gamma_jitter=0.1), gamma, rng)
    assert (out == 128).all()  # 0.25 ** (1 / 2) = 0.5


def test_jitter_is_seeded_per_capture_and_recorded():
    scene, caster = _office()
    cond = ConditionSettings(exposure_jitter_ev=0.5, gamma_jitter=0.1, white_balance_jitter=0.1)
    xyz = np.array([[0.0, 0.0, 1.2], [0.5, 0.0, 1.2], [0.0, 0.5, 1.2]] * 20)
    a = plan_conditions(cond, caster, xyz, 0.35)
    assert plan_conditions(cond, caster, xyz, 0.35) == a
    ev = np.array([c.exposure_ev for c in a])
    assert 0.35 < ev.std() < 0.65
    wb = np.array([c.white_balance for c in a])
    np.testing.assert_allclose(np.exp(np.log(wb).mean(axis=1)), 1.0)
    assert a[0].csv_columns(cond).keys() == {"exposure_ev", "gamma", "wb_r", "wb_g", "wb_b"}


def test_moved_chairs_keep_clear_and_passers_by_stand_apart():
    scene, caster = _office(seed=3)
    cs = CaptureSettings(nx=3, ny=3, spacing=0.5, seed=3)
    xyz = np.array([[c.x, c.y, c.z] for c in plan_captures(cs, caster)])
    cond = ConditionSettings(move_objects_m=0.5, passers_by=2, moves="per-capture")
    drawn = plan_conditions(cond, caster, xyz, cs.clearance)
    chairs = [g for g in scene.groups if g.startswith("chair")]
    assert chairs and drawn[0].moves.keys() == set(chairs)
    assert drawn[0].moves != drawn[1].moves  # per capture
    assert 30 <= drawn[0].door_deg <= 100
    spots = set()
    for k, cc in enumerate(drawn):
        moved = Raycaster(scene_for_capture(scene, cond, cc))
        from alvimg.render import clearance_ok

        assert clearance_ok(moved, xyz[k : k + 1, :2], 1.2, 0.3).all()
        assert len(cc.passers_by) == 2
        for x, y, _, _ in cc.passers_by:
            dist = np.hypot(x - xyz[k, 0], y - xyz[k, 1])
            assert dist >= PASSER_MIN_DISTANCE_M
            spots.add((x, y))
            # The passer-by is where the truth says: a horizontal ray meets its body.
            d = np.array([[x - xyz[k, 0], y - xyz[k, 1], 0.0]]) / dist
            hit = moved.cast(xyz[k][None, :], d.astype(np.float32))
            assert hit.distance[0] == pytest.approx(dist - PASSER_RADIUS_M, abs=0.02)
    assert len(spots) == 2 * len(drawn)  # other spots in every capture
    once = plan_conditions(ConditionSettings(move_objects_m=0.5), caster, xyz, cs.clearance)
    assert all(c.moves == once[0].moves for c in once)


def test_unfurnished_office_has_little_texture():
    full, _ = _office(seed=3)
    bare, bare_caster = _office(seed=3, furniture="none")
    assert len(bare.faces) < len(full.faces) / 5 and not any(
        g.startswith("chair") for g in bare.groups
    )
    from alvimg.render import render_panorama

    pos = np.array([0.0, 0.0, 1.2])
    imgs = [
        render_panorama(c, pos, 0.0, RenderSettings(width=512)).rgb
        for c in (_office(seed=3)[1], bare_caster)
    ]
    sift = cv2.SIFT_create()
    counts = [len(sift.detect(np.clip(im * 255, 0, 255).astype(np.uint8), None)) for im in imgs]
    assert counts[1] < counts[0] / 3, counts


def test_random_layout_at_room_scale(tmp_path):
    _, caster = _office(seed=3)
    cs = CaptureSettings(
        layout="random", n_random=8, min_separation=0.6, max_separation=3.0, seed=2
    )
    caps = plan_captures(cs, caster)
    xy = np.array([[c.x, c.y] for c in caps])
    d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    assert d.min() >= 0.6 and d.min(axis=1).max() <= 3.0
    assert d[np.isfinite(d)].max() > 3.0  # a chain: pairs may lie further apart
    with pytest.raises(AlvimgError, match="max_separation"):
        CaptureSettings(layout="random", min_separation=1.0, max_separation=0.5)
    # A cluster: every pair 0.6-3 m apart.
    cluster = plan_captures(
        CaptureSettings(
            layout="random", n_random=12, min_separation=0.6, max_pair_distance=3.0, seed=2
        ),
        caster,
    )
    xy = np.array([[c.x, c.y] for c in cluster])
    d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
    off = ~np.eye(len(xy), dtype=bool)
    assert len(xy) == 12 and d[off].min() >= 0.6 and d[off].max() <= 3.0
    with pytest.raises(AlvimgError, match="max_pair_distance=0.5"):
        CaptureSettings(layout="random", min_separation=1.0, max_pair_distance=0.5)


def test_rooms_joined_by_doorways():
    from alvimg.render.office import DOORWAY_M, WALL_THICKNESS_M

    scene, caster = _cached(OfficeSettings(seed=2, rooms=2), "embree")
    lx = 7.0
    assert scene.floor_xy[1] == pytest.approx(lx + WALL_THICKNESS_M + lx / 2)
    # Exactly one horizontal line along x at doorway height crosses from room 0 into room 1
    # through a gap DOORWAY_M[0] wide: find it by casting east from a column of points.
    ys = np.linspace(-2.9, 2.9, 300)
    start = np.column_stack([np.full_like(ys, lx / 2 - 0.4), ys, np.full_like(ys, 1.0)])
    hits = caster.cast(start, np.tile([1.0, 0.0, 0.0], (len(ys), 1)))
    through = hits.distance > 0.4 + WALL_THICKNESS_M + 0.01
    gap = ys[through]
    assert gap.max() - gap.min() == pytest.approx(DOORWAY_M[0], abs=0.03)
    cs = CaptureSettings(layout="random", n_random=10, min_separation=0.6, seed=1)
    xs = np.array([c.x for c in plan_captures(cs, caster)])
    assert (xs < lx / 2).any() and (xs > lx / 2 + WALL_THICKNESS_M).any()  # both rooms
    assert len(scene.lamps_world) == 18 and scene.door is not None


def test_exported_mesh_renders_like_the_scene(tmp_path):
    from alvimg.render import MeshSettings, build_scene, render_panorama
    from alvimg.render.scene import export_glb

    scene = _marker_scene([(1.0, 1.0, 1.2), (-1.5, 0.3, 1.0)], size=0.3)
    path = export_glb(scene, tmp_path / "m.glb")
    loaded = build_scene(MeshSettings(str(path)))
    assert len(loaded.faces) == len(scene.faces)
    np.testing.assert_allclose(np.sort(loaded.vertices, 0), np.sort(scene.vertices, 0), atol=1e-6)
    rs = RenderSettings(width=128, supersample=1, shading=0.0)
    pos = np.array([0.0, 0.0, 1.2])
    a = render_panorama(Raycaster(scene), pos, 0.0, rs).rgb
    b = render_panorama(Raycaster(loaded), pos, 0.0, rs).rgb
    assert np.abs(a - b).max() < 2 / 255


def test_conditions_render_byte_identical_for_the_same_seed(tmp_path):
    cond = ConditionSettings(
        camera="two-lens",
        exposure_jitter_ev=0.4,
        gamma_jitter=0.1,
        white_balance_jitter=0.05,
        vignetting=0.2,
        motion_blur_px=2,
        mask_deg=15,
        light="lamps",
        move_objects_m=0.4,
        passers_by=1,
        seed=4,
    )
    cs = CaptureSettings(nx=2, ny=1, seed=1)
    outs = []
    for name, c in (
        ("a", cond),
        ("b", cond),
        ("c", ConditionSettings(**{**cond.__dict__, "seed": 5})),
    ):
        outs.append(
            render_dataset(
                tmp_path / name, OfficeSettings(seed=1), cs, SMALL, workers=1, conditions=c
            )
        )
    a, b, c = outs
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    for rel in files:
        if rel.name != "dataset.json":
            assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / "images/x00_y00.jpg").read_bytes() != (c / "images/x00_y00.jpg").read_bytes()
    ds = load_dataset(a)
    assert ds.meta.provenance["conditions"]["camera"] == "two-lens"
    truth = json.loads((a / ds.meta.labels["conditions"]).read_text())
    assert set(truth["captures"]) == set(ds.ids)
    assert {"exposure_ev", "passers_by", "door_deg"} <= set(ds.extra)


def test_plain_settings_keep_their_hash_so_office_grid_stays_valid():
    sys.path.insert(0, str(ROOT / "tools"))
    from make_office_grid import CAPTURE, RENDER, SCENE

    state = {
        "scene": _settings_json(SCENE),
        "render": _settings_json(RENDER),
        "capture": _settings_json(CAPTURE),
    }
    recorded = json.loads((ROOT / "datasets/office_grid/render.json").read_text())["hash"]
    assert settings_hash(state) == recorded


def test_rendering_into_a_foreign_or_other_settings_folder_needs_overwrite(tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    cs = CaptureSettings(nx=2, ny=1)
    scene = OfficeSettings(seed=1)
    with pytest.raises(AlvimgError, match="--overwrite"):
        render_dataset(out, scene, cs, SMALL, workers=1)
    render_dataset(out, scene, cs, SMALL, workers=1, overwrite=True)
    assert (out / "notes.txt").read_text() == "mine"  # not ours: left alone
    render_dataset(out, scene, cs, SMALL, workers=1)  # same settings: a resume, no question
    with pytest.raises(AlvimgError, match="other settings"):
        render_dataset(out, scene, CaptureSettings(nx=1, ny=1), SMALL, workers=1)
    render_dataset(
        out, scene, CaptureSettings(nx=1, ny=1, spacing=0.7), SMALL, workers=1, overwrite=True
    )
    assert sorted(p.name for p in (out / "images").iterdir()) == ["x00_y00.jpg"]
    assert len(load_dataset(out)) == 1
    with pytest.raises(AlvimgError, match="not a folder"):
        render_dataset(out / "notes.txt", scene, cs, SMALL, workers=1)


def test_overwrite_removes_only_files_an_earlier_render_recorded(tmp_path):
    """A user's photos (listed in their own captures.csv) are never deleted; an earlier
    render's files are, so no stale image stays; a user's file among them stays too."""
    out = tmp_path / "mine"
    (out / "images").mkdir(parents=True)
    photos = [out / "images" / f"photo{k}.jpg" for k in range(2)]
    for k, photo in enumerate(photos):
        photo.write_bytes(b"user photo %d" % k)
    (out / "captures.csv").write_text("image\nimages/photo0.jpg\nimages/photo1.jpg\n")
    scene = OfficeSettings(seed=1)
    render_dataset(out, scene, CaptureSettings(nx=2, ny=1), SMALL, workers=1, overwrite=True)
    assert [p.read_bytes() for p in photos] == [b"user photo 0", b"user photo 1"]
    recorded = json.loads((out / "render.json").read_text())["files"]
    assert "images/x00_y00.jpg" in recorded and "images/photo0.jpg" not in recorded
    (out / "images" / "added.jpg").write_bytes(b"added later by the user")
    render_dataset(
        out, scene, CaptureSettings(nx=1, ny=1, spacing=0.7), SMALL, workers=1, overwrite=True
    )
    assert sorted(p.name for p in (out / "images").iterdir()) == [
        "added.jpg",
        "photo0.jpg",
        "photo1.jpg",
        "x00_y00.jpg",
    ]


def _cli(args):
    return CliRunner().invoke(cli, ["-q", "render", *args])


def test_cli_render_with_conditions_end_to_end(tmp_path):
    out = tmp_path / "night"
    args = ["office", "-o", str(out), "--nx", "2", "--ny", "1", "--width", "256", "--workers", "1"]
    cond = [
        "--camera", "two-lens", "--lens-baseline", "0.04", "--exposure", "0.3",
        "--exposure-jitter", "0.3", "--gamma-jitter", "0.05", "--wb-jitter", "0.05",
        "--vignetting", "0.2", "--motion-blur", "1.5", "--mask-deg", "20", "--light", "lamps",
        "--condition", "night", "--move-objects", "0.3", "--moves", "per-capture",
        "--passers-by", "1",
    ]  # fmt: skip
    res = _cli(args + cond)
    assert res.exit_code == 0, res.output
    ds = load_dataset(out)
    prov = ds.meta.provenance["conditions"]
    assert (prov["camera"], prov["condition"], prov["passers_by"]) == ("two-lens", "night", 1)
    assert prov["lens_baseline_m"] == 0.04 and prov["moves"] == "per-capture"
    img = cv2.imread(str(ds.image_path(0)))
    assert img[-10:].max() < 12  # the mask (black up to JPEG ringing)
    res = _cli(args + cond)  # same settings: resumes
    assert res.exit_code == 0, res.output
    res = _cli(args)  # other settings into it: refused, one line
    assert res.exit_code == 2 and "--overwrite" in res.output and "Traceback" not in res.output
    res = _cli(args + ["--overwrite"])
    assert res.exit_code == 0, res.output
    assert "conditions" not in load_dataset(out).meta.provenance
    res = _cli(["office", "-o", str(tmp_path / "bare"), "--furniture", "none", "--rooms", "2",
                "--layout", "random", "--n-random", "4", "--min-separation", "0.6",
                "--max-separation", "3", "--width", "256", "--workers", "1"])  # fmt: skip
    assert res.exit_code == 0, res.output
    bare = load_dataset(tmp_path / "bare")
    assert bare.meta.provenance["scene"]["furniture"] == "none"
    assert bare.meta.provenance["scene"]["rooms"] == 2
    assert bare.meta.provenance["capture"]["max_separation"] == 3.0


@pytest.mark.parametrize(
    "bad, message",
    [
        (["--exposure-jitter", "-0.5"], "'--exposure-jitter': '-0.5' must be"),
        (["--exposure", "-11"], "'--exposure': '-11' must be"),
        (["--condition", "night"], "needs light='lamps'"),
        (["--vignetting", "1.5"], "'--vignetting': '1.5' must be"),
        (["--mask-deg", "95"], "'--mask-deg': '95' must be"),
        (["--mask", "95"], "'--mask': '95' must be"),  # the old spelling, still checked
        (["--passers-by", "-1"], "'--passers-by': '-1' must be"),
        (["--move-objects", "-1"], "'--move-objects': '-1' must be"),
        (["--motion-blur", "-2"], "'--motion-blur': '-2' must be"),
        (["--lens-baseline", "0.05"], "lens_baseline_m applies to camera='two-lens'"),
        (["--gamma-jitter", "nan"], "'--gamma-jitter': 'nan' must be"),
        (["--wb-jitter", "-1"], "'--wb-jitter': '-1' must be"),
        (["--min-separation", "2", "--max-separation", "1"], "max_separation=1.0"),
        (["--min-separation", "2", "--max-pair-distance", "1"], "max_pair_distance=1.0"),
        (["--max-pair-distance", "3"], "applies to layout='random'"),
        (["--condition", "dusk"], "dusk"),
        (["--camera", "fisheye"], "fisheye"),
        (["--light", "sun"], "sun"),
        (["--moves", "never"], "never"),
        (["--furniture", "some"], "some"),
        (["--rooms", "0"], "'--rooms': '0' must be"),
    ],
)
def test_cli_bad_condition_values_are_one_error_with_exit_2(tmp_path, bad, message):
    res = _cli(["office", "-o", str(tmp_path / "x"), "--width", "256", *bad])
    assert res.exit_code == 2, res.output
    assert message in res.output and "Traceback" not in res.output
    assert not (tmp_path / "x" / "images").exists()


def test_grid_outside_the_floor_says_where_free_floor_is(tmp_path):
    res = _cli(["office", "-o", str(tmp_path / "x"), "--width", "256", "--origin", "3", "2"])
    assert res.exit_code == 2
    assert "free floor lies within" in res.output and "--origin" in res.output


def test_row_bands_in_threads_give_the_same_panorama():
    scene, _ = _office()
    cond = ConditionSettings(light="lamps", camera="two-lens")
    caster = Raycaster(scene_for_capture(scene, cond, CaptureConditions()))
    pos = np.array([0.3, -0.2, 1.2])
    a = render_capture(caster, pos, 1.0, SMALL, cond, threads=1)
    b = render_capture(caster, pos, 1.0, SMALL, cond, threads=3)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth, b.depth)


def test_readme_mesh_example_runs_on_the_generated_mesh(tmp_path, monkeypatch):
    sys.path.insert(0, str(ROOT / "tools"))
    import make_house_mesh

    glb = tmp_path / "house.glb"
    monkeypatch.setattr(
        sys, "argv", ["make_house_mesh.py", str(glb), "--furniture", "none", "--max-texture", "64"]
    )
    make_house_mesh.main()
    # The README's command (smaller images): the default grid lies on the mesh's free floor.
    res = _cli(["mesh", str(glb), "-o", str(tmp_path / "house"), "--nx", "3", "--ny", "3",
                "--width", "128", "--workers", "1"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert len(load_dataset(tmp_path / "house")) == 9


def test_two_lens_feature_labels_land_on_their_blobs(tmp_path):
    from alvimg.render import WallsSettings

    cond = ConditionSettings(camera="two-lens", lens_baseline_m=0.2)
    cs = CaptureSettings(nx=1, ny=1, headings="fixed", heading_deg=30.0, image_format="png")
    walls = WallsSettings(n_features=300, feature_radius=0.06, seed=1)
    root = render_dataset(tmp_path / "w", walls, cs, RenderSettings(width=512), 1, conditions=cond)
    ds = load_dataset(root)
    gray = cv2.imread(str(ds.image_path(0)), cv2.IMREAD_GRAYSCALE)
    import csv

    with (root / "labels" / f"{ds.ids[0]}.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["visible"] == "1"]
    assert len(rows) > 100
    at = np.array([gray[int(float(r["v"])), int(float(r["u"]))] for r in rows])
    assert (at < 120).mean() > 0.97  # each label's pixel lies on its dark blob
    # From the rig centre the same features would miss their blobs by pixels, near the seams.
    from alvimg.render.capture import feature_labels

    scene, caster = _cached(walls, "embree")
    cap = plan_captures(cs, caster)[0]
    rs = RenderSettings(width=512)
    plain = feature_labels(caster, scene.features, cap, rs.projection, 512, 256)
    lens = feature_labels(caster, scene.features, cap, rs.projection, 512, 256, 0.2)
    both = plain["visible"] & lens["visible"]
    assert np.abs(plain["u"][both] - lens["u"][both]).max() > 3
