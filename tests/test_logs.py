"""Robot log import: bags written here with known images, headings and poses import back exactly."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.cli import cli
from alvimg.conventions import angular_error
from alvimg.dataset import load_dataset
from alvimg.errors import AlvimgError
from alvimg.logs import ImportSettings, as_dataset, detect_kind, import_source, list_topics
from alvimg.logs.bags import BagWriter
from alvimg.logs.common import Subsampler, Track, TrackSampler
from alvimg.logs.headings import (
    compass_from_enu_yaw,
    compass_from_magnetic,
    compass_from_quaternion,
    quaternion_from_compass,
    yaw_from_quaternion,
)

pytest.importorskip("rosbags")

W, H = 128, 64
HEADINGS_DEG = np.array([0.0, 90.0, 180.0, 270.0, 45.0, 300.0])


def textures(n, seed=0, shape=(H, W, 3), dtype=np.uint8):
    rng = np.random.default_rng(seed)
    high = 256 if dtype == np.uint8 else 65536
    return [rng.integers(0, high, shape, dtype=dtype) for _ in range(n)]


def path_xyz(n):
    """A known trajectory: a curve in the floor plane at a fixed height, metres."""
    i = np.arange(n, dtype=float)
    return np.stack([0.5 * i, 0.2 * i**2 - 1.0, np.full(n, 0.3)], axis=1)


def write_log(path, storage, n=6, pose="odometry", t0=100.0, **image_kw):
    images = textures(n)
    xyz = path_xyz(n)
    heading = np.deg2rad(HEADINGS_DEG[:n])
    with BagWriter(path, storage) as bag:
        for i in range(n):
            bag.image("/camera/image", t0 + i, images[i], **image_kw)
            if pose == "odometry":
                bag.odometry("/odom", t0 + i, xyz[i], heading[i])
            elif pose == "pose":
                bag.pose("/pose", t0 + i, xyz[i], heading[i])
            elif pose == "imu+pose":
                bag.imu("/imu", t0 + i, heading[i])
                bag.pose("/pose", t0 + i, xyz[i], heading[i] + 1.0)  # a different heading
    return images, xyz, heading


@pytest.fixture
def warnings_log(caplog):
    """Captured alvimg warnings (the CLI's setup_logging stops propagation to the root logger)."""
    logger = logging.getLogger("alvimg")
    logger.addHandler(caplog.handler)
    with caplog.at_level(logging.WARNING, logger="alvimg"):
        yield caplog
    logger.removeHandler(caplog.handler)


def read_image(ds, i):
    return cv2.imread(str(ds.image_path(i)), cv2.IMREAD_UNCHANGED)


# ---------------------------------------------------------------------------------------------
# REP-103 -> compass
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("yaw_deg", "compass_deg"), [(0, 90), (90, 0), (180, 270), (-90, 180), (270, 180)]
)
def test_enu_yaw_to_compass_at_the_four_compass_points(yaw_deg, compass_deg):
    yaw = np.deg2rad(yaw_deg)
    assert np.rad2deg(compass_from_enu_yaw(yaw)) == pytest.approx(compass_deg, abs=1e-9)
    q = (0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2))
    assert np.rad2deg(compass_from_quaternion(*q)) == pytest.approx(compass_deg % 360, abs=1e-9)


def test_quaternion_round_trip_and_tilt_independence():
    heading = np.deg2rad(np.arange(0, 360, 15.0))
    q = quaternion_from_compass(heading)
    np.testing.assert_allclose(compass_from_quaternion(*q.T), heading, atol=1e-12)
    # A 20 degree roll about the body's forward axis leaves the heading as it is.
    roll = np.deg2rad(20.0)
    yaw = np.deg2rad(30.0)
    # q = q_yaw * q_roll (roll about body x), w last
    qz = np.array([0, 0, np.sin(yaw / 2), np.cos(yaw / 2)])
    qx = np.array([np.sin(roll / 2), 0, 0, np.cos(roll / 2)])
    x1, y1, z1, w1 = qz
    x2, y2, z2, w2 = qx
    prod = (
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
    )
    assert np.rad2deg(yaw_from_quaternion(*prod)) == pytest.approx(30.0, abs=1e-9)


