"""Every homing method on rendered truth: pure rotation, pure translations, no overlap."""

import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.cli import cli
from alvimg.conventions import angular_error
from alvimg.dataset import load_dataset
from alvimg.evaluate import EVALUATE_ALIGNMENT, EVALUATE_FEATURES
from alvimg.features import extract_features
from alvimg.geometry.estimate import estimate_rotation
from alvimg.homing import (
    DEFAULT_METHODS,
    IMAGE_METHODS,
    METHOD_INFO,
    METHODS,
    PairSet,
    PanoramaStore,
    world_bearings,
)
from alvimg.homing.epipolar import EpipolarSettings, translation_direction
from alvimg.loading import read_image
from alvimg.pairs.matching import MatchSettings, match_features

render = pytest.importorskip("alvimg.render")

# Captures of one office (true headings; home at the origin) and one of another scene.
POSES = [  # id, x, y, z, heading (deg)
    ("home", 0.0, 0.0, 1.2, 30.0),
    ("rot", 0.0, 0.0, 1.2, 100.0),  # pure rotation by +70 deg
    ("tx", 0.6, 0.0, 1.2, 30.0),  # pure translation along x: home is due west (270)
    ("ty", 0.0, 0.6, 1.2, 30.0),  # ... along y: home is due south (180)
    ("tz", 0.0, 0.0, 1.6, 30.0),  # ... along z: home is straight below
]
PAIR = {name: k for k, name in enumerate(["rot", "tx", "ty", "tz", "elsewhere"])}


@pytest.fixture(scope="module")
def truth_pairs(tmp_path_factory):
    from alvimg.render import CaptureSettings, render_dataset
    from alvimg.render.office import OfficeSettings
    from alvimg.render.raycast import RenderSettings
    from alvimg.render.walls import WallsSettings

    root = tmp_path_factory.mktemp("truth")
    rs = RenderSettings(width=512)
    csv = root / "office.csv"
    csv.write_text(
        "id,x,y,z,heading\n" + "".join(f"{i},{x},{y},{z},{h}\n" for i, x, y, z, h in POSES)
    )
    other = root / "other.csv"
    other.write_text("id,x,y,heading\nelsewhere,0,0,30\n")
    paths = []
    for name, scene, positions in (
        ("office", OfficeSettings(seed=0), csv),
        ("walls", WallsSettings(n_features=400, feature_radius=0.06, seed=1), other),
    ):
        cs = CaptureSettings(
            layout="csv",
            positions_csv=str(positions),
            headings="given",
            compass_noise_deg=0.0,
            jpeg_quality=95,
        )
        ds = load_dataset(render_dataset(root / name, scene, cs, rs, workers=1))
        paths += [ds.image_path(i) for i in range(len(ds))]
        projection = ds.projection
    images = [read_image(p) for p in paths]
    feats = [extract_features(im, projection, EVALUATE_FEATURES) for im in images]
    heading = np.deg2rad([p[4] for p in POSES] + [30.0])
    home, current = np.zeros(5, int), np.arange(1, 6)
    mp, mh, mc = [], [], []
    for k, c in enumerate(current):  # match + verify as evaluate does
        m = match_features(feats[0], feats[c], MatchSettings())
        a, b = feats[0].bearings_cam[m[:, 0]], feats[c].bearings_cam[m[:, 1]]
        est = estimate_rotation(a, b, EVALUATE_ALIGNMENT)
        v = m[est.inliers] if est.ok else m
        mp.append(np.full(len(v), k))
        mh.append(v[:, 0])
        mc.append(v[:, 1])
    pairs = PairSet(
        home,
        current,
        heading[current] - heading[home],
        feats,
        np.concatenate(mp),
        np.concatenate(mh),
        np.concatenate(mc),
        panoramas=PanoramaStore(lambda i: images[i], projection),
    )
    results = {name: fn(pairs) for name, fn in METHODS.items()}
    return pairs, heading, results


