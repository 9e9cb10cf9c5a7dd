"""The ALV core against analytic truth."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from landmark_pairs import pairs_of_landmarks
from scipy.spatial.transform import Rotation

from alvimg.alv import (
    alv_ragged,
    average_landmark_vector,
    homing_direction,
    homing_vector,
    normalize,
)
from alvimg.conventions import angular_error, compass_from_xy


def bearings_to(landmarks, position):
    return normalize(landmarks - position)


def ring(n=360, radius=5.0, z=0.0):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([radius * np.cos(a), radius * np.sin(a), np.full(n, z)])


def test_alv_is_the_mean_of_unit_vectors_and_weights_and_masks_apply():
    b = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(average_landmark_vector(b), [1 / 3] * 3)
    np.testing.assert_allclose(average_landmark_vector(b, weights=[2, 1, 1]), [0.5, 0.25, 0.25])
    np.testing.assert_allclose(average_landmark_vector(b, mask=[True, False, False]), [1, 0, 0])
    np.testing.assert_allclose(average_landmark_vector(b, mask=[False] * 3), [0, 0, 0])


def test_homing_vector_is_zero_at_home():
    landmarks = np.random.default_rng(0).uniform(-5, 5, (100, 3))
    home = np.array([0.3, -0.2, 1.0])
    a = average_landmark_vector(bearings_to(landmarks, home))
    np.testing.assert_allclose(homing_vector(a, a), 0.0)


def test_isotropic_ring_homing_points_home_from_everywhere():
    landmarks = ring()
    home = np.array([0.5, -0.3, 0.0])
    alv_home = average_landmark_vector(bearings_to(landmarks, home))
    g = np.linspace(-2, 2, 9)
    currents = np.array([[x, y, 0.0] for x in g for y in g])
    currents = currents[np.linalg.norm(currents - home, axis=1) > 1e-6]
    # Batched: (C, N, 3) bearings of every landmark from every current position.
    b = normalize(landmarks[None] - currents[:, None])
    hv = homing_vector(average_landmark_vector(b), alv_home)
    bearing, length = homing_direction(hv)
    to_home = home[None, :2] - currents[:, :2]
    truth = compass_from_xy(to_home[:, 0], to_home[:, 1])
    # For a circular ring the ALV homing direction is exact for points inside.
    assert np.rad2deg(angular_error(bearing, truth)).max() < 1.0
    assert (length > 0).all()


def test_homing_vector_with_known_depth_is_exactly_the_displacement():
    # Eq. (1)-(2) with full (non-unit) landmark vectors: homing = d - x exactly.
    rng = np.random.default_rng(1)
    landmarks = rng.uniform(-5, 5, (50, 3))
    x, d = np.array([1.0, 2.0, 0.0]), np.array([-1.0, 0.5, 0.0])
    hv = homing_vector(
        average_landmark_vector(landmarks - x), average_landmark_vector(landmarks - d)
    )
    np.testing.assert_allclose(hv, d - x, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 200))
def test_rotating_all_bearings_rotates_the_alv(seed, n):
    rng = np.random.default_rng(seed)
    b = normalize(rng.normal(size=(n, 3)))
    rot = Rotation.random(random_state=seed)
    np.testing.assert_allclose(
        average_landmark_vector(rot.apply(b)), rot.apply(average_landmark_vector(b)), atol=1e-12
    )


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_ragged_alv_equals_per_capture_alv(seed):
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 30, size=6)
    groups = [normalize(rng.normal(size=(c, 3))) for c in counts]
    flat = np.concatenate(groups) if counts.sum() else np.zeros((0, 3))
    group = np.repeat(np.arange(len(counts)), counts)
    alv, count = alv_ragged(flat, group, len(counts))
    np.testing.assert_array_equal(count, counts)
    for g, c, a in zip(groups, counts, alv, strict=True):
        expected = g.mean(axis=0) if c else np.zeros(3)
        np.testing.assert_allclose(a, expected, atol=1e-12)


def test_homing_direction_reports_compass_bearing_and_floor_length():
    bearing, length = homing_direction(np.array([[3.0, 4.0, 7.0], [0.0, -1.0, 0.0]]))
    np.testing.assert_allclose(np.rad2deg(bearing), [np.rad2deg(np.arctan2(3, 4)), 180.0])
    np.testing.assert_allclose(length, [5.0, 1.0])


def test_alv_layout_undoes_the_turn_of_landmarks_crowded_ahead_and_behind():
    """A walk along a path: the landmarks lie ahead and behind (+-15 deg), 8-12 m away. The
    matched ALV turns the home direction towards the side by up to ~50 deg (motion along the
    path barely moves those bearings); balancing in azimuth cannot help (no landmark on the
    sides); alv_layout, M^-1 times the same difference, is within a fraction of a degree."""
    from alvimg.conventions import wrap_pi
    from alvimg.homing import METHODS, homing_directions

    rng = np.random.default_rng(5)
    n = 300
    az = np.where(rng.random(n) < 0.5, 0.0, np.pi) + rng.normal(0, np.deg2rad(15), n)
    el = rng.uniform(-0.4, 0.4, n)
    r = rng.uniform(8, 12, n)
    landmarks = r[:, None] * np.c_[np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)]
    ang = np.deg2rad([30, 60, 90, 120, 150, 200, 250, 300])
    xy = np.r_[[[0.0, 0.0]], 0.5 * np.c_[np.sin(ang), np.cos(ang)]]
    headings = rng.uniform(0, 2 * np.pi, len(xy))
    pairs = pairs_of_landmarks(landmarks, xy, headings)
    d = xy[pairs.home] - xy[pairs.current]
    truth = compass_from_xy(d[:, 0], d[:, 1])
    err = {}
    for name in ("alv_matched", "alv_balanced", "alv_layout"):
        res = METHODS[name](pairs)
        assert res.answered.all(), name
        est, _ = homing_directions(res.vectors, headings[pairs.home])
        err[name] = np.rad2deg(np.abs(wrap_pi(est - truth)))
    assert err["alv_matched"].max() > 30.0, err  # the bias this method exists for
    assert err["alv_balanced"].max() > 30.0, err
    assert err["alv_layout"].max() < 1.0, err


def test_layout_tensors_eigenvalues_and_abstention_on_one_line():
    from alvimg.homing.alv import LAYOUT_MIN_EIGENVALUE, homing_alv_layout, layout_tensors

    el = np.deg2rad(30.0)
    lone = np.array([[0.0, np.cos(el), np.sin(el)]])  # straight ahead, 30 deg up
    np.testing.assert_allclose(
        np.linalg.eigvalsh(layout_tensors(lone, [0], 1))[0], [np.sin(el) ** 2, 1.0]
    )
    a = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    horizon = np.c_[np.sin(a), np.cos(a), np.zeros(36)]
    both = layout_tensors(np.r_[horizon, lone], np.r_[np.zeros(36), 1], 3)
    np.testing.assert_allclose(both[0], 0.5 * np.eye(2), atol=1e-12)
    np.testing.assert_allclose(both[2], np.eye(2))  # no bearing
    # Landmarks on the horizon straight ahead and behind only: motion along that line moves
    # none of them, so no direction; one a little off the line (eigenvalue 0.03) answers.
    line = np.array([[0.0, 20.0, 0.0], [0.0, -20.0, 0.0]] * 5)
    xy = np.array([[0.0, 0.0], [0.3, 0.4]])
    pairs = pairs_of_landmarks(line, xy, np.zeros(2))
    assert not homing_alv_layout(pairs).answered[0]
    off = line + np.array([[np.sin(np.deg2rad(10)) * 20, 0, 0]] * 10)
    pairs = pairs_of_landmarks(off, xy, np.zeros(2))
    assert np.sin(np.deg2rad(10)) ** 2 > LAYOUT_MIN_EIGENVALUE
    assert homing_alv_layout(pairs).answered[0]