@pytest.mark.parametrize("compass_deg", [0.0, 90.0, 180.0, 270.0])
def test_optical_frame_heading_at_the_four_compass_points(compass_deg):
    """A camera optical frame (x right, y down, z forward) looking along compass bearing theta."""
    from scipy.spatial.transform import Rotation

    looking_north = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # columns: x, y, z in world
    theta = np.deg2rad(compass_deg)
    for tilt_deg in (0.0, -20.0):  # pitched down 20 degrees: same heading
        tilt = Rotation.from_rotvec([np.deg2rad(tilt_deg), 0, 0]).as_matrix()  # about cam x
        world_from_cam = Rotation.from_rotvec([0, 0, -theta]).as_matrix() @ looking_north @ tilt
        q = Rotation.from_matrix(world_from_cam).as_quat()  # x y z w
        got = compass_from_quaternion(*q, forward_axis="z")
        assert np.rad2deg(angular_error(got, theta)) < 1e-9


@pytest.mark.parametrize("compass_deg", [0.0, 90.0, 180.0, 270.0])
def test_magnetometer_heading_at_the_four_compass_points(compass_deg):
    theta = np.deg2rad(compass_deg)
    # Magnetic north seen from a robot with heading theta lies at angle -theta from forward:
    # FLU components (cos theta, sin theta); an FRD sensor sees y negated.
    got = compass_from_magnetic(np.cos(theta), np.sin(theta), "flu")
    assert np.rad2deg(got) == pytest.approx(compass_deg, abs=1e-9)
    got = compass_from_magnetic(np.cos(theta), -np.sin(theta), "frd")
    assert np.rad2deg(got) == pytest.approx(compass_deg, abs=1e-9)
    east = compass_from_magnetic(np.cos(theta), np.sin(theta), "flu", np.deg2rad(10.0))
    assert np.rad2deg(east) == pytest.approx((compass_deg + 10.0) % 360, abs=1e-9)


# ---------------------------------------------------------------------------------------------
# Pairing and subsampling
# ---------------------------------------------------------------------------------------------
def test_track_interpolation_unwraps_heading_and_respects_tolerance():
    track = Track("test")
    for t, h, x in [(0.0, 350.0, 0.0), (1.0, 10.0, 2.0), (2.0, 30.0, 4.0)]:
        track.add(t, np.deg2rad(h), (x, 0.0, 0.0))
    sample = TrackSampler(track, "interpolate", tolerance_s=0.6)
    heading, xyz = sample([0.5, 1.25, 2.5, 3.0])
    np.testing.assert_allclose(np.rad2deg(heading[:3]), [0.0, 15.0, 30.0], atol=1e-9)
    np.testing.assert_allclose(xyz[:3, 0], [1.0, 2.5, 4.0])
    assert np.isnan(heading[3]) and np.isnan(xyz[3]).all()  # 1 s from the last sample
    heading, _ = TrackSampler(track, "nearest", 0.6)([0.4, 0.6])
    np.testing.assert_allclose(np.rad2deg(heading), [350.0, 10.0], atol=1e-9)


def test_subsampler_by_time_and_distance():
    sub = Subsampler(every_s=1.0, every_m=0.0)
    kept = [t for t in np.arange(0, 3.01, 0.25) if sub.offer(t, (0, 0, 0))]
    np.testing.assert_allclose(kept, [0, 1, 2, 3])
    sub = Subsampler(every_s=0.0, every_m=1.0)
    xs = [0.0, 0.4, 0.8, 1.2, 1.3, 2.3, np.nan, 3.0]
    kept = [i for i, x in enumerate(xs) if sub.offer(float(i), (x, 0.0, 0.0))]
    assert kept == [0, 3, 5]  # unknown positions add no distance; 2.3 -> 3.0 is 0.7 m


# ---------------------------------------------------------------------------------------------
# Bags
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("storage", "name", "pose", "source"),
    [
        ("ros1", "run.bag", "odometry", "odometry"),
        ("sqlite3", "run2", "pose", "pose"),
        ("mcap", "run3", "imu+pose", "imu"),
    ],
)
def test_bag_round_trip_is_exact(tmp_path, storage, name, pose, source):
    images, xyz, heading = write_log(tmp_path / name, storage, pose=pose)
    settings = ImportSettings(heading_topic="/imu") if pose == "imu+pose" else None
    assert detect_kind(tmp_path / name) == "rosbag"
    ds = load_dataset(import_source(tmp_path / name, tmp_path / "out", settings))
    assert len(ds) == len(images)
    assert ds.meta.heading_source == source
    np.testing.assert_allclose(ds.heading_deg, np.rad2deg(heading), atol=1e-6)
    np.testing.assert_allclose(np.stack([ds.x, ds.y, ds.z], 1), xyz, atol=1e-9)
    np.testing.assert_allclose(ds.t, 100.0 + np.arange(len(images)))
    for i, image in enumerate(images):
        np.testing.assert_array_equal(read_image(ds, i), image)


