"""``alvimg export``: a dataset written as a bag reads back through ``alvimg import``."""

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.cli import cli
from alvimg.dataset import load_dataset
from alvimg.logs import import_source

OFFICE_GRID = str(Path(__file__).resolve().parents[1] / "datasets" / "office_grid")


@pytest.mark.parametrize(
    ("name", "storage"), [("run.bag", "ros1"), ("run.mcap", "mcap"), ("run.db3", "sqlite3")]
)
def test_export_then_import_round_trips(tmp_path, name, storage):
    pytest.importorskip("rosbags")
    runner = CliRunner()
    bag = tmp_path / name
    result = runner.invoke(cli, ["export", OFFICE_GRID, "-o", str(bag)])
    assert result.exit_code == 0, result.output
    assert result.output == f"{bag}: 35 frames ({storage}) from office_grid\n"
    # Nothing but the bag is left beside it (no staging folder), and it is the file named:
    # run.mcap is an MCAP file, not a folder holding run.mcap.mcap.
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]
    assert bag.is_file()
    result = runner.invoke(cli, ["import", str(bag), "-o", str(tmp_path / "back")])
    assert result.exit_code == 0, result.output
    original, back = load_dataset(OFFICE_GRID), load_dataset(tmp_path / "back")
    np.testing.assert_allclose(back.x, original.x, atol=1e-6)
    np.testing.assert_allclose(back.y, original.y, atol=1e-6)
    wrapped = (back.heading_deg - original.heading_deg + 180) % 360 - 180
    np.testing.assert_allclose(wrapped, 0.0, atol=1e-4)
    first = original.image_path(0).read_bytes()
    assert back.image_path(0).read_bytes() == first  # JPEG bytes copied, not re-encoded


def test_export_refuses_existing_and_unknown_suffix(tmp_path):
    runner = CliRunner()
    existing = tmp_path / "run.bag"
    existing.write_bytes(b"keep me")
    result = runner.invoke(cli, ["export", OFFICE_GRID, "-o", str(existing)])
    assert result.exit_code == 2
    assert "exists; pass --overwrite" in result.output
    assert existing.read_bytes() == b"keep me"
    folder = tmp_path / "notes.db3"
    folder.mkdir()
    (folder / "mine.txt").write_text("keep")
    result = runner.invoke(cli, ["export", OFFICE_GRID, "-o", str(folder), "--overwrite"])
    assert result.exit_code == 2 and "not a ROS 2 bag" in result.output
    assert (folder / "mine.txt").read_text() == "keep"
    result = runner.invoke(cli, ["export", OFFICE_GRID, "-o", str(tmp_path / "run.xyz")])
    assert result.exit_code == 2
    assert "--storage" in result.output
    result = runner.invoke(cli, ["export", OFFICE_GRID])
    assert result.exit_code == 2 and "error: export needs an output: -o/--out OUT" in result.output
    bad = tmp_path / "x.bag"
    result = runner.invoke(cli, ["export", OFFICE_GRID, "--period-s", "0", "-o", str(bad)])
    assert (
        result.exit_code == 2 and "'--period-s': '0' must be a finite number > 0" in result.output
    )
    assert not bad.exists()


def test_export_positional_out_still_works_with_a_deprecation_line(tmp_path):
    pytest.importorskip("rosbags")
    bag = tmp_path / "old.mcap"
    result = CliRunner().invoke(cli, ["export", OFFICE_GRID, str(bag)])
    assert result.exit_code == 0, result.output
    assert "warning: a second argument OUT is deprecated; use -o/--out OUT" in result.output
    assert f"{bag}: 35 frames (mcap) from office_grid" in result.output
    result = CliRunner().invoke(cli, ["export", OFFICE_GRID, str(bag), "-o", str(bag)])
    assert result.exit_code == 2 and "give the output once" in result.output


def test_export_with_storage_and_no_suffix_is_a_ros2_bag_folder(tmp_path):
    pytest.importorskip("rosbags")
    bag = tmp_path / "run"
    result = CliRunner().invoke(cli, ["export", OFFICE_GRID, "-o", str(bag), "--storage", "mcap"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "run.mcap"]
    result = CliRunner().invoke(cli, ["import", str(bag), "-o", str(tmp_path / "back")])
    assert result.exit_code == 0, result.output
    assert len(load_dataset(tmp_path / "back")) == 35


def test_export_overwrite_replaces_an_existing_bag(tmp_path):
    pytest.importorskip("rosbags")
    old = tmp_path / "run.bag"
    old.write_bytes(b"an earlier export")
    result = CliRunner().invoke(cli, ["export", OFFICE_GRID, "-o", str(old), "--overwrite"])
    assert result.exit_code == 0, result.output
    assert old.read_bytes() != b"an earlier export"
    assert len(load_dataset(import_source(old, tmp_path / "back"))) == 35
