"""Min-warping's compiled search against a straightforward numpy reference, on random strips.

The reference below computes the whole scale-plane stack of NSAD column distances and every
``(alpha, x, nu, psi)`` lookup as one array, as the method's definition reads (Moeller et
al. 2010); the library computes only the distances a search window reads, in a numba
kernel. Both sum each column's L1 distance in float64 (exact for float32 inputs, so the
order cannot matter) and the mean over snapshot columns in float32 in column order, so the
answers agree to the last bit; the tolerances below (1e-9 rad, float32 costs within 1 ulp)
only allow for an inexact float64 sum, which these inputs do not produce.
"""

from __future__ import annotations

import numpy as np
import pytest

from alvimg.homing import warp_kernel, warping
from alvimg.homing.warping import WarpingSettings, min_warp, warp_view


def reference_stack(snap_planes, cur_planes) -> np.ndarray:
    """``D[s, x, c]`` for every plane and column pair, with a penalty plane of ones: (S+1, W, W)."""
    a = snap_planes.astype(np.float64)  # (S, R, W)
    b = cur_planes.astype(np.float64)
    l1 = np.abs(a[:, :, :, None] - b[:, :, None, :]).sum(axis=1)  # (S, W, W)
    # The norms summed in float32 along each column held contiguously (numpy's pairwise
    # order), as the implementation before the kernel did.
    na, nb = (np.abs(np.swapaxes(v, 1, 2).copy()).sum(axis=2, dtype=np.float32) for v in (a, b))
    norm = na[:, :, None] + nb[:, None, :]
    stack = l1.astype(np.float32) / np.maximum(norm, np.float32(1e-6))
    return np.concatenate([stack, np.ones((1,) + stack.shape[1:], np.float32)])


def reference_costs(snap_planes, cur_planes, model, alphas, psi_lo, n_psi, interpolate):
    """``mean_x min_nu D[plane, x, x + offset - psi]`` for every alpha and psi: (A, n_psi)."""
    plane, offset, frac = model  # (W, J) each, indexed by q = x - alpha
    stack = reference_stack(snap_planes, cur_planes)
    w = stack.shape[1]
    alphas = np.asarray(alphas)
    x = np.arange(w)[None, :, None, None]
    q = (x - alphas[:, None, None, None]) % w  # (A, W, 1, 1)
    j = np.arange(plane.shape[1])[None, None, :, None]
    psi = (psi_lo + np.arange(n_psi))[None, None, None, :]
    s = plane[q, j]  # (A, W, J, 1)
    c = (x + offset[q, j] - psi) % w  # (A, W, J, P)
    d = stack[s, x, c]
    if interpolate:
        f = frac[q, j]
        d = d * (np.float32(1.0) - f) + stack[s, x, (c + 1) % w] * f
    return d.min(axis=2).mean(axis=1)


def random_planes(rng, n_planes=5, rows=12, width=36):
    return [rng.normal(size=(n_planes, rows, width)).astype(np.float32) for _ in range(2)]


@pytest.mark.parametrize("interpolate", [False, True])
@pytest.mark.parametrize(
    "alphas, psi_lo, n_psi",
    [
        (np.arange(36), 0, 36),  # the coarse level's full search: every row read whole
        (np.array([34, 35, 0, 1, 2]), -3, 7),  # a window across the seam, negative psi
        (np.array([17]), 40, 5),  # psi beyond one turn
    ],
)
def test_kernel_costs_equal_the_reference(interpolate, alphas, psi_lo, n_psi):
    rng = np.random.default_rng(7)
    snap, cur = random_planes(rng)
    model = warping._min_warp_model(36, 10, 5, 2.0)
    assert (model[0] == 5).any() and (model[0] < 5).any()  # the penalty plane is read too
    dist = warping._distances(snap, cur)
    got = warp_kernel.min_warp_costs(*dist, *model, alphas, psi_lo, n_psi, interpolate)
    want = reference_costs(snap, cur, model, alphas, psi_lo, n_psi, interpolate)
    np.testing.assert_array_max_ulp(got, want, maxulp=1)
    # A second window over the same memo (distances computed by the first) agrees too.
    again = warp_kernel.min_warp_costs(*dist, *model, alphas[:1], psi_lo + 1, 3, interpolate)
    np.testing.assert_array_max_ulp(
        again, reference_costs(snap, cur, model, alphas[:1], psi_lo + 1, 3, interpolate), 1
    )


def reference_costs_from_kernel_args(
    snap_cols, cur_cols, _snap_norm, _cur_norm, _table, _done, plane, offset, frac, *window
):
    """:func:`reference_costs` called as :func:`warp_kernel.min_warp_costs` is."""
    planes = [np.swapaxes(v, 1, 2) for v in (snap_cols, cur_cols)]
    return reference_costs(*planes, (plane, offset, frac), *window)


