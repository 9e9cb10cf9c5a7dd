"""The conventions of docs/CONVENTIONS.md, checked against hand-computed values."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from alvimg.conventions import (
    Projection,
    angular_error,
    compass_from_xy,
    rotate_bearings_yaw,
    world_from_cam_yaw,
    wrap_2pi,
    xy_from_compass,
)
from alvimg.errors import AlvimgError

PROJECTIONS = [
    Projection(),
    Projection("equirectangular", (-30.0, 45.0)),
    Projection("cylindrical", (-40.0, 50.0)),
]


def test_equirectangular_pixel_centres_match_the_written_formulas():
    W, H = 1024, 512
    proj = Projection()
    u = np.array([0, 511, 512, 1023, 256])
    v = np.array([0, 255, 256, 511, 100])
    b = proj.bearings_from_pixels(u, v, W, H)
    lam = np.deg2rad((u + 0.5) / W * 360 - 180)
    phi = np.deg2rad(90 - (v + 0.5) / H * 180)
    expected = np.stack([np.cos(phi) * np.sin(lam), np.cos(phi) * np.cos(lam), np.sin(phi)], -1)
    np.testing.assert_allclose(b, expected, atol=1e-12)


def test_image_centre_is_forward_and_right_is_positive_longitude():
    proj = Projection()
    W, H = 360, 180
    # The centre of the image (between the two middle columns, on the horizon) looks along +y.
    b = proj.bearings_from_pixels(np.array([W / 2 - 0.5]), np.array([H / 2 - 0.5]), W, H)
    np.testing.assert_allclose(b[0], [0, 1, 0], atol=1e-12)
    # A quarter width to the right of centre is the camera's right (+x).
    b = proj.bearings_from_pixels(np.array([3 * W / 4 - 0.5]), np.array([H / 2 - 0.5]), W, H)
    np.testing.assert_allclose(b[0], [1, 0, 0], atol=1e-12)
    # The top row looks up.
    assert proj.bearings_from_pixels(np.array([0]), np.array([0]), W, H)[0, 2] > 0.99


def test_cylindrical_rows_are_linear_in_tan_latitude():
    proj = Projection("cylindrical", (-30.0, 60.0))
    H = 300
    v = np.arange(H)
    lat = proj.lat_from_row(v, H)
    lo, hi = np.tan(np.deg2rad(-30.0)), np.tan(np.deg2rad(60.0))
    np.testing.assert_allclose(np.tan(lat), hi - (v + 0.5) / H * (hi - lo), atol=1e-12)
    # The image edges (not pixel centres) are the field of view's limits.
    np.testing.assert_allclose(proj.lat_from_row(-0.5, H), np.deg2rad(60.0))
    np.testing.assert_allclose(proj.lat_from_row(H - 0.5, H), np.deg2rad(-30.0))


@pytest.mark.parametrize("proj", PROJECTIONS, ids=lambda p: f"{p.kind}{p.vertical_fov_deg}")
@pytest.mark.parametrize("width", [64, 1024, 2048])
def test_pixel_bearing_pixel_round_trip(proj, width):
    H = proj.height_for_width(width)
    rng = np.random.default_rng(width)
    u = rng.uniform(-0.49, width - 0.51, 500)
    v = rng.uniform(-0.49, H - 0.51, 500)
    b = proj.bearings_from_pixels(u, v, width, H)
    np.testing.assert_allclose(np.linalg.norm(b, axis=-1), 1.0, atol=1e-12)
    u2, v2, visible = proj.pixels_from_bearings(b, width, H)
    assert visible.all()
    np.testing.assert_allclose(u2, u, atol=1e-7)
    np.testing.assert_allclose(v2, v, atol=1e-7)


@settings(max_examples=200, deadline=None)
@given(
    lon=st.floats(-179.9, 179.9),
    lat=st.floats(-89.9, 89.9),
    lo=st.floats(-80, 0),
    hi=st.floats(5, 80),
)
def test_bearing_pixel_bearing_round_trip_property(lon, lat, lo, hi):
    for proj in (Projection(), Projection("cylindrical", (lo, hi))):
        W = 1000
        H = proj.height_for_width(W)
        lat_use = np.clip(lat, proj.vertical_fov_deg[0], proj.vertical_fov_deg[1])
        lam, phi = np.deg2rad(lon), np.deg2rad(lat_use)
        b = np.array([np.cos(phi) * np.sin(lam), np.cos(phi) * np.cos(lam), np.sin(phi)])
        u, v, visible = proj.pixels_from_bearings(b, W, H)
        assert visible
        np.testing.assert_allclose(proj.bearings_from_pixels(u, v, W, H), b, atol=1e-9)


def test_bearings_outside_the_vertical_field_are_not_visible():
    proj = Projection("equirectangular", (-20.0, 20.0))
    b = np.array([[0, 1, 0], [0, 1, 1], [0, 1, -1]], dtype=float)
    _, _, visible = proj.pixels_from_bearings(b, 360, 40)
    assert visible.tolist() == [True, False, False]


def test_compass_bearings_are_clockwise_from_north():
    xy = np.array([[0, 1], [1, 0], [0, -1], [-1, 0]], dtype=float)
    np.testing.assert_allclose(compass_from_xy(xy[:, 0], xy[:, 1]), np.deg2rad([0, 90, 180, 270]))
    np.testing.assert_allclose(xy_from_compass(np.deg2rad([0, 90, 180, 270])), xy, atol=1e-12)


def test_world_bearing_of_a_pixel_is_heading_plus_longitude():
    heading = np.deg2rad(30.0)
    lam = np.deg2rad(45.0)
    b_cam = np.array([np.sin(lam), np.cos(lam), 0.0])
    b_world = rotate_bearings_yaw(b_cam, heading)
    assert np.rad2deg(compass_from_xy(b_world[0], b_world[1])) == pytest.approx(75.0)
    np.testing.assert_allclose(world_from_cam_yaw(heading) @ b_cam, b_world, atol=1e-12)
    # The camera's forward axis points along (sin theta, cos theta).
    fwd = rotate_bearings_yaw(np.array([0.0, 1.0, 0.0]), heading)
    np.testing.assert_allclose(fwd[:2], [np.sin(heading), np.cos(heading)], atol=1e-12)


def test_angular_error_wraps_to_0_180():
    a = np.deg2rad([0, 350, 10, 180, 90])
    b = np.deg2rad([359, 10, 350, 0, 270])
    np.testing.assert_allclose(np.rad2deg(angular_error(a, b)), [1, 20, 20, 180, 180], atol=1e-9)
    assert float(wrap_2pi(-1e-18)) < 2 * np.pi


def test_projection_validation_and_aspect():
    with pytest.raises(AlvimgError, match="not one of"):
        Projection("fisheye")
    with pytest.raises(AlvimgError, match="poles"):
        Projection("cylindrical", (-90, 90))
    with pytest.raises(AlvimgError, match="lo < hi"):
        Projection("equirectangular", (10, -10))
    assert Projection().aspect() == pytest.approx(2.0)
    assert Projection("equirectangular", (-45, 45)).aspect() == pytest.approx(4.0)
    Projection().check_size(1024, 512)
    with pytest.raises(AlvimgError, match="1024x600"):
        Projection().check_size(1024, 600, where="img.png")
