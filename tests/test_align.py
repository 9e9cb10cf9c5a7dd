"""Alignment: rotations of real panoramas, the essential model, the visual compass."""

from dataclasses import replace

import cv2
import numpy as np
import pytest
from landmark_pairs import pairs_of_landmarks
from shared_data import REAL_PANORAMAS

from alvimg.align import visual_compass_spectra, visual_compass_yaws
from alvimg.alv import normalize
from alvimg.conventions import Projection, compass_from_xy, world_from_cam_yaw, wrap_pi
from alvimg.errors import AlvimgError
from alvimg.features import extract_features
from alvimg.geometry.estimate import estimate_rotation
from alvimg.geometry.rotation import kabsch, yaw_from_rotation
from alvimg.geometry.settings import AlignSettings
from alvimg.loading import read_image
from alvimg.pairs.matching import match_features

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


def _ransac_reference(fit, residual, size, threshold, a, b, sub, rng, cap, pool=None):
    """RANSAC as geometry.ransac.ransac did before its inlier tests became matrix products: the
    residual angles of every hypothesis and match, compared with the threshold."""
    from alvimg.geometry.ransac import samples

    best, best_count, drawn, needed = None, -1, 0, cap
    while drawn < min(needed, cap):
        sample = samples(rng, len(a) if pool is None else len(pool), 50, size)
        if pool is not None:
            sample = pool[sample]
        drawn += 50
        hyp = fit(a[sample], b[sample])
        counts = (residual(hyp, a[sub], b[sub]) < threshold).sum(axis=-1)
        k = int(counts.argmax())
        if counts[k] > best_count:
            best, best_count = hyp[k], int(counts[k])
            p_good = max(best_count / len(a[sub]), 1e-9) ** size
            needed = np.log(1 - 0.999) / np.log1p(-p_good) if p_good < 1 else 0
    model, inliers = best, residual(best, a, b) < threshold
    for _ in range(3):
        if inliers.sum() < size:
            break
        model = fit(a[inliers], b[inliers])
        refit = residual(model, a, b) < threshold
        if np.array_equal(refit, inliers):
            break
        inliers = refit
    return model, inliers


def test_inlier_products_equal_the_residual_angles():
    """The matrix-product inlier tests decide as the residual angles do, batched or not."""
    from alvimg.geometry.essential import epipolar_inliers, epipolar_residual, essential_8pt
    from alvimg.geometry.ransac import Matches
    from alvimg.geometry.rotation import rotation_inliers, rotation_residual

    rng = np.random.default_rng(5)
    ca, cb = np.array([0.2, 0.1, 0.0]), np.array([-0.6, 0.5, 0.1])
    a, b, _ = scene_bearings(rng, 300, ca, cb, 0.4, -0.3, noise=0.004, outliers=0.3)
    m = Matches(a, b)
    # Hypotheses around the estimated model: rotations off by up to 2 deg, translations by
    # up to 0.05 rad, so that residuals spread across the thresholds.
    est = estimate_rotation(a, b)
    assert est.model == "essential"
    turn = np.array([rotation(*rng.uniform(-0.035, 0.035, 3)) for _ in range(40)])
    r = turn @ est.b_from_a  # (40, 3, 3)
    t = normalize(est.translation + rng.normal(0, 0.03, (40, 3)))
    cross = np.cross(t[:, None, :], np.eye(3)[None]) * -1  # [t]x: [t]x v = t x v
    e = cross @ r
    assert np.array_equal(essential_8pt(a[:8], b[:8]).shape, (3, 3))
    decided = []
    for thr in np.deg2rad([0.25, 0.5, 1.0, 3.0]):
        for model, fast, slow in (
            (e, epipolar_inliers, epipolar_residual),
            (r, rotation_inliers, rotation_residual),
        ):
            res = slow(model, a, b)
            clear = np.abs(res - thr) > 1e-9  # rounding may decide a residual at the threshold
            assert clear.mean() > 0.99
            got = fast(model, m, thr)
            assert got.shape == res.shape == (40, 300)
            assert np.array_equal(got[clear], (res < thr)[clear])
            assert np.array_equal(fast(model[0], m, thr)[clear[0]], (res[0] < thr)[clear[0]])
            decided.append(res < thr)
    decided = np.concatenate(decided)
    assert 0.05 < decided.mean() < 0.95  # both answers are common: the check is not trivial