@pytest.mark.parametrize("refine", [True, False])
def test_min_warp_equals_the_reference_on_random_strips(refine, monkeypatch):
    """A smooth random texture and the same strip turned by 5.33 columns, with noise."""
    from scipy.ndimage import gaussian_filter

    s = WarpingSettings(
        width=72, rows=16, coarse_width=18, n_scales=9, n_nu=8, n_nu_fine=12, refine=refine
    )
    rng = np.random.default_rng(3)
    hi = rng.uniform(0, 255, size=(s.rows, s.width * 3))  # oversampled 3 times
    hi = gaussian_filter(hi, (1.0, 3.0), mode="wrap").astype(np.float32)
    turned = np.roll(hi, -16, axis=1) + rng.normal(0, 2, hi.shape).astype(np.float32)
    views = [warp_view(strip, s, 3) for strip in (hi, turned)]
    got = min_warp(views[0], views[1], s)
    monkeypatch.setattr(warp_kernel, "min_warp_costs", reference_costs_from_kernel_args)
    want = min_warp(views[0], views[1], s)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    assert np.rad2deg(got[1]) == pytest.approx(16 / 3 * 5.0, abs=1.0)  # 5.33 columns of 5 deg


def textured_panorama(seed=0, shape=(256, 512)) -> np.ndarray:
    """A smooth random grey texture, as an equirectangular panorama (uint8)."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    img = gaussian_filter(rng.uniform(0, 255, shape), (3.0, 3.0), mode="wrap")
    return np.clip((img - img.mean()) * 6 + 128, 0, 255).astype(np.uint8)


def holistic_pairs(images, home, current):
    from alvimg.conventions import Projection
    from alvimg.homing.base import PairSet, PanoramaStore

    empty = np.zeros(0, np.intp)
    pairs = PairSet(
        np.asarray(home),
        np.asarray(current),
        np.zeros(len(home)),
        [None] * len(images),
        empty,
        empty,
        empty,
    )
    pairs.panoramas = PanoramaStore(lambda i: images[i], Projection("equirectangular"))
    return pairs


@pytest.mark.parametrize("name", ["min_warping", "warping_1d"])
def test_a_view_without_contrast_gets_no_direction(name):
    from alvimg.homing import METHODS

    images = [
        textured_panorama(),
        np.zeros((256, 512), np.uint8),
        np.full((256, 512), 90, np.uint8),
    ]
    res = METHODS[name](holistic_pairs(images, [0, 1, 1, 2], [1, 0, 1, 0]))
    assert not res.answered.any() and (res.confidence == 0).all()
    assert (res.vectors_current == 0).all()
    why = res.extra["no_direction"]
    assert why[0].startswith("no contrast in the current panorama")
    assert why[1].startswith("no contrast in the home panorama")
    assert why[2].startswith("no contrast in the home panorama")  # both black
    assert why[3].startswith("no contrast in the home panorama")  # uniform grey


@pytest.mark.parametrize("name", ["min_warping", "warping_1d"])
def test_identical_views_are_at_home_and_a_moved_one_is_not(name):
    """The same panorama twice, and turned by 90 deg (128 of 512 pixels): already at home,
    with the turn kept in psi; an unrelated view is not."""
    from alvimg.homing import METHODS

    home = textured_panorama()
    images = [home, np.roll(home, -128, axis=1), textured_panorama(seed=5)]
    res = METHODS[name](holistic_pairs(images, [0, 0, 0], [0, 1, 2]))
    assert not res.answered[:2].any()
    for k, turn_deg in ((0, 0.0), (1, 90.0)):
        assert res.extra["no_direction"][k].startswith("already at home"), k
        assert np.rad2deg(res.extra["psi_rad"][k]) == pytest.approx(turn_deg, abs=0.5)
    assert not res.extra["no_direction"][2].startswith("already at home")


def test_cli_home_says_why_there_is_no_direction(tmp_path):
    import cv2
    from click.testing import CliRunner

    from alvimg.cli import cli

    textured, black = str(tmp_path / "textured.png"), str(tmp_path / "black.png")
    cv2.imwrite(textured, textured_panorama())
    cv2.imwrite(black, np.zeros((256, 512), np.uint8))
    runner = CliRunner()
    for method in ("warping_1d", "min_warping"):
        out = runner.invoke(cli, ["home", textured, black, "--method", method]).output
        assert "home: no direction (no contrast in the current panorama" in out, out
        out = runner.invoke(cli, ["home", textured, textured, "--method", method]).output
        # The CLI aligns by features, so the matches' parallax test speaks first; both say
        # the robot is at home (the library's own reason is tested above).
        assert "home: no direction (" in out and (
            "already at home: the current view is the home view" in out
            or "no parallax: a pure rotation" in out
        ), out
