"""SIFT bearings: pixel -> bearing, the seam, latitude band and mask, matching, the cache."""

from dataclasses import replace

import cv2
import numpy as np
import pytest
from shared_data import REAL_PANORAMAS

from alvimg.conventions import Projection, angles_from_bearings
from alvimg.dataset import write_dataset
from alvimg.features import (
    FeatureSettings,
    extract_dataset_features,
    extract_features,
    features_dir,
)
from alvimg.loading import read_image
from alvimg.pairs.matching import MatchSettings, match_features

EQ = Projection()
REAL = REAL_PANORAMAS


def blob_image(w, h, centres, sigma=3.0):
    """Dark Gaussian blobs on grey; ``centres`` are (u, v) pixel indices, wrapping in u."""
    u = np.arange(w)[None, :]
    v = np.arange(h)[:, None]
    img = np.full((h, w), 200.0)
    for cu, cv in centres:
        du = (u - cu + w / 2) % w - w / 2  # wrapped distance across the seam
        img -= 150.0 * np.exp(-(du**2 + (v - cv) ** 2) / (2 * sigma**2))
    return np.clip(img, 0, 255).astype(np.uint8)


def real_panorama(name="dancing_hall.png", width=512):
    path = REAL / name
    if not path.is_file():
        pytest.skip(f"{path} not available")
    img = read_image(path, EQ)
    return cv2.resize(img, (width, width // 2), interpolation=cv2.INTER_AREA)


def test_blob_bearings_match_their_pixels():
    w, h = 256, 128
    centres = [(40.0, 64.0), (128.3, 50.0), (200.0, 80.7)]
    f = extract_features(blob_image(w, h, centres), EQ, FeatureSettings(max_features=0))
    for cu, cv in centres:
        d = np.hypot(f.uv[:, 0] - cu, f.uv[:, 1] - cv)
        k = np.argmin(d)
        assert d[k] < 0.05  # sub-pixel: OpenCV's quarter-pixel bias is corrected
        lon, lat = angles_from_bearings(f.bearings_cam[k])
        # Conventions: lon = ((u + 0.5) / W) 360 - 180, lat = 90 - ((v + 0.5) / H) 180.
        assert np.rad2deg(lon) == pytest.approx((f.uv[k, 0] + 0.5) / w * 360 - 180)
        assert np.rad2deg(lat) == pytest.approx(90 - (f.uv[k, 1] + 0.5) / h * 180)
    np.testing.assert_allclose(np.linalg.norm(f.bearings_cam, axis=1), 1.0)


def test_first_octave_zero_skips_the_finest_scales_only():
    # Blobs at known positions: without the upsampled octave they are found where they are,
    # at the same scale; on a real panorama the finest keypoints (sizes below the base
    # octave's) are gone.
    w, h = 512, 256
    centres = [(40.0, 128.0), (256.6, 100.0), (400.0, 160.7), (0.3, 128.0), (511.2, 90.0)]
    img = blob_image(w, h, centres, sigma=4.0)
    fine = extract_features(img, EQ, FeatureSettings(max_features=0))
    coarse = extract_features(img, EQ, FeatureSettings(max_features=0, first_octave=0))
    for cu, cv in centres:
        k_f, k_c = (
            np.argmin(np.hypot(np.mod(f.uv[:, 0] - cu + w / 2, w) - w / 2, f.uv[:, 1] - cv))
            for f in (fine, coarse)
        )
        assert (
            np.hypot(np.mod(coarse.uv[k_c, 0] - cu + w / 2, w) - w / 2, coarse.uv[k_c, 1] - cv)
            < 0.05
        )
        assert coarse.size[k_c] == pytest.approx(fine.size[k_f], rel=0.02)
    real = real_panorama()
    fine = extract_features(real, EQ, FeatureSettings(max_features=0))
    coarse = extract_features(real, EQ, FeatureSettings(max_features=0, first_octave=0))
    base_size = np.sort(coarse.size)[len(coarse) // 100]
    assert np.mean(fine.size < 0.8 * base_size) > 0.4  # most fine keypoints are finer ...
    assert np.mean(coarse.size < 0.8 * base_size) < 0.01  # ... than any coarse one
    assert len(coarse) < 0.6 * len(fine)


def _offsets_near(f, centre_u, centre_v, w, radius=12.0):
    """Keypoint offsets (du, dv, size) around a blob centre, wrapping du across the seam."""
    du = np.mod(f.uv[:, 0] - centre_u + w / 2, w) - w / 2
    dv = f.uv[:, 1] - centre_v
    near = np.hypot(du, dv) < radius
    # One location may carry several keypoints that differ only in orientation (a round blob
    # has no single dominant gradient direction); compare locations and scales.
    return np.unique(np.round(np.c_[du[near], dv[near], f.size[near]], 1), axis=0)


@pytest.mark.parametrize("first_octave", [-1, 0])
@pytest.mark.parametrize("seam_u", [-0.5, 0.0, 1.3, 254.7])
def test_feature_across_the_seam_is_found_once(seam_u, first_octave):
    # Two identical blobs half a turn apart (128 px: a multiple of every pyramid decimation):
    # one straddles the seam, its twin sits mid-image. The seam blob must yield exactly the
    # twin's keypoints, neither doubled (found again in the padding) nor cut.
    w, h = 256, 128
    twin_u = seam_u + 128
    img = blob_image(w, h, [(seam_u, 64.0), (twin_u, 64.0)], sigma=4.0)
    f = extract_features(img, EQ, FeatureSettings(max_features=0, first_octave=first_octave))
    assert f.uv[:, 0].min() >= -0.5 and f.uv[:, 0].max() < w - 0.5
    seam, twin = _offsets_near(f, seam_u, 64, w), _offsets_near(f, twin_u, 64, w)
    assert len(seam) >= 1
    np.testing.assert_allclose(seam, twin, atol=0.11)
    # Without the wrap padding the seam blob is cut by the image edge.
    f0 = extract_features(
        img, EQ, FeatureSettings(max_features=0, seam_pad=0.0, first_octave=first_octave)
    )
    seam0 = _offsets_near(f0, seam_u, 64, w)
    assert seam0.shape != twin.shape or not np.allclose(seam0, twin, atol=0.11)


def test_rolled_panorama_gives_rolled_keypoints():
    img = real_panorama()
    w = img.shape[1]
    shift = 128  # a multiple of the SIFT pyramid's decimation, so the grids coincide
    a = extract_features(img, EQ, FeatureSettings(max_features=0))
    b = extract_features(np.roll(img, shift, axis=1), EQ, FeatureSettings(max_features=0))
    au = np.mod(a.uv[:, 0] + shift + 0.5, w) - 0.5
    from scipy.spatial import cKDTree

    d, _ = cKDTree(b.uv).query(np.c_[au, a.uv[:, 1]])
    assert abs(len(a) - len(b)) <= 0.02 * len(a)
    assert np.mean(d < 0.05) > 0.97


def test_latitude_band_and_mask_exclude_keypoints():
    img = real_panorama()
    h, w = img.shape
    f = extract_features(img, EQ, FeatureSettings(lat_band_deg=(-20, 30), max_features=0))
    _, lat = angles_from_bearings(f.bearings_cam)
    assert len(f) > 20
    assert np.rad2deg(lat).min() >= -20 and np.rad2deg(lat).max() <= 30
    mask = np.ones((h, w), bool)
    mask[:, : w // 2] = False
    g = extract_features(img, EQ, FeatureSettings(max_features=0), mask=mask)
    assert len(g) > 20 and g.uv[:, 0].min() >= w // 2 - 0.5


def test_half_size_keypoint_mask_spares_descriptors_only(monkeypatch):
    """first_octave 0 hands SIFT a mask of the pixels that may hold a kept keypoint (seam
    padding, latitude band and mask off): the features are those of an unmasked detection
    filtered after, bit for bit, and fewer descriptors are computed."""
    import alvimg.features as features

    img = real_panorama(width=768)
    h, w = img.shape
    mask = np.ones((h, w), bool)
    mask[:, w // 3 : w // 2] = False
    mask[h // 2 : h // 2 + 7, :] = False
    settings = FeatureSettings(first_octave=0, lat_band_deg=(-50, 60), max_features=0)
    counted = []

    class Counting:  # the SIFT detector, counting the descriptors it computes
        def __init__(self, sift):
            self.sift = sift

        def detectAndCompute(self, image, m):
            kp, desc = self.sift.detectAndCompute(image, m)
            counted.append(len(kp))
            return kp, desc

    create = cv2.SIFT_create
    monkeypatch.setattr(cv2, "SIFT_create", lambda **kw: Counting(create(**kw)))
    masked = extract_features(img, EQ, settings, mask=mask)
    monkeypatch.setattr(features, "_half_size_mask", lambda keep, shape: None)
    plain = extract_features(img, EQ, settings, mask=mask)
    assert len(masked) > 50
    for name in ("uv", "bearings_cam", "descriptors", "size", "response"):
        assert np.array_equal(getattr(masked, name), getattr(plain, name)), name
    assert counted[0] < 0.9 * counted[1]  # the masked detection described fewer keypoints


def test_max_features_keeps_the_strongest_and_rootsift_is_unit():
    img = real_panorama()
    f = extract_features(img, EQ, FeatureSettings(max_features=100))
    full = extract_features(img, EQ, FeatureSettings(max_features=0))
    assert len(f) == 100
    assert np.all(np.diff(f.response) <= 0)
    assert f.response.min() >= np.sort(full.response)[-100] - 1e-6
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, rtol=1e-5)


def test_matching_a_rolled_panorama_recovers_the_roll():
    img = real_panorama()
    w = img.shape[1]
    shift = 77
    a = extract_features(img, EQ)
    b = extract_features(np.roll(img, shift, axis=1), EQ)
    m = match_features(a, b, MatchSettings())
    assert len(m) > 100
    du = np.mod(b.uv[m[:, 1], 0] - a.uv[m[:, 0], 0] + w / 2, w) - w / 2
    assert np.mean(np.abs(du - shift) < 1.0) > 0.95
    # Mutual check: no keypoint of b is used twice.
    assert len(np.unique(m[:, 1])) == len(m)


def test_dataset_features_are_cached_and_resume(tmp_path):
    rng = np.random.default_rng(1)
    (tmp_path / "ds" / "images").mkdir(parents=True)
    rows = []
    for i in range(3):
        centres = rng.uniform([0, 20], [128, 44], size=(15, 2))
        cv2.imwrite(str(tmp_path / "ds" / "images" / f"{i}.png"), blob_image(128, 64, centres, 2))
        rows.append({"image": f"images/{i}.png"})
    write_dataset(tmp_path / "ds", rows)
    from alvimg.dataset import load_dataset

    ds = load_dataset(tmp_path / "ds")
    settings = FeatureSettings(lat_band_deg=(-80, 80))
    feats, problems = extract_dataset_features(ds, settings, tmp_path / "cache", workers=1)
    assert not problems and all(len(f) > 5 for f in feats)
    folder = features_dir(tmp_path / "cache", settings, ds.projection)
    files = sorted(folder.glob("*.npz"))
    assert len(files) == 3
    stamps = {p: p.stat().st_mtime_ns for p in files}
    # Interrupted run: one file missing -> only that one is redone.
    files[1].unlink()
    again, _ = extract_dataset_features(ds, settings, tmp_path / "cache", workers=1)
    assert files[1].is_file()
    assert files[0].stat().st_mtime_ns == stamps[files[0]]
    assert files[2].stat().st_mtime_ns == stamps[files[2]]
    for f, g in zip(feats, again, strict=True):
        np.testing.assert_array_equal(f.uv, g.uv)
    # Other settings: another folder.
    assert features_dir(tmp_path / "cache", FeatureSettings(max_features=10)) != folder
    # A mask is known by its content: one mask in two output folders is one folder (and one
    # pair folder), another mask another.
    from alvimg.geometry.settings import AlignSettings
    from alvimg.pairs.cache import pairs_dir

    keep = np.full((64, 128), 255, np.uint8)
    keep[50:] = 0
    masks = [tmp_path / name / "body_mask.png" for name in ("out_a", "out_b", "out_c")]
    for path, rows in zip(masks, (50, 50, 40), strict=True):
        path.parent.mkdir()
        keep[:rows], keep[rows:] = 255, 0
        cv2.imwrite(str(path), keep)
    folders = [
        features_dir(tmp_path / "cache", replace(settings, mask=str(m)), ds.projection)
        for m in masks
    ]
    assert folders[0] == folders[1] != folders[2] and folder not in folders
    pair_folders = [
        pairs_dir(
            tmp_path / "cache", replace(settings, mask=str(m)), MatchSettings(), AlignSettings()
        )
        for m in masks
    ]
    assert pair_folders[0] == pair_folders[1] != pair_folders[2]
    # A broken image is reported, not raised, and the rest goes on.
    (tmp_path / "ds" / "images" / "2.png").write_bytes(b"")
    feats, problems = extract_dataset_features(ds, settings, tmp_path / "cache", workers=1)
    assert list(problems) == [2] and "0 bytes" in problems[2] and feats[2] is None


def test_mask_image_setting(tmp_path):
    img = real_panorama()
    h, w = img.shape
    mask = np.zeros((h // 2, w // 2), np.uint8)  # resized to the panorama on use
    mask[:, : w // 4] = 255  # keep the left half only
    cv2.imwrite(str(tmp_path / "mask.png"), mask)
    f = extract_features(img, EQ, FeatureSettings(max_features=0, mask=str(tmp_path / "mask.png")))
    assert len(f) > 20 and f.uv[:, 0].max() < w // 2


@pytest.mark.parametrize("first_octave", [-1, 0])
def test_black_tripod_band_is_masked_automatically(first_octave):
    """A 360 camera's painted-out tripod: the bottom rows black. Its edge makes keypoints
    (the same in every view) unless the automatic band mask drops them."""
    from alvimg.features import BAND_MARGIN, black_band_mask

    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 255, (256, 512)).astype(np.uint8), (0, 0), 2.0)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
    edge = 204  # latitude -53.4 deg: inside the default latitude band
    img[edge:] = 3
    keep = black_band_mask(img)
    margin = int(round(BAND_MARGIN * 256))
    assert keep[: edge - margin].all() and not keep[edge - margin :].any()
    assert black_band_mask(np.flipud(img))[edge - margin :].all()  # the band on top, mirrored
    assert black_band_mask(np.full((64, 128), 128, np.uint8)).all()  # no band: keep all
    settings = FeatureSettings(max_features=0, first_octave=first_octave)
    plain = extract_features(img, EQ, FeatureSettings(**{**settings.__dict__, "auto_mask": False}))
    masked = extract_features(img, EQ, settings)
    assert (plain.uv[:, 1] >= edge - margin).sum() > 5
    assert (masked.uv[:, 1] < edge - margin).all() and len(masked) > 500