def test_batched_ransac_equals_the_residual_reference():
    """geometry.ransac.ransac (inliers by matrix products) picks the same models and inliers
    as the residual-angle RANSAC it replaced, on the same random stream."""
    from alvimg.geometry.essential import (
        epipolar_inliers,
        epipolar_residual,
        essential_8pt,
        essential_from_rows,
    )
    from alvimg.geometry.ransac import Matches, ransac
    from alvimg.geometry.rotation import kabsch_from_rows, rotation_inliers, rotation_residual

    settings = AlignSettings()
    for seed in range(4):
        rng = np.random.default_rng(seed)
        ca, cb = np.array([0.3, -0.2, 0.0]), np.array([-0.9, 0.8, 0.0])
        a, b, bad = scene_bearings(rng, 260, ca, cb, 0.7, -1.9, outliers=0.15 + 0.05 * seed)
        sub = rng.permutation(len(a))[:200]
        data = (Matches(a, b), Matches(a[sub], b[sub]))
        thr_e, thr_r = np.deg2rad(0.5), np.deg2rad(1.0)
        e_new, in_new = ransac(
            essential_from_rows,
            epipolar_inliers,
            8,
            thr_e,
            data,
            settings.ransac_iterations,
            rng_new := np.random.default_rng(seed),
        )
        e_ref, in_ref = _ransac_reference(
            essential_8pt,
            epipolar_residual,
            8,
            thr_e,
            a,
            b,
            sub,
            np.random.default_rng(seed),
            300,
        )
        assert np.array_equal(in_new, in_ref)
        np.testing.assert_allclose(e_new, e_ref, atol=1e-9)
        assert np.mean(in_new == ~bad) > 0.95
        pool = np.flatnonzero(in_new)
        r_new, rin_new = ransac(
            kabsch_from_rows,
            rotation_inliers,
            3,
            thr_r,
            data,
            settings.ransac_iterations,
            rng_new,
            pool=pool,
            max_hypotheses=50,
        )
        rng_ref = np.random.default_rng(seed)
        _ransac_reference(essential_8pt, epipolar_residual, 8, thr_e, a, b, sub, rng_ref, 300)
        r_ref, rin_ref = _ransac_reference(
            kabsch, rotation_residual, 3, thr_r, a, b, sub, rng_ref, 50, pool=pool
        )
        assert np.array_equal(rin_new, rin_ref)
        np.testing.assert_allclose(r_new, r_ref, atol=1e-9)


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


# --------------------------------------------------------------------------------------------
# Compass-guided verification, the rotation model's limit, abstention, the visual confidence
# --------------------------------------------------------------------------------------------
def test_guided_estimate_recovers_a_wide_baseline_from_few_matches():
    """16 true matches 3 m apart among 60% outliers: the 8-point RANSAC fails, two-point
    translation sampling under a compass 4 deg off finds them, and the refit yaw is the
    features' own (closer to the truth than the compass)."""
    from alvimg.geometry.translation import estimate_guided

    rng = np.random.default_rng(5)
    ca, cb = np.array([0.0, 0.0, 0.0]), np.array([2.2, 2.0, 0.0])
    tha, thb = 0.4, 2.1
    ba, bb, bad = scene_bearings(rng, 40, ca, cb, tha, thb, outliers=0.6)
    settings = AlignSettings(epipolar_threshold_deg=1.0)
    assert estimate_rotation(ba, bb, settings).model == "failed"
    prior = world_from_cam_yaw(tha - thb + np.deg2rad(4.0))  # a compass 4 deg off
    est = estimate_guided(ba, bb, prior, settings)
    assert est.model == "guided" and est.n_inliers >= 12
    assert np.mean(est.inliers[bad]) < 0.1
    assert np.degrees(abs(wrap_pi(est.yaw_rad - (tha - thb)))) < 1.0
    # A compass that contradicts the matches by more than compass_tolerance_deg: no estimate.
    wrong = world_from_cam_yaw(tha - thb + np.deg2rad(40.0))
    assert estimate_guided(ba, bb, wrong, settings).model == "failed"