def bearings_deg(truth_pairs, name):
    pairs, heading, results = truth_pairs
    est, _ = world_bearings(results[name], heading[pairs.home], heading[pairs.current])
    return np.rad2deg(est)


# Largest error (deg) of each method on a pure translation along x or y: the geometric and
# holistic methods are precise; HiSS and the ALV only point roughly home (the ALV's known
# bias towards near, densely textured surfaces).
TRANSLATION_TOLERANCE = {
    "epipolar": 1.5,
    "min_warping": 1.0,
    "warping_1d": 8.0,
    "alv_matched": 10.0,
    "alv_balanced": 10.0,
    "alv_layout": 10.0,
    "hiss": 20.0,
    "hiss_3d": 20.0,
    "alv": 90.0,
}


@pytest.mark.parametrize("name", list(METHODS))
def test_pure_translation_along_x_and_y(truth_pairs, name):
    est = bearings_deg(truth_pairs, name)
    answered = truth_pairs[2][name].answered
    for pair, truth in (("tx", 270.0), ("ty", 180.0)):
        k = PAIR[pair]
        assert answered[k], (name, pair)
        err = float(np.rad2deg(angular_error(np.deg2rad(est[k]), np.deg2rad(truth))))
        assert err < TRANSLATION_TOLERANCE[name], (name, pair, est[k])


def test_translation_along_z_is_vertical_for_the_epipolar_method(truth_pairs):
    res = truth_pairs[2]["epipolar"]
    k = PAIR["tz"]
    assert res.answered[k]
    # The camera rose 0.4 m: home lies straight below, in any frame.
    angle = np.rad2deg(np.arccos(np.clip(-res.vectors[k, 2], -1, 1)))
    assert angle < 2.0


def test_pure_rotation(truth_pairs):
    _, _, results = truth_pairs
    k = PAIR["rot"]
    # No baseline, no parallax: the translation is not observable, so no direction.
    assert not results["epipolar"].answered[k]
    # The holistic methods' own compasses find the 70 degree turn, and they say that the
    # turn alone explains the view: already at home, no direction.
    for name in IMAGE_METHODS:
        psi = np.rad2deg(results[name].extra["psi_rad"][k])
        assert psi == pytest.approx(70.0, abs=0.25 if name == "min_warping" else 1.0), name
        assert not results[name].answered[k], name
        assert results[name].extra["no_direction"][k].startswith("already at home"), name
        assert all(results[name].answered[PAIR[p]] for p in ("tx", "ty")), name
    # Same place: both ALVs of the same landmarks agree, the homing vector nearly vanishes.
    assert np.hypot(*results["alv_matched"].vectors[k, :2]) < 0.02


def test_holistic_compass_on_translated_pairs(truth_pairs):
    _, _, results = truth_pairs
    for pair in ("tx", "ty"):
        psi = results["min_warping"].extra["psi_rad"][PAIR[pair]]
        assert abs(np.rad2deg(psi)) < 0.5, pair  # no rotation between these views


def test_min_warping_compass_resolves_a_fraction_of_a_column(truth_pairs):
    from alvimg.homing.warping import WarpingSettings, min_warp, panorama_strip, warp_view

    pairs, _, _ = truth_pairs
    home = pairs.panoramas.derived("raw", 0, lambda im: im)
    s = WarpingSettings()
    turn_deg = 12.3  # 9.84 strip columns (the search grid holds whole columns only)
    w = home.shape[1]
    # The same place turned right by turn_deg: pixel u shows what home's u + shift showed.
    map_x = (np.arange(w, dtype=np.float32) + np.float32(turn_deg / 360 * w))[None, :]
    map_x = np.broadcast_to(map_x, home.shape).astype(np.float32)
    map_y = np.broadcast_to(np.arange(home.shape[0], dtype=np.float32)[:, None], home.shape)
    import cv2

    turned = cv2.remap(home, map_x, map_y.astype(np.float32), cv2.INTER_CUBIC, cv2.BORDER_WRAP)
    views = [
        warp_view(panorama_strip(im, pairs.panoramas.projection, s, oversample=3), s, 3)
        for im in (home, turned)
    ]
    _, psi, _, _ = min_warp(views[0], views[1], s)
    assert np.rad2deg(psi) == pytest.approx(turn_deg, abs=0.15)


