"""The dataset folder format: reading, validation errors that name the file, writing."""

import json

import numpy as np
import pytest

from alvimg.conventions import Projection
from alvimg.dataset import DatasetMeta, load_dataset, write_dataset
from alvimg.errors import DatasetError


def make(tmp_path, csv_text, meta=None, images=("a.png", "b.png")):
    (tmp_path / "images").mkdir(exist_ok=True)
    for name in images:
        (tmp_path / "images" / name).write_bytes(b"x")
    (tmp_path / "captures.csv").write_text(csv_text)
    if meta is not None:
        (tmp_path / "dataset.json").write_text(json.dumps(meta))
    return tmp_path


def test_reads_columns_defaults_and_extras(tmp_path):
    root = make(tmp_path, "image,x,y,heading,note\nimages/a.png,1,2,90,hello\nimages/b.png,,,,\n")
    ds = load_dataset(root)
    assert ds.ids == ["a", "b"]
    np.testing.assert_array_equal(ds.x[:1], [1.0])
    assert np.isnan(ds.x[1]) and np.isnan(ds.heading_deg[1]) and np.isnan(ds.z).all()
    assert ds.extra == {"note": ["hello", ""]}
    assert ds.has_positions.tolist() == [True, False]
    assert ds.projection == Projection()
    assert ds.name == root.name


def test_round_trip_write_then_load(tmp_path):
    rows = [
        {"id": "p0", "image": "images/a.png", "x": 0.5, "y": -1.25, "heading": 359.5, "z": 1.0},
        {"id": "p1", "image": "images/b.png", "x": 1.0, "y": 0.0, "heading": float("nan")},
    ]
    make(tmp_path, "image\n")
    meta = DatasetMeta(projection=Projection("cylindrical", (-30, 40)), name="demo", home="p1")
    write_dataset(tmp_path, rows, meta)
    ds = load_dataset(tmp_path)
    assert ds.ids == ["p0", "p1"]
    assert ds.meta.home == "p1" and ds.name == "demo"
    assert ds.projection == Projection("cylindrical", (-30.0, 40.0))
    np.testing.assert_allclose(ds.heading_deg[0], 359.5)
    assert np.isnan(ds.heading_deg[1])
    assert ds.subset([1]).ids == ["p1"]


@pytest.mark.parametrize(
    "csv_text, message",
    [
        ("x,y\n1,2\n", "no 'image' column"),
        ("image,x\nimages/a.png,abc\n", "x='abc' is not a number"),
        ("image,x\nimages/a.png,nan\n", "not finite"),
        ("image,id\nimages/a.png,p\nimages/b.png,p\n", "duplicate capture id 'p'"),
        ("image\nimages/missing.png\n", "does not exist"),
        ("image\n../outside.png\n", "outside the dataset folder"),
        ("image\n", "no captures"),
        ("", "empty file"),
        ("image,x\nimages/a.png\n", "1 fields but the header has 2"),
    ],
)
def test_bad_captures_csv_names_the_file_and_problem(tmp_path, csv_text, message):
    root = make(tmp_path, csv_text)
    with pytest.raises(DatasetError, match=message) as info:
        load_dataset(root)
    assert "captures.csv" in str(info.value)


@pytest.mark.parametrize(
    "meta, message",
    [
        ({"colour": "red"}, "unknown key"),
        ({"projection": "fisheye"}, "projection='fisheye'"),
        ({"projection": "cylindrical"}, "needs vertical_fov_deg"),
        ({"vertical_fov_deg": [10]}, "must be \\[bottom, top\\]"),
        ({"home": "nope"}, "home='nope' is not a capture id"),
    ],
)
def test_bad_dataset_json(tmp_path, meta, message):
    root = make(tmp_path, "image\nimages/a.png\n", meta=meta)
    with pytest.raises(DatasetError, match=message) as info:
        load_dataset(root)
    assert "dataset.json" in str(info.value)


def test_missing_folder_and_missing_csv(tmp_path):
    with pytest.raises(DatasetError, match="no such dataset folder"):
        load_dataset(tmp_path / "nope")
    with pytest.raises(DatasetError, match="captures.csv: missing"):
        load_dataset(tmp_path)