def test_bare_db3_and_mcap_files_import(tmp_path):
    for storage in ("sqlite3", "mcap"):
        write_log(tmp_path / storage, storage, n=2)
        bare = next((tmp_path / storage).glob("*.db3" if storage == "sqlite3" else "*.mcap"))
        ds = load_dataset(import_source(bare, tmp_path / f"out_{storage}"))
        np.testing.assert_allclose(ds.heading_deg, [0.0, 90.0], atol=1e-6)


@pytest.mark.parametrize(
    ("encoding", "shape", "dtype", "to_bgr"),
    [
        ("rgb8", (H, W, 3), np.uint8, cv2.COLOR_RGB2BGR),
        ("mono8", (H, W), np.uint8, None),
        ("mono16", (H, W), np.uint16, None),
        ("bgra8", (H, W, 4), np.uint8, None),
        ("rgba8", (H, W, 4), np.uint8, cv2.COLOR_RGBA2BGRA),
    ],
)
def test_raw_encodings(tmp_path, encoding, shape, dtype, to_bgr):
    image = textures(1, 3, shape, dtype)[0]
    with BagWriter(tmp_path / "b", "sqlite3") as bag:
        bag.image("/cam", 1.0, image, encoding=encoding)
    ds = load_dataset(import_source(tmp_path / "b", tmp_path / "out"))
    expected = image if to_bgr is None else cv2.cvtColor(image, to_bgr)
    got = read_image(ds, 0)
    assert got.dtype == dtype
    np.testing.assert_array_equal(got, expected)


def test_compressed_images_keep_their_bytes(tmp_path):
    image = textures(1, 4)[0]
    with BagWriter(tmp_path / "b.bag", "ros1") as bag:
        bag.image("/cam/compressed", 1.0, image, compressed="png")
        bag.image("/cam/compressed", 2.0, image, compressed="jpeg")
    ds = load_dataset(import_source(tmp_path / "b.bag", tmp_path / "out"))
    assert [Path(p).suffix for p in ds.images] == [".png", ".jpg"]
    np.testing.assert_array_equal(read_image(ds, 0), image)
    jpeg = cv2.imencode(".jpg", image)[1].tobytes()
    assert ds.image_path(1).read_bytes() == jpeg


def test_pairing_interpolates_between_pose_samples_and_uses_bag_time(tmp_path):
    """Odometry at 1 Hz half a second off the images; image stamps are zero (bag time used)."""
    images = textures(3)
    with BagWriter(tmp_path / "b", "mcap") as bag:
        for i, h in enumerate([340.0, 20.0, 60.0, 100.0]):
            bag.odometry("/odom", 9.5 + i, (float(i), 0.0, 0.0), np.deg2rad(h))
        for i in range(3):
            bag.image("/cam", 10.0 + i, images[i], zero_stamp=True)
    ds = load_dataset(
        import_source(tmp_path / "b", tmp_path / "a", ImportSettings(tolerance_s=0.5))
    )
    np.testing.assert_allclose(ds.t, [10.0, 11.0, 12.0])
    np.testing.assert_allclose(ds.heading_deg, [0.0, 40.0, 80.0], atol=1e-6)
    np.testing.assert_allclose(ds.x, [0.5, 1.5, 2.5], atol=1e-9)
    near = load_dataset(
        import_source(
            tmp_path / "b", tmp_path / "n", ImportSettings(tolerance_s=0.5, pairing="nearest")
        )
    )
    np.testing.assert_allclose(near.heading_deg, [340.0, 20.0, 60.0], atol=1e-6)


def test_magnetometer_heading_and_separate_position_topic(tmp_path):
    images, xyz, heading = textures(4), path_xyz(4), np.deg2rad(HEADINGS_DEG[:4])
    with BagWriter(tmp_path / "b", "sqlite3") as bag:
        for i in range(4):
            bag.image("/cam", float(i), images[i])
            bag.magnetic("/mag", float(i), heading[i])
            bag.odometry("/odom", float(i), xyz[i], 0.0)
    settings = ImportSettings(heading_topic="/mag", position_topic="/odom", declination_deg=5.0)
    ds = load_dataset(import_source(tmp_path / "b", tmp_path / "out", settings))
    assert ds.meta.heading_source == "magnetometer"
    np.testing.assert_allclose(ds.heading_deg, (HEADINGS_DEG[:4] + 5.0) % 360, atol=1e-6)
    np.testing.assert_allclose(ds.x, xyz[:, 0])