def test_shifted_strip_and_the_quadratic_fit():
    from alvimg.homing.warping import _quadratic_peak_2d, shifted_strip

    rng = np.random.default_rng(0)
    hi = rng.normal(size=(4, 30)).astype(np.float32)  # 10 columns, oversampled 3 times
    plain = hi[:, 1::3]
    np.testing.assert_array_equal(shifted_strip(hi, 0.0, 3), plain)
    np.testing.assert_allclose(shifted_strip(hi, 2.0, 3), np.roll(plain, -2, axis=1))
    np.testing.assert_allclose(shifted_strip(hi, 1 / 3, 3), hi[:, 2::3])
    np.testing.assert_allclose(
        shifted_strip(hi, 0.5, 3), 0.5 * (hi[:, 2::3] + np.roll(hi, -3, axis=1)[:, ::3])
    )
    # An oblique valley: the full fit finds its vertex; separable parabolas would not.
    i, j = np.meshgrid(np.arange(5) - 2.0, np.arange(5) - 2.0, indexing="ij")
    di, dj = i - 0.3, j + 0.2
    cost = 2.0 * di**2 + 1.6 * di * dj + 1.0 * dj**2
    k = np.unravel_index(int(cost.argmin()), cost.shape)
    found = np.array(k) - 2 + np.array(_quadratic_peak_2d(cost, k))
    np.testing.assert_allclose(found, [0.3, -0.2], atol=1e-9)


def test_a_pair_without_overlap_gets_no_direction(truth_pairs):
    _, _, results = truth_pairs
    k = PAIR["elsewhere"]
    for name in ("alv_matched", "hiss", "hiss_3d", "epipolar", "min_warping"):
        assert not results[name].answered[k], name
        assert results[name].confidence[k] == 0.0
    # Plain ALV and 1-D warping have no evidence of overlap of their own (every keypoint is
    # averaged; any two horizons warp onto each other): the ALV abstains only with the
    # alignment (features alignment finds no model here), which the next test covers.


def test_unaligned_pairs_abstain_only_where_the_method_needs_alignment(truth_pairs):
    pairs, heading, results = truth_pairs
    unaligned = PairSet(
        **{**pairs.__dict__, "aligned": np.zeros(len(pairs), bool), "delta_rad": pairs.delta_rad}
    )
    for name, info in METHOD_INFO.items():
        res = info.fn(unaligned)
        if info.alignment:
            assert not res.answered.any(), name
        else:
            np.testing.assert_array_equal(res.answered, results[name].answered, err_msg=name)


def test_orientation_invariant_methods_ignore_the_alignment(truth_pairs):
    pairs, heading, results = truth_pairs
    wrong = PairSet(**{**pairs.__dict__, "delta_rad": pairs.delta_rad + 0.5})
    for name in ("hiss", "min_warping"):
        again = METHODS[name](wrong)
        np.testing.assert_allclose(again.vectors_current, results[name].vectors_current)


def test_epipolar_translation_on_synthetic_bearings():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-4, 4, (200, 3))
    t = np.array([0.3, -0.4, 0.05])  # home position seen from the current place
    h = pts - t
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    c = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    c[:40] = rng.normal(size=(40, 3))  # 20% outliers
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    est, n_in, sigma, ok = translation_direction(h, c, EpipolarSettings())
    assert ok and n_in >= 150
    assert np.rad2deg(np.arccos(np.clip(est @ (t / np.linalg.norm(t)), -1, 1))) < 0.5
    # Planar prior: t_z = 0 exactly.
    est_p, _, _, ok_p = translation_direction(h, c, EpipolarSettings(planar=True))
    assert ok_p and est_p[2] == 0.0
    # Too few matches: no direction.
    assert not translation_direction(h[:5], c[:5])[3]


