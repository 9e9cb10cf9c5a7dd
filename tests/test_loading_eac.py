"""GoPro MAX EAC frames: the documented layout, and a synthetic scene to EAC and back."""

import numpy as np
import pytest
from PIL import Image

from alvimg.conventions import EQUIRECTANGULAR
from alvimg.errors import AlvimgError
from alvimg.loading_eac import (
    EAC_LAYOUTS,
    eac_track_bearings,
    equirectangular_from_eac,
    read_gopro_eac,
)

LAYOUT_3K = EAC_LAYOUTS[1]  # 2272 x 736: the test runs in a second


def scene(bearings):
    """A smooth analytic brightness over the sphere (no seam, no pole singularity)."""
    x, y, z = np.moveaxis(bearings, -1, 0)
    return 128 + 50 * np.sin(4 * x + 1) + 40 * np.cos(5 * y) + 30 * np.sin(3 * z + 2 * x * y)


def test_layout_matches_the_gopro_description():
    b = eac_track_bearings(LAYOUT_3K)
    h, w = LAYOUT_3K.height, LAYOUT_3K.width
    side, centre = LAYOUT_3K.side_px, LAYOUT_3K.centre_px
    mid = h // 2

    def near(v, target, tol_deg=1.0):
        return np.degrees(np.arccos(np.clip(v @ np.asarray(target, float), -1, 1))) < tol_deg

    # An outer tile's middle column starts its right half: it sees the face centre shifted by
    # the lens overlap (blend_px of the tile's 768: about 2 deg).

    # Track 0: left | front | right, upright (top rows look up).
    assert near(b[0][mid, w // 2], [0, 1, 0])
    assert near(b[0][mid, side // 2], [-1, 0, 0], 3.0)
    assert near(b[0][mid, side + centre + side // 2], [1, 0, 0], 3.0)
    assert b[0][0, w // 2, 2] > 0.6 and b[0][-1, w // 2, 2] < -0.6
    # Track 5: down | back | top, turned 90 deg: each tile's top row faces the camera's right.
    assert near(b[5][mid, side // 2], [0, 0, -1], 3.0)
    assert near(b[5][mid, w // 2], [0, -1, 0])
    assert near(b[5][mid, side + centre + side // 2], [0, 0, 1], 3.0)
    assert b[5][0, w // 2, 0] > 0.6
    # Neighbouring columns see neighbouring directions across every tile border (no flip);
    # the outer tiles repeat directions across their lens overlap (a jump back of 2 blend_px).
    for track in (0, 5):
        step = np.degrees(np.arccos(np.clip((b[track][:, 1:] * b[track][:, :-1]).sum(-1), -1, 1)))
        for border in (side, side + centre):
            assert step[:, border - 1].max() < 0.3
    # The two tracks cover the sphere: every direction lies within 1 deg of a pixel of every
    # 8th row and column (8 px of a 736 px face are about 1 deg).
    both = np.concatenate([b[t][::8, ::8].reshape(-1, 3) for t in (0, 5)])
    probe = EQUIRECTANGULAR.pixel_grid_bearings(64, 32).reshape(-1, 3)
    assert np.degrees(np.arccos(np.clip(probe @ both.T, -1, 1).max(axis=1))).max() < 1.0


def test_synthetic_scene_round_trip(tmp_path):
    b = eac_track_bearings(LAYOUT_3K)
    tracks = {t: np.clip(np.rint(scene(b[t])), 0, 255).astype(np.uint8) for t in (0, 5)}
    width = 2048
    pano = equirectangular_from_eac(tracks[0], tracks[5], width)
    assert pano.shape == (width // 2, width)
    truth = scene(EQUIRECTANGULAR.pixel_grid_bearings(width, width // 2))
    err = np.abs(pano.astype(float) - truth)
    # Bilinear sampling of a smooth scene quantised to 8 bits: about half a grey level.
    assert err.mean() < 0.8, err.mean()
    assert err.max() < 6, err.max()
    # A colour frame read from two files gives the same panorama in every channel.
    for t in (0, 5):
        Image.fromarray(np.repeat(tracks[t][..., None], 3, axis=2)).save(tmp_path / f"t{t}.png")
    rgb = read_gopro_eac(tmp_path / "t0.png", tmp_path / "t5.png", width)
    assert rgb.shape == (width // 2, width, 3)
    assert np.abs(rgb[..., 1].astype(int) - pano).max() <= 1


def test_bad_tracks_name_the_file(tmp_path):
    Image.fromarray(np.zeros((100, 300, 3), np.uint8)).save(tmp_path / "a.png")
    Image.fromarray(np.zeros((736, 2272, 3), np.uint8)).save(tmp_path / "b.png")
    (tmp_path / "c.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(AlvimgError, match=r"a\.png: 300x100 is not a GoPro MAX track size"):
        read_gopro_eac(tmp_path / "a.png", tmp_path / "b.png", 512)
    with pytest.raises(AlvimgError, match=r"c\.jpg: cannot read"):
        read_gopro_eac(tmp_path / "b.png", tmp_path / "c.jpg", 512)


def _tool():
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / "make_garden_walk.py"
    spec = importlib.util.spec_from_file_location("make_garden_walk", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass looks its module up
    spec.loader.exec_module(module)
    return module


def test_shipped_garden_walk_is_what_its_tool_writes(tmp_path):
    from pathlib import Path

    from alvimg.dataset import load_dataset

    shipped = Path(__file__).resolve().parents[1] / "datasets" / "garden_walk"
    ds = load_dataset(shipped)
    assert len(ds) == 10 and not ds.has_positions.any() and not ds.has_heading.any()
    with Image.open(ds.image_path(0)) as im:
        assert im.size == (2048, 1024)
    assert "Copyright (c) 2021 Trek View Limited" in (shipped / "LICENSE-MIT.txt").read_text()
    tool = _tool()
    assert tool.default_out(tool.SHIPPED) == Path("datasets/garden_walk")
    tool.write_metadata(tmp_path)
    for name in ("captures.csv", "dataset.json", "README.md"):
        assert (tmp_path / name).read_text() == (shipped / name).read_text(), name
    # It cannot download: without the raw frames it names what is missing.
    with pytest.raises(AlvimgError, match=r"raw: missing raw frames \(no track0/<VIDEO>_<N>\.jpg"):
        tool.make(tmp_path / "raw", tmp_path / "out", None)


def test_tool_rebuilds_a_frame_from_raw_tracks(tmp_path):
    """tools/make_garden_walk.py on one synthetic 5.6K frame (two tracks of a known scene)."""
    tool = _tool()
    bearings = eac_track_bearings(EAC_LAYOUTS[0])
    for t in (0, 5):
        (tmp_path / "raw" / f"track{t}").mkdir(parents=True)
        track = np.clip(np.rint(scene(bearings[t])), 0, 255).astype(np.uint8)
        rgb = np.repeat(track[..., None], 3, axis=2)
        Image.fromarray(rgb).save(tmp_path / "raw" / f"track{t}" / "GS018421_1.jpg", quality=95)
    licences = tmp_path / "lic"
    licences.mkdir()
    for name in tool.LICENSES:
        (licences / name).write_text("licence text\n")
    tool.make(tmp_path / "raw", tmp_path / "out", licences)
    with Image.open(tmp_path / "out" / "images" / "frame_01.jpg") as im:
        pano = np.asarray(im.convert("L"), float)
    assert pano.shape == (1024, 2048)
    truth = scene(EQUIRECTANGULAR.pixel_grid_bearings(2048, 1024))
    assert np.abs(pano - truth).mean() < 2.0  # two JPEG passes and a Lanczos downscale
    assert (tmp_path / "out" / "captures.csv").read_text().startswith("id,image\nframe_01,")


def _eac_tracks_of(pano: np.ndarray, layout) -> dict[int, np.ndarray]:
    """The two GoPro MAX tracks that see an equirectangular panorama (the inverse mapping)."""
    import cv2

    h, w = pano.shape[:2]
    tracks = {}
    for t, bearings in eac_track_bearings(layout).items():
        u, v, _ = EQUIRECTANGULAR.pixels_from_bearings(bearings, w, h)
        tracks[t] = cv2.remap(
            pano,
            np.asarray(u, np.float32),  # pixel-index coordinates, as cv2.remap takes them
            np.asarray(v, np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_WRAP,
        )
    return tracks


def test_tool_converts_a_3k_video(tmp_path):
    """A 3K pass (testframes/3k of the source: GS018423_N, 2272 x 736 tracks, any frame
    numbers): the garden's own frames turned into 3K tracks come back as the same panoramas."""
    from pathlib import Path

    from alvimg.dataset import load_dataset

    tool = _tool()
    garden = Path(__file__).resolve().parents[1] / "datasets" / "garden_walk" / "images"
    raw, out = tmp_path / "3k", tmp_path / "garden_3k"
    for t in (0, 5):
        (raw / f"track{t}").mkdir(parents=True)
    truth = {}
    for n, source in ((4, "frame_03.jpg"), (12, "frame_07.jpg")):
        with Image.open(garden / source) as im:
            truth[n] = np.asarray(im.convert("RGB"))
        for t, track in _eac_tracks_of(truth[n], EAC_LAYOUTS[1]).items():
            Image.fromarray(track).save(raw / f"track{t}" / f"GS018423_{n}.jpg", quality=95)
    # Licence files missing from --licenses: refused before any frame is converted.
    with pytest.raises(AlvimgError, match=r"nolic/LICENSE-MIT\.txt: licence file not found"):
        tool.make(raw, out, tmp_path / "nolic")
    assert not out.exists()
    video = tool.make(raw, out, None)  # the licence: the shipped set's (one repository)
    assert (video.video, video.frames, video.layout.name) == ("GS018423", (4, 12), "3K")
    assert tool.default_out(video) == Path("datasets/gs018423_3k")  # not the shipped set
    shipped = garden.parent / "LICENSE-MIT.txt"
    assert (out / "LICENSE-MIT.txt").read_text() == shipped.read_text()
    ds = load_dataset(out)
    assert list(ds.ids) == ["frame_04", "frame_12"] and ds.name == "garden_3k"
    for n in (4, 12):
        with Image.open(out / "images" / f"frame_{n:02d}.jpg") as im:
            pano = np.asarray(im.convert("RGB"), float)
        assert pano.shape == truth[n].shape
        # Two JPEG passes and two resamplings of a real photo: a few grey levels; a
        # misplaced tile would be off by tens.
        err = np.abs(pano - truth[n]).mean(axis=-1)
        # Measured 2.6 and 2.3 (median 1.0); half a track pixel off gives 5.1.
        assert err.mean() < 3.5, err.mean()
        assert np.median(err) < 2.0
    readme = (out / "README.md").read_text()
    assert "GoPro MAX 3K" in readme and "testframes/3k/track0/GS018423_{4,12}.jpg" in readme
    assert "2272 x 736" in readme and "frame_01` and `frame_02`" not in readme
    meta = (out / "dataset.json").read_text()
    assert '"home": "frame_04"' in meta and "testframes/3k" in meta


def test_tool_refuses_mixed_raw_folders(tmp_path):
    tool = _tool()
    raw = tmp_path / "raw"
    for t in (0, 5):
        (raw / f"track{t}").mkdir(parents=True)
    blank = {k: np.zeros((lay.height, lay.width, 3), np.uint8) for k, lay in enumerate(EAC_LAYOUTS)}
    Image.fromarray(blank[1]).save(raw / "track0" / "GS018423_1.jpg")
    with pytest.raises(AlvimgError, match=r"missing raw frames \(.*track5/GS018423_1\.jpg\)"):
        tool.find_raw_video(raw)
    Image.fromarray(blank[1]).save(raw / "track5" / "GS018423_1.jpg")
    Image.fromarray(blank[0]).save(raw / "track0" / "GS018423_2.jpg")
    Image.fromarray(blank[0]).save(raw / "track5" / "GS018423_2.jpg")
    with pytest.raises(AlvimgError, match=r"GS018423_2\.jpg: a 5\.6K track \(4096x1344\) among 3K"):
        tool.find_raw_video(raw)
    Image.fromarray(blank[1]).save(raw / "track0" / "GS018421_1.jpg")
    with pytest.raises(AlvimgError, match=r"frames of 2 videos \(GS018421, GS018423\)"):
        tool.find_raw_video(raw)