def test_subsampling_by_time_and_distance_in_a_bag(tmp_path):
    write_log(tmp_path / "b", "sqlite3", n=6)  # x = 0.5 i, y = 0.2 i^2 - 1
    ds = load_dataset(import_source(tmp_path / "b", tmp_path / "t", ImportSettings(every_s=2.0)))
    assert ds.ids == ["frame_000000", "frame_000002", "frame_000004"]
    ds = load_dataset(import_source(tmp_path / "b", tmp_path / "d", ImportSettings(every_m=1.5)))
    xyz = path_xyz(6)
    step = np.linalg.norm(np.diff(xyz, axis=0), axis=1)  # 0.54, 0.78, 1.08, 1.49, 1.89
    assert step[0] + step[1] < 1.5 <= step[0] + step[1] + step[2]
    assert ds.ids == ["frame_000000", "frame_000003", "frame_000005"]


def test_rerun_resumes_and_a_finished_import_is_skipped(tmp_path, monkeypatch):
    images, _, _ = write_log(tmp_path / "b", "sqlite3", n=4)
    import alvimg.logs.common as common

    real = common.atomic_path

    def failing(path, suffix=None):  # the run is interrupted while writing the third frame
        if Path(path).name == "frame_000002.png":
            raise KeyboardInterrupt
        return real(path, suffix)

    monkeypatch.setattr(common, "atomic_path", failing)
    with pytest.raises(KeyboardInterrupt):
        import_source(tmp_path / "b", tmp_path / "out")
    monkeypatch.setattr(common, "atomic_path", real)
    written = sorted((tmp_path / "out" / "images").glob("*.png"))
    # Writer threads may finish frames queued after the failing one; the failed one is absent.
    assert 2 <= len(written) <= 3 and not (tmp_path / "out/images/frame_000002.png").exists()
    mtimes = [p.stat().st_mtime_ns for p in written]
    ds = load_dataset(import_source(tmp_path / "b", tmp_path / "out"))
    assert len(ds) == 4
    assert [p.stat().st_mtime_ns for p in written] == mtimes  # not rewritten
    csv_mtime = (tmp_path / "out" / "captures.csv").stat().st_mtime_ns
    import_source(tmp_path / "b", tmp_path / "out")
    assert (tmp_path / "out" / "captures.csv").stat().st_mtime_ns == csv_mtime
    with pytest.raises(AlvimgError, match="other settings"):
        import_source(tmp_path / "b", tmp_path / "out", ImportSettings(every_s=1.0))
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("mine")
    with pytest.raises(AlvimgError, match="not empty"):
        import_source(tmp_path / "b", tmp_path / "other")


def test_as_dataset_imports_once_into_the_cache(tmp_path):
    write_log(tmp_path / "b.bag", "ros1", n=2)
    first = as_dataset(tmp_path / "b.bag", tmp_path / "cache")
    assert first.parent == tmp_path / "cache" and len(load_dataset(first)) == 2
    mtime = (first / "captures.csv").stat().st_mtime_ns
    assert as_dataset(tmp_path / "b.bag", tmp_path / "cache") == first
    assert (first / "captures.csv").stat().st_mtime_ns == mtime
    assert as_dataset(first, tmp_path / "elsewhere") == first  # a dataset is used as is


# ---------------------------------------------------------------------------------------------
# Bad bags: clear errors and warnings
# ---------------------------------------------------------------------------------------------
def test_bag_without_image_topic(tmp_path):
    with BagWriter(tmp_path / "b", "sqlite3") as bag:
        bag.odometry("/odom", 1.0, (0, 0, 0), 0.0)
    with pytest.raises(AlvimgError, match=r"no sensor_msgs/Image .*topics are /odom"):
        import_source(tmp_path / "b", tmp_path / "out")
    assert not (tmp_path / "out").exists()  # nothing half-made left behind
    result = CliRunner().invoke(cli, ["import", str(tmp_path / "b"), str(tmp_path / "out2")])
    assert result.exit_code == 2 and "error:" in result.output
    assert "Traceback" not in result.output