def test_epipolar_started_on_an_executor_gives_the_serial_answer_and_caches_it(
    truth_pairs, tmp_path
):
    """start_homing_result runs a pooled method in the background (its batches submitted
    largest first) with the same answer as a serial run, and serves the cache after."""
    from concurrent.futures import ThreadPoolExecutor

    from alvimg.homing.run import homing_cache_file, start_homing_result

    pairs, _, results = truth_pairs

    class Counting(ThreadPoolExecutor):
        started = submitted = 0

        def start(self):
            self.started += 1

        def submit(self, fn, *args, **kwargs):
            self.submitted += 1
            return super().submit(fn, *args, **kwargs)

    with Counting(2) as pool:
        finish = start_homing_result("epipolar", pairs, tmp_path, "digest", pool)
        res = finish()
        assert pool.started == 1 and pool.submitted >= 1
        assert homing_cache_file("epipolar", "digest", tmp_path).is_file()
        serial = results["epipolar"]
        assert np.array_equal(res.vectors, serial.vectors)
        assert np.array_equal(res.answered, serial.answered)
        n = pool.submitted
        again = start_homing_result("epipolar", pairs, tmp_path, "digest", pool)()
        assert pool.submitted == n and pool.started == 1  # read back, nothing submitted
        assert np.array_equal(again.vectors, serial.vectors)


def test_epipolar_rotation_matrices_are_scipys_bit_for_bit():
    """The method's own rotation-vector -> matrix conversion (no scipy import in the worker
    processes) gives scipy's matrices exactly, on both sides of its small-angle branch."""
    from scipy.spatial.transform import Rotation

    from alvimg.homing.epipolar import _rotation_matrices

    rng = np.random.default_rng(3)
    for scale in (0.0, 1e-6, 1e-3, 0.03, 1.0, 3.0):
        omega = rng.normal(size=(500, 3)) * scale
        omega[::4, :2] = 0.0  # yaw only, as a compass correction
        assert np.array_equal(_rotation_matrices(omega), Rotation.from_rotvec(omega).as_matrix())


def test_epipolar_corrects_a_full_rotation_a_fraction_of_a_degree_off():
    """An essential model's rotation 0.5 deg off (about a tilted axis) biases the direction;
    the 3-D rotation correction on the inliers removes the bias (noise-free bearings)."""
    from scipy.spatial.transform import Rotation

    from alvimg.homing.epipolar import translation_directions

    rng = np.random.default_rng(5)
    pts = rng.uniform(-4, 4, (300, 3))
    t = np.array([1.5, -1.0, 0.0])  # a long baseline: rotation errors matter most there
    h = pts - t
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    c = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    off = Rotation.from_rotvec(np.deg2rad(0.5) * np.array([0.6, 0.8, 0.0])).as_matrix()
    c = c @ off.T  # the current bearings rotated by a slightly wrong rotation
    valid = np.ones((1, len(h)), bool)
    truth = t / np.linalg.norm(t)

    def error_deg(settings):
        est, _, _, ok, _ = translation_directions(
            h[None], c[None], valid, settings, refine=np.array([False])
        )
        assert ok[0]
        return np.rad2deg(np.arccos(np.clip(est[0] @ truth, -1, 1)))

    plain = error_deg(EpipolarSettings(refine_rotation_deg=0.0))
    corrected = error_deg(EpipolarSettings())
    assert plain > 0.1  # the wrong rotation does bias the fit (0.14 deg; unweighted 0.3)
    assert corrected < 0.01


