"""Loading panoramas: bit depths and channels, incomplete files, sizes, GPano photos."""

import struct

import cv2
import numpy as np
import pytest

from alvimg.conventions import Projection
from alvimg.errors import AlvimgError, DatasetError
from alvimg.loading import (
    dataset_from_photos,
    grey_from_array,
    open_source,
    read_gpano,
    read_image,
    safe_name,
)

EQ = Projection()


def grey_pattern(w=64, h=32):
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (h, w), dtype=np.uint8)


@pytest.mark.parametrize("kind", ["grey8", "bgr8", "bgra8", "grey16", "bgr16"])
def test_reads_depths_and_channels_to_grey8(tmp_path, kind):
    g = grey_pattern()
    if kind == "grey8":
        img, expect = g, g
    elif kind == "bgr8":
        img, expect = np.dstack([g, g, g]), g
    elif kind == "bgra8":
        img, expect = np.dstack([g, g, g, np.full_like(g, 255)]), g
    elif kind == "grey16":
        img, expect = g.astype(np.uint16) * 257, g
    else:
        img, expect = np.dstack([g, g, g]).astype(np.uint16) * 257, g
    path = tmp_path / "p.png"
    cv2.imwrite(str(path), img)
    out = read_image(path, EQ)
    assert out.dtype == np.uint8 and out.shape == (32, 64)
    # Equal channels: grey conversion is exact up to OpenCV's rounding.
    assert np.abs(out.astype(int) - expect.astype(int)).max() <= 1


def test_alpha_becomes_mask(tmp_path):
    g = grey_pattern()
    alpha = np.zeros_like(g)
    alpha[:, :10] = 255
    cv2.imwrite(str(tmp_path / "a.png"), np.dstack([g, g, g, alpha]))
    _, mask = read_image(tmp_path / "a.png", keep_alpha=True)
    assert mask[:, :10].all() and not mask[:, 10:].any()


def test_array_conversion_matches_file_reading(tmp_path):
    rng = np.random.default_rng(1)
    bgra = rng.integers(0, 256, (32, 64, 4), dtype=np.uint8)
    for img in (bgra[:, :, 0], bgra[:, :, :3], bgra, bgra[:, :, :3].astype(np.uint16) * 257):
        path = tmp_path / "x.png"
        cv2.imwrite(str(path), img)
        want, want_mask = read_image(path, keep_alpha=True)
        got, got_mask = grey_from_array(img)
        np.testing.assert_array_equal(got, want)
        assert (got_mask is None) == (want_mask is None)
        if got_mask is not None:
            np.testing.assert_array_equal(got_mask, bgra[:, :, 3] > 127)
    with pytest.raises(AlvimgError, match="cam0.*int32"):
        grey_from_array(np.zeros((4, 8), np.int32), where="cam0")
    with pytest.raises(AlvimgError, match=r"cam0.*\(4, 8, 2\)"):
        grey_from_array(np.zeros((4, 8, 2), np.uint8), where="cam0")


