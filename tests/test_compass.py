"""The images outvote a wrong compass (issue 20): the rule, the rotation average over the pair
graph, the compass health summary, and ``--align both`` against ``--align compass`` on a
render whose heading column a disturbed compass wrote (the truth in ``heading_true``)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.alv import normalize
from alvimg.cli import cli
from alvimg.compass_health import OFF_DEG, compass_health
from alvimg.conventions import world_from_cam_yaw, wrap_pi
from alvimg.evaluate import EVALUATE_ALIGNMENT
from alvimg.features import Features
from alvimg.pairs.decide import images_decide, verification_settings
from alvimg.pairs.matching import MatchSettings
from alvimg.pairs.rotation_average import average_yaws, circular_median
from alvimg.pairs.verify import match_and_verify


def disturbed_graph(rng, n=24, n_off=7, edge_keep=0.5, gross=0.05):
    """True headings, a compass (3 deg noise, n_off captures 25-40 deg off) and pair edges
    (0.1 deg noise, a fraction ``gross`` of them wrong by anything)."""
    truth = rng.uniform(-np.pi, np.pi, n)
    compass = truth + np.deg2rad(rng.normal(0, 3, n))
    off = np.sort(rng.choice(n, n_off, replace=False))
    compass[off] += np.deg2rad(rng.uniform(25, 40, n_off) * rng.choice([-1, 1], n_off))
    i, j = np.triu_indices(n, 1)
    keep = rng.random(len(i)) < edge_keep
    i, j = i[keep], j[keep]
    delta = truth[j] - truth[i] + np.deg2rad(rng.normal(0, 0.1, len(i)))
    bad = rng.random(len(i)) < gross
    delta[bad] += rng.uniform(-np.pi, np.pi, bad.sum())
    return truth, compass, off, i, j, delta


def test_rotation_average_fits_the_edges_and_the_health_names_the_off_compasses():
    rng = np.random.default_rng(2)
    truth, compass, off, i, j, delta = disturbed_graph(rng)
    graph = average_yaws(len(truth), i, j, delta, compass)
    err = np.rad2deg(wrap_pi(graph.heading_rad - truth))
    # One turn for all (the anchor: the compass mean of the good captures) ...
    good = np.setdiff1d(np.arange(len(truth)), off)
    noise_mean = np.rad2deg(np.mean(wrap_pi(compass[good] - truth[good])))
    assert abs(err.mean() - noise_mean) < 0.1, (err.mean(), noise_mean)
    se = np.rad2deg(graph.anchor_se_rad[0])
    assert abs(err.mean()) < 3 * se and graph.anchor_n[0] == len(good)
    # ... and the headings relative to each other as good as the edges.
    assert np.abs(err - err.mean()).max() < 0.2
    ids = [f"c{k}" for k in range(len(truth))]
    health = compass_health(ids, compass, graph)
    assert sorted(health["off"]) == sorted(ids[k] for k in off)
    for k in off:
        entry = health["captures"][ids[k]]
        true_offset = np.rad2deg(wrap_pi(compass[k] - truth[k]))
        assert abs(entry["offset_deg"] - true_offset) < 3 * se + 0.5
        assert entry["n_pairs"] >= 5 and entry["spread_deg"] < 1.0
    assert (
        f"{len(off)} of {len(truth)} checked off by more than {OFF_DEG:g}°" in (health["summary"])
    )


def test_a_component_without_compass_has_no_world_heading():
    """Two captures linked to each other only, neither with a compass: no heading (NaN),
    while the compassed component is anchored."""
    n = 4
    compass = np.array([0.1, 0.5, np.nan, np.nan])
    graph = average_yaws(n, np.array([0, 2]), np.array([1, 3]), np.array([0.4, 1.0]), compass)
    assert np.isnan(graph.heading_rad[2:]).all() and np.isfinite(graph.heading_rad[:2]).all()
    assert abs(wrap_pi(graph.heading_rad[1] - graph.heading_rad[0]) - 0.4) < 1e-6


def test_the_images_decide_rule_and_the_strict_compass():
    s = EVALUATE_ALIGNMENT
    assert s.decisive_inliers == 50
    decide = images_decide(
        np.array(["essential", "rotation", "essential", "guided", "failed"]),
        np.array([50, 200, 49, 300, 0]),
        s,
    )
    assert decide.tolist() == [True, True, False, False, False]
    assert verification_settings("compass", s).decisive_inliers == 0  # strict
    assert verification_settings("both", s) == s == verification_settings("features", s)
    assert not images_decide(
        np.array(["essential"]), np.array([500]), verification_settings("compass", s)
    ).any()


def _features(bearings, descriptors):
    n = len(bearings)
    ones = np.ones(n, np.float32)
    return Features(np.zeros((n, 2)), bearings, descriptors, ones, ones, 1024, 512)


# The two views of the tests below: camera a at the origin facing 0.4 rad, camera b at
# (0.8, 0.5) facing 1.3 rad, 198 points of a room around them, every one matched.
THA, THB = 0.4, 1.3


def _two_views():
    """``(fa, fb)``: the two views' features."""
    rng = np.random.default_rng(7)
    n = 198
    ca, cb = np.zeros(3), np.array([0.8, 0.5, 0.0])
    points = np.c_[rng.uniform(-4, 4, (n, 2)), rng.uniform(-1, 1.5, n)]
    ba = normalize((points - ca) @ world_from_cam_yaw(THA))
    bb = normalize((points - cb) @ world_from_cam_yaw(THB))
    desc = normalize(rng.normal(size=(n, 64))).astype(np.float32)
    return _features(ba, desc), _features(bb, desc)