def _noisy_pairs(seed, g=40, m=150, outliers=0.0):
    """G synthetic pairs of M matches in an office-sized box, each bearing perturbed by
    tangent noise whose sd grows with a lognormal keypoint 'size' (sd 1e-3 rad at size 1):
    h, c (G, M, 3), valid, noise (sd_h, sd_c), the true directions (G, 3)."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-4, 4, (g, m, 3)) * [1, 1, 0.4]
    t = np.concatenate([rng.normal(size=(g, 2)), np.zeros((g, 1))], axis=1)
    t *= rng.uniform(0.3, 2.0, (g, 1)) / np.linalg.norm(t, axis=1, keepdims=True)
    sd = [1e-3 * rng.lognormal(0.0, 0.8, (g, m)) for _ in range(2)]

    def noisy(v, s):
        v = v / np.linalg.norm(v, axis=-1, keepdims=True)
        d = rng.normal(size=v.shape) * s[..., None]
        d -= np.sum(d * v, axis=-1, keepdims=True) * v  # tangent
        v = v + d
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    h, c = noisy(pts - t[:, None], sd[0]), noisy(pts, sd[1])
    k = int(outliers * m)  # small outliers: 0.3-0.8 deg off, inside the 1-deg threshold
    c[:, :k] = noisy(c[:, :k], np.full((g, k), np.deg2rad(0.55)))
    return h, c, np.ones((g, m), bool), (sd[0], sd[1]), t / np.linalg.norm(t, axis=1)[:, None]


def _errors_deg(h, c, valid, noise, truth, settings):
    from alvimg.homing.epipolar import translation_directions

    est, _, _, ok, _ = translation_directions(h, c, valid, settings, noise=noise)
    assert ok.all()
    return np.rad2deg(np.arccos(np.clip(np.sum(est * truth, axis=1), -1, 1))), est


def test_epipolar_residual_variance_matches_monte_carlo():
    """The refit's first-order variance of t . (h x c) under tangent bearing noise."""
    from alvimg.homing.epipolar import _variance

    rng = np.random.default_rng(2)
    h = np.array([[[0.6, 0.8, 0.0], [0.0, 0.6, 0.8]]])
    c = np.array([[[0.8, 0.6, 0.0], [0.3, 0.5, 0.81]]])
    c /= np.linalg.norm(c, axis=-1, keepdims=True)
    t = np.array([[0.0, 0.0, 1.0]]) + [[0.3, -0.2, 0.0]]
    t /= np.linalg.norm(t)
    sd = (np.array([[1e-3, 2e-3]]), np.array([[3e-3, 0.5e-3]]))
    var = _variance(t, h, c, np.cross(h, c), sd, EpipolarSettings(epipole_floor_deg=0.0))[0]
    draws = []
    for _ in range(20000 // 100):
        d = [rng.normal(size=(100, 2, 3)) * s[0][None, :, None] for s in sd]
        hh, cc = h[0] + d[0], c[0] + d[1]
        hh /= np.linalg.norm(hh, axis=-1, keepdims=True)
        cc /= np.linalg.norm(cc, axis=-1, keepdims=True)
        draws.append(np.cross(hh, cc) @ t[0])
    # 3-D noise, renormalised: its two tangent components are the model's tangent noise
    empirical = np.concatenate(draws).var(axis=0)
    np.testing.assert_allclose(empirical, var, rtol=0.1)


def test_epipolar_weighted_refit_is_more_precise_and_unbiased():
    """Scale-dependent bearing noise: the Sampson-weighted refit with each bearing's own sd
    beats the unweighted algebraic fit by a wide margin, and neither is biased."""
    h, c, valid, noise, truth = _noisy_pairs(7)
    plain = EpipolarSettings(weighting="none", robust="none")
    weighted = EpipolarSettings(robust="none")
    e_plain, est_plain = _errors_deg(h, c, valid, None, truth, plain)
    e_equal, _ = _errors_deg(h, c, valid, None, truth, weighted)
    e_w, est_w = _errors_deg(h, c, valid, noise, truth, weighted)
    assert e_w.mean() < 0.7 * e_plain.mean()
    assert e_w.mean() < e_equal.mean()  # the per-bearing sd is what helps most
    for est in (est_plain, est_w):  # no bias: errors scatter both ways about the truth
        side = np.sum(np.cross(truth, est) * [0, 0, 1], axis=1)
        assert abs(np.mean(np.sign(side))) < 0.4


def test_epipolar_cauchy_refit_resists_small_outliers_inside_the_threshold():
    """10% of the matches 0.3-0.8 deg off (inliers by the 1-deg test): the Cauchy loss
    keeps the weighted refit's precision, the hard inlier set loses it."""
    h, c, valid, noise, truth = _noisy_pairs(8, outliers=0.1)
    hard, _ = _errors_deg(h, c, valid, noise, truth, EpipolarSettings(robust="none"))
    soft, _ = _errors_deg(h, c, valid, noise, truth, EpipolarSettings())
    assert soft.mean() < 0.8 * hard.mean()


def test_cli_rejects_unknown_methods_with_one_error_line(tmp_path):
    ds = render.make_test_dataset(tmp_path / "d", "walls", nx=2, ny=1, width=256)
    runner = CliRunner()
    for args in (["--method", "nope"], ["--methods", "alv,nope"]):
        result = runner.invoke(cli, ["evaluate", str(ds), "-o", str(tmp_path / "o"), *args])
        assert result.exit_code == 2
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:") and "nope" in lines[0]
    result = runner.invoke(cli, ["home", str(ds / "images" / "x00_y00.jpg")] * 1 + ["--help"])
    assert all(name in result.output for name in METHODS)


def test_default_methods_are_the_cheap_ones():
    assert set(DEFAULT_METHODS) == {"alv", "alv_matched", "alv_layout", "hiss", "epipolar"}
    assert not set(IMAGE_METHODS) & set(DEFAULT_METHODS)


@pytest.mark.parametrize("name", ["epipolar", "hiss", "min_warping"])
def test_home_command_agent_uses_each_method(truth_pairs, tmp_path, name):
    from alvimg.online import HomingAgent, OnlineSettings

    pairs, heading, _ = truth_pairs
    images = [pairs.panoramas.derived("raw", i, lambda im: im) for i in (0, 2)]  # home, tx
    agent = HomingAgent(
        images[0], heading[0], settings=OnlineSettings(method=name, align="compass")
    )
    r = agent.home_direction(images[1], heading_rad=heading[2])
    assert r.method == name
    # Home is due west of "tx": world bearing 270, robot bearing 270 - 30.
    assert np.rad2deg(angular_error(r.bearing_world_rad, np.deg2rad(270.0))) < 12.0
    assert np.rad2deg(angular_error(r.bearing_robot_rad, np.deg2rad(240.0))) < 12.0


def test_epipolar_inlier_test_without_square_roots_decides_as_the_residual_angle(monkeypatch):
    import alvimg.homing.epipolar as epipolar
    from alvimg.homing.epipolar import _residual, _stacked, _within

    rng = np.random.default_rng(7)
    g, k, m = 5, 9, 40
    h = rng.normal(size=(g, m, 3))
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    c = h + 0.05 * rng.normal(size=(g, m, 3))
    c /= np.linalg.norm(c, axis=-1, keepdims=True)
    t = rng.normal(size=(g, k, 3))
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    n = np.cross(h, c)
    for thr in (np.sin(np.radians(0.5)), np.sin(np.radians(1.0)), np.sin(np.radians(5.0))):
        ref = _residual(t, h, c, n) < thr
        assert 0 < ref.sum() < ref.size  # both decisions occur
        np.testing.assert_array_equal(_within(t, _stacked(h, c, n), thr), ref)
    # In blocks of two pairs (large batches are cut so that each block stays in the cache).
    monkeypatch.setattr(epipolar, "_WITHIN_CHUNK_BYTES", 2 * k * 3 * m * 8)
    np.testing.assert_array_equal(_within(t, _stacked(h, c, n), thr), ref)
