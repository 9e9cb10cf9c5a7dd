"""The online homing agent and replay, against rendered panoramas with exact poses."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

import alvimg.online as online
from alvimg.cli import cli
from alvimg.conventions import angular_error, compass_from_xy
from alvimg.dataset import load_dataset
from alvimg.errors import AlvimgError
from alvimg.online import HomingAgent, OnlineSettings
from alvimg.replay import replay


@pytest.fixture(scope="module")
def office(office):
    """conftest's 3 x 3 grid (0.5 m, 256 x 128, random headings, 2 deg compass noise), loaded."""
    return load_dataset(office)


def true_heading_rad(ds):
    return np.deg2rad([float(v) for v in ds.extra["heading_true"]])


def true_bearing(ds, home, i):
    return float(compass_from_xy(ds.x[home] - ds.x[i], ds.y[home] - ds.y[i]))


@pytest.mark.parametrize("align", ["compass", "features"])
def test_agent_points_home_on_a_rendered_grid(office, align):
    h = office.index(office.meta.home)
    heading = np.deg2rad(office.heading_deg)
    agent = HomingAgent(
        office.image_path(h), heading[h], office.projection, OnlineSettings(align=align)
    )
    truth_h = true_heading_rad(office)
    errors = []
    for i in range(len(office)):
        if i == h:
            continue
        image = cv2.imread(str(office.image_path(i)))  # arrays (BGR) as a robot passes them
        r = agent.home_direction(image, heading[i])
        assert r.align == align and r.n_home_features == len(agent.home_features)
        errors.append(np.rad2deg(angular_error(r.bearing_world_rad, true_bearing(office, h, i))))
        # Robot frame = world frame minus the current heading the agent used.
        used_heading = heading[h] + r.delta_rad
        assert (
            np.rad2deg(angular_error(r.bearing_robot_rad + used_heading, r.bearing_world_rad))
            < 1e-6
        )
        if align == "features":
            # The recovered rotation matches the true heading difference.
            true_delta = truth_h[i] - truth_h[h]
            assert np.rad2deg(angular_error(r.delta_rad, true_delta)) < 2.0
            assert 0.3 < r.confidence <= 1.0 and r.n_inliers >= 12
    errors = np.array(errors)
    # Measured on this grid with the default alv_layout: mean 2.5 deg (compass), 2.3 deg
    # (features), max 4.3 deg (alv_matched: 5.5 and 4.6, max 12).
    assert errors.mean() < 6.0 and errors.max() < 15.0, errors


def test_rotation_only_is_recovered_and_gives_no_direction(office):
    """The same place seen after turning: a column roll of k pixels is a turn of -k * 360/W,
    and with no parallax there is no direction to home in, whatever the method."""
    home = cv2.imread(str(office.image_path(0)), cv2.IMREAD_GRAYSCALE)
    width = home.shape[1]
    k = 37
    current = np.roll(home, k, axis=1)
    expected = -k * 2 * np.pi / width
    for method in ("alv_layout", "alv_matched", "alv", "hiss", "epipolar", "min_warping"):
        settings = OnlineSettings(align="features", method=method)
        r = HomingAgent(home, np.deg2rad(10.0), settings=settings).home_direction(current)
        assert np.rad2deg(angular_error(r.delta_rad, expected)) < 0.3
        assert np.rad2deg(r.heading_rad) == pytest.approx((10.0 - k * 360 / width) % 360, abs=0.3)
        assert r.confidence > 0.9
        assert r.no_direction == "no parallax: a pure rotation", (method, r.no_direction)
        assert r.parallax_t2 < online.PARALLAX_T2 and np.isnan(r.bearing_robot_rad)
        line = r.line()
        assert line.startswith("home: no direction (no parallax: a pure rotation)"), line
        turned = float(line.split("turned ")[1].split("°")[0])
        assert turned == pytest.approx(np.rad2deg(expected), abs=0.3), line
    visual = HomingAgent(home, settings=OnlineSettings(align="visual")).home_direction(current)
    assert visual.align == "visual"
    assert np.rad2deg(angular_error(visual.delta_rad, expected)) < 0.5


