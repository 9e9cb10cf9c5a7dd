"""Every command in order through the CLI, on one tiny rendered dataset (OpenSfM-style).

render -> evaluate (compass) -> poses (COLMAP) -> evaluate (features, COLMAP poses) ->
a ROS 2 bag of the same images -> import -> replay -> home; plus a tiny simulate study.
Each step checks its result against the rendered truth, not just its exit code.
"""

import csv
import json

import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.cli import cli
from alvimg.dataset import load_dataset


def run(*args):
    result = CliRunner().invoke(cli, ["-q", *map(str, args)], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.output


def headline_aae(metrics_path):
    metrics = json.loads(metrics_path.read_text())
    method = metrics["headline_method"] if "headline_method" in metrics else "alv_matched"
    return metrics["methods"][method]["aae_deg"]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    # 384 px wide (512 before, as the README's example): 44% fewer rays, and the checks keep
    # their margins (AAE 5.2 and 4.3 degrees against 15; COLMAP 9/9 within 3.1 mm against 10).
    out = tmp_path_factory.mktemp("e2e") / "grid"
    run(
        "render",
        "office",
        "-o",
        out,
        "--nx",
        3,
        "--ny",
        3,
        "--spacing",
        0.5,
        "--width",
        384,
        "--workers",
        1,
        "--seed",
        4,
    )
    return out


def test_render_then_evaluate_then_poses_then_evaluate_on_colmap_poses(rendered, tmp_path):
    ds = load_dataset(rendered)
    assert len(ds) == 9 and np.isfinite(ds.heading_deg).all()

    run("evaluate", rendered, "-o", tmp_path / "ev", "--align", "compass", "--workers", 1)
    aae_compass = headline_aae(tmp_path / "ev" / "metrics.json")
    assert aae_compass < 15.0
    assert (tmp_path / "ev" / "report.md").is_file()

    run("poses", rendered, "-o", tmp_path / "poses", "-j", 1)
    with open(tmp_path / "poses" / "poses.csv") as f:
        poses = list(csv.DictReader(f))
    assert len(poses) == 9 and all(p["registered"] == "1" for p in poses)
    err = [
        np.hypot(float(p["x"]) - x, float(p["y"]) - y)
        for p, x, y in zip(poses, ds.x, ds.y, strict=True)
    ]
    assert max(err) < 0.01 * 1.0  # 1% of the 1 m grid extent

    run(
        "evaluate",
        rendered,
        "-o",
        tmp_path / "ev2",
        "--align",
        "features",
        "--poses",
        tmp_path / "poses" / "poses.csv",
        "--workers",
        1,
        # The figures were drawn above (and on COLMAP poses by the README's example); this
        # step checks the scores.
        "--no-figures",
    )
    assert headline_aae(tmp_path / "ev2" / "metrics.json") < 15.0


def test_bag_import_replay_and_home(rendered, tmp_path):
    pytest.importorskip("rosbags")
    from alvimg.logs.bags import write_dataset_bag

    bag = tmp_path / "grid.mcap"
    write_dataset_bag(load_dataset(rendered), bag, storage="mcap")
    run("import", bag, "--list")
    run("import", bag, "-o", tmp_path / "imported")
    imported = load_dataset(tmp_path / "imported")
    original = load_dataset(rendered)
    assert len(imported) == len(original)
    np.testing.assert_allclose(imported.x, original.x, atol=1e-6)
    heading_error = (imported.heading_deg - original.heading_deg + 180) % 360 - 180
    np.testing.assert_allclose(heading_error, 0.0, atol=1e-4)

    run("replay", tmp_path / "imported", "--home", "0", "-o", tmp_path / "replay", "--workers", 1)
    with open(tmp_path / "replay" / "homing.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(original)

    home_image, current_image = original.image_path(4), original.image_path(0)
    out = run(
        "home",
        home_image,
        current_image,
        "--heading",
        original.heading_deg[0],
        "--home-heading",
        original.heading_deg[4],
        "--json",
    )
    result = json.loads(out)
    # Truth: from capture 0 towards the grid centre (capture 4).
    dx, dy = original.x[4] - original.x[0], original.y[4] - original.y[0]
    truth = np.rad2deg(np.arctan2(dx, dy)) % 360
    bearing = result.get("bearing_world_deg")
    assert bearing is not None
    assert abs((bearing - truth + 180) % 360 - 180) < 20.0


def test_tiny_simulation_study(tmp_path):
    out = tmp_path / "sim"
    # Undisturbed homing succeeds; panoramas rotated at random by up to pi never get home.
    run(
        "simulate",
        "--out",
        out,
        "--parameters",
        "rotation",
        "--values",
        f"rotation=0,{np.pi}",
        "--worlds",
        "1",
        "--runs",
        4,
        "--extra-fake",
        "",
        "--workers",
        1,
    )
    with open(out / "summary.csv") as f:
        summary = {float(row["value"]): float(row["success_rate"]) for row in csv.DictReader(f)}
    assert summary[0.0] == 1.0
    assert [rate for value, rate in summary.items() if abs(value - np.pi) < 1e-9] == [0.0]
    assert (out / "runs.csv").is_file() and (out / "summary.json").is_file()
