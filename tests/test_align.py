"""Alignment: rotations of real panoramas, the essential model, the visual compass."""

import cv2
import numpy as np
import pytest
from shared_data import REAL_PANORAMAS

from alvimg.align import (
    AlignSettings,
    estimate_rotation,
    kabsch,
    visual_compass_spectra,
    visual_compass_yaws,
    yaw_from_rotation,
)
from alvimg.alv import normalize
from alvimg.conventions import Projection, world_from_cam_yaw, wrap_pi
from alvimg.features import extract_features, match_features
from alvimg.loading import read_image

EQ = Projection()
REAL = REAL_PANORAMAS
PHOTOS = ["autoshop_01.png", "dancing_hall.png", "sepulchral_chapel_rotunda.png"]


def rotation(yaw, pitch, roll):
    """b = R a for a camera turned by ``yaw`` (heading difference) and tilted."""
    cz, sz = np.cos(yaw), np.sin(yaw)
    cx, sx = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(roll), np.sin(roll)
    rz = np.array([[cz, sz, 0], [-sz, cz, 0], [0, 0, 1]])  # world_from_cam_yaw form
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return rx @ ry @ rz


def rerender(img, b_from_a):
    """The panorama seen by a camera rotated so that bearings map b = R a (bilinear remap)."""
    h, w = img.shape
    bearings_b = EQ.pixel_grid_bearings(w, h)
    bearings_a = bearings_b @ b_from_a  # R^T b
    u, v, _ = EQ.pixels_from_bearings(bearings_a, w, h)
    wrapped = np.concatenate([img, img[:, :1]], axis=1)  # bilinear across the seam
    return cv2.remap(
        wrapped,
        np.mod(u, w).astype(np.float32),
        v.astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )


def test_yaw_from_rotation_inverts_world_from_cam_yaw():
    yaws = np.linspace(-np.pi, np.pi, 13, endpoint=False)
    np.testing.assert_allclose(
        yaw_from_rotation(world_from_cam_yaw(yaws)), wrap_pi(yaws), atol=1e-12
    )


@pytest.mark.parametrize("photo", PHOTOS)
def test_feature_alignment_recovers_rotations_of_real_panoramas(photo):
    path = REAL / photo
    if not path.is_file():
        pytest.skip(f"{path} not available")
    img = read_image(path, EQ)
    rng = np.random.default_rng(7)
    feats_a = extract_features(img, EQ)
    for yaw_deg, pitch_deg, roll_deg in [(37.3, 0.0, 0.0), (-121.6, 3.0, -2.0), (178.2, -4.0, 5.0)]:
        r_true = rotation(*np.deg2rad([yaw_deg, pitch_deg, roll_deg]))
        other = rerender(img, r_true).astype(float)
        # Exposure change and sensor noise.
        other = np.clip(0.65 * other + 25 + rng.normal(0, 4.0, other.shape), 0, 255)
        feats_b = extract_features(other.astype(np.uint8), EQ)
        m = match_features(feats_a, feats_b)
        est = estimate_rotation(feats_a.bearings_cam[m[:, 0]], feats_b.bearings_cam[m[:, 1]])
        assert est.model == "rotation" and est.n_inliers > 100
        angle = np.degrees(np.arccos(np.clip((np.trace(est.b_from_a.T @ r_true) - 1) / 2, -1, 1)))
        assert angle < 1.0, f"{photo}: 3-D rotation error {angle:.3f} deg"
        yaw_err = np.degrees(abs(wrap_pi(est.yaw_rad - yaw_from_rotation(r_true))))
        assert yaw_err < 1.0, f"{photo}: yaw error {yaw_err:.3f} deg"


def scene_bearings(rng, n, ca, cb, tha, thb, noise=0.001, outliers=0.25):
    points = np.c_[rng.uniform(-4, 4, (n, 2)), rng.uniform(-1, 1.5, n)]
    ba = normalize((points - ca) @ world_from_cam_yaw(tha))  # cam_from_world applied to rows
    bb = normalize((points - cb) @ world_from_cam_yaw(thb))
    ba = normalize(ba + rng.normal(0, noise, ba.shape))
    bb = normalize(bb + rng.normal(0, noise, bb.shape))
    bad = rng.random(n) < outliers
    bb[bad] = normalize(rng.normal(size=(bad.sum(), 3)))
    return ba, bb, bad


def test_essential_model_handles_parallax_and_outliers():
    rng = np.random.default_rng(3)
    ca, cb = np.array([0.3, -0.2, 0.0]), np.array([-0.9, 0.8, 0.0])
    tha, thb = 0.7, -1.9
    ba, bb, bad = scene_bearings(rng, 400, ca, cb, tha, thb)
    est = estimate_rotation(ba, bb)
    assert est.model == "essential"
    assert np.degrees(abs(wrap_pi(est.yaw_rad - (tha - thb)))) < 0.5
    assert np.mean(est.inliers == ~bad) > 0.97
    # Translation: view a's centre seen from b, in b's frame.
    t_true = normalize((ca - cb) @ world_from_cam_yaw(thb))
    assert np.degrees(np.arccos(est.translation @ t_true)) < 3.0
    # A least-squares rotation of the true inliers absorbs the parallax as a tilt: the
    # essential model's rotation is closer to the truth (pure yaw).
    r_only = kabsch(ba[~bad], bb[~bad])
    tilt = np.degrees(np.arccos(np.clip(r_only[2, 2], -1, 1)))
    assert tilt > 3 * np.degrees(np.arccos(np.clip(est.b_from_a[2, 2], -1, 1)))


def test_too_few_matches_fail_visibly():
    rng = np.random.default_rng(0)
    a = normalize(rng.normal(size=(30, 3)))
    b = normalize(rng.normal(size=(30, 3)))  # unrelated: no model fits
    est = estimate_rotation(a, b, AlignSettings(min_inliers=12))
    assert est.model == "failed" and not est.ok and est.n_inliers == 0
    assert estimate_rotation(a[:5], b[:5]).model == "failed"


def test_visual_compass_sub_column_shift():
    path = REAL / "circus_arena.png"
    if not path.is_file():
        pytest.skip(f"{path} not available")
    img = read_image(path, EQ)
    settings = AlignSettings(visual_width=512)
    truths = np.deg2rad([0.0, 12.34, -97.5, 179.0])
    images = [rerender(img, rotation(y, 0, 0)) for y in truths]
    spectra = visual_compass_spectra(images, EQ, settings)
    homes = np.zeros(len(truths), int)
    currents = np.arange(len(truths))
    delta = visual_compass_yaws(spectra, homes, currents)
    # rotation(y) turns the camera so that heading_current - heading_home = -y.
    err = np.degrees(np.abs(wrap_pi(delta + truths)))
    assert err.max() < 0.2, err  # far below one column of 512 (0.7 deg)