def test_unknown_encoding(tmp_path):
    with BagWriter(tmp_path / "b.bag", "ros1") as bag:
        bag.image("/cam", 1.0, np.zeros((H, W * 2), np.uint8), encoding="yuv422")
    with pytest.raises(AlvimgError, match=r"/cam: image encoding 'yuv422' is not supported"):
        import_source(tmp_path / "b.bag", tmp_path / "out")


def test_several_image_topics_need_a_choice(tmp_path):
    with BagWriter(tmp_path / "b", "mcap") as bag:
        bag.image("/left", 1.0, textures(1)[0])
        bag.image("/right", 1.0, textures(1)[0])
    with pytest.raises(AlvimgError, match="several image topics.*--image-topic"):
        import_source(tmp_path / "b", tmp_path / "out")
    ds = load_dataset(
        import_source(tmp_path / "b", tmp_path / "o", ImportSettings(image_topic="/right"))
    )
    assert len(ds) == 1
    with pytest.raises(AlvimgError, match="no topic '/middle'"):
        import_source(tmp_path / "b", tmp_path / "o2", ImportSettings(image_topic="/middle"))


def test_missing_headings_warn_and_leave_the_column_empty(tmp_path, warnings_log):
    images = textures(3)
    with BagWriter(tmp_path / "b", "sqlite3") as bag:
        for i in range(3):
            bag.image("/cam", float(i), images[i])
        bag.imu("/imu", 0.0, np.deg2rad(90.0))
        bag.imu("/imu", 1.0, None)  # "no orientation"
        # nothing near t = 2
    ds = load_dataset(
        import_source(tmp_path / "b", tmp_path / "out", ImportSettings(tolerance_s=0.05))
    )
    np.testing.assert_allclose(ds.heading_deg[0], 90.0, atol=1e-6)
    assert np.isnan(ds.heading_deg[1:]).all()
    text = warnings_log.text
    assert "have no orientation" in text and "2 of 3 frames have no heading" in text

    with BagWriter(tmp_path / "c", "sqlite3") as bag:
        bag.image("/cam", 0.0, images[0])
    warnings_log.clear()
    ds = load_dataset(import_source(tmp_path / "c", tmp_path / "out_c"))
    assert np.isnan(ds.heading_deg).all() and "headings left empty" in warnings_log.text
    with pytest.raises(AlvimgError, match="every_m=1.0 needs positions"):
        import_source(tmp_path / "c", tmp_path / "out_d", ImportSettings(every_m=1.0))


@pytest.mark.parametrize(
    "field, value",
    [
        ("pairing", "cubic"),
        ("tolerance_s", -1.0),
        ("every_m", float("nan")),
        ("forward_axis", "y"),
        ("magnetometer_frame", "ned"),
        ("projection", "fisheye"),
    ],
)
def test_import_settings_refuse_bad_values(field, value):
    with pytest.raises(AlvimgError, match=f"{value!r}" if isinstance(value, str) else field):
        ImportSettings(**{field: value})


def test_not_a_log(tmp_path):
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(AlvimgError, match="not a recognised log"):
        import_source(tmp_path / "x.txt", tmp_path / "out")
    (tmp_path / "broken.bag").write_bytes(b"not a bag at all")
    with pytest.raises(AlvimgError, match="cannot read as a ROS bag"):
        import_source(tmp_path / "broken.bag", tmp_path / "out")


# ---------------------------------------------------------------------------------------------
# bob_robotics ImageDatabase
# ---------------------------------------------------------------------------------------------
def write_bob_database(root: Path, kind: str, n: int = 4):
    """A database as bob_robotics writes it: ', '-separated CSV, OpenCV FileStorage YAML."""
    root.mkdir()
    images = textures(n, 7)
    xyz_mm = np.round(path_xyz(n) * 1000.0)
    bob_heading = np.array([0.0, 90.0, -90.0, 180.0, 30.0][:n])  # clockwise from +y
    grid = (
        "   grid:\n      beginAtMM: [ 0., -1000., 300. ]\n"
        "      separationMM: [ 500., 500., 0. ]\n      size: [ 4, 1, 1 ]\n"
    )
    (root / "database_metadata.yaml").write_text(
        "%YAML:1.0\n---\nmetadata:\n"
        f"   type: {kind}\n"
        "   camera:\n      name: pixpro_usb\n"
        f"      resolution: [ {W}, {H} ]\n      isPanoramic: 1\n"
        + (grid if kind == "grid" else "")
        + "   needsUnwrapping: 0\n   isGreyscale: 0\n"
    )
    header = ["X [mm]", "Y [mm]", "Z [mm]", "Heading [degrees]", "Filename"]
    header += ["Grid X", "Grid Y", "Grid Z"] if kind == "grid" else ["Timestamp [ms]"]
    lines = [", ".join(header)]
    for i in range(n):
        name = (
            f"image_{int(xyz_mm[i, 0]):+07d}_{int(xyz_mm[i, 1]):+07d}_{int(xyz_mm[i, 2]):+07d}.png"
            if kind == "grid"
            else f"image_{i:05d}.png"
        )
        cv2.imwrite(str(root / name), images[i])
        cells = [f"{v:g}" for v in xyz_mm[i]] + [f"{bob_heading[i]:g}", name]
        cells += [str(i), "0", "0"] if kind == "grid" else [str(250 * i)]
        lines.append(", ".join(cells))
    (root / "database_entries.csv").write_text("\n".join(lines) + "\n")
    return images, xyz_mm / 1000.0, bob_heading