@pytest.mark.parametrize("align", ["compass", "features"])
def test_views_at_two_places_show_parallax_and_method_fields(office, align):
    """Every pair of grid captures (0.5 to 1.4 m apart) passes the parallax test, and the
    line carries |ALV| for the ALV methods only."""
    h = office.index(office.meta.home)
    heading = np.deg2rad(office.heading_deg)
    lines = {}
    for method in ("alv_matched", "epipolar"):
        agent = HomingAgent(
            office.image_path(h),
            heading[h],
            office.projection,
            OnlineSettings(align=align, method=method),
        )
        for i in range(len(office)):
            if i == h:
                continue
            r = agent.home_direction(office.image_path(i), heading[i])
            assert r.has_direction and r.parallax_t2 > 3 * online.PARALLAX_T2, (i, r)
            lines[method] = r.line()
    assert "|ALV|" in lines["alv_matched"] and "|ALV|" not in lines["epipolar"]
    for line in lines.values():
        assert "(world)" in line and "turned " in line and "matches " in line, line


def test_one_feature_extraction_per_call(office, monkeypatch):
    calls = {"n": 0}
    real = online.extract_features

    def counting(*args, **kwargs):
        calls["n"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(online, "extract_features", counting)
    agent = HomingAgent(office.image_path(4), 0.0, office.projection)
    assert calls["n"] == 1
    for i in (0, 1, 2):
        agent.home_direction(office.image_path(i), 0.5)
    assert calls["n"] == 4


def test_agent_input_errors(office):
    agent = HomingAgent(
        office.image_path(4), None, office.projection, OnlineSettings(align="compass")
    )
    with pytest.raises(AlvimgError, match="align=compass needs the home heading"):
        agent.home_direction(office.image_path(0), 0.0)
    with pytest.raises(AlvimgError, match="aspect"):
        agent.home_direction(np.zeros((100, 100), np.uint8))
    with pytest.raises(AlvimgError, match="method='nope'"):
        OnlineSettings(method="nope")


def test_cli_home_one_line_and_json(office):
    runner = CliRunner()
    h, i = office.index(office.meta.home), 0
    args = [
        "home",
        str(office.image_path(h)),
        str(office.image_path(i)),
        "--heading",
        f"{office.heading_deg[i]}",
        "--home-heading",
        f"{office.heading_deg[h]}",
    ]
    result = runner.invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert result.output.count("\n") == 1 and "(world)" in result.output
    result = runner.invoke(cli, [*args, "--json"])
    data = json.loads(result.output)
    truth = np.rad2deg(true_bearing(office, h, i))
    assert abs((data["bearing_world_deg"] - truth + 180) % 360 - 180) < 15
    assert data["align"] == "compass" and data["n_features"] > 50
    result = runner.invoke(
        cli, ["home", str(office.image_path(h)), str(office.image_path(i)), "--align", "compass"]
    )
    assert result.exit_code == 2 and "error: align=compass needs" in result.output


def test_replay_a_bag_of_the_rendered_grid(office, tmp_path):
    """Replay on a ROS 2 bag written from the dataset (imported on the fly) and on the dataset."""
    pytest.importorskip("rosbags")
    from alvimg.logs.bags import write_dataset_bag

    bag = write_dataset_bag(office, tmp_path / "grid_bag", "mcap")
    out = tmp_path / "replay"
    # One worker: a process pool forked after this process ran OpenCV's thread pool (the
    # renderer) can deadlock in the children.
    result = CliRunner().invoke(
        cli, ["replay", str(bag), "--home", "4", "-o", str(out), "--workers", "1"]
    )
    assert result.exit_code == 0, result.output
    assert "9 frames homed to frame_000004" in result.output
    with open(out / "homing.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 9 and rows[4]["error_deg"] == ""  # the home itself has no error
    errors = np.array([float(r["error_deg"]) for r in rows if r["error_deg"]])
    assert len(errors) == 8 and errors.mean() < 10.0
    truth = [np.rad2deg(true_bearing(office, 4, i)) for i in range(9) if i != 4]
    got = [float(r["true_bearing_deg"]) for r in rows if r["true_bearing_deg"]]
    np.testing.assert_allclose(got, truth, atol=1e-3)
    assert (out / "homing.png").stat().st_size > 10_000
    # The same frames from the dataset folder itself give the same directions.
    direct = replay(office.root, office.meta.home, tmp_path / "direct", plot=False, workers=1)
    with open(direct.csv_path, newline="") as fh:
        rows_direct = list(csv.DictReader(fh))
    # At home the homing vector is zero: no direction (an empty cell), in both.
    assert rows[4]["bearing_world_deg"] == rows_direct[4]["bearing_world_deg"] == ""
    np.testing.assert_allclose(
        [float(r["bearing_world_deg"]) for r in rows_direct if r["bearing_world_deg"]],
        [float(r["bearing_world_deg"]) for r in rows if r["bearing_world_deg"]],
        atol=1e-3,
    )
    assert direct.home_id == office.meta.home


def test_no_direction_when_the_alignment_abstains(office, tmp_path):
    """An unrelated current view: no rotation fits, so the agent says it has no direction
    (a line, exit 0, null in JSON), never 0.0 deg or a silent visual-compass guess."""
    rng = np.random.default_rng(1)
    noise = cv2.GaussianBlur(rng.integers(0, 255, (128, 256)).astype(np.uint8), (0, 0), 1.5)
    other = tmp_path / "elsewhere.png"
    cv2.imwrite(str(other), noise)
    h = office.index(office.meta.home)
    agent = HomingAgent(office.image_path(h), None, office.projection, OnlineSettings())
    r = agent.home_direction(str(other))
    assert r.align == "not_aligned" and not r.aligned and not r.has_direction
    assert np.isnan(r.bearing_robot_rad) and np.isnan(r.bearing_world_rad)
    assert r.line().startswith("home: no direction (the alignment abstained")
    runner = CliRunner()
    args = ["home", str(office.image_path(h)), str(other), "--align", "features"]
    result = runner.invoke(cli, args)
    assert result.exit_code == 0 and result.output.startswith("home: no direction"), result.output
    data = json.loads(runner.invoke(cli, [*args, "--json"]).output)
    assert data["bearing_robot_deg"] is None and data["bearing_world_deg"] is None
    assert data["aligned"] is False


def test_settings_follow_the_panorama_width(office, tmp_path):
    """evaluate's features, matching and alignment, with SIFT's upsampled octave on
    panoramas narrower than upsample_below_px (the working width: after max_width)."""
    from dataclasses import replace

    from alvimg.evaluate import EVALUATE_ALIGNMENT, EVALUATE_FEATURES, EVALUATE_MATCHING
    from alvimg.features import extract_features

    s = OnlineSettings()
    assert (s.features, s.matching, s.alignment) == (
        EVALUATE_FEATURES,
        EVALUATE_MATCHING,
        EVALUATE_ALIGNMENT,
    )
    upsampled = replace(EVALUATE_FEATURES, first_octave=-1)
    assert s.for_width(2047).features == upsampled and s.for_width(2048) == s
    assert OnlineSettings(upsample_below_px=0).for_width(256) == OnlineSettings(upsample_below_px=0)
    with pytest.raises(AlvimgError, match="upsample_below_px=-1"):
        OnlineSettings(upsample_below_px=-1)

    # The 256 px grid: the home is extracted with the upsampled octave, which finds more
    # keypoints there than octave 0 (measured: 243 against 89 a panorama on such a grid).
    h = office.index(office.meta.home)
    agent = HomingAgent(office.image_path(h), None, office.projection)
    grey = cv2.imread(str(office.image_path(h)), cv2.IMREAD_GRAYSCALE)
    assert agent.settings.features == upsampled and agent.requested_settings == s
    coarse = extract_features(grey, office.projection, EVALUATE_FEATURES)
    assert len(agent.home_features) == len(extract_features(grey, office.projection, upsampled))
    assert len(agent.home_features) > len(coarse)
    # The same view at 2048 px keeps octave 0; read at a working width of 1024 it upsamples.
    wide = tmp_path / "wide.png"
    cv2.imwrite(str(wide), cv2.resize(grey, (2048, 1024), interpolation=cv2.INTER_CUBIC))
    assert HomingAgent(wide).settings.features == EVALUATE_FEATURES
    narrow = OnlineSettings(features=replace(EVALUATE_FEATURES, max_width=1024))
    assert HomingAgent(wide, settings=narrow).settings.features.first_octave == -1
    # replay resolves the settings from the dataset's panoramas and records them.
    replay(office.root, h, tmp_path / "rp", plot=False, workers=1)
    recorded = json.loads((tmp_path / "rp" / "replay.json").read_text())["settings"]
    assert recorded["features"]["first_octave"] == -1 and recorded["upsample_below_px"] == 2048
