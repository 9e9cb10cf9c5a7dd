"""alvimg.truth: the one poses.csv reader, the capture spacing and true bearings."""

from __future__ import annotations

import math

import numpy as np
import pytest

from alvimg.errors import AlvimgError
from alvimg.truth import (
    POSES_COLUMNS,
    median_spacing,
    read_poses_table,
    true_bearings,
)

HEADER = ",".join(POSES_COLUMNS)


def write(tmp_path, *rows, header=HEADER):
    path = tmp_path / "poses.csv"
    path.write_text("\n".join([header, *rows]) + "\n")
    return path


@pytest.mark.parametrize(
    "cell, registered",
    [("1", True), ("TRUE", True), ("true", True), ("Yes", True), ("0", False), ("FALSE", False)]
    + [("", False), ("no", False)],
)
def test_a_registered_cell_means_one_thing(tmp_path, cell, registered):
    table = read_poses_table(write(tmp_path, f"a,1.0,2.0,0.5,90,{cell},0.4,120"))
    assert table.registered.tolist() == [registered]
    np.testing.assert_allclose(table.xyz[0], [1.0, 2.0, 0.5])
    assert table.heading_deg[0] == 90 and table.observations[0] == 120


def test_without_the_column_rows_with_positions_are_registered(tmp_path):
    table = read_poses_table(write(tmp_path, "a,1,2,90", "b,,,", header="id,x,y,heading"))
    assert table.ids == ["a", "b"] and table.registered.tolist() == [True, False]
    assert np.isnan(table.xyz[1]).all() and np.isnan(table.reproj_error).all()


@pytest.mark.parametrize(
    "row, message",
    [
        ("a,1.0,2.0", "line 2: 3 fields but the header has 8"),
        ("a,1,2,0,90,1,0.1,10,extra", "line 2: 9 fields but the header has 8"),
        ("a,1,2,0,90,maybe,,", "registered='maybe' must be one of"),
        ("a,one,2,0,90,1,,", "line 2: x='one' is not a number"),
    ],
)
def test_damaged_rows_are_one_clear_error(tmp_path, row, message):
    with pytest.raises(AlvimgError, match=message):
        read_poses_table(write(tmp_path, row))


def test_an_unregistered_row_may_hold_anything(tmp_path):
    table = read_poses_table(write(tmp_path, "a,n/a,?,,,0,,", "b,0,0,0,0,1,0.1,10"))
    assert table.registered.tolist() == [False, True]


def test_missing_file_and_columns(tmp_path):
    with pytest.raises(AlvimgError, match="does not exist"):
        read_poses_table(tmp_path / "none.csv")
    with pytest.raises(AlvimgError, match="expected a poses.csv with columns id, x"):
        read_poses_table(write(tmp_path, "a,1", header="id,x"))


def test_spacing_and_true_bearings():
    gx, gy = np.meshgrid(np.arange(4) * 0.5, np.arange(3) * 0.5)
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    assert median_spacing(xy) == pytest.approx(0.5)
    # Unknown positions and repeated captures at one place are no spacing.
    assert median_spacing(np.vstack([xy, xy[:1], [np.nan, np.nan]])) == pytest.approx(0.5)
    assert median_spacing(np.zeros((3, 2))) == 0.0
    # From (0, 0) home at (0.5, 0) is east (90 deg), at (0, 0.5) north (0 deg).
    bearings = true_bearings(xy, np.array([1, 4]), np.array([0, 0]))
    np.testing.assert_allclose(bearings, [math.pi / 2, 0.0], atol=1e-12)