def test_bad_files_name_the_file(tmp_path):
    good = tmp_path / "good.jpg"
    cv2.imwrite(str(good), grey_pattern())
    data = good.read_bytes()
    cases = {
        "missing.jpg": None,
        "empty.jpg": b"",
        "truncated.jpg": data[: len(data) // 2],
        "corrupt.jpg": b"\x00garbage" * 100,
    }
    png = tmp_path / "good.png"
    cv2.imwrite(str(png), grey_pattern())
    cases["truncated.png"] = png.read_bytes()[:-30]
    messages = {
        "missing": "does not exist",
        "empty": "0 bytes",
        "truncated": "truncated",
        "corrupt": "not a readable image",
    }
    for name, content in cases.items():
        path = tmp_path / name
        if content is not None:
            path.write_bytes(content)
        with pytest.raises(DatasetError) as exc:
            read_image(path, EQ)
        assert str(path) in str(exc.value)
        assert messages[name.split(".")[0]] in str(exc.value)


def test_size_must_fit_projection(tmp_path):
    path = tmp_path / "square.png"
    cv2.imwrite(str(path), np.zeros((64, 64), np.uint8))
    with pytest.raises(DatasetError, match=r"square.png: image is 64x64"):
        read_image(path, EQ)
    # A partial strip of 90 degrees is 4:1.
    cv2.imwrite(str(path), np.zeros((16, 64), np.uint8))
    assert read_image(path, Projection("equirectangular", (-45, 45))).shape == (16, 64)


def jpeg_with_xmp(path, image, xmp: str):
    ok, buf = cv2.imencode(".jpg", image)
    data = buf.tobytes()
    payload = b"http://ns.adobe.com/xap/1.0/\x00" + xmp.encode()
    app1 = b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    path.write_bytes(data[:2] + app1 + data[2:])


def gpano_xmp(heading=None, full=(64, 32), crop=(64, 32), left=0, top=0, attrs=True):
    fields = {
        "ProjectionType": "equirectangular",
        "FullPanoWidthPixels": full[0],
        "FullPanoHeightPixels": full[1],
        "CroppedAreaImageWidthPixels": crop[0],
        "CroppedAreaImageHeightPixels": crop[1],
        "CroppedAreaLeftPixels": left,
        "CroppedAreaTopPixels": top,
    }
    if heading is not None:
        fields["PoseHeadingDegrees"] = heading
    if attrs:
        body = " ".join(f'GPano:{k}="{v}"' for k, v in fields.items())
        desc = f'<rdf:Description rdf:about="" {body}/>'
    else:
        body = "".join(f"<GPano:{k}>{v}</GPano:{k}>" for k, v in fields.items())
        desc = f'<rdf:Description rdf:about="">{body}</rdf:Description>'
    return (
        '<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF '
        'xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#" '
        'xmlns:GPano="http://ns.google.com/photos/1.0/panorama/">'
        f"{desc}</rdf:RDF></x:xmpmeta>"
    )


@pytest.mark.parametrize("attrs", [True, False])
def test_gpano_photos_make_a_dataset(tmp_path, attrs):
    # Two full panoramas, headings from the XMP.
    for name, heading in (("a", 30.5), ("b", 300.0)):
        jpeg_with_xmp(tmp_path / f"{name}.jpg", grey_pattern(), gpano_xmp(heading, attrs=attrs))
    ds = open_source(tmp_path)
    assert ds.ids == ["a", "b"]
    np.testing.assert_allclose(ds.heading_deg, [30.5, 300.0])
    assert ds.projection == EQ and not ds.has_positions.any()
    assert read_image(ds.image_path(0), ds.projection).shape == (32, 64)


def test_gpano_vertical_crop_is_a_partial_strip(tmp_path):
    # A 64 x 16 crop from rows 8..24 of a 64 x 32 sphere covers latitudes 45 .. -45.
    p = tmp_path / "strip.jpg"
    jpeg_with_xmp(p, grey_pattern(64, 16), gpano_xmp(None, crop=(64, 16), top=8))
    gp = read_gpano(p)
    assert gp.crop_top == 8 and np.isnan(gp.heading_deg)
    ds = dataset_from_photos([p], root=tmp_path)
    assert ds.projection == Projection("equirectangular", (-45.0, 45.0))


def test_photo_without_gpano_or_partial_width_is_an_error(tmp_path):
    p = tmp_path / "plain.jpg"
    cv2.imwrite(str(p), grey_pattern())
    with pytest.raises(DatasetError, match="plain.jpg: no GPano"):
        open_source(tmp_path)
    q = tmp_path / "narrow.jpg"
    jpeg_with_xmp(q, grey_pattern(32, 32), gpano_xmp(0, crop=(32, 32)))
    with pytest.raises(DatasetError, match="narrow.jpg: the photo covers 32 of 64 columns"):
        dataset_from_photos([q], root=tmp_path)


def test_safe_name_is_flat_and_unique():
    a, b = safe_name("a/b.png"), safe_name("a_b.png")
    assert "/" not in a and a != b


@pytest.mark.parametrize("heading", ["nan", "inf"])
def test_gpano_numbers_must_be_finite(tmp_path, heading):
    path = tmp_path / "p.jpg"
    jpeg_with_xmp(path, grey_pattern(), gpano_xmp(heading=heading))
    with pytest.raises(DatasetError, match=f"PoseHeadingDegrees='{heading}' is not a finite"):
        read_gpano(path)