def test_guided_estimate_keeps_the_tilt_of_a_whole_prior_rotation():
    """The same 16 true matches, view b tilted 6 deg (a hand-held camera): under a level
    prior with the right yaw the yaw search finds no fit (the tilt breaks the epipolar
    test); under the whole rotation (tilt included, its yaw 3 deg off, as a rotation chained
    through the pair graph gives it) the estimate is the true rotation."""
    from alvimg.geometry.translation import estimate_guided

    rng = np.random.default_rng(5)
    ca, cb = np.array([0.0, 0.0, 0.0]), np.array([2.2, 2.0, 0.0])
    tha, thb = 0.4, 2.1
    ba, bb, bad = scene_bearings(rng, 40, ca, cb, tha, thb, outliers=0.6)
    c, s = np.cos(np.deg2rad(6.0)), np.sin(np.deg2rad(6.0))
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    bb = bb @ tilt.T
    truth = tilt @ world_from_cam_yaw(tha - thb)
    settings = AlignSettings(epipolar_threshold_deg=1.0)
    level = estimate_guided(ba, bb, world_from_cam_yaw(tha - thb), settings)
    assert level.model == "failed"
    prior = world_from_cam_yaw(np.deg2rad(3.0)) @ truth
    est = estimate_guided(ba, bb, prior, settings)
    assert est.model == "guided" and est.n_inliers >= 12
    assert np.mean(est.inliers[bad]) < 0.1
    # Within a step of the fine yaw search (half the 1 deg epipolar threshold) or two.
    off = np.arccos(np.clip((np.trace(est.b_from_a @ truth.T) - 1) / 2, -1, 1))
    assert np.degrees(off) < 1.0, np.degrees(off)
    assert np.degrees(abs(wrap_pi(est.yaw_rad - yaw_from_rotation(truth)))) < 1.0


def test_pure_rotation_needs_many_inliers():
    """A handful of matches that fit a rotation (distant or repeated structure) cannot make
    the rotation model win: below rotation_min_inliers it is the essential model or nothing."""
    rng = np.random.default_rng(2)
    a = normalize(rng.normal(size=(30, 3)))
    r = rotation(1.0, 0.0, 0.0)
    b = a @ r.T
    loose = AlignSettings(rotation_min_inliers=12)
    assert estimate_rotation(a, b, loose).model == "rotation"
    assert estimate_rotation(a, b, AlignSettings(rotation_min_inliers=40)).model != "rotation"
    many = normalize(rng.normal(size=(80, 3)))
    assert estimate_rotation(many, many @ r.T).model == "rotation"


def test_rotation_model_found_with_few_hypotheses_at_its_acceptance_limit():
    """The 17 rotation hypotheses (drawn from the essential inliers) find a pure rotation
    over 40 seeds with random yaws and tilts, noise, 20 % outliers and 15 % of the matches
    moved 2 deg sideways (the rotation then explains 0.89-0.95 of the essential inliers).
    A single hypothesis misses one of the 40."""
    from alvimg.geometry.estimate import rotation_hypotheses

    assert rotation_hypotheses(AlignSettings()) == 17
    assert rotation_hypotheses(AlignSettings(rotation_preference=0.95)) < 17
    found = 0
    for seed in range(40):
        rng = np.random.default_rng(100 + seed)
        r = rotation(rng.uniform(-np.pi, np.pi), *rng.uniform(-0.05, 0.05, 2))
        a = normalize(rng.normal(size=(150, 3)))
        b = normalize(a @ r.T + rng.normal(0, 0.002, a.shape))
        near = rng.random(150) < 0.15  # parallax: moved off the rotation along one axis
        b[near] = normalize(b[near] + np.deg2rad(2.0) * normalize(np.cross(b[near], [0, 0, 1])))
        bad = rng.random(150) < 0.2
        b[bad] = normalize(rng.normal(size=(bad.sum(), 3)))
        est = estimate_rotation(a, b, rng=np.random.default_rng(seed))
        assert est.model == "rotation", seed
        assert abs(np.degrees(wrap_pi(est.yaw_rad - yaw_from_rotation(r)))) < 0.2
        found += 1
    assert found == 40


def test_visual_compass_confidence_separates_alike_from_unrelated_views():
    from alvimg.align import visual_compass

    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 255, (128, 256)).astype(np.uint8), (0, 0), 2)
    other = cv2.GaussianBlur(rng.integers(0, 255, (128, 256)).astype(np.uint8), (0, 0), 2)
    images = [base, np.roll(base, 40, axis=1), other]
    spectra = visual_compass_spectra(images, EQ, AlignSettings(visual_width=256))
    delta, conf = visual_compass(spectra, [0, 0], [1, 2])
    assert np.degrees(abs(wrap_pi(delta[0] + 40 * 2 * np.pi / 256))) < 0.5
    assert conf[0] > 0.95 and conf[1] < 0.3 and ((conf >= 0) & (conf <= 1)).all()


