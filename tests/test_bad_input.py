"""Every kind of bad input through ``alvimg evaluate``: one line naming the file, no traceback.

Problems confined to one image are a warning and a skip (the rest is still scored); problems
that leave nothing to score are an error with exit status 2.
"""

import json
import shutil

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.cli import cli

render = pytest.importorskip("alvimg.render")


@pytest.fixture(scope="module")
def base(office_dataset):
    return office_dataset(nx=2, ny=2)


def copy(base, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(base, root)
    return root


def evaluate(root, tmp_path):
    result = CliRunner().invoke(
        cli,
        ["evaluate", str(root), "-o", str(tmp_path / "out"), "--workers", "1", "--no-figures"],
    )
    text = result.output  # click >= 8.2: stdout and stderr interleaved
    assert "Traceback" not in text, text
    assert not isinstance(result.exception, Exception) or isinstance(result.exception, SystemExit)
    return result.exit_code, text


def first_image(root):
    return sorted((root / "images").iterdir())[0]


def set_csv(root, text):
    (root / "captures.csv").write_text(text)


def edit_csv(root, fn):
    lines = (root / "captures.csv").read_text().splitlines()
    set_csv(root, "\n".join(fn(lines)) + "\n")


def _zero(root):
    first_image(root).write_bytes(b"")


def _truncated(root):
    p = first_image(root)
    p.write_bytes(p.read_bytes()[:2000])


def _corrupt(root):
    first_image(root).write_bytes(b"not an image at all" * 50)


def _wrong_size(root):
    p = first_image(root)
    cv2.imwrite(str(p), np.zeros((200, 256, 3), np.uint8))


def _blank(root):
    p = first_image(root)
    cv2.imwrite(str(p), np.full((128, 256, 3), 128, np.uint8))


# Problems with one image: warning naming the image, skip, the other three are still scored.
SKIPPED = {
    "missing image": (lambda r: first_image(r).rename(r / "moved.jpg"), "image does not exist"),
    "zero-byte image": (_zero, "0 bytes"),
    "truncated image": (_truncated, "truncated JPEG"),
    "corrupt image": (_corrupt, "not a readable image"),
    "image size does not fit": (_wrong_size, "image is 256x200"),
    "featureless panorama": (_blank, "featureless or blank"),
}


@pytest.mark.parametrize("case", list(SKIPPED))
def test_bad_image_is_warned_and_skipped(base, tmp_path, case):
    root = copy(base, tmp_path)
    damage, message = SKIPPED[case]
    damage(root)
    code, text = evaluate(root, tmp_path)
    assert code == 0, text
    warning = next(line for line in text.splitlines() if message in line)
    assert "x00_y00.jpg" in warning and warning.startswith("WARNING")
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["dataset"]["n_used"] == 3


def _all_blank(root):
    for p in (root / "images").iterdir():
        cv2.imwrite(str(p), np.full((128, 256, 3), 128, np.uint8))


def _only_one(root):
    edit_csv(root, lambda lines: lines[:2])
    meta = json.loads((root / "dataset.json").read_text())
    meta.pop("home", None)  # the default home is one of the dropped captures
    (root / "dataset.json").write_text(json.dumps(meta))


# Problems that leave nothing to do: exit 2 with one "error:" line naming the file.
FATAL = {
    "no image column": (
        lambda r: edit_csv(r, lambda ls: [ls[0].replace("image", "picture")] + ls[1:]),
        "captures.csv",
        "no 'image' column",
    ),
    "non-numeric position": (
        lambda r: edit_csv(r, lambda ls: [ls[0], ls[1].replace(",-0.25,", ",abc,", 1)] + ls[2:]),
        "captures.csv",
        "is not a number",
    ),
    "NaN position": (
        lambda r: edit_csv(r, lambda ls: [ls[0], ls[1].replace(",-0.25,", ",nan,", 1)] + ls[2:]),
        "captures.csv",
        "not finite",
    ),
    "duplicate ids": (
        lambda r: edit_csv(r, lambda ls: ls + [ls[1]]),
        "captures.csv",
        "duplicate capture id",
    ),
    "path outside the dataset": (
        lambda r: edit_csv(
            r,
            lambda ls: (
                ls + [ls[1].replace("images/", "../", 1).replace(ls[1].split(",")[0], "extra", 1)]
            ),
        ),
        "captures.csv",
        "outside the dataset folder",
    ),
    "empty dataset": (lambda r: edit_csv(r, lambda ls: ls[:1]), "captures.csv", "no captures"),
    "single capture": (_only_one, "ds", "homing needs at least two"),
    "every panorama blank": (_all_blank, "ds", "usable capture"),
    "unknown dataset.json key": (
        lambda r: (r / "dataset.json").write_text(json.dumps({"projektion": "x"})),
        "dataset.json",
        "unknown key",
    ),
    "bad dataset.json value": (
        lambda r: (r / "dataset.json").write_text(json.dumps({"projection": "fisheye"})),
        "dataset.json",
        "projection='fisheye'",
    ),
    "dataset.json not JSON": (
        lambda r: (r / "dataset.json").write_text("{oops"),
        "dataset.json",
        "not valid JSON",
    ),
    "no such folder": (lambda r: shutil.rmtree(r), "ds", "no such dataset folder"),
}


@pytest.mark.parametrize("case", list(FATAL))
def test_fatal_input_is_one_line_error(base, tmp_path, case):
    root = copy(base, tmp_path)
    damage, where, message = FATAL[case]
    damage(root)
    code, text = evaluate(root, tmp_path)
    assert code == 2, text
    errors = [line for line in text.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, text
    assert where in errors[0] and message in errors[0], errors[0]