def test_a_pair_that_the_images_determine_keeps_its_rotation_against_the_compass():
    """The issue's class: 198 inliers, a compass 22 deg off. The images' rotation stays (and
    its matches); under the strict compass it is verified again under the compass."""
    fa, fb = _two_views()
    true_yaw = THA - THB
    wrong_compass = true_yaw + np.deg2rad(22.0)
    pm = match_and_verify(fa, fb, MatchSettings(), EVALUATE_ALIGNMENT, wrong_compass)
    assert pm.estimate.model == "essential" and pm.estimate.n_inliers >= 190
    assert np.rad2deg(abs(wrap_pi(pm.estimate.yaw_rad - true_yaw))) < 0.2
    strict = verification_settings("compass", EVALUATE_ALIGNMENT)
    pm = match_and_verify(fa, fb, MatchSettings(), strict, wrong_compass)
    assert pm.estimate.model in ("guided", "failed")
    assert not pm.estimate.ok or np.rad2deg(abs(wrap_pi(pm.estimate.yaw_rad - true_yaw))) > 5


def _evaluate(root, out, *args):
    result = CliRunner().invoke(
        cli, ["evaluate", str(root), "-o", str(out), "--no-figures", "--workers", "1", *args]
    )
    assert result.exit_code == 0, result.output
    with open(out / "pairs.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return result.output, json.loads((out / "metrics.json").read_text()), rows


def test_both_outvotes_a_disturbed_compass_and_compass_stays_strict(office_dataset, tmp_path):
    """A 4 x 3 render at 512 px whose compass has 3 deg noise and 4 captures 25-40 deg off.

    Default (``both``): the health summary names exactly the 4, every pair is answered,
    epipolar AAE <= 1 deg and alv_matched <= 8 deg with abstentions as 90 deg (measured
    0.6 / 5.9). ``--align compass``: the compass is the rotation of every pair, pairs that
    contradict it lose their own rotation, and epipolar is far worse (measured 10.5 deg,
    coverage 0.48).
    """
    from alvimg.render.compass import CompassDisturbance, disturb_compass

    src = office_dataset(nx=4, ny=3, width=512, seed=0)
    root = tmp_path / "disturbed"
    offsets = disturb_compass(src, root, CompassDisturbance(seed=0))
    assert len(offsets) == 4 and all(25 <= abs(v) <= 40 for v in offsets.values())
    out, metrics, rows = _evaluate(root, tmp_path / "both", "--cache", tmp_path / "c")
    assert metrics["align"] == "both"
    health = metrics["compass_health"]
    assert sorted(health["off"]) == sorted(offsets)
    assert health["summary"] in out and "4 of 12 checked off by more than 10°" in out
    m = metrics["methods"]
    assert m["epipolar"]["aae90_deg"] <= 1.0, m["epipolar"]
    assert m["alv_matched"]["aae90_deg"] <= 8.0, m["alv_matched"]
    epi = [r for r in rows if r["method"] == "epipolar"]
    assert {r["align_status"] for r in epi} <= {"features", "guided", "graph"}
    against = [
        r
        for r in epi
        if r["compass_disagreement_deg"] and abs(float(r["compass_disagreement_deg"])) > 15
    ]
    assert len(against) > 20 and all(r["align_status"] != "not_aligned" for r in against)
    assert all(r["answered"] == "1" for r in against)
    # Strict compass: delta is the heading column's difference; no pair keeps a rotation
    # that contradicts it.
    _, strict, srows = _evaluate(
        root, tmp_path / "compass", "--align", "compass", "--cache", tmp_path / "c"
    )
    heading = {r["id"]: float(r["heading"]) for r in csv.DictReader(open(root / "captures.csv"))}
    for r in (r for r in srows if r["method"] == "epipolar"):
        want = (heading[r["current"]] - heading[r["home"]] + 180) % 360 - 180
        assert abs((float(r["delta_deg"]) - want + 180) % 360 - 180) < 1e-3
        assert not r["compass_disagreement_deg"] or abs(float(r["compass_disagreement_deg"])) <= 15
    assert strict["compass_health"] is None
    assert strict["methods"]["epipolar"]["aae90_deg"] > 5 * m["epipolar"]["aae90_deg"]


def test_both_takes_each_pairs_own_rotation_unless_the_graph_outvotes_it():
    """Six captures, every pair verified: the compass of capture 0 is 30 deg off (the pairs
    keep their own yaw), one pair's visual yaw is 40 deg wrong (the graph outvotes it), one
    pair failed (the graph's headings), one is guided and agrees."""
    from alvimg.pairs.both import align_both, pair_graph

    rng = np.random.default_rng(0)
    n = 6
    truth = rng.uniform(-np.pi, np.pi, n)
    compass = truth + np.deg2rad(rng.normal(0, 1, n))
    compass[0] += np.deg2rad(30)
    home, current = (a.ravel() for a in np.meshgrid(np.arange(n), np.arange(n), indexing="ij"))
    keep = home != current
    home, current = home[keep], current[keep]
    yaw = wrap_pi(truth[current] - truth[home])
    model = np.full(len(home), "essential", dtype=object)
    inliers = np.full(len(home), 120)
    wrong = np.flatnonzero((home == 2) & (current == 3))[0]
    yaw[wrong] += np.deg2rad(40)
    failed = np.flatnonzero((home == 4) & (current == 5))[0]
    model[failed], inliers[failed] = "failed", 0
    guided = np.flatnonzero((home == 1) & (current == 4))[0]
    model[guided], inliers[guided] = "guided", 30
    graph = pair_graph(n, home, current, yaw, model, inliers, compass, EVALUATE_ALIGNMENT)
    out = align_both(home, current, EVALUATE_ALIGNMENT, compass, yaw, model, inliers, graph)
    assert out.status[wrong] == "graph" and out.status[failed] == "graph"
    assert out.status[guided] == "guided"
    others = np.setdiff1d(np.arange(len(home)), [wrong, failed, guided])
    assert (out.status[others] == "features").all() and out.aligned.all()
    err = np.rad2deg(np.abs(wrap_pi(out.delta_rad - (truth[current] - truth[home]))))
    assert err.max() < 0.1, err.max()  # the outvoted edge pulls a little (Cauchy)
    # The pairs with capture 0 disagree with its compass by about 30 deg, and keep their yaw.
    with0 = (home == 0) & (model != "failed")
    assert np.all(np.abs(np.rad2deg(out.compass_disagreement_rad[with0])) > 25)
    assert out.images_decide[others].all() and not out.images_decide[guided]


def test_a_rotation_chained_through_the_walk_rescues_its_far_pairs(office_dataset, tmp_path):
    """Seven captures in a line 0.5 m apart (512 px), no compass: verified by their images
    alone (``--no-guided``), the pairs 2-3 m apart fail (8 of 42). The rotation chained
    through the pairs that the images decided is the prior of a guided verification that
    answers every one of them, each within 1 deg of the true rotation (measured: 0.55 at
    most), labelled ``graph_guided`` in pairs.csv and counted in the summary."""
    import shutil

    src = office_dataset(nx=7, ny=1, spacing=0.5, width=512, seed=0)
    root = tmp_path / "no_compass"
    shutil.copytree(src, root)
    with open(src / "captures.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    with open(root / "captures.csv", "w", newline="") as f:
        w = csv.DictWriter(f, [k for k in rows[0] if k != "heading"], extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    true_heading = {r["id"]: float(r["heading_true"]) for r in rows}
    args = ("--align", "features", "--methods", "alv_matched", "--cache", tmp_path / "c")
    _, alone, rows_alone = _evaluate(root, tmp_path / "alone", *args, "--no-guided")
    out, chained, rows_chained = _evaluate(root, tmp_path / "chained", *args)
    failed = {(r["home"], r["current"]) for r in rows_alone if r["align_model"] == "failed"}
    assert len(failed) >= 6, failed
    assert alone["methods"]["alv_matched"]["coverage"] <= 1 - len(failed) / 42 + 1e-9
    rescued = [  # one method's rows: a pair per row
        r
        for r in rows_chained
        if r["align_model"] == "graph_guided" and r["method"] == "alv_matched"
    ]
    assert failed <= {(r["home"], r["current"]) for r in rescued}
    for r in rescued:
        true = true_heading[r["current"]] - true_heading[r["home"]]
        err = abs((float(r["delta_deg"]) - true + 180) % 360 - 180)
        assert r["aligned"] == "1" and err < 1.0, (r["home"], r["current"], err)
    assert chained["methods"]["alv_matched"]["coverage"] == 1.0
    assert f"{len(rescued)} graph-guided" in out


def test_chain_rotations_keeps_the_tilt_and_outvotes_a_wrong_edge():
    """Eight tilted cameras (up to 8 deg off level), a chain of edges plus every second-next
    one, 0.1 deg noise on each, one edge 30 deg wrong: the rotation chained between the two
    ends is the true one within 0.3 deg, tilt included; a capture without edges is in a
    component of its own and gets no chained rotation."""
    from scipy.spatial.transform import Rotation

    from alvimg.pairs.rotation_chain import chain_rotations, chained_b_from_a

    rng = np.random.default_rng(1)
    n = 9  # capture 8 has no edges
    tilt = Rotation.from_rotvec(np.c_[rng.uniform(-0.14, 0.14, (n, 2)), np.zeros(n)])
    cam_from_world = (
        tilt * Rotation.from_euler("z", rng.uniform(-np.pi, np.pi, (n, 1)))
    ).as_matrix()
    i = np.array([*range(7), *range(6)])
    j = np.array([*range(1, 8), *range(2, 8)])
    noise = Rotation.from_rotvec(rng.normal(0, np.deg2rad(0.1) / np.sqrt(3), (len(i), 3)))
    edges = noise.as_matrix() @ cam_from_world[j] @ np.swapaxes(cam_from_world[i], 1, 2)
    edges[3] = Rotation.from_euler("z", 30, degrees=True).as_matrix() @ edges[3]
    rot, comp = chain_rotations(n, i, j, edges)
    got = chained_b_from_a(rot, comp, 0, 7)
    true = cam_from_world[7] @ cam_from_world[0].T
    err = np.degrees(Rotation.from_matrix(got @ true.T).magnitude())
    assert err < 0.3, err
    assert chained_b_from_a(rot, comp, 0, 8) is None


def walk_graph(rng, n=10, column_sd_deg=0.5, travel=True, travel_sd_deg=8.0):
    """A forward walk: camera headings near -20 deg, each camera's direction of travel in its
    own frame -25 deg +- ``travel_sd_deg`` (carried askew), every pair's yaw (0.1 deg
    noise), and a heading column that is the bearing of travel (``travel``) or a compass,
    with ``column_sd_deg`` noise."""
    truth = np.deg2rad(-20 + rng.normal(0, 5, n))
    lam = np.deg2rad(-25 + rng.normal(0, travel_sd_deg, n))
    column = truth + (lam if travel else 0) + np.deg2rad(rng.normal(0, column_sd_deg, n))
    i, j = np.triu_indices(n, 1)
    delta = truth[j] - truth[i] + np.deg2rad(rng.normal(0, 0.1, len(i)))
    return truth, lam, column, i, j, delta


def test_a_heading_column_that_is_a_bearing_of_travel_is_read_as_one():
    """A GPS image direction computed from the track reads the camera's heading plus its
    direction of travel (here 25 deg askew). Read as a compass the world anchor is off by
    that much; given the images' travel directions the column fits markedly better as a
    bearing of travel, the anchor is right, and the health summary says how it was read."""
    rng = np.random.default_rng(4)
    truth, lam, column, i, j, delta = walk_graph(rng)
    as_compass = average_yaws(len(truth), i, j, delta, column)
    assert abs(np.rad2deg(np.mean(wrap_pi(as_compass.heading_rad - truth))) + 25) < 5
    graph = average_yaws(len(truth), i, j, delta, column, travel_rad=lam)
    assert graph.read_as_travel.all()
    err = np.rad2deg(wrap_pi(graph.heading_rad - truth))
    assert np.abs(err).max() < 0.5, err
    ids = [f"c{k}" for k in range(len(truth))]
    health = compass_health(ids, column, graph)
    assert health["reading"] == "travel" and health["n_off"] == 0
    assert abs(health["travel_deg"] - np.rad2deg(circular_median(lam))) < 1e-3
    assert "read as bearings of travel" in health["summary"]
    # Travel known for too few captures: the column stays a compass.
    few = np.where(np.arange(len(truth)) < 3, lam, np.nan)
    assert not average_yaws(len(truth), i, j, delta, column, travel_rad=few).read_as_travel.any()


def test_a_compass_stays_a_compass_beside_the_images_travel():
    """A compass (3 deg noise) with the same travel directions: the travel reading fits
    worse, the anchor and the headings are those without it."""
    rng = np.random.default_rng(5)
    truth, lam, column, i, j, delta = walk_graph(rng, column_sd_deg=3.0, travel=False)
    plain = average_yaws(len(truth), i, j, delta, column)
    graph = average_yaws(len(truth), i, j, delta, column, travel_rad=lam)
    assert not graph.read_as_travel.any() and (graph.column_offset_rad == 0).all()
    np.testing.assert_allclose(graph.heading_rad, plain.heading_rad)
    assert compass_health([f"c{k}" for k in range(len(truth))], column, graph)["reading"] == (
        "compass"
    )


def test_the_anchor_of_a_noisy_column_uses_its_spread():
    """Offsets of 30 deg sd (a heading from a noisy track): the inlier band widens to three
    robust spreads, so the anchor is near the mean of all (RMS over 300 draws of 10 within
    15% of 30 / sqrt(10) deg; the fixed 10 deg band alone: 12.9 deg). Offsets of 3 deg sd
    with 30% of them 25-40 deg off keep the fixed band: exactly the mean of the good ones."""
    from alvimg.pairs.rotation_average import robust_circular_mean

    rng = np.random.default_rng(0)
    band = np.deg2rad(10.0)
    noisy = [robust_circular_mean(np.deg2rad(rng.normal(0, 30, 10)), band)[0] for _ in range(300)]
    rms = np.rad2deg(np.sqrt(np.mean(np.square(noisy))))
    assert rms < 1.15 * 30 / np.sqrt(10), rms
    for _ in range(50):
        good = rng.normal(0, 3, 14)
        bad = rng.uniform(25, 40, 6) * rng.choice([-1, 1], 6)
        mean, inl = robust_circular_mean(np.deg2rad(np.r_[good, bad]), band)
        assert inl.tolist() == [True] * 14 + [False] * 6
        assert abs(np.rad2deg(mean) - good.mean()) < 1e-9


def test_travel_directions_from_the_essential_model():
    """Two views of a scene, camera a at the origin facing 0.4 rad, b 0.94 m away at bearing
    58.0 deg facing 1.3 rad: the travel a -> b is 35.1 deg right of a's front, and seen from
    b (the last capture: travel from the one before) 16.5 deg left of b's front."""
    from alvimg.pairs.both import travel_directions
    from alvimg.pairs.cache import PairStore

    pm = match_and_verify(*_two_views(), MatchSettings(), EVALUATE_ALIGNMENT)
    assert pm.estimate.model == "essential"
    bearing = np.arctan2(0.8, 0.5)
    for order in ([0, 1], [1, 0]):
        store = PairStore()
        store.add(0, 1, pm)
        travel = travel_directions(store, np.array(order), EVALUATE_ALIGNMENT)
        walked = bearing if order == [0, 1] else bearing + np.pi  # b -> a: the other way
        want = wrap_pi(walked - np.array([THA, THB]))
        assert np.rad2deg(np.abs(wrap_pi(travel - want))).max() < 1.0, np.rad2deg(travel)


def test_a_noisy_bearing_of_travel_is_read_so_where_the_dataset_says_it_is_one():
    """A bearing of travel with 20 deg noise (a noisy track over short steps) hides how the
    camera's angle to its travel varies: the test reads it as a compass, off by the camera's
    25 deg. Declared (``column="travel"``: heading_source travel) it anchors within three
    standard errors of its noise's mean."""
    rng = np.random.default_rng(6)
    truth, lam, column, i, j, delta = walk_graph(rng, n=12, column_sd_deg=20.0, travel_sd_deg=4.0)
    auto = average_yaws(len(truth), i, j, delta, column, travel_rad=lam)
    assert not auto.read_as_travel.any()
    assert abs(np.rad2deg(np.mean(wrap_pi(auto.heading_rad - truth)))) > 15
    # The summary names the camera's consistent angle to its travel, and the way to read it.
    ids = [f"c{k}" for k in range(len(truth))]
    summary = compass_health(ids, column, auto)["summary"]
    assert f"travel at {np.rad2deg(circular_median(lam)):+.1f}° of its front" in summary
    assert "heading_source travel" in summary
    told = average_yaws(len(truth), i, j, delta, column, travel_rad=lam, column="travel")
    assert told.read_as_travel.all()
    err = np.rad2deg(np.mean(wrap_pi(told.heading_rad - truth)))
    assert abs(err) < 3 * 20 / np.sqrt(len(truth)), err
    never = average_yaws(len(truth), i, j, delta, column, travel_rad=lam, column="compass")
    np.testing.assert_allclose(
        never.heading_rad, average_yaws(len(truth), i, j, delta, column).heading_rad
    )
    with pytest.raises(ValueError, match="column='gps'"):
        average_yaws(len(truth), i, j, delta, column, column="gps")
