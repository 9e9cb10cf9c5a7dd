"""``alvimg export``: a dataset written as a bag reads back through ``alvimg import``."""

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.cli import cli
from alvimg.dataset import load_dataset

OFFICE_GRID = str(Path(__file__).resolve().parents[1] / "datasets" / "office_grid")


@pytest.mark.parametrize("name", ["run.bag", "run.mcap", "run.db3"])
def test_export_then_import_round_trips(tmp_path, name):
    pytest.importorskip("rosbags")
    runner = CliRunner()
    bag = tmp_path / name
    result = runner.invoke(cli, ["export", OFFICE_GRID, str(bag)])
    assert result.exit_code == 0, result.output
    assert f"{bag}: 35 frames" in result.output
    # Nothing but the bag is left beside it (no staging folder).
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]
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
    result = runner.invoke(cli, ["export", OFFICE_GRID, str(existing)])
    assert result.exit_code == 2
    assert "exists" in result.output
    assert existing.read_bytes() == b"keep me"
    result = runner.invoke(cli, ["export", OFFICE_GRID, str(tmp_path / "run.xyz")])
    assert result.exit_code == 2
    assert "--storage" in result.output
