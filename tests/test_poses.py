"""alvimg.poses: COLMAP <-> conventions, alignment, pair lists, and COLMAP runs on rendered grids.

The unit tests need no images: synthetic poses with known truth. The end-to-end tests render a
tiny grid (3x3 at 256-384 px) with exact poses and run pycolmap on it.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.conventions import (
    EQUIRECTANGULAR,
    Projection,
    angular_error,
    world_from_cam_yaw,
)
from alvimg.poses import (
    ALV_FROM_COLMAP_CAM,
    PoseSettings,
    align_to_dataset,
    colmap_pixels_from_alvimg,
    compare_to_truth,
    gravity_up,
    headings_from_rotations,
    neighbour_pairs,
    poses_from_colmap,
    read_poses,
    resample_to_equirectangular,
    rotation_between,
    sequential_pairs,
    umeyama_2d,
)

pycolmap = pytest.importorskip("pycolmap")


def random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def colmap_from_truth(world_from_cam_alv, centres, colmap_from_world):
    """COLMAP ``cam_from_world`` (R, t) of alvimg poses seen in a world moved by a similarity."""
    s, rot, t = colmap_from_world
    w_from_ccam = rot @ world_from_cam_alv @ ALV_FROM_COLMAP_CAM  # colmap cam -> colmap world
    c_colmap = s * centres @ rot.T + t
    r_cw = np.swapaxes(w_from_ccam, -1, -2)
    return r_cw, -np.einsum("nij,nj->ni", r_cw, c_colmap)


# --------------------------------------------------------------------------------------------
# COLMAP camera and pose conventions
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("size", [(512, 256), (2048, 1024)])
def test_colmap_equirectangular_pixels_match_conventions(size):
    rng = np.random.default_rng(1)
    width, height = size
    camera = pycolmap.Camera.create_from_model_id(
        camera_id=1,
        model=pycolmap.CameraModelId.EQUIRECTANGULAR,
        focal_length=0.0,
        width=width,
        height=height,
    )
    r_cw = random_rotation(rng)
    t = rng.normal(size=3)
    points = rng.normal(size=(500, 3)) * 4
    uv_colmap = np.asarray(camera.img_from_cam(points @ r_cw.T + t))

    world_from_cam, centre = poses_from_colmap(r_cw[None], t[None])
    bearings_cam = (points - centre[0]) @ world_from_cam[0]  # R^T (X - c), alvimg camera frame
    u, v, visible = EQUIRECTANGULAR.pixels_from_bearings(bearings_cam, width, height)
    u_c, v_c = colmap_pixels_from_alvimg(u, v)
    assert visible.all()
    du = (u_c - uv_colmap[:, 0] + width / 2) % width - width / 2  # seam
    np.testing.assert_allclose(du, 0, atol=1e-6)
    np.testing.assert_allclose(v_c, uv_colmap[:, 1], atol=1e-6)


def test_colmap_pose_of_a_compass_heading():
    rng = np.random.default_rng(2)
    headings = rng.uniform(0, 2 * np.pi, 20)
    w_from_cam = world_from_cam_yaw(headings)
    centres = rng.normal(size=(20, 3))
    r_cw, t = colmap_from_truth(w_from_cam, centres, (1.0, np.eye(3), np.zeros(3)))
    w_back, c_back = poses_from_colmap(r_cw, t)
    np.testing.assert_allclose(w_back, w_from_cam, atol=1e-12)
    np.testing.assert_allclose(c_back, centres, atol=1e-12)
    np.testing.assert_allclose(
        angular_error(headings_from_rotations(w_back), headings), 0, atol=1e-12
    )
    # COLMAP's camera looks along +z with y down: the panorama centre is the compass heading.
    forward_world = np.einsum("nji,j->ni", r_cw, [0.0, 0.0, 1.0])
    np.testing.assert_allclose(
        forward_world[:, :2], np.stack([np.sin(headings), np.cos(headings)], -1), atol=1e-12
    )


# --------------------------------------------------------------------------------------------
# Alignment pieces
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("case", ["random", "same", "opposite"])
def test_rotation_between(case):
    rng = np.random.default_rng(3)
    a = rng.normal(size=3)
    b = {"random": rng.normal(size=3), "same": 2 * a, "opposite": -a}[case]
    r = rotation_between(a, b)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(r @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)


def grid_xy(nx=4, ny=3, spacing=0.5):
    gx, gy = np.meshgrid(np.arange(nx) * spacing, np.arange(ny) * spacing)
    return np.stack([gx.ravel(), gy.ravel()], -1)


def test_gravity_from_up_vectors_and_floor_plane():
    rng = np.random.default_rng(4)
    xy = grid_xy()
    n = len(xy)
    centres = np.column_stack([xy, np.full(n, 1.2)])
    w_from_cam = world_from_cam_yaw(rng.uniform(0, 2 * np.pi, n))
    tilt = random_rotation(rng)
    up, info = gravity_up(tilt @ w_from_cam, centres @ tilt.T)
    np.testing.assert_allclose(up, tilt[:, 2], atol=1e-12)
    assert info["source"] == "floor_plane"
    # A camera mounted 2 degrees off vertical on a robot that keeps its heading biases every up
    # vector alike; the floor does not.
    mount = rot_x(math.radians(2.0))
    up, info = gravity_up(tilt @ world_from_cam_yaw(np.full(n, 0.3)) @ mount, centres @ tilt.T)
    np.testing.assert_allclose(up, tilt[:, 2], atol=1e-12)
    assert info["angle_deg"] == pytest.approx(2.0, abs=0.3)
    # Cameras on a line fix no plane: the up vectors decide.
    line = np.column_stack([np.arange(n) * 0.3, np.zeros(n), np.full(n, 1.2)])
    up, info = gravity_up(tilt @ w_from_cam, line @ tilt.T)
    assert info["source"] == "up_vectors"
    np.testing.assert_allclose(up, tilt[:, 2], atol=1e-12)


def test_umeyama_recovers_a_similarity_and_refuses_reflections():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(12, 2))
    a = 0.7
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    dst = 2.5 * src @ rot.T + [3.0, -1.0]
    s, r, t = umeyama_2d(src, dst)
    assert s == pytest.approx(2.5)
    np.testing.assert_allclose(r, rot, atol=1e-12)
    np.testing.assert_allclose(t, [3.0, -1.0], atol=1e-12)
    _, r, _ = umeyama_2d(src, dst * [1, -1])  # a mirror image: the best proper rotation
    assert np.linalg.det(r) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="coincide"):
        umeyama_2d(np.ones((3, 2)), dst[:3])


def synthetic_colmap_grid(rng, nx=4, ny=3, spacing=0.5):
    xy = grid_xy(nx, ny, spacing) + [2.0, -1.0]
    n = len(xy)
    truth_centres = np.column_stack([xy, np.full(n, 1.1)])
    headings = rng.uniform(0, 2 * np.pi, n)
    sim = (0.37, random_rotation(rng), rng.normal(size=3) * 5)
    r_cw, t = colmap_from_truth(world_from_cam_yaw(headings), truth_centres, sim)
    return truth_centres, headings, poses_from_colmap(r_cw, t)


def test_align_to_given_positions_recovers_the_truth():
    rng = np.random.default_rng(6)
    truth, headings, (w_from_cam, centres) = synthetic_colmap_grid(rng)
    known_xy = truth[:, :2].copy()
    known_xy[[1, 5]] = np.nan  # a few unknown positions are fine
    al = align_to_dataset(w_from_cam, centres, known_xy=known_xy, known_z=truth[:, 2])
    w_out, c_out = al.apply(w_from_cam, centres)
    np.testing.assert_allclose(c_out, truth, atol=1e-9)
    np.testing.assert_allclose(
        angular_error(headings_from_rotations(w_out), headings), 0, atol=1e-9
    )
    assert al.info["frame"] == "similarity_to_given_positions"
    assert al.scale == pytest.approx(1 / 0.37)


def test_align_without_positions_anchors_first_capture_and_home_heading():
    rng = np.random.default_rng(7)
    truth, headings, (w_from_cam, centres) = synthetic_colmap_grid(rng, spacing=0.5)
    home = 4
    al = align_to_dataset(
        w_from_cam, centres, anchor=0, home=home, home_heading_rad=headings[home], spacing_m=0.5
    )
    w_out, c_out = al.apply(w_from_cam, centres)
    np.testing.assert_allclose(c_out[:, :2], truth[:, :2] - truth[0, :2], atol=1e-9)
    np.testing.assert_allclose(c_out[:, 2], 0, atol=1e-9)  # relative to the mean height
    np.testing.assert_allclose(
        angular_error(headings_from_rotations(w_out), headings), 0, atol=1e-9
    )
    # No scale given: positions in units of the median neighbour distance; directions exact.
    al = align_to_dataset(w_from_cam, centres, anchor=0, home=home, home_heading_rad=math.nan)
    w_out, c_out = al.apply(w_from_cam, centres)
    assert not al.info["scale_known"]
    assert headings_from_rotations(w_out)[home] == pytest.approx(0.0, abs=1e-9)
    rot = headings[home]  # the frame is the truth turned so the home faces north
    c, s = math.cos(rot), math.sin(rot)
    expected = (truth[:, :2] - truth[0, :2]) @ np.array([[c, -s], [s, c]]).T / 0.5
    np.testing.assert_allclose(c_out[:, :2], expected, atol=1e-9)


def test_compare_to_truth():
    rng = np.random.default_rng(8)
    xy = grid_xy(5, 5, 1.0)
    headings = rng.uniform(0, 2 * np.pi, len(xy))
    a = 0.4
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    est = 3.0 * xy @ rot.T + 7.0  # the estimate in another frame: exact after the fit
    m = compare_to_truth(est, headings - a, xy, headings)
    assert m["rmse"] == pytest.approx(0, abs=1e-9)
    assert m["heading_err_deg_max"] == pytest.approx(0, abs=1e-9)
    assert m["bearing_err_deg_max"] == pytest.approx(0, abs=1e-6)
    assert m["extent"] == pytest.approx(4.0)
    bumped = est.copy()
    bumped[12] += [0.3, 0.0]  # 0.1 m in truth units, at the centre: the fit barely moves
    m = compare_to_truth(bumped, headings - a, xy, headings)
    assert m["max_error"] == pytest.approx(0.1, rel=0.1)


def test_pairs():
    xy = grid_xy(5, 4, 1.0)
    pairs = neighbour_pairs(xy, 4)
    assert all(i < j for i, j in pairs) and len(set(pairs)) == len(pairs)
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    adjacent = {
        (i, j)
        for i in range(len(xy))
        for j in range(i + 1, len(xy))
        if d[i, j] == pytest.approx(1.0)
    }
    assert adjacent <= set(pairs)
    assert max(d[i, j] for i, j in pairs) <= 2.0 + 1e-9  # a corner's 4th nearest is 2 away
    assert sequential_pairs(5, 2) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4), (3, 4)]


@pytest.mark.parametrize(
    "projection",
    [Projection("cylindrical", (-40.0, 35.0)), Projection("equirectangular", (-30.0, 50.0))],
)
def test_resample_partial_panoramas_to_full_sphere(projection):
    def scene(bearings):  # a smooth pattern of direction, values in [0, 255]
        lon = np.arctan2(bearings[..., 0], bearings[..., 1])
        return (127.5 + 100 * np.sin(3 * lon) * np.cos(2 * bearings[..., 2])).astype(np.float32)

    width = 720
    height = projection.height_for_width(width)
    src = scene(projection.pixel_grid_bearings(width, height))
    full, mask = resample_to_equirectangular(src, projection, 720)
    truth = scene(EQUIRECTANGULAR.pixel_grid_bearings(720, 360))
    assert full.shape == (360, 720) and mask.shape == (360, 720)
    lat = EQUIRECTANGULAR.lat_from_row(np.arange(360), 360)
    lo, hi = projection.lat_range_rad
    np.testing.assert_array_equal(mask[:, 0] > 0, (lat >= lo) & (lat <= hi))
    inner = (lat > lo + 0.02) & (lat < hi - 0.02)
    assert np.abs(full[inner] - truth[inner]).max() < 2.5  # interpolation error, of 200 range


def test_settings_are_validated():
    with pytest.raises(ValueError, match="route"):
        PoseSettings(route="cubemap")
    with pytest.raises(ValueError, match="spacing_m"):
        PoseSettings(spacing_m=-1.0)


# --------------------------------------------------------------------------------------------
# COLMAP on rendered grids with exact truth
# --------------------------------------------------------------------------------------------
def render_grid(out: Path, nx=3, ny=3, width=384, seed=0, projection=None, scene="office"):
    """A rendered capture grid with exact poses (captures.csv: x, y, z, heading, heading_true)."""
    make_test_dataset = getattr(pytest.importorskip("alvimg.render"), "make_test_dataset", None)
    if make_test_dataset is None:
        pytest.skip("alvimg.render.make_test_dataset is not available")
    return Path(
        make_test_dataset(
            out,
            scene=scene,
            nx=nx,
            ny=ny,
            spacing=0.5,
            width=width,
            seed=seed,
            headings="random",
            projection=projection,
        )
    )


def truth_of(root: Path):
    with open(root / "captures.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    xy = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    heading = np.radians([float(r["heading_true"]) for r in rows])
    return [r.get("id") or Path(r["image"]).stem for r in rows], xy, heading


def check_accuracy(poses: dict, root: Path, n_registered=None):
    ids, xy, heading = truth_of(root)
    assert poses.ids == ids
    reg = poses.registered
    assert reg.sum() == (len(ids) if n_registered is None else n_registered)
    m = compare_to_truth(poses.xyz[:, :2], np.radians(poses.heading_deg), xy, heading)
    assert m["rmse_pct_extent"] < 1.0, m
    assert m["heading_err_deg_max"] < 0.5, m
    assert m["bearing_err_deg_median"] < 1.0, m
    return m


# COLMAP is deterministic for a seed only on one thread; tests must not depend on scheduling.
ONE_THREAD = ["-j", "1"]


@pytest.fixture(scope="module")
def grid(office_dataset):
    return office_dataset(width=384)


def snapshot(root: Path) -> dict:
    return {
        p.relative_to(root).as_posix(): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()
    }


def test_cli_end_to_end_native(grid, tmp_path):
    from alvimg.cli import cli

    before = snapshot(grid)
    out = tmp_path / "poses"
    res = CliRunner().invoke(cli, ["-q", "poses", str(grid), "--out", str(out), *ONE_THREAD])
    assert res.exit_code == 0, res.output
    assert "9/9 captures registered" in res.output
    poses = read_poses(out / "poses.csv")
    ids, xy, heading = truth_of(grid)
    # The 2-D similarity went to the given (exact) positions: no further fit needed.
    assert np.linalg.norm(poses.xyz[:, :2] - xy, axis=1).max() < 0.02  # 2% of the extent
    assert np.degrees(angular_error(np.radians(poses.heading_deg), heading)).max() < 0.5
    check_accuracy(poses, grid)
    assert (poses.observations > 50).all() and (poses.reproj_error < 1.5).all()
    with open(out / "poses.csv", newline="") as f:
        assert next(csv.reader(f)) == [
            "id",
            "x",
            "y",
            "z",
            "heading",
            "registered",
            "reproj_error",
            "observations",
            "same_spot",
        ]
    # The binary model, in the dataset frame, under the dataset's image names.
    rec = pycolmap.Reconstruction(out / "sparse" / "0")
    assert rec.num_reg_images() == 9
    centres = {im.name: im.projection_center() for im in rec.images.values()}
    with open(grid / "captures.csv", newline="") as f:
        first = next(csv.DictReader(f))
    np.testing.assert_allclose(
        centres[first["image"]][:2], [float(first["x"]), float(first["y"])], atol=0.01
    )
    settings = json.loads((out / "settings.json").read_text())
    assert settings["settings"]["route"] == "native"
    assert (out / "poses.png").stat().st_size > 10_000
    assert snapshot(grid) == before  # the dataset is never written to
    # The spelling before 0.2, --threads, still works, with one deprecation line.
    res = CliRunner().invoke(cli, ["-q", "poses", str(grid), "--out", str(out), "--threads", "1"])
    assert res.exit_code == 0 and "warning: --threads is deprecated; use -j/--workers" in res.output
    # A rerun with the same settings reuses the result.
    res = CliRunner().invoke(cli, ["-q", "poses", str(grid), "--out", str(out), *ONE_THREAD])
    assert res.exit_code == 0 and "up to date" in res.output
    # --overwrite redoes the alignment and outputs from the kept features, matches and model.
    work = next((out / "work").iterdir())

    def stages():  # stage markers and the mapper's models (the database is opened to be read)
        return {
            p: p.stat().st_mtime_ns
            for p in work.rglob("*")
            if p.is_file() and not p.name.startswith("database.db")
        }

    kept = stages()
    assert any(p.name == "models.json" for p in kept)
    res = CliRunner().invoke(
        cli, ["-q", "poses", str(grid), "--out", str(out), "--overwrite", *ONE_THREAD]
    )
    assert res.exit_code == 0 and "9/9 captures registered" in res.output
    assert stages() == kept


def test_incremental_mapper_and_ensure_poses(grid, tmp_path):
    from alvimg.poses import ensure_poses

    settings = PoseSettings(mapper="incremental", num_threads=1)
    path = ensure_poses(grid, tmp_path / "g", settings)
    assert path == tmp_path / "g" / "poses" / "poses.csv"
    check_accuracy(read_poses(path), grid)
    mtime = path.stat().st_mtime_ns
    assert ensure_poses(grid, tmp_path / "g", settings) == path
    assert path.stat().st_mtime_ns == mtime  # cached, not recomputed


def test_opencv_sift_in_colmap_format_and_colmap_extractor(grid, tmp_path):
    import cv2

    from alvimg.poses import run_poses
    from alvimg.poses.colmap import _colmap_sift

    gray = cv2.imread(str(next((grid / "images").iterdir())), cv2.IMREAD_GRAYSCALE)
    keypoints, desc = cv2.SIFT_create().detectAndCompute(gray, None)
    rows, data = _colmap_sift(keypoints, desc)
    assert rows.shape == (len(keypoints), 6) and data.shape == (len(keypoints), 128)
    k = keypoints[0]
    np.testing.assert_allclose(rows[0, :2], np.array(k.pt) + 0.5, atol=1e-4)  # COLMAP origin
    np.testing.assert_allclose(np.hypot(rows[0, 2], rows[0, 4]), k.size / 2, rtol=1e-5)
    root = data.astype(float) / 512  # RootSIFT: unit L2 norm, as COLMAP normalises
    np.testing.assert_allclose(np.linalg.norm(root, axis=1), 1.0, atol=0.03)
    settings = PoseSettings(extractor="colmap", matching="neighbours", neighbours=4, num_threads=1)
    result = run_poses(grid, tmp_path / "out", settings)
    assert result.report["matching"] == "neighbours" and result.report["pairs"] < 36
    check_accuracy(read_poses(result.poses_csv), grid)


def test_without_positions_first_capture_is_origin(grid, tmp_path):
    from alvimg.poses import run_poses

    ds_dir = tmp_path / "nopos"
    shutil.copytree(grid, ds_dir)
    with open(grid / "captures.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    with open(ds_dir / "captures.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[k for k in rows[0] if k not in ("x", "y")])
        w.writeheader()
        w.writerows([{k: v for k, v in r.items() if k not in ("x", "y")} for r in rows])
    settings = PoseSettings(
        spacing_m=0.5, matching="sequential", sequential_overlap=4, num_threads=1
    )
    result = run_poses(ds_dir, tmp_path / "out", settings)
    assert result.report["alignment"]["frame"] == "first_capture_at_origin"
    np.testing.assert_allclose(result.xyz[0, :2], 0, atol=1e-9)
    # The home keeps its compass heading from captures.csv: the reference of the frame.
    home_id = json.loads((grid / "dataset.json").read_text()).get("home", result.ids[0])
    home = result.ids.index(home_id)
    assert math.degrees(result.heading_rad[home]) == pytest.approx(
        float(rows[home]["heading"]), abs=1e-6
    )
    _, xy, heading = truth_of(grid)
    m = compare_to_truth(result.xyz[:, :2], result.heading_rad, xy, heading)
    assert m["rmse_pct_extent"] < 1.0 and m["bearing_err_deg_median"] < 1.0
    nn = np.sort(np.linalg.norm(result.xyz[:, None, :2] - result.xyz[None, :, :2], axis=-1))[:, 1]
    assert np.median(nn) == pytest.approx(0.5, rel=1e-6)


def test_rig_route(tmp_path):
    from alvimg.poses import run_poses
    from alvimg.render import CaptureSettings, OfficeSettings, RenderSettings, render_dataset

    # The rig's virtual views are a quarter of the panorama wide: 384 px leaves 96 px views
    # that register 2 of 9, 768 px all 9. make_test_dataset's grid, one ray per pixel (its 2 x 2
    # supersampling took 8 of the test's 30 s of CPU; the checks hold either way). A 3 x 2 grid
    # (72 virtual views; 3 x 3 had 108, with 2.2 times the pairs to match) keeps a 2-D layout
    # for the similarity fit and halves the test's CPU: RMSE 0.20% of the extent, heading error
    # at most 0.08 degrees (3 x 3: 0.12%, 0.05 degrees), against the same limits.
    captures = CaptureSettings(nx=3, ny=2, spacing=0.5, headings="random", jpeg_quality=95, seed=1)
    root = render_dataset(
        tmp_path / "g768",
        OfficeSettings(seed=1),
        captures,
        RenderSettings(width=768, supersample=1),
        workers=1,
    )
    # COLMAP's example (its SIFT), on one thread: the suite keeps both cores busy with its two
    # workers, and a second COLMAP thread cost 20% more CPU for no shorter run there.
    settings = PoseSettings(route="rig", extractor="colmap", num_threads=1)
    result = run_poses(root, tmp_path / "out", settings)
    check_accuracy(read_poses(result.poses_csv), root)
    rec = pycolmap.Reconstruction(result.model_dir / "0")
    names = {im.name for im in rec.images.values()}
    with open(root / "captures.csv", newline="") as f:
        assert names == {r["image"] for r in csv.DictReader(f)}


def test_cylindrical_panoramas(tmp_path):
    from alvimg.poses import run_poses

    root = render_grid(
        tmp_path / "cyl", seed=2, projection=Projection("cylindrical", (-45.0, 45.0))
    )
    result = run_poses(root, tmp_path / "out", PoseSettings(num_threads=1))
    check_accuracy(read_poses(result.poses_csv), root)
    with pytest.raises(ValueError, match="route 'rig'.*full-sphere"):
        run_poses(root, tmp_path / "out_rig", PoseSettings(route="rig"))


def write_captures(root: Path, rows: list[dict]) -> Path:
    with open(root / "captures.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return root


def test_bad_input_exits_with_a_message(grid, tmp_path):
    from alvimg.cli import cli

    with open(grid / "captures.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    runner = CliRunner()

    def run(rows_, name, images_from=grid):
        root = tmp_path / name
        shutil.copytree(images_from / "images", root / "images")
        write_captures(root, rows_)
        return runner.invoke(
            cli, ["-q", "poses", str(root), "--out", str(tmp_path / f"o_{name}"), *ONE_THREAD]
        )

    res = run(rows[:2], "two")
    assert res.exit_code == 2 and "at least 3" in res.output
    dup = [dict(r) for r in rows[:4]]
    dup[3]["image"], dup[3]["id"] = dup[1]["image"], "copy"
    res = run(dup, "dup")
    assert res.exit_code == 2 and "same image file" in res.output
    # Textureless: flat grey panoramas of the same size.
    flat = tmp_path / "flat"
    (flat / "images").mkdir(parents=True)
    import cv2

    first = cv2.imread(str(grid / rows[0]["image"]))
    for k, r in enumerate(rows[:5]):
        cv2.imwrite(str(flat / r["image"]), np.full_like(first, 90 + k))
    res = run(rows[:5], "flatgrey", images_from=flat)
    assert res.exit_code == 2 and "textureless" in res.output, res.output
    assert "Traceback" not in res.output
    work = next((tmp_path / "o_flatgrey" / "work").iterdir())
    assert (work / "database.db").exists()  # what was computed is kept for a rerun
    # Textured but unrelated views (independent noise): features, no model.
    noise = tmp_path / "noise_src"
    (noise / "images").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for r in rows[:4]:
        img = cv2.GaussianBlur(rng.uniform(0, 255, first.shape).astype(np.uint8), (0, 0), 1.5)
        cv2.imwrite(str(noise / r["image"]), img)
    res = run(rows[:4], "noise", images_from=noise)
    assert res.exit_code == 2 and "no model" in res.output, res.output
    work = next((tmp_path / "o_noise" / "work").iterdir())
    assert (work / "features.done.json").exists() and (work / "matches.done.json").exists()


def test_several_models_use_the_largest(grid, tmp_path):
    from alvimg.poses import run_poses

    other = render_grid(tmp_path / "other", nx=2, ny=2, seed=5, scene="walls")
    root = tmp_path / "mixed"
    shutil.copytree(grid, root)
    with open(grid / "captures.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    with open(other / "captures.csv", newline="") as f:
        for r in csv.DictReader(f):
            target = f"images/other_{Path(r['image']).name}"
            shutil.copy(other / r["image"], root / target)
            rows.append(
                {
                    **r,
                    "id": f"other_{r.get('id') or Path(r['image']).stem}",
                    "image": target,
                    "x": float(r["x"]) + 50,
                }
            )
    write_captures(root, rows)
    result = run_poses(root, tmp_path / "out", PoseSettings(num_threads=1))
    assert result.registered[:9].all()
    assert not result.registered[9:].any()
    assert set(result.report["unregistered"]) == {r["id"] for r in rows[9:]}
    (other_model,) = result.report["other_models"]  # the walls room: its own model, reported
    assert set(other_model["ids"]) == {r["id"] for r in rows[9:]}


# --------------------------------------------------------------------------------------------
# Reliability: damaged outputs and work folders, partial and collapsed reconstructions
# --------------------------------------------------------------------------------------------
def test_assess_reconstruction_flags_partial_misfit_and_collapsed_results():
    from alvimg.poses import assess_reconstruction

    gx, gy = np.meshgrid(np.arange(3) * 1.5, np.arange(3) * 1.5)
    given = np.column_stack([gx.ravel(), gy.ravel()])
    ids = [f"c{i}" for i in range(9)]
    settings = PoseSettings()
    good = assess_reconstruction(ids, given + 0.01, np.ones(9, bool), given, settings)
    assert good["ok"] and good["problems"] == [] and good["collapsed"] == []
    assert good["fit_rmse_over_spacing"] == pytest.approx(0.01 * math.sqrt(2) / 1.5)
    # Four captures within 3 cm of each other where the given spacing is 1.5 m.
    collapsed = given.copy()
    collapsed[[0, 1, 3, 4]] = [[0.0, 0.0], [0.02, 0.0], [0.0, 0.02], [0.02, 0.02]]
    bad = assess_reconstruction(ids, collapsed, np.ones(9, bool), given, settings)
    assert not bad["ok"] and set(bad["collapsed"]) == {"c0", "c1", "c3", "c4"}
    assert any("collapsed reconstruction" in p for p in bad["problems"])
    assert any("RMSE" in p and "1.5 m capture spacing" in p for p in bad["problems"])
    # Without given positions the recovered spacing is the reference.
    unknown = np.full_like(given, np.nan)
    assert not assess_reconstruction(ids, collapsed, np.ones(9, bool), unknown, settings)["ok"]
    assert assess_reconstruction(ids, given, np.ones(9, bool), unknown, settings)["ok"]
    # Four of nine registered: below half.
    reg = np.arange(9) < 4
    part = assess_reconstruction(ids, np.where(reg[:, None], given, np.nan), reg, given, settings)
    assert not part["ok"] and "only 4 of 9 captures registered" in part["problems"][0]


def test_coinciding_captures_without_parallax_are_one_spot_not_a_collapse():
    from alvimg.poses import assess_reconstruction

    gx, gy = np.meshgrid(np.arange(3) * 1.0, np.arange(3) * 1.0)
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    xy[1] = xy[0] + [0.004, 0.0]  # c1 coincides with c0 in the model
    ids = [f"c{i}" for i in range(9)]
    unknown = np.full_like(xy, np.nan)
    settings = PoseSettings()
    reg = np.ones(9, bool)
    still = assess_reconstruction(ids, xy, reg, unknown, settings, {(0, 1): (0.05, 900)})
    assert still["ok"] and still["same_spot"] == [["c0", "c1"]] and still["collapsed"] == []
    assert still["parallax_deg"] == {"c0 c1": 0.05}
    # Their images show parallax, or nothing is known of it: a collapsed reconstruction.
    moved = assess_reconstruction(ids, xy, reg, unknown, settings, {(0, 1): (1.5, 900)})
    assert not moved["ok"] and moved["collapsed"] == ["c0", "c1"]
    assert "median parallax of 1.5 deg" in moved["problems"][0]
    assert not assess_reconstruction(ids, xy, reg, unknown, settings)["ok"]
    # A large share of the captures crowding onto shared spots is a collapse even without
    # parallax: five of nine at two spots.
    crowd = xy.copy()
    crowd[[1, 2]] = crowd[0] + [[0.004, 0], [0, 0.004]]
    crowd[[4, 5]] = crowd[3] + [[0.004, 0], [0, 0.004]]
    flat = {p: (0.01, 500) for p in [(0, 1), (0, 2), (1, 2), (3, 4), (3, 5), (4, 5)]}
    crowded = assess_reconstruction(ids, crowd, reg, unknown, settings, flat)
    assert not crowded["ok"] and "6 of 9 registered captures share a spot" in crowded["problems"][0]


def test_a_camera_standing_still_is_one_spot(grid, tmp_path):
    """A capture repeated at one spot, turned (its panorama rolled by a quarter turn: an exact
    yaw with zero parallax), is accepted, marked in poses.csv and left out of scoring."""
    import cv2

    from alvimg.evaluate import EvaluateSettings, run_evaluate
    from alvimg.poses import run_poses
    from alvimg.poses.parallax import pair_parallax_deg
    from alvimg.summary import summary_text

    data = tmp_path / "still"
    shutil.copytree(grid, data)
    with open(data / "captures.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    first = dict(rows[4])
    image = cv2.imread(str(data / first["image"]))
    cv2.imwrite(str(data / "images" / "still.jpg"), np.roll(image, image.shape[1] // 4, axis=1))
    first.update(id="still", image="images/still.jpg", heading="", heading_true="")
    first.update(x="", y="")  # a capture with no given position
    rows.append(first)
    write_captures(data, rows)
    result = run_poses(data, tmp_path / "poses", PoseSettings(num_threads=1))
    quality = result.report["quality"]
    centre = rows[4]["id"]
    assert quality["ok"] and quality["same_spot"] == [[centre, "still"]], quality
    assert quality["parallax_deg"][f"{centre} still"] < 0.2
    table = read_poses(result.poses_csv)
    assert table.same_spot[4] == table.same_spot[-1] == centre
    assert table.same_spot[0] == ""
    # A neighbour 0.5 m away shows parallax (the measure can tell the two apart).
    names = [r["image"] for r in rows]
    (p,) = pair_parallax_deg(
        pycolmap,
        next((tmp_path / "poses" / "work").glob("*/database.db")),
        names,
        [(3, 4)],
        result.world_from_cam,
    ).values()
    assert p[0] > 1.0 and p[1] > 50, p
    r = run_evaluate(
        data,
        EvaluateSettings(poses=str(result.poses_csv), align="features", figures=False),
        tmp_path / "eval",
        workers=1,
    )
    assert r.metrics["n_same_spot"] == 2  # (centre, still) and (still, centre)
    # The truth came from these images: said so, geometric methods flagged, sd in pairs.csv.
    truth = r.metrics["truth"]
    assert truth["recovered_from_images"] and truth["self_consistency_only"] == ["epipolar"]
    assert truth["length_unit"] == "m"  # given positions set the scale
    assert truth["bearing_sd"] == "reconstruction covariance" and truth["n_pairs_with_sd"] > 0
    with open(r.pairs_csv, newline="") as f:
        sd = [row["true_bearing_sd_deg"] for row in csv.DictReader(f)]
    assert all(float(v) > 0 for v in sd)
    assert "self-consistency only" in summary_text(r.metrics)


def test_poses_without_a_scale_are_in_capture_spacings_and_the_report_says_so(tmp_path):
    import json

    from alvimg.report import length_unit_text
    from alvimg.truth import SPACING_UNIT, poses_length_unit

    report = tmp_path / "report.json"
    assert poses_length_unit(report) == "m"  # no report: a poses.csv of the user's, metres
    for known, unit in ((True, "m"), (False, SPACING_UNIT)):
        report.write_text(json.dumps({"alignment": {"scale_known": known}}))
        assert poses_length_unit(report) == unit
    report.write_text("{not json")
    assert poses_length_unit(report) == "m"

    class Unscaled:
        length_unit = SPACING_UNIT

    assert length_unit_text(Unscaled()) == "capture spacings"


def test_given_positions_with_an_accuracy_give_each_pair_its_sd(grid, tmp_path):
    from alvimg.evaluate import EvaluateSettings, run_evaluate

    data = tmp_path / "gps"
    shutil.copytree(grid, data)
    with open(data / "captures.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r["position_sd"] = "0.05"
    write_captures(data, rows)
    r = run_evaluate(data, EvaluateSettings(figures=False), tmp_path / "eval", workers=1)
    assert not r.metrics["truth"]["recovered_from_images"]
    assert r.metrics["truth"]["self_consistency_only"] == []
    with open(r.pairs_csv, newline="") as f:
        got = list(csv.DictReader(f))
    xy = {row["id"]: (float(row["x"]), float(row["y"])) for row in rows}
    for row in got[:20]:
        dist = math.dist(xy[row["home"]], xy[row["current"]])
        expected = math.degrees(math.atan2(math.hypot(0.05, 0.05), dist))
        assert float(row["true_bearing_sd_deg"]) == pytest.approx(expected, abs=1e-3)


@pytest.fixture(scope="module")
def finished(grid, tmp_path_factory):
    """A finished ``alvimg poses`` output folder of the grid (copy it before damaging it)."""
    from alvimg.poses import run_poses

    out = tmp_path_factory.mktemp("finished") / "poses"
    run_poses(grid, out, PoseSettings(num_threads=1))
    return out


def poses_cli(grid, out, *extra):
    from alvimg.cli import cli

    return CliRunner().invoke(
        cli, ["-q", "poses", str(grid), "--out", str(out), *ONE_THREAD, *extra]
    )


def test_truncated_or_edited_outputs_are_never_trusted(grid, finished, tmp_path):
    from alvimg.poses import ensure_poses

    out = tmp_path / "poses"
    shutil.copytree(finished, out)
    with open(out / "poses.csv", "r+b") as f:
        f.truncate(50)
    res = poses_cli(grid, out)
    assert res.exit_code == 0, res.output
    assert "up to date" not in res.output and "9/9 captures registered" in res.output
    assert read_poses(out / "poses.csv").registered.all()
    # The same under evaluate's stage cache (ensure_poses): a short row is recomputed too.
    cache = tmp_path / "cache"
    shutil.copytree(finished, cache / "poses")
    lines = (cache / "poses" / "poses.csv").read_text().splitlines()
    (cache / "poses" / "poses.csv").write_text("\n".join(lines[:4] + [lines[4][:9]]) + "\n")
    path = ensure_poses(grid, cache, PoseSettings(num_threads=1))
    assert len(read_poses(path).ids) == 9
    # A short row handed over directly is one clear error, never a traceback.
    short = tmp_path / "short.csv"
    short.write_text("\n".join(lines[:3] + ["x00_y01,0.5"]) + "\n")
    with pytest.raises(ValueError, match="line 4: 2 fields but the header has 9"):
        read_poses(short)


def test_damaged_database_is_recomputed(grid, finished, tmp_path):
    import sqlite3

    out = tmp_path / "poses"
    shutil.copytree(finished, out)
    database = next((out / "work").iterdir()) / "database.db"
    with sqlite3.connect(database) as db:  # one capture's descriptors go missing
        db.execute("DELETE FROM descriptors WHERE image_id = 3")
    res = poses_cli(grid, out, "--overwrite")
    assert res.exit_code == 0, res.output
    assert "descriptors" in res.output and "recomputing" in res.output
    assert "9/9 captures registered" in res.output
    with open(database, "r+b") as f:  # a truncated database file
        f.truncate(database.stat().st_size // 3)
    res = poses_cli(grid, out, "--force")  # the old spelling of --overwrite
    assert res.exit_code == 0, res.output
    assert "warning: --force is deprecated; use --overwrite" in res.output
    assert "not a readable COLMAP database" in res.output and "9/9 captures" in res.output
    check_accuracy(read_poses(out / "poses.csv"), grid)


def test_damaged_models_are_mapped_again(grid, finished, tmp_path):
    out = tmp_path / "poses"
    shutil.copytree(finished, out)
    (models,) = (next((out / "work").iterdir()) / "models").iterdir()
    record = json.loads((models / "models.json").read_text())
    record["models"].append(7)  # names a model that is not there
    (models / "models.json").write_text(json.dumps(record))
    res = poses_cli(grid, out, "--overwrite")
    assert res.exit_code == 0, res.output
    assert "model 7 is listed but has no files" in res.output
    assert "9/9 captures registered" in res.output
    points = next(models.glob("*/points3D.bin"))
    with open(points, "r+b") as f:
        f.truncate(points.stat().st_size // 2)
    res = poses_cli(grid, out, "--overwrite")
    assert res.exit_code == 0, res.output
    assert "points3D.bin is changed" in res.output and "9/9 captures registered" in res.output
    check_accuracy(read_poses(out / "poses.csv"), grid)


def test_a_reconstruction_that_fails_its_checks_exits_2_unless_allowed(grid, finished, tmp_path):
    # Given positions that do not fit the recovered ones (two rows' positions swapped across
    # the grid): COLMAP's model is fine, the fit to captures.csv is not.
    root = tmp_path / "swapped"
    shutil.copytree(grid, root)
    with open(grid / "captures.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for a, b in ((0, 8), (2, 6)):
        for k in ("x", "y"):
            rows[a][k], rows[b][k] = rows[b][k], rows[a][k]
    write_captures(root, rows)
    out = tmp_path / "poses"
    shutil.copytree(finished, out)  # features, matches and model are reused: same images
    res = poses_cli(root, out)
    assert res.exit_code == 2, res.output
    (line,) = res.output.strip().splitlines()
    assert line.startswith("error: ") and "failed its checks" in line and "RMSE" in line
    assert "--allow-partial" in line
    report = json.loads((out / "report.json").read_text())
    assert report["quality"]["ok"] is False and report["quality"]["fit_rmse_over_spacing"] > 0.25
    res = poses_cli(root, out)  # the cached result is refused the same way
    assert res.exit_code == 2 and "failed its checks" in res.output
    res = poses_cli(root, out, "--allow-partial")
    assert res.exit_code == 0, res.output
    assert "up to date" in res.output and "used anyway" in res.output
    # evaluate --poses colmap (ensure_poses) refuses it too, and says how to use it anyway.
    from alvimg.poses import ensure_poses

    cache = tmp_path / "cache"
    shutil.copytree(finished, cache / "poses")
    with pytest.raises(ValueError, match=r"failed its checks.*give the poses file itself"):
        ensure_poses(root, cache, PoseSettings(num_threads=1))


def test_default_output_folder_is_relative_to_the_working_directory(
    grid, finished, tmp_path, monkeypatch
):
    from alvimg.cli import cli

    shutil.copytree(finished, tmp_path / f"{grid.name}_poses")
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(cli, ["-q", "poses", str(grid), *ONE_THREAD])
    assert res.exit_code == 0, res.output
    assert f"up to date: {grid.name}_poses/poses.csv" in res.output
    assert f"wrote {grid.name}_poses/poses.csv, {grid.name}_poses/sparse/0" in res.output


def _without_positions(src: Path, dst: Path) -> Path:
    """A copy of a rendered dataset with no positions and no headings (as real photos)."""
    shutil.copytree(src, dst)
    with open(dst / "captures.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r.update(x="", y="", z="", heading="")
    write_captures(dst, rows)
    return dst


def test_two_datasets_in_one_frame(office_dataset, tmp_path):
    """Two grids of one office, the second offset by (0.25, 0.25) m with the same ids and no
    positions given: one joint reconstruction puts both in one frame, and evaluate scores the
    second against the first's homes through it."""
    from alvimg.cli import cli
    from alvimg.evaluate import EvaluateSettings, run_evaluate
    from alvimg.poses.joint import ensure_joint_poses

    first = office_dataset(width=384)
    second = office_dataset(width=384, origin_xy=(0.25, 0.25))
    a = _without_positions(first, tmp_path / "pass_a")
    b = _without_positions(second, tmp_path / "pass_b")
    out = tmp_path / "joint"
    res = CliRunner().invoke(cli, ["-q", "poses", str(a), str(b), "--out", str(out), *ONE_THREAD])
    assert res.exit_code == 0, res.output
    assert "18/18 captures registered" in res.output
    pa, pb = read_poses(out / "pass_a" / "poses.csv"), read_poses(out / "pass_b" / "poses.csv")
    ids_a, xy_a, h_a = truth_of(first)
    ids_b, xy_b, h_b = truth_of(second)
    assert pa.ids == ids_a and pb.ids == ids_b and set(ids_a) == set(ids_b)  # ids coincide
    est = np.concatenate([pa.xyz[:, :2], pb.xyz[:, :2]])
    heading = np.radians(np.concatenate([pa.heading_deg, pb.heading_deg]))
    m = compare_to_truth(est, heading, np.concatenate([xy_a, xy_b]), np.concatenate([h_a, h_b]))
    # One similarity fits both: the second pass sits where it was rendered, relative to the first.
    assert m["rmse_pct_extent"] < 1.0 and m["bearing_err_deg_max"] < 2.0, m
    assert m["heading_err_deg_max"] < 0.5, m
    # evaluate B --homes-from A --poses colmap: every home of A with every view of B, scored
    # against bearings of the joint frame (the default joint folder is reused when it is there).
    cache = tmp_path / "cache"
    paths = ensure_joint_poses([a, b], cache, PoseSettings(num_threads=1))
    assert [p.parent.name for p in paths] == ["pass_a", "pass_b"]
    r = run_evaluate(
        b,
        EvaluateSettings(homes_from=str(a), poses="colmap", align="features", figures=False),
        tmp_path / "eval",
        cache_dir=cache,
        workers=1,
    )
    assert r.metrics["methods"]["alv_matched"]["n_pairs"] == 81
    # Pairs across the two passes carry the joint model's uncertainty.
    assert r.metrics["truth"]["recovered_from_images"]
    assert r.metrics["truth"]["n_pairs_with_sd"] == 81
    with open(r.pairs_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    pairs = {k: [row[k] for row in rows] for k in ("home", "current", "true_bearing_deg")}
    index_a, index_b = {c: k for k, c in enumerate(ids_a)}, {c: k for k, c in enumerate(ids_b)}
    d = np.array(
        [
            xy_a[index_a[h.split(":", 1)[1]]] - xy_b[index_b[c]]
            for h, c in zip(pairs["home"], pairs["current"], strict=True)
        ]
    )
    truth = np.degrees(np.arctan2(d[:, 0], d[:, 1])) % 360
    diff = (np.array(pairs["true_bearing_deg"], float) - truth + 180) % 360 - 180
    # The joint frame is the first pass's home at the origin, turned: one rotation for all.
    assert np.abs(diff - np.median(diff)).max() < 2.0


def test_fit_check_compares_the_rmse_with_the_positions_accuracy():
    from alvimg.poses import assess_reconstruction

    gx, gy = np.meshgrid(np.arange(4) * 1.5, np.arange(4) * 1.5)
    given = np.column_stack([gx.ravel(), gy.ravel()])
    ids = [f"c{i}" for i in range(16)]
    rng = np.random.default_rng(0)
    noisy = given + rng.normal(0, 0.4, given.shape)  # GPS-like: 0.4 m sd per axis
    reg, settings = np.ones(16, bool), PoseSettings()
    # Against the 1.5 m spacing a 0.55 m RMSE looks like a misfit ...
    plain = assess_reconstruction(ids, noisy, reg, given, settings)
    assert not plain["ok"] and "capture spacing" in plain["problems"][0]
    # ... but it is what 0.4 m positions explain; 0.013 m positions do not explain it.
    sd = np.full(16, 0.4)
    gps = assess_reconstruction(ids, noisy, reg, given, settings, given_sd_m=sd)
    assert gps["ok"], gps["problems"]
    assert 0.5 < gps["fit_rmse_over_position_sd"] < 1.5
    exact = assess_reconstruction(ids, noisy, reg, given, settings, given_sd_m=sd / 30)
    assert not exact["ok"] and "stated accuracy (position_sd)" in exact["problems"][0]


def test_each_pair_bearing_carries_its_uncertainty(finished, grid):
    """bearing_sd.csv, from pycolmap's covariance of the model, is the size of the recovered
    bearings' real errors against the rendered truth (not a bound that cannot fail)."""
    from alvimg.truth import read_bearing_sd_csv

    report = json.loads((finished / "report.json").read_text())
    assert report["truth_uncertainty"]["n_pairs"] == 36
    assert report["truth_uncertainty"]["method"].startswith("pycolmap estimate_ba_covariance")
    sd = read_bearing_sd_csv(finished / "bearing_sd.csv")
    poses = read_poses(finished / "poses.csv")
    ids, xy, _ = truth_of(grid)
    err, sds = [], []
    for a in range(9):
        for b in range(a + 1, 9):
            d_t, d_e = xy[a] - xy[b], poses.xyz[a, :2] - poses.xyz[b, :2]
            e = math.atan2(d_e[0], d_e[1]) - math.atan2(d_t[0], d_t[1])
            err.append(abs(math.degrees(math.remainder(e, 2 * math.pi))))
            sds.append(sd[(ids[a], ids[b])])
    err, sds = np.array(err), np.array(sds)
    assert (sds > 0).all() and (err < 3 * sds).mean() >= 0.9
    # A Gaussian's median |error| is 0.67 sd: the estimate is of the right size.
    assert 0.2 < np.median(err) / np.median(sds) < 2.0, (np.median(err), np.median(sds))


def test_bearing_sd_does_not_depend_on_the_captures_held(finished):
    """The covariance's gauge is minimal (one capture held, the scale free): every pair's
    bearing sd is the same whichever captures are held, in a copy of the model as in the
    model (COLMAP's three-point gauge over-fixes it: for one real model of five frames it
    gave 0.25 deg read back from disk and 84 or 247 deg in memory)."""
    from alvimg.poses.uncertainty import ANCHORS, pair_bearing_sd_deg

    def by_name(rec, order):
        """Each pair's sd keyed by its two image names, the captures numbered in ``order``
        (the first ANCHORS of it are held)."""
        sd = pair_bearing_sd_deg(pycolmap, rec, {n: k for k, n in enumerate(order)}, np.eye(3))
        return {frozenset((order[i], order[j])): v for (i, j), v in sd.items()}

    rec = pycolmap.Reconstruction(finished / "sparse" / "0")  # the dataset frame: z up
    names = sorted(im.name for im in rec.images.values())
    first = by_name(rec, names)
    assert len(first) == 36 and 0 < min(first.values()) and max(first.values()) < 5
    held = names[::-1]  # other captures held
    assert not set(held[:ANCHORS]) & set(names[:ANCHORS])
    for other in (by_name(rec, held), by_name(pycolmap.Reconstruction(rec), held)):
        assert other.keys() == first.keys()
        np.testing.assert_allclose([other[k] for k in first], list(first.values()), rtol=0.03)


def test_mask_and_latitude_band_keep_keypoints_out(grid, tmp_path):
    from PIL import Image

    from alvimg.poses import run_poses

    mask = np.full((64, 128), 255, np.uint8)
    mask[:, :32] = 0  # the left quarter (longitudes -180 to -90 deg) is the camera's body
    Image.fromarray(mask).save(tmp_path / "mask.png")
    settings = PoseSettings(num_threads=1, mask=str(tmp_path / "mask.png"), lat_band_deg=(-40, 40))
    result = run_poses(grid, tmp_path / "poses", settings)
    assert result.registered.all()
    (db,) = (tmp_path / "poses" / "work").glob("*/database.db")
    with pycolmap.Database.open(db) as d:
        xy = np.concatenate([d.read_keypoints(im.image_id)[:, :2] for im in d.read_all_images()])
    width, height = 384, 192
    lat = 90 - (xy[:, 1] / height) * 180
    assert len(xy) > 1000 and np.abs(lat).max() <= 40.5
    assert xy[:, 0].min() >= width / 4 - 1
    # A mask that cannot be read is one clear error naming it.
    from alvimg.errors import AlvimgError

    missing = PoseSettings(num_threads=1, mask=str(tmp_path / "nope.png"))
    with pytest.raises(AlvimgError, match=r"--mask .*nope\.png: cannot read"):
        run_poses(grid, tmp_path / "poses2", missing)


def test_a_second_pass_revisiting_the_first_ones_spots_is_not_a_collapse():
    """Joint reconstruction of two passes down one line (``passes``): pass b stands on every
    other spot of pass a (no parallax), or near it (parallax): a revisit, not a collapse."""
    from alvimg.poses import assess_reconstruction
    from alvimg.poses.similarity import coinciding_pairs

    a = np.column_stack([np.arange(10.0), np.zeros(10)])
    b = a[::2] + [0.004, 0.0]
    xy = np.concatenate([a, b])
    ids = [f"a:{i}" for i in range(10)] + [f"b:{i}" for i in range(5)]
    passes = np.array(["a"] * 10 + ["b"] * 5)
    reg, unknown, settings = np.ones(15, bool), np.full_like(xy, np.nan), PoseSettings()
    # Within a pass the spacing is 1 (a's) and 2 (b's): every b capture coincides with one a.
    pairs = coinciding_pairs(xy, reg, unknown, settings, passes)
    assert pairs == [(2 * k, 10 + k) for k in range(5)]
    still = {p: (0.04, 800) for p in pairs}
    one_frame = assess_reconstruction(ids, xy, reg, unknown, settings, still, passes=passes)
    assert one_frame["ok"], one_frame["problems"]
    assert one_frame["same_spot"] == [[f"a:{2 * k}", f"b:{k}"] for k in range(5)]
    # Taken as one pass, 10 of 15 captures on shared spots is a collapse.
    alone = assess_reconstruction(ids, xy, reg, unknown, settings, still)
    assert not alone["ok"] and "10 of 15 registered captures share a spot" in alone["problems"][0]
    # Near (not on) the first pass's spots, with parallax: still no collapse across passes ...
    moved = {p: (1.5, 800) for p in pairs}
    near = assess_reconstruction(ids, xy, reg, unknown, settings, moved, passes=passes)
    assert near["ok"] and near["same_spot"] == [] and near["collapsed"] == []
    # ... but two captures of one pass that coincide with parallax are one.
    xy[3] = xy[2] + [0.004, 0.0]
    bad = assess_reconstruction(
        ids, xy, reg, unknown, settings, {**moved, (2, 3): (1.5, 800)}, passes=passes
    )
    assert not bad["ok"] and bad["collapsed"] == ["a:2", "a:3"]
    # A pass crowding onto its own spots is still refused, by name.
    crowd = np.concatenate([a, np.repeat(b[:1], 5, axis=0) + np.arange(5)[:, None] * 1e-4])
    flat = {(10 + i, 10 + j): (0.01, 500) for i in range(5) for j in range(i + 1, 5)}
    flat.update({(0, 10 + k): (0.01, 500) for k in range(5)})
    crowded = assess_reconstruction(ids, crowd, reg, unknown, settings, flat, passes=passes)
    assert not crowded["ok"]
    assert "5 of 5 registered captures of b share a spot" in " ".join(crowded["problems"])


def test_panoramas_of_two_sizes_are_read_at_the_largest(tmp_path):
    """Two passes at two resolutions (a joint reconstruction): one size for COLMAP."""
    from PIL import Image

    from alvimg.dataset import load_dataset
    from alvimg.poses import check_images

    rng = np.random.default_rng(3)
    root = tmp_path / "ds"
    (root / "images").mkdir(parents=True)
    for name, width in (("a", 128), ("b", 256), ("c", 128)):
        pixels = rng.integers(0, 255, (width // 2, width, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(root / "images" / f"{name}.png")
    (root / "captures.csv").write_text("image\nimages/a.png\nimages/b.png\nimages/c.png\n")
    size, digests, uniform = check_images(load_dataset(root))
    assert size == (256, 128) and not uniform and len(digests) == 3
    (root / "captures.csv").write_text("image\nimages/a.png\nimages/c.png\n")
    assert check_images(load_dataset(root))[::2] == ((128, 64), True)


def test_a_second_garden_pass_on_the_first_ones_spots_in_one_frame(tmp_path):
    """Real photos: pass A = garden frames 03-06 at 1024 px, pass B = frames 03 and 05 again
    at 768 px under colliding ids (B's frame_01 is A's frame_03). The joint reconstruction
    takes both sizes, puts each of B's captures on its twin's spot (known: the same photo),
    and is not refused as collapsed."""
    import cv2

    from alvimg.cli import cli

    garden = Path(__file__).resolve().parents[1] / "datasets" / "garden_walk"

    def make(name, frames, width):
        root = tmp_path / name
        (root / "images").mkdir(parents=True)
        for i, k in enumerate(frames, 1):
            image = cv2.imread(str(garden / "images" / f"frame_{k:02d}.jpg"))
            small = cv2.resize(image, (width, width // 2), interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(root / "images" / f"frame_{i:02d}.jpg"), small)
        rows = "".join(
            f"frame_{i:02d},images/frame_{i:02d}.jpg\n" for i in range(1, len(frames) + 1)
        )
        (root / "captures.csv").write_text("id,image\n" + rows)
        return root

    a, b = make("pass_a", [3, 4, 5, 6], 1024), make("pass_b", [3, 5], 768)
    out = tmp_path / "ab"
    res = CliRunner().invoke(cli, ["-q", "poses", str(a), str(b), "--out", str(out), *ONE_THREAD])
    assert res.exit_code == 0, res.output
    assert "6/6 captures registered" in res.output
    report = json.loads((out / "report.json").read_text())
    assert report["quality"]["same_spot"] == [
        ["pass_a:frame_01", "pass_b:frame_01"],
        ["pass_a:frame_03", "pass_b:frame_02"],
    ]
    pa, pb = read_poses(out / "pass_a" / "poses.csv"), read_poses(out / "pass_b" / "poses.csv")
    spacing = np.median(np.linalg.norm(np.diff(pa.xyz[:, :2], axis=0), axis=1))
    twin = np.linalg.norm(pb.xyz[:, :2] - pa.xyz[[0, 2], :2], axis=1)
    assert twin.max() < 0.05 * spacing, (twin, spacing)
