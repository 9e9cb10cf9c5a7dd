"""One image reader and checker for every command (issue 21): what ``evaluate`` refuses,
``poses`` refuses with the same words; odd but valid files (motion photos, float TIFFs,
symlinks into a shared store) are read; a bad file among good ones is skipped with a warning
naming it, never a crash.
"""

from __future__ import annotations

import io
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from alvimg.cli import cli
from alvimg.conventions import Projection
from alvimg.dataset import load_dataset
from alvimg.errors import DatasetError
from alvimg.loading import check_image, read_image

EQ = Projection()


def pattern(w=256, h=128, seed=0):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (h // 8, w // 8), np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def jpeg_bytes(image, exif_orientation=None) -> bytes:
    buf = io.BytesIO()
    im = Image.fromarray(image)
    if exif_orientation is None:
        im.save(buf, "JPEG", quality=95)
    else:
        exif = Image.Exif()
        exif[0x0112] = exif_orientation
        im.save(buf, "JPEG", quality=95, exif=exif)
    return buf.getvalue()


def evaluate(root, out):
    result = CliRunner().invoke(
        cli, ["evaluate", str(root), "-o", str(out), "-j", "1", "--no-figures"]
    )
    assert "Traceback" not in result.output, result.output
    return result.exit_code, result.output


def copy(src, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(src, root)
    return root


def first_image(root) -> Path:
    return root / load_dataset(root).images[0]


# ---------------------------------------------------------------------------------------------
# A bad file among good ones: skipped with a warning naming it
# ---------------------------------------------------------------------------------------------
def _tiny(path: Path, size):
    path.unlink()
    cv2.imwrite(str(path), np.full((size[1], size[0], 3), 128, np.uint8))


def _loop(path: Path):
    path.unlink()
    os.symlink(path.name, path)  # points at itself


@pytest.mark.parametrize(
    "damage, needle",
    [
        (lambda p: _tiny(p, (1, 1)), "1x1, too small for a panorama"),
        (lambda p: _tiny(p, (2, 1)), "2x1, too small for a panorama"),
        (_loop, "symlink loop"),
    ],
    ids=["1x1", "2x1", "symlink-loop"],
)
def test_a_bad_image_among_good_ones_is_skipped_with_a_warning(office, tmp_path, damage, needle):
    root = copy(office, tmp_path)
    path = first_image(root)
    damage(path)
    code, text = evaluate(root, tmp_path / "out")
    assert code == 0, text
    warning = [line for line in text.splitlines() if "skipped" in line and needle in line]
    assert warning and str(path.name) in warning[0], text


def test_symlink_loop_in_captures_csv_is_one_error_at_load(office, tmp_path):
    root = copy(office, tmp_path)
    _loop(first_image(root))
    with pytest.raises(DatasetError, match="is a symlink loop"):
        load_dataset(root, check_images=True)


def test_symlinks_to_a_shared_image_store_are_allowed(office, tmp_path):
    root = copy(office, tmp_path)
    store = tmp_path / "store"
    store.mkdir()
    ds = load_dataset(root)
    for rel in ds.images:  # every image moved to the store, a symlink left in its place
        target = store / Path(rel).name
        shutil.move(root / rel, target)
        os.symlink(target, root / rel)
    assert len(load_dataset(root, check_images=True)) == len(ds)
    lines = (root / "captures.csv").read_text().splitlines()
    lines[1] = lines[1].replace("images/", "../store/", 1)
    (root / "captures.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"points outside the dataset folder \('\.\.'\)"):
        load_dataset(root)


# ---------------------------------------------------------------------------------------------
# One check for every command
# ---------------------------------------------------------------------------------------------
def _damaged_jpeg(tmp_path) -> Path:
    data = bytearray(jpeg_bytes(pattern()))
    start = data.index(b"\xff\xda") + 20  # inside the entropy-coded data
    data[start : start + 400] = bytes(range(256)) + bytes(144)
    path = tmp_path / "damaged.jpg"
    path.write_bytes(bytes(data))
    return path


def test_damaged_jpeg_is_refused_identically_by_every_reader(tmp_path):
    from alvimg.poses.colmap import check_images

    path = _damaged_jpeg(tmp_path)
    with pytest.raises(DatasetError) as evaluate_says:
        read_image(path, EQ)
    with pytest.raises(DatasetError) as check_says:
        check_image(path, EQ)
    assert "damaged JPEG" in str(evaluate_says.value)
    assert str(check_says.value) == str(evaluate_says.value)
    root = tmp_path / "ds"
    (root / "images").mkdir(parents=True)
    shutil.copy(path, root / "images" / "a.jpg")
    (root / "captures.csv").write_text("image\nimages/a.jpg\n")
    with pytest.raises(DatasetError) as poses_says:
        check_images(load_dataset(root))
    assert str(poses_says.value) == str(evaluate_says.value).replace(
        str(path), str(root / "images" / "a.jpg")
    )


@pytest.mark.parametrize("orientation", [3, 6, 8])
@pytest.mark.parametrize("max_width", [None, 256, 128, 64, 32])
def test_exif_orientation_is_refused_at_every_working_width(tmp_path, orientation, max_width):
    path = tmp_path / "turned.jpg"
    path.write_bytes(jpeg_bytes(pattern(), exif_orientation=orientation))
    with pytest.raises(DatasetError, match=f"EXIF orientation {orientation} .*upright"):
        read_image(path, EQ, max_width=max_width)
    with pytest.raises(DatasetError, match=f"EXIF orientation {orientation}"):
        check_image(path)


@pytest.mark.parametrize("max_width", [None, 128, 64])
def test_upright_exif_tag_reads_like_no_tag(tmp_path, max_width):
    image = pattern()
    plain, tagged = tmp_path / "plain.jpg", tmp_path / "tagged.jpg"
    plain.write_bytes(jpeg_bytes(image))
    tagged.write_bytes(jpeg_bytes(image, exif_orientation=1))
    np.testing.assert_array_equal(
        read_image(plain, EQ, max_width=max_width), read_image(tagged, EQ, max_width=max_width)
    )


@pytest.mark.parametrize("kind", ["jpg", "png"])
def test_complete_image_with_trailing_data_is_read(tmp_path, kind):
    """A motion photo: a complete image, then a video (which holds an end marker of its own)."""
    image = pattern()
    path = tmp_path / f"motion.{kind}"
    data = jpeg_bytes(image) if kind == "jpg" else cv2.imencode(".png", image)[1].tobytes()
    trailer = b"\x00\x00\x00\x18ftypmp42" + np.random.default_rng(0).bytes(200_000) + b"\xff\xd9"
    path.write_bytes(data + trailer)
    (tmp_path / f"plain.{kind}").write_bytes(data)
    np.testing.assert_array_equal(read_image(path, EQ), read_image(tmp_path / f"plain.{kind}", EQ))
    cut = tmp_path / f"cut.{kind}"
    cut.write_bytes(data[: len(data) * 2 // 3] + trailer[:5000])
    with pytest.raises(DatasetError, match="truncated"):
        read_image(cut, EQ)


def test_float_tiff_in_unit_range_reads_as_8_bit(tmp_path):
    grey = pattern()
    colour = np.repeat(grey[:, :, None], 3, axis=2).astype(np.float32) / 255.0
    path = tmp_path / "float.tif"
    assert cv2.imwrite(str(path), colour)
    np.testing.assert_array_equal(read_image(path, EQ), grey)
    assert check_image(path, EQ) == (256, 128)


def test_float_tiff_outside_the_unit_range_is_refused(tmp_path):
    path = tmp_path / "hdr.tif"
    assert cv2.imwrite(str(path), pattern().astype(np.float32))  # 0-255 floats
    with pytest.raises(DatasetError, match=r"floating-point image with values in \[0, 2"):
        read_image(path, EQ)


@pytest.mark.parametrize("command", ["home", "replay", "poses"])
def test_a_tiny_image_is_refused_or_skipped_by_every_command(office, tmp_path, command):
    root = copy(office, tmp_path)
    path = first_image(root)
    _tiny(path, (2, 1))
    other = root / load_dataset(root).images[1]
    args = {
        "home": ["home", other, path],
        "replay": ["replay", root, "-o", tmp_path / "r", "--no-figures", "-j", "1", "--home", "1"],
        "poses": ["poses", root, "-o", tmp_path / "p", "-j", "1"],
    }[command]
    if command == "poses":
        pytest.importorskip("pycolmap")
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert "Traceback" not in result.output, result.output
    lines = [line for line in result.output.splitlines() if "too small for a panorama" in line]
    assert lines and str(path) in lines[0], result.output
    if command == "replay":  # a log's bad frame is skipped, the others homed
        assert result.exit_code == 0, result.output
    else:
        assert result.exit_code == 2 and lines[0].startswith("error:"), result.output
