"""Homing methods on analytic scenes: exact agreement with an independent ALV, and direction."""

import numpy as np
import pytest

from alvimg.alv import normalize
from alvimg.conventions import (
    angular_error,
    compass_from_xy,
    world_from_cam_yaw,
)
from alvimg.features import Features
from alvimg.homing import IMAGE_METHODS, METHODS, PairSet, homing_directions

# Methods over features (the holistic ones need images: tests/test_methods.py).
FEATURE_METHODS = {k: v for k, v in METHODS.items() if k not in IMAGE_METHODS}


def scene(seed=0, n_landmarks=300, grid=3, spacing=0.5):
    """Landmarks on the walls of a 6 x 5 m room and captures on a grid with random headings."""
    rng = np.random.default_rng(seed)
    side = rng.integers(0, 4, n_landmarks)
    s = rng.uniform(-1, 1, n_landmarks)
    x = np.select([side == 0, side == 1, side == 2], [3.0, -3.0, 3.0 * s], 3.0 * s)
    y = np.select([side == 0, side == 1, side == 2], [2.5 * s, 2.5 * s, 2.5], -2.5)
    landmarks = np.c_[x, y, rng.uniform(-1.0, 1.0, n_landmarks)]
    g = (np.arange(grid) - (grid - 1) / 2) * spacing
    xy = np.array([(a, b) for b in g for a in g])
    headings = rng.uniform(0, 2 * np.pi, len(xy))
    return landmarks, xy, headings


def features_of(landmarks, xy, heading):
    rel = landmarks - np.r_[xy, 0.0]
    dist = np.linalg.norm(rel, axis=1)
    b_cam = normalize(rel) @ world_from_cam_yaw(heading)  # cam_from_world on rows
    n = len(landmarks)
    return Features(
        uv=np.zeros((n, 2)),
        bearings_cam=b_cam,
        descriptors=np.zeros((n, 128), np.float32),
        size=(10.0 / dist).astype(np.float32),
        response=np.ones(n, np.float32),
        width=512,
        height=256,
    )


def all_pairs(landmarks, xy, headings, keep=None):
    feats = [features_of(landmarks, p, h) for p, h in zip(xy, headings, strict=True)]
    n = len(xy)
    hh, cc = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    off = hh != cc
    home, current = hh[off], cc[off]
    ids = np.arange(len(landmarks))
    mp, mh, mc = [], [], []
    for k in range(len(home)):
        sel = ids if keep is None else ids[keep[home[k]] & keep[current[k]]]
        mp.append(np.full(len(sel), k))
        mh.append(sel)
        mc.append(sel)
    pairs = PairSet(
        home,
        current,
        headings[current] - headings[home],
        feats,
        np.concatenate(mp),
        np.concatenate(mh),
        np.concatenate(mc),
    )
    return pairs


def test_alv_matches_independent_world_frame_computation():
    landmarks, xy, headings = scene()
    pairs = all_pairs(landmarks, xy, headings)
    # Independent: ALV of world-frame unit vectors at each position (eq. 1), difference (eq. 2).
    alv_world = np.array([normalize(landmarks - np.r_[p, 0.0]).mean(axis=0) for p in xy])
    hv = alv_world[pairs.current] - alv_world[pairs.home]
    expected = compass_from_xy(hv[:, 0], hv[:, 1])
    for name in ("alv", "alv_matched"):
        vec, used = METHODS[name](pairs)
        est, length = homing_directions(vec, headings[pairs.home])
        np.testing.assert_allclose(np.cos(est - expected), 1.0, atol=1e-12)
        np.testing.assert_allclose(length, np.hypot(hv[:, 0], hv[:, 1]), rtol=1e-9)
        assert np.all(used == len(landmarks))


def test_every_method_points_home_in_an_isotropic_room():
    landmarks, xy, headings = scene(seed=1, grid=5)
    pairs = all_pairs(landmarks, xy, headings)
    d = xy[pairs.home] - xy[pairs.current]
    truth = compass_from_xy(d[:, 0], d[:, 1])
    for name, vec_fn in FEATURE_METHODS.items():
        vec, _ = vec_fn(pairs)
        est, _ = homing_directions(vec, headings[pairs.home])
        err = np.degrees(angular_error(est, truth))
        assert err.max() < 90, name  # always a component towards home
        assert err.mean() < 25, name


def test_matched_alv_removes_the_density_bias_of_plain_alv():
    # A near wall yields more detections: keep landmarks with a probability falling with
    # distance, independently per capture (different detections at each place).
    landmarks, xy, headings = scene(seed=2, n_landmarks=1500, grid=5)
    rng = np.random.default_rng(5)
    dist = np.linalg.norm(landmarks[None, :, :2] - xy[:, None], axis=-1)
    keep = rng.random(dist.shape) < np.clip(1.2 / dist**2, 0, 1)
    feats = []
    for i in range(len(xy)):
        f = features_of(landmarks[keep[i]], xy[i], headings[i])
        feats.append(f)
    # Rebuild the pairs with per-capture keypoint indices.
    pairs = all_pairs(landmarks, xy, headings, keep=keep)
    index_in = [np.cumsum(k) - 1 for k in keep]
    pairs.features = feats
    pairs.match_home = np.array(
        [
            index_in[h][j]
            for h, j in zip(pairs.home[pairs.match_pair], pairs.match_home, strict=True)
        ]
    )
    pairs.match_current = np.array(
        [
            index_in[c][j]
            for c, j in zip(pairs.current[pairs.match_pair], pairs.match_current, strict=True)
        ]
    )
    d = xy[pairs.home] - xy[pairs.current]
    truth = compass_from_xy(d[:, 0], d[:, 1])
    errs = {}
    for name, fn in FEATURE_METHODS.items():
        vec, _ = fn(pairs)
        est, _ = homing_directions(vec, headings[pairs.home])
        errs[name] = np.degrees(angular_error(est, truth)).mean()
    assert errs["alv_matched"] < 20
    assert errs["alv"] > errs["alv_matched"] + 20


def test_hiss_sign_convention():
    # One landmark straight north of the current position, farther than from home (home is
    # north): it looks smaller now (contracted), so HiSS moves towards it, i.e. north.
    # (Five landmarks stacked at each place: a direction needs 8 or more matches.)
    z = np.linspace(-0.5, 0.5, 5)
    lm = np.r_[np.c_[0 * z, 3 + 0 * z, z], np.c_[0 * z, -3 + 0 * z, z]]
    xy = np.array([[0.0, 1.0], [0.0, 0.0]])
    headings = np.array([0.0, 0.0])
    pairs = all_pairs(lm, xy, headings)
    vec, used = METHODS["hiss"](pairs)
    est, _ = homing_directions(vec, headings[pairs.home])
    # pair 0: home 0 (north), current 1: go north (0 rad); pair 1: go south.
    assert np.degrees(est[0]) == pytest.approx(0.0, abs=1e-9)
    assert np.degrees(est[1]) == pytest.approx(180.0, abs=1e-9)
    assert used.tolist() == [10, 10]