@pytest.mark.parametrize("kind", ["route", "grid"])
def test_bob_database_round_trip(tmp_path, kind):
    images, xyz, bob_heading = write_bob_database(tmp_path / "db", kind)
    assert detect_kind(tmp_path / "db") == "bob"
    ds = load_dataset(import_source(tmp_path / "db", tmp_path / "out"))
    np.testing.assert_allclose(np.stack([ds.x, ds.y, ds.z], 1), xyz, atol=1e-9)
    # Default convention, bob_robotics' own: the heading is already a compass heading.
    np.testing.assert_allclose(ds.heading_deg, bob_heading % 360, atol=1e-9)
    for i, image in enumerate(images):
        np.testing.assert_array_equal(read_image(ds, i), image)
    assert ds.meta.provenance["bob_metadata"]["type"] == kind
    assert ds.meta.provenance["bob_metadata"]["camera"]["resolution"] == [W, H]
    if kind == "grid":
        assert ds.meta.provenance["bob_metadata"]["grid"]["size"] == [4, 1, 1]
        assert ds.extra["Grid X"] == ["0", "1", "2", "3"]
        assert ds.ids[1] == "image_+000500_-000800_+000300"
    else:
        np.testing.assert_allclose(ds.t, [0.0, 0.25, 0.5, 0.75])
        assert ds.extra["Timestamp [ms]"] == ["0", "250", "500", "750"]
    # Another convention: 0 faces +x (east, compass 90), counter-clockwise (REP-103 style).
    rep103 = ImportSettings(bob_heading_zero_deg=90.0, bob_heading_clockwise=False)
    ds = load_dataset(import_source(tmp_path / "db", tmp_path / "out2", rep103))
    np.testing.assert_allclose(ds.heading_deg, (90.0 - bob_heading) % 360, atol=1e-9)


