"""The ALV core against analytic truth."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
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