def test_align_pairs_abstains_instead_of_falling_back():
    from alvimg.align import align_pairs

    home, current = np.array([0, 0, 1]), np.array([1, 2, 2])
    yaw = np.array([0.1, 0.2, 0.3])
    model = np.array(["essential", "failed", "guided"], dtype=object)
    inliers = np.array([40, 3, 12])
    out = align_pairs("features", home, current, AlignSettings(), None, yaw, model, inliers)
    assert out.aligned.tolist() == [True, False, True]
    assert out.status.tolist() == ["features", "not_aligned", "features"]
    assert np.isnan(out.delta_rad[1]) and out.delta_rad[0] == pytest.approx(0.1)
    np.testing.assert_allclose(out.confidence, [40 / 52, 0.0, 0.5])

    def visual(h, c):
        return np.full(len(h), 0.5), np.array([0.9] * len(h))

    # With the visual fallback on, a confident visual compass takes over and says so.
    fb = align_pairs(
        "features",
        home,
        current,
        AlignSettings(visual_fallback=True),
        None,
        yaw,
        model,
        inliers,
        visual,
    )
    assert fb.status[1] == "fallback:visual" and fb.aligned.all() and fb.delta_rad[1] == 0.5
    low = align_pairs(
        "visual", home, current, AlignSettings(), visual=lambda h, c: (np.zeros(3), [0.9, 0.1, 0.3])
    )
    assert low.aligned.tolist() == [True, False, True]
    heads = align_pairs("compass", home, current, headings_rad=np.array([0.0, 1.0, -3.0]))
    np.testing.assert_allclose(heads.delta_rad, wrap_pi(np.array([1.0, -3.0, -4.0])))
    assert heads.aligned.all() and (heads.status == "compass").all()


def test_guided_estimate_ignores_matches_without_parallax():
    """Matches at infinity (b = R a exactly) give two-point samples with no translation;
    such a hypothesis must not count every match as its inlier."""
    from alvimg.geometry.translation import estimate_guided

    rng = np.random.default_rng(8)
    ca, cb = np.array([0.0, 0.0, 0.0]), np.array([1.5, -0.8, 0.0])
    tha, thb = -0.3, 1.2
    ba, bb, bad = scene_bearings(rng, 40, ca, cb, tha, thb, outliers=0.3)
    r = world_from_cam_yaw(thb).T @ world_from_cam_yaw(tha)  # b = R a for far points
    far = normalize(rng.normal(size=(40, 3)))
    ba, bb = np.r_[ba, far], np.r_[bb, far @ r.T]
    est = estimate_guided(ba, bb, world_from_cam_yaw(tha - thb + 0.03), AlignSettings())
    assert est.model == "guided"
    assert np.degrees(abs(wrap_pi(est.yaw_rad - (tha - thb)))) < 1.0
    t_true = normalize((ca - cb) @ world_from_cam_yaw(thb))
    assert np.degrees(np.arccos(np.clip(est.translation @ t_true, -1, 1))) < 3.0


def synthetic_features(bearings, descriptors):
    from alvimg.features import Features

    n = len(bearings)
    return Features(
        np.zeros((n, 2)),
        bearings,
        descriptors.astype(np.float32),
        np.ones(n, np.float32),
        np.ones(n, np.float32),
        1024,
        512,
    )


def ambiguous_pair(rng, n_true=30, n_other=170):
    """Two views 2.5 m apart whose true matches all fail a 0.9 ratio test: each landmark's
    descriptor has a near-twin in the other view (a repeated texture), so only the mutual
    nearest neighbour without a ratio test finds them."""
    ca, cb = np.array([0.0, 0.0, 0.0]), np.array([2.0, 1.5, 0.0])
    tha, thb = 0.5, -1.0
    ba, bb, _ = scene_bearings(rng, n_true, ca, cb, tha, thb, outliers=0.0)
    dim = 128
    d = normalize(rng.normal(size=(n_true + n_other, dim)))
    da = d.copy()
    # b: the true partner at distance ~0.19, a twin of it at ~0.2 (ratio ~0.95).
    true_b = normalize(d[:n_true] + 0.017 * rng.normal(size=(n_true, dim)))
    twin_b = normalize(d[:n_true] + 0.018 * rng.normal(size=(n_true, dim)))
    other_a = normalize(rng.normal(size=(n_other, 3)))
    other_b = normalize(rng.normal(size=(2 * n_other, 3)))  # the twins' and the rest's
    fa = synthetic_features(np.r_[ba, other_a], da)
    desc_b = np.r_[true_b, twin_b, normalize(rng.normal(size=(2 * n_other - n_true, dim)))]
    fb = synthetic_features(np.r_[bb, other_b], desc_b)  # twins and the rest: elsewhere
    return fa, fb, tha - thb