def test_bob_video_database(tmp_path):
    """A route recorded as one video: rows name frames; the video is decoded once, in order."""
    root = tmp_path / "db"
    root.mkdir()
    writer = cv2.VideoWriter(str(root / "route.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    levels = [20, 70, 120, 170, 220]
    for level in levels:
        writer.write(np.full((H, W, 3), level, np.uint8))
    writer.release()
    (root / "database_metadata.yaml").write_text(
        "%YAML:1.0\n---\nmetadata:\n   type: route\n   videoFile: route.avi\n"
        "   frameRate: 10\n   needsUnwrapping: 0\n"
    )
    lines = ["X [mm], Y [mm], Z [mm], Heading [degrees], Frame"]
    lines += [f"{100 * i}, 0, 0, {10 * i}, {i}" for i in (0, 2, 4)]  # every other frame
    (root / "database_entries.csv").write_text("\n".join(lines) + "\n")
    ds = load_dataset(import_source(root, tmp_path / "out"))
    assert ds.ids == ["frame_000000", "frame_000002", "frame_000004"]
    np.testing.assert_allclose(ds.x, [0.0, 0.2, 0.4])
    np.testing.assert_allclose(ds.heading_deg, [0.0, 20.0, 40.0])
    means = [read_image(ds, i).mean() for i in range(3)]
    np.testing.assert_allclose(means, [20, 120, 220], atol=3)  # MJPG is lossy


@pytest.mark.parametrize("cell", ["", "nan", "2.5", "-1"])
def test_bob_video_database_bad_frame_number(tmp_path, cell):
    """A Frame cell that names no video frame is a one-line error naming file, line and cell."""
    root = tmp_path / "db"
    root.mkdir()
    (root / "database_metadata.yaml").write_text(
        "%YAML:1.0\n---\nmetadata:\n   type: route\n   videoFile: route.avi\n"
    )
    (root / "database_entries.csv").write_text(
        f"X [mm], Y [mm], Z [mm], Heading [degrees], Frame\n0, 0, 0, 0, 0\n0, 0, 0, 0, {cell}\n"
    )
    with pytest.raises(AlvimgError, match=rf"database_entries.csv: line 3: Frame='{cell}'"):
        import_source(root, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_bob_database_missing_column(tmp_path):
    (tmp_path / "db").mkdir()
    (tmp_path / "db" / "database_entries.csv").write_text("X [mm], Y [mm], Filename\n0, 0, a.png\n")
    with pytest.raises(AlvimgError, match=r"database_entries.csv: missing column\(s\)"):
        import_source(tmp_path / "db", tmp_path / "out")


# ---------------------------------------------------------------------------------------------
# TUM and EuRoC sequences
# ---------------------------------------------------------------------------------------------
def test_tum_sequence(tmp_path):
    root = tmp_path / "tum"
    (root / "rgb").mkdir(parents=True)
    images, xyz = textures(3, 9), path_xyz(4)
    heading = np.deg2rad([0.0, 90.0, 180.0, 270.0])
    q = quaternion_from_compass(heading)  # x y z w
    lines = ["# color images", "# timestamp filename"]
    for i in range(3):
        t = 1305031102.0 + i + 0.5
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), images[i])
        lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    gt = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    for i in range(4):
        gt.append(" ".join(f"{v:.9f}" for v in [1305031102.0 + i, *xyz[i], *q[i]]))
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    assert detect_kind(root) == "tum"
    assert [t.count for t in list_topics(root)] == [3, 4]
    ds = load_dataset(import_source(root, tmp_path / "out", ImportSettings(tolerance_s=0.5)))
    np.testing.assert_allclose(ds.heading_deg, [45.0, 135.0, 225.0], atol=1e-6)
    np.testing.assert_allclose(ds.x, (xyz[:3, 0] + xyz[1:, 0]) / 2, atol=1e-6)
    np.testing.assert_array_equal(read_image(ds, 2), images[2])


def test_euroc_sequence(tmp_path):
    mav = tmp_path / "seq" / "mav0"
    (mav / "cam0" / "data").mkdir(parents=True)
    (mav / "state_groundtruth_estimate0").mkdir()
    images, xyz = textures(3, 11), path_xyz(3)
    heading = np.deg2rad([10.0, 100.0, 350.0])
    q = quaternion_from_compass(heading)
    t_ns = 1403636579763555584 + np.arange(3) * 50_000_000
    cam = ["#timestamp [ns],filename"]
    gt = [
        "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
        "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1]"
    ]
    for i in range(3):
        cv2.imwrite(str(mav / "cam0" / "data" / f"{t_ns[i]}.png"), images[i])
        cam.append(f"{t_ns[i]},{t_ns[i]}.png")
        gt.append(
            ",".join(
                [
                    str(t_ns[i]),
                    *(f"{v:.9f}" for v in xyz[i]),
                    *(f"{v:.12f}" for v in (q[i, 3], q[i, 0], q[i, 1], q[i, 2])),
                    "0",
                ]
            )
        )
    (mav / "cam0" / "data.csv").write_text("\n".join(cam) + "\n")
    (mav / "state_groundtruth_estimate0" / "data.csv").write_text("\n".join(gt) + "\n")
    assert detect_kind(tmp_path / "seq") == "euroc"
    ds = load_dataset(import_source(tmp_path / "seq", tmp_path / "out"))
    np.testing.assert_allclose(ds.heading_deg, [10.0, 100.0, 350.0], atol=1e-6)
    np.testing.assert_allclose(np.stack([ds.x, ds.y, ds.z], 1), xyz, atol=1e-6)
    assert ds.ids[0] == str(t_ns[0])
    np.testing.assert_array_equal(read_image(ds, 1), images[1])


@pytest.mark.parametrize("kind", ["tum", "euroc"])
def test_sequence_bad_timestamp_names_file_and_line(tmp_path, kind):
    root = tmp_path / "seq"
    if kind == "tum":
        (root / "rgb").mkdir(parents=True)
        cv2.imwrite(str(root / "rgb" / "a.png"), textures(1, 3)[0])
        table = root / "rgb.txt"
        table.write_text("# timestamp filename\n1.5 rgb/a.png\n2.x rgb/a.png\n")
    else:
        (root / "mav0" / "cam0" / "data").mkdir(parents=True)
        cv2.imwrite(str(root / "mav0" / "cam0" / "data" / "a.png"), textures(1, 3)[0])
        table = root / "mav0" / "cam0" / "data.csv"
        table.write_text("#timestamp [ns],filename\n100,a.png\n1.5e9,a.png\n")
    with pytest.raises(AlvimgError, match=rf"{table.name}: line 3: .* not all numbers"):
        import_source(root, tmp_path / "out")


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
def test_cli_import_and_list(tmp_path):
    write_log(tmp_path / "run.bag", "ros1", n=3)
    runner = CliRunner()
    result = runner.invoke(cli, ["import", str(tmp_path / "run.bag"), "--list"])
    assert result.exit_code == 0, result.output
    assert "/camera/image\tsensor_msgs/msg/Image\t3\timage" in result.output
    assert "/odom\tnav_msgs/msg/Odometry\t3\theading+position" in result.output
    result = runner.invoke(
        cli,
        ["import", str(tmp_path / "run.bag"), "-o", str(tmp_path / "ds"), "--heading-offset", "90"],
    )
    assert result.exit_code == 0, result.output
    assert "3 frames, 3 with heading, 3 with position" in result.output
    assert "deprecated" not in result.output
    # The spelling before 0.2, OUT as a second argument, still works with one warning line.
    old = runner.invoke(cli, ["import", str(tmp_path / "run.bag"), str(tmp_path / "ds_old")])
    assert old.exit_code == 0, old.output
    assert "warning: a second argument OUT is deprecated; use -o/--out OUT" in old.output
    assert len(load_dataset(tmp_path / "ds_old")) == 3
    ds = load_dataset(tmp_path / "ds")
    np.testing.assert_allclose(ds.heading_deg, (HEADINGS_DEG[:3] + 90) % 360, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# A rendered dataset, through a bag and back; evaluate reads the bag directly
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rendered(office_dataset):
    return load_dataset(office_dataset(nx=2, ny=2, width=128))


@pytest.mark.parametrize("storage", ["ros1", "sqlite3", "mcap"])
def test_rendered_dataset_through_a_bag_is_exact(rendered, tmp_path, storage):
    from alvimg.logs.bags import write_dataset_bag

    bag = write_dataset_bag(
        rendered,
        tmp_path / ("b.bag" if storage == "ros1" else "b"),
        storage,
        heading_column="heading_true",
    )
    ds = load_dataset(import_source(bag, tmp_path / "out"))
    truth = np.array([float(v) for v in rendered.extra["heading_true"]])
    assert len(ds) == len(rendered)
    np.testing.assert_allclose(ds.heading_deg, truth, atol=1e-6)
    for a, b in ((ds.x, rendered.x), (ds.y, rendered.y), (ds.z, rendered.z)):
        np.testing.assert_allclose(a, b, atol=1e-9)
    for i in range(len(ds)):
        assert ds.image_path(i).read_bytes() == rendered.image_path(i).read_bytes()


def test_dataset_bag_needs_an_existing_heading_column(rendered, tmp_path):
    from alvimg.logs.bags import write_dataset_bag

    with pytest.raises(AlvimgError, match=r"captures.csv: no column 'heading_gt'.*heading_true"):
        write_dataset_bag(rendered, tmp_path / "b.bag", "ros1", heading_column="heading_gt")
    assert not (tmp_path / "b.bag").exists()


def test_evaluate_accepts_a_bag(rendered, tmp_path, monkeypatch, stage_cache):
    from alvimg.logs.bags import write_dataset_bag

    bag = write_dataset_bag(rendered, tmp_path / "grid.bag", "ros1")
    monkeypatch.chdir(tmp_path)
    args = ["evaluate", str(bag), "--workers", "1", "--no-figures", "-o", str(tmp_path / "ev")]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert "grid: 4 captures" in result.output
    # Imported once into the stage cache (the user's cache folder: here the test's own).
    imported = list((stage_cache / "imports").iterdir())
    assert len(imported) == 1 and (imported[0] / "captures.csv").is_file()
    assert not (tmp_path / ".alvimg_cache").exists()
