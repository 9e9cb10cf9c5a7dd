"""The wall-world simulator against analytic truth and against itself (plain vs batched)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from alvimg.errors import AlvimgError
from alvimg.sim.simulate import (
    ARRIVED,
    BLIND,
    DISTANCE,
    ITERATIONS,
    RunResults,
    SimSettings,
    _bearing_sums,
    _Draw,
    _draw_projection,
    _kept,
    _present,
    _project_plain,
    simulate_run,
    simulate_runs,
)

BASE = SimSettings()


def test_undisturbed_runs_reach_the_goal_in_every_world():
    for world in (1, 2, 3, 4):
        s = replace(BASE, world=world)
        for seed in range(2):
            res, path = simulate_run(s, seed, record_path=True)
            assert res.success[0] and res.reason[0] == ARRIVED
            assert math.dist(path[-1], s.goal_xy_m) <= s.arrival_radius_m
            # With 1000 features the path is nearly straight: little more than the ideal 2.83 m
            # (and at least the ideal less the arrival radius, where the run stops).
            assert res.ideal_m[0] == pytest.approx(2 * math.sqrt(2))
            assert -s.arrival_radius_m <= res.excess_m[0] < 0.1 * res.ideal_m[0]
            assert len(path) == res.iterations[0] + 1
            assert np.isclose(
                np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)), res.driven_m[0]
            )


def _ring(n=720, radius=3.0, heights=(0.6, 1.4)):
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    z = np.resize(np.asarray(heights), n)
    return np.column_stack([radius * np.cos(angle), radius * np.sin(angle), z])


@pytest.mark.parametrize("projection", ["cylindrical", "equirectangular"])
def test_noise_free_homing_vector_points_home_for_an_isotropic_ring(projection):
    s = replace(BASE, projection=projection, vertical_fov_deg=(-60.0, 60.0))
    features = _ring()
    none = _Draw(None, None, None, 0.0)
    home_xy = np.array([0.3, -0.2])
    home = _project_plain(features, home_xy, none, s)
    rng = np.random.default_rng(1)
    for _ in range(20):
        here = home_xy + rng.uniform(-1.0, 1.0, 2)
        hv = _project_plain(features, here, none, s) - home
        to_home = home_xy - here
        cos = hv[:2] @ to_home / np.linalg.norm(hv[:2]) / np.linalg.norm(to_home)
        assert cos > math.cos(math.radians(10))
        # Near the centre of a ring of radius R the floor ALV is -x / (2 R) (cylinder).
    if projection == "cylindrical":
        small = np.array([0.01, 0.0])
        alv = _project_plain(features, small, none, s) - _project_plain(
            features, 0 * small, none, s
        )
        assert alv[:2] == pytest.approx(-small / (2 * 3.0), rel=1e-3, abs=1e-9)


def test_visibility_is_the_elevation_band():
    s = replace(BASE, vertical_fov_deg=(-20.0, 30.0))
    # Points 2 m away at elevations -25, -15, 25, 35 degrees: only the middle two are visible.
    elev = np.deg2rad([-25.0, -15.0, 25.0, 35.0])
    px = 2.0 * np.ones((1, 4))
    py = np.zeros((1, 4))
    pz = s.camera_height_m + 2.0 * np.tan(elev)[None]
    sx, sy, count = _bearing_sums(px, py, pz, np.zeros((1, 2)), s)
    assert count.tolist() == [2]
    assert sx[0] == pytest.approx(2.0) and sy[0] == pytest.approx(0.0)
    present = np.array([[True, False, True, True]])
    assert _bearing_sums(px, py, pz, np.zeros((1, 2)), s, present)[2].tolist() == [1]


def _mixed_runs():
    """Runs covering every disturbance, both home views, blind steps and each failure rule."""
    cases = [
        {},
        {"noise_sd_m": 0.05},
        {"n_removed": 990},
        {"n_fake": 40},
        {"max_rotation_rad": 0.6},
        {"n_removed": 1000},
        {"n_features": 20},
        {"wall_length_m": 15.0},
        {"home_view": "same_features", "n_removed": 950, "noise_sd_m": 0.01},
        {"noise_sd_m": 0.05, "noise_accumulates": True, "max_rotation_rad": 0.1},
        {"vertical_fov_deg": (-5.0, 5.0), "n_features": 40, "max_step_m": 0.05},
        {"projection_radius_m": 0.3, "scale_start_goal": True, "wall_length_m": 10.0},
        {"stop_hv_m": 0.02, "n_removed": 500, "projection_radius_m": 0.5},
    ]
    settings, seeds = [], []
    for i, case in enumerate(cases):
        for world in (1, 2, 3, 4):
            settings.append(replace(BASE, world=world, **case))
            seeds.append((3, i, world))
    return settings, seeds


@pytest.fixture(scope="module")
def mixed():
    """The mixed runs with their plain-loop and batched results, computed once for the module.

    Returns ``(settings, seeds, plain, batched)``; the tests only read the results.
    """
    settings, seeds = _mixed_runs()
    plain = RunResults.concatenate(
        [simulate_run(s, seed) for s, seed in zip(settings, seeds, strict=True)]
    )
    return settings, seeds, plain, simulate_runs(settings, seeds)


def test_batched_engine_equals_the_plain_loop(mixed):
    settings, seeds, plain, batched = mixed
    np.testing.assert_array_equal(batched.success, plain.success)
    np.testing.assert_array_equal(batched.reason, plain.reason)
    np.testing.assert_array_equal(batched.iterations, plain.iterations)
    np.testing.assert_allclose(batched.driven_m, plain.driven_m, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(batched.final_xy_m, plain.final_xy_m, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(batched.mean_hv_m, plain.mean_hv_m, rtol=1e-9, atol=1e-12)
    # The mix really exercises the rules: some runs succeed, some fail.
    assert plain.success.any() and not plain.success.all()
    assert {ARRIVED, BLIND} <= set(plain.reason.tolist())


def test_float32_batches_agree_with_the_plain_loop(mixed):
    settings, seeds, plain, _ = mixed
    fast = simulate_runs(settings, seeds, dtype="float32")
    np.testing.assert_array_equal(fast.success, plain.success)
    np.testing.assert_array_equal(fast.reason, plain.reason)
    np.testing.assert_array_equal(fast.iterations, plain.iterations)
    ok = plain.success
    np.testing.assert_allclose(fast.final_xy_m[ok], plain.final_xy_m[ok], atol=1e-4)
    with pytest.raises(AlvimgError, match="dtype"):
        simulate_runs(settings[:1], seeds[:1], dtype="float16")


def test_batching_does_not_change_results(mixed):
    settings, seeds, _, whole = mixed
    one_per_batch = simulate_runs(settings, seeds, chunk_points=1)
    reversed_order = simulate_runs(settings[::-1], seeds[::-1])
    for other in (one_per_batch, reversed_order):
        order = slice(None) if other is one_per_batch else slice(None, None, -1)
        np.testing.assert_array_equal(other.iterations[order], whole.iterations)
        np.testing.assert_array_equal(other.final_xy_m[order], whole.final_xy_m)


def test_removing_every_feature_triggers_the_blind_rule():
    s = replace(BASE, n_removed=BASE.n_features)
    for engine in ("plain", "batched"):
        res = simulate_run(s, 5) if engine == "plain" else simulate_runs([s], [5])
        assert not res.success[0] and res.reason[0] == BLIND
        # Five random steps are allowed; the sixth blind step in a row fails the run.
        assert res.iterations[0] == s.max_blind_steps
        assert res.driven_m[0] == pytest.approx(s.max_blind_steps * s.random_vector_m)
        assert np.isnan(res.mean_hv_m[0])


def test_iteration_and_distance_limits():
    res = simulate_run(replace(BASE, max_iterations=3), 0)
    assert res.reason[0] == ITERATIONS and res.iterations[0] == 3
    s = replace(BASE, max_distance_factor=0.5)
    res = simulate_run(s, 0)
    assert res.reason[0] == DISTANCE
    assert res.driven_m[0] > 0.5 * s.ideal_distance_m
    res_b = simulate_runs([s], [0])
    assert res_b.reason[0] == DISTANCE and res_b.iterations[0] == res.iterations[0]


def test_random_rotation_breaks_homing():
    seeds = list(range(8))
    aligned = simulate_runs([BASE] * 8, seeds)
    rotated = simulate_runs([replace(BASE, max_rotation_rad=math.pi)] * 8, seeds)
    assert aligned.success.all()
    assert rotated.success.mean() <= 0.125


def test_step_cap_and_gain():
    s = replace(BASE, max_step_m=0.05)
    _, path = simulate_run(s, 2, record_path=True)
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).max() <= 0.05 + 1e-12
    # Halving the gain slows the geometric approach: more iterations to arrive.
    fast = simulate_run(BASE, 2)
    slow = simulate_run(replace(BASE, gain=0.5), 2)
    assert slow.success[0] and slow.iterations[0] > 1.5 * fast.iterations[0]


def test_runs_are_seeded_and_features_redrawn():
    a = simulate_run(replace(BASE, noise_sd_m=0.01), (1, 2))
    b = simulate_run(replace(BASE, noise_sd_m=0.01), (1, 2))
    c = simulate_run(replace(BASE, noise_sd_m=0.01), (1, 3))
    assert a.final_xy_m.tolist() == b.final_xy_m.tolist()
    assert a.final_xy_m.tolist() != c.final_xy_m.tolist()


def test_disturbance_draws():
    s = replace(
        BASE,
        world=3,
        wall_length_m=10.0,
        n_fake=500,
        n_removed=300,
        noise_sd_m=0.1,
        max_rotation_rad=0.5,
    )
    d = _draw_projection(np.random.default_rng(0), s)
    assert d.noise.shape == (3, 1000)
    present = _present(d.removal_keys, 300)
    assert present.sum() == 700  # exactly n_removed removed
    # Gathering the survivors and masking the removed agree on the subset.
    assert sorted(_kept(d.removal_keys, 300)) == np.flatnonzero(present).tolist()
    assert len(_kept(d.removal_keys[None].repeat(2, 0), 1000)[0]) == 0
    assert d.fakes.shape == (3, 500)
    assert np.all(np.abs(d.fakes[0]) <= 5.0) and np.all(np.abs(d.fakes[1]) <= 2.5)
    assert np.all((d.fakes[2] >= 0) & (d.fakes[2] <= 2.0))
    assert abs(d.rotation_rad) <= 0.5
    none = _draw_projection(np.random.default_rng(0), BASE)
    assert none == _Draw(None, None, None, 0.0)


@pytest.mark.parametrize(
    "change",
    [
        {"n_removed": 1001},
        {"projection": "fisheye"},
        {"vertical_fov_deg": (10.0, -10.0)},
        {"world": 5},
        {"arrival_radius_m": 0.0},
        {"start_xy_m": (1.0, 1.0)},
        {"home_view": "both"},
        {"max_rotation_rad": 4.0},
        {"projection_radius_m": 0.0},
        {"stop_hv_m": -0.1},
    ],
)
def test_bad_settings_are_refused(change):
    with pytest.raises(AlvimgError):
        replace(BASE, **change)


def test_settings_round_trip_through_json():
    s = replace(BASE, vertical_fov_deg=(-20.0, 25.0), start_xy_m=(-2.0, 0.5))
    import json

    assert SimSettings.from_json(json.loads(json.dumps(s.to_json()))) == s
    with pytest.raises(AlvimgError, match="unknown"):
        SimSettings.from_json({"speed": 3})


def test_projection_radius_scales_the_alv_and_equals_the_gain():
    features = _ring()
    none = _Draw(None, None, None, 0.0)
    here = np.array([0.4, -0.3])
    unit = _project_plain(features, here, none, BASE)
    assert _project_plain(features, here, none, replace(BASE, projection_radius_m=0.2)) == (
        pytest.approx(0.2 * unit)
    )
    # With step = homing vector, a cylinder of radius r moves the robot exactly as gain r does;
    # only the homing vectors it reports are r times as long.
    r = 0.3
    small, path_small = simulate_run(replace(BASE, projection_radius_m=r), 4, record_path=True)
    gain, path_gain = simulate_run(replace(BASE, gain=r), 4, record_path=True)
    np.testing.assert_allclose(path_small, path_gain, atol=1e-12)
    assert small.mean_hv_m[0] == pytest.approx(r * gain.mean_hv_m[0])


def test_start_and_goal_scale_with_the_room():
    s = replace(BASE, scale_start_goal=True, wall_length_m=30.0)
    assert s.start_goal_xy_m() == ((-6.0, -1.0), (6.0, 1.0))
    assert s.ideal_distance_m == pytest.approx(math.hypot(12.0, 2.0))
    assert replace(s, wall_length_m=5.0).start_goal_xy_m() == ((-1.0, -1.0), (1.0, 1.0))
    res, path = simulate_run(s, 1, record_path=True)
    assert path[0].tolist() == [-6.0, -1.0]
    assert res.success[0] and math.dist(path[-1], (6.0, 1.0)) <= s.arrival_radius_m


def test_stop_rule_ends_the_run_when_the_homing_vector_is_short():
    # Arrival radius effectively off: the run ends only by the homing-vector rule, which a
    # noise-free run meets near the goal (the homing vector is about distance / (2 R)).
    s = replace(BASE, stop_hv_m=0.01, arrival_radius_m=1e-9)
    res, path = simulate_run(s, 3, record_path=True)
    assert res.success[0] and res.reason[0] == ARRIVED
    final = math.dist(path[-1], s.goal_xy_m)
    assert 0 < final < 0.2  # stopped short of the goal, close to it
    longer = simulate_run(replace(s, stop_hv_m=0.001), 3)
    assert longer.iterations[0] > res.iterations[0]
    assert math.dist(longer.final_xy_m[0], s.goal_xy_m) < final
    b = simulate_runs([s], [3])
    assert b.iterations[0] == res.iterations[0] and b.reason[0] == ARRIVED


def test_old_projection_spellings_still_work_with_a_deprecation_warning():
    with pytest.warns(DeprecationWarning, match="'cylinder' is deprecated"):
        s = replace(BASE, projection="cylinder")
    assert s == BASE
    with pytest.warns(DeprecationWarning):
        assert replace(BASE, projection="sphere").projection == "equirectangular"