def test_loose_guided_pass_answers_only_above_chance():
    from alvimg.pairs.matching import MatchSettings
    from alvimg.pairs.verify import match_and_verify

    rng = np.random.default_rng(4)
    fa, fb, prior = ambiguous_pair(rng)
    strict = AlignSettings(epipolar_threshold_deg=1.0, loose_ratio=0.0)
    assert match_and_verify(fa, fb, MatchSettings(), strict, prior).estimate.model == "failed"
    loose = AlignSettings(epipolar_threshold_deg=1.0)
    pm = match_and_verify(fa, fb, MatchSettings(), loose, prior)
    assert pm.estimate.model == "guided" and pm.estimate.n_inliers >= 12
    true_inliers = pm.matches[pm.inliers]
    assert np.mean(true_inliers[:, 0] == true_inliers[:, 1]) > 0.9  # the landmarks' own
    assert np.degrees(abs(wrap_pi(pm.estimate.yaw_rad - prior))) < 1.0
    # The same candidates with the bearings of view b shuffled: chance alone, no answer.
    shuffled = synthetic_features(fb.bearings_cam[rng.permutation(len(fb))], fb.descriptors)
    assert match_and_verify(fa, shuffled, MatchSettings(), loose, prior).estimate.model == (
        "failed"
    )


def test_a_failed_guided_pass_is_retried_at_the_stricter_ratio(monkeypatch):
    import alvimg.pairs.verify as verify
    from alvimg.pairs.matching import MatchSettings, NearestNeighbours

    rng = np.random.default_rng(4)
    fa, fb, prior = ambiguous_pair(rng)  # no ratio test up to 0.9 keeps the true matches
    nn = NearestNeighbours(fa, fb, MatchSettings())
    calls = []
    real = verify.estimate_guided

    def spy(a, b, *args, **kw):
        calls.append(len(a))
        return real(a, b, *args, **kw)

    monkeypatch.setattr(verify, "estimate_guided", spy)
    base = AlignSettings(epipolar_threshold_deg=1.0, loose_ratio=0.0, guided_ratio=0.9)
    for retry, want in ((0.0, [0.9]), (0.85, [0.9, 0.85]), (0.95, [0.9])):
        calls.clear()
        settings = replace(base, guided_retry_ratio=retry)
        pm = verify.match_and_verify(fa, fb, MatchSettings(), settings, prior)
        assert pm.estimate.model == "failed"
        assert calls == [len(nn.matches(r)) for r in want]
    assert len(nn.matches(0.85)) < len(nn.matches(0.9))  # the retry sees other candidates
    with pytest.raises(AlvimgError, match="guided_retry_ratio"):
        AlignSettings(guided_retry_ratio=1.5)


def test_nearest_neighbours_give_match_features_at_every_ratio():
    from alvimg.pairs.matching import MatchSettings, NearestNeighbours

    rng = np.random.default_rng(1)
    fa, fb, _ = ambiguous_pair(rng)
    nn = NearestNeighbours(fa, fb)
    for ratio in (0.6, 0.8, 0.9, 1.0):
        np.testing.assert_array_equal(
            nn.matches(ratio), match_features(fa, fb, MatchSettings(ratio=ratio))
        )
    assert len(nn.matches(1.0)) > len(nn.matches(0.9)) > len(nn.matches(0.8))


@pytest.mark.parametrize("field, value", [("loose_ratio", 1.5), ("loose_chance_factor", -1.0)])
def test_align_settings_reject_bad_loose_pass(field, value):
    from alvimg.errors import AlvimgError

    with pytest.raises(AlvimgError, match=field):
        AlignSettings(**{field: value})


# --------------------------------------------------------------------------------------------
# alv_balanced: matched landmarks balanced in azimuth (alvimg/homing/alv.py)
# --------------------------------------------------------------------------------------------
def test_azimuth_balance_weights_even_out_a_crowded_wall():
    from alvimg.homing.alv import azimuth_balance_weights

    rng = np.random.default_rng(0)
    even = np.linspace(-np.pi, np.pi, 72, endpoint=False) + np.pi / 72
    crowd = rng.uniform(0.2, 0.5, 200)  # 200 landmarks within 17 deg
    az = np.r_[even, crowd]
    b = np.c_[np.sin(az), np.cos(az), np.zeros(len(az))]
    w = azimuth_balance_weights(b, np.zeros(len(az), int), 1)
    # The even ring alone weighs alike; the crowd's total weight is about the share of the
    # circle that one kernel covers (about 50 deg of 360), not 200 / 272 of the landmarks.
    ring_only = azimuth_balance_weights(b[:72], np.zeros(72, int), 1)
    assert ring_only.max() / ring_only.min() < 1.001
    assert w[72:].sum() / w.sum() < 0.2
    # Balanced, the weighted mean of the bearings is short; unweighted it is long.
    assert np.linalg.norm((w[:, None] * b).sum(0) / w.sum()) < 0.2
    assert np.linalg.norm(b.mean(0)) > 0.6
    # kappa 0 is the plain ALV; groups are weighed apart.
    assert (azimuth_balance_weights(b, np.zeros(len(az), int), 1, kappa=0.0) == 1).all()
    two = azimuth_balance_weights(np.r_[b, b[:72]], np.r_[np.zeros(len(az)), np.ones(72)], 2)
    np.testing.assert_allclose(two[: len(az)], w)
    np.testing.assert_allclose(two[len(az) :], ring_only)


def test_alv_balanced_tolerates_a_compass_error_that_alv_matched_does_not():
    """Landmarks crowded on one wall, a 4 deg compass error: the plain matched ALV turns the
    error into a large direction error, the balanced one into about the compass error."""
    from alvimg.homing import METHODS, homing_directions

    rng = np.random.default_rng(3)
    n_wall, n_rest = 240, 40
    wall = np.c_[np.full(n_wall, 3.0), rng.uniform(-2.5, 2.5, n_wall), rng.uniform(-1, 1, n_wall)]
    side = rng.integers(0, 3, n_rest)
    s = rng.uniform(-1, 1, n_rest)
    x = np.select([side == 0, side == 1], [-3.0, 3.0 * s], 3.0 * s)
    y = np.select([side == 0, side == 1], [2.5 * s, 2.5], -2.5)
    landmarks = np.r_[wall, np.c_[x, y, rng.uniform(-1, 1, n_rest)]]
    xy = np.array([[0.0, 0.0], [0.4, 0.3], [-0.5, 0.2], [0.1, -0.6]])
    headings = rng.uniform(0, 2 * np.pi, len(xy))
    pairs = pairs_of_landmarks(landmarks, xy, headings, np.deg2rad(4.0))  # a compass 4 deg off
    home, current = pairs.home, pairs.current
    d = xy[home] - xy[current]
    truth = compass_from_xy(d[:, 0], d[:, 1])
    err = {}
    for name in ("alv_matched", "alv_balanced"):
        vec = METHODS[name](pairs).vectors
        est, _ = homing_directions(vec, headings[home])
        err[name] = np.rad2deg(np.abs(wrap_pi(est - truth)))
    assert err["alv_balanced"].max() < 10.0, err
    assert err["alv_matched"].mean() > 2 * err["alv_balanced"].mean(), err


def test_pair_cache_folder_follows_the_verification_code(monkeypatch, tmp_path):
    import alvimg.pairs.cache as cache
    from alvimg.features import FeatureSettings
    from alvimg.pairs.matching import MatchSettings

    args = (tmp_path, FeatureSettings(), MatchSettings(), AlignSettings())
    folder = cache.pairs_dir(*args)
    assert cache.pairs_dir(*args) == folder  # stable for the same code and settings
    assert cache.pairs_dir(tmp_path, FeatureSettings(), MatchSettings(), AlignSettings(seed=1)) != (
        folder
    )
    monkeypatch.setattr(cache, "verification_code_digest", lambda: "changed code")
    assert cache.pairs_dir(*args) != folder  # changed code is never served old pairs
