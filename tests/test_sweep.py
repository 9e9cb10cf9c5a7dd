"""alvimg sweep: disturbances against known answers, spec validation, Dask equals serial,
a killed worker is retried, a rerun computes only the missing cells."""

import json
import math
import os
import signal
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.cli import cli
from alvimg.conventions import Projection, angles_from_bearings
from alvimg.errors import AlvimgError
from alvimg.evaluate import EvaluateSettings, run_evaluate
from alvimg.features import Features
from alvimg.pairs.cache import PairStore
from alvimg.parallel import DaskBackend, SerialBackend
from alvimg.sweep import load_spec, run_sweep
from alvimg.sweep.perturb import Perturbation, perturb_current, roll_columns, rotation_rad
from alvimg.sweep.runner import run_cells

render = pytest.importorskip("alvimg.render")
METRICS = (
    "aae_deg",
    "median_deg",
    "rr",
    "ca",
    "coverage",
    "aae90_deg",
    "n_pairs",
    "n_no_direction",
)


@pytest.fixture(scope="module")
def office(tmp_path_factory):
    return render.make_test_dataset(
        tmp_path_factory.mktemp("office") / "office3", "office", nx=3, ny=3, width=256
    )


def fake_features(n=400, seed=0, width=512):
    rng = np.random.default_rng(seed)
    proj = Projection()
    z = rng.uniform(-0.9, 0.9, n)
    lon = rng.uniform(-np.pi, np.pi, n)
    r = np.sqrt(1 - z**2)
    b = np.stack([r * np.sin(lon), r * np.cos(lon), z], axis=-1)
    u, v, _ = proj.pixels_from_bearings(b, width, width // 2)
    d = np.abs(rng.normal(size=(n, 128))).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    resp = np.sort(rng.random(n).astype(np.float32))[::-1]
    f = Features(np.stack([u, v], -1), b, d, np.full(n, 3.0, np.float32), resp, width, width // 2)
    return f, proj


def test_occlusion_removes_the_fraction_nested_across_values():
    f, proj = fake_features()
    kept = {}
    for frac in (0.1, 0.5, 0.9):
        g = perturb_current(f, Perturbation(occlusion=frac), 7, 3, proj)
        assert len(g) == len(f) - round(frac * len(f))
        kept[frac] = {tuple(x) for x in np.round(g.bearings_cam, 12)}
        assert np.all(np.diff(g.response) <= 0)  # still sorted by response
    assert kept[0.9] <= kept[0.5] <= kept[0.1]  # common random numbers: nested subsets
    again = perturb_current(f, Perturbation(occlusion=0.5), 7, 3, proj)
    assert {tuple(x) for x in np.round(again.bearings_cam, 12)} == kept[0.5]
    other = perturb_current(f, Perturbation(occlusion=0.5), 7, 4, proj)  # another capture
    assert {tuple(x) for x in np.round(other.bearings_cam, 12)} != kept[0.5]


def test_fakes_are_added_inside_the_band_with_unit_vectors():
    f, proj = fake_features()
    g = perturb_current(f, Perturbation(fake=1000), 1, 0, proj, lat_band_deg=(-30.0, 20.0))
    assert len(g) == len(f) + 1000
    np.testing.assert_allclose(np.linalg.norm(g.bearings_cam, axis=1), 1.0)
    np.testing.assert_allclose(np.linalg.norm(g.descriptors, axis=1), 1.0, rtol=1e-5)
    real = {tuple(x) for x in np.round(f.bearings_cam, 12)}
    new = np.array([tuple(x) not in real for x in np.round(g.bearings_cam, 12)])
    assert new.sum() == 1000
    _, lat = angles_from_bearings(g.bearings_cam[new])
    assert np.rad2deg(lat).min() >= -30.0 and np.rad2deg(lat).max() <= 20.0
    # Uniform on the sphere's band: sin(latitude) uniform, so its mean is the band's middle.
    mid = (math.sin(math.radians(-30)) + math.sin(math.radians(20))) / 2
    assert abs(np.sin(lat).mean() - mid) < 0.03
    assert np.all(np.diff(g.response) <= 0)


def test_bearing_noise_has_the_requested_sd():
    f, proj = fake_features(n=4000)
    g = perturb_current(f, Perturbation(bearing_noise_deg=2.0), 3, 0, proj)
    ang = np.rad2deg(np.arccos(np.clip(np.sum(f.bearings_cam * g.bearings_cam, 1), -1, 1)))
    # Two tangent axes of sd s: the angle is Rayleigh with E[angle^2] = 2 s^2.
    assert math.sqrt(np.mean(ang**2) / 2) == pytest.approx(2.0, rel=0.05)
    np.testing.assert_array_equal(g.descriptors, f.descriptors)


def test_rotation_is_a_whole_column_roll_and_within_max():
    f, proj = fake_features(width=360)
    p = Perturbation(max_rotation_deg=90.0)
    yaws = np.array([rotation_rad(p, 5, c, 360) for c in range(200)])
    assert np.abs(np.rad2deg(yaws)).max() <= 90.0 + 0.5
    np.testing.assert_allclose(np.rad2deg(yaws), np.round(np.rad2deg(yaws)), atol=1e-9)
    g = perturb_current(f, p, 5, 0, proj)
    lon0, _ = angles_from_bearings(f.bearings_cam)
    lon1, _ = angles_from_bearings(g.bearings_cam)
    # The camera turned by +yaw: every landmark appears yaw further to the left.
    d = np.angle(np.exp(1j * (lon0 - lon1)))
    np.testing.assert_allclose(d, yaws[0], atol=1e-9)
    image = np.arange(360)[None, :].repeat(4, 0)
    rolled = roll_columns(image, yaws[0])
    shift = round(np.rad2deg(yaws[0]))
    # The content at column u + shift moved to column u.
    np.testing.assert_array_equal(rolled[:, 0], image[:, shift % 360])


def test_budget_keeps_the_strongest_in_both_views():
    f, proj = fake_features()
    g = perturb_current(f, Perturbation(max_keypoints=50), 0, 0, proj)
    np.testing.assert_array_equal(g.response, f.response[:50])


def write_spec(path: Path, dataset: Path, perturbations: str, **top) -> Path:
    lines = [f"{k} = {json.dumps(v)}" for k, v in top.items()]
    lines += [
        "[[datasets]]",
        f'path = "{dataset}"',
        "[[features]]",
        "first_octave = -1",  # 256 px panoramas: the upsampled octave gives enough keypoints
        "[perturbations]",
        perturbations,
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


def records_by_key(run):
    return {r["key"]: r for r in run.records}


def test_undisturbed_cell_equals_evaluate(office, tmp_path):
    spec = load_spec(
        write_spec(
            tmp_path / "s.toml",
            office,
            "",
            methods=["alv", "alv_matched", "hiss", "epipolar"],
            alignments=["compass", "features"],
        )
    )
    run = run_cells(spec, tmp_path / "out", backend=SerialBackend())
    assert run.computed == 8 and len(run.records) == 8
    for align in ("compass", "features"):
        # evaluate with the sweep's alignment settings (no compass-guided passes, which
        # evaluate's own defaults add for weak pairs)
        settings = EvaluateSettings(
            align=align,
            features=spec.features[0].settings,
            alignment=spec.alignment,
            figures=False,
        )
        ev = run_evaluate(office, settings, tmp_path / f"ev_{align}", workers=1).metrics
        for r in run.records:
            if r["axes"]["align"] != align:
                continue
            want = ev["methods"][r["axes"]["method"]]
            got = r["metrics"]
            assert got["n_pairs"] == want["n_pairs"] == 72
            # Exactly: both call one recipe (alvimg.recipe) on the same verified pairs.
            for k in ("aae_deg", "median_deg", "aae90_deg", "rr", "ca", "coverage"):
                assert got[k] == want[k], (align, r["axes"]["method"], k)


def test_dask_equals_serial_killed_worker_and_resume(office, tmp_path):
    spec_path = write_spec(
        tmp_path / "s.toml",
        office,
        "occlusion = [0.5]\nfake = [50]\nmax_rotation_deg = [90]\ncompass_error_deg = [20]",
        methods=["alv", "alv_matched"],
        alignments=["compass", "features"],
        seed=3,
        chunk_pairs=24,
    )
    spec = load_spec(spec_path)
    serial = run_cells(spec, tmp_path / "serial", backend=SerialBackend())
    assert len(serial.records) == 5 * 2 * 2
    # Disturbances do what they should on the matched ALV with the compass (truth known):
    by = {
        (r["axes"]["varied"], r["axes"]["align"], r["axes"]["method"]): r["metrics"]
        for r in serial.records
    }
    assert (
        by[("max_rotation_deg", "compass", "alv_matched")]["aae_deg"]
        > 3 * by[("default", "compass", "alv_matched")]["aae_deg"]
    )
    # ... and the feature alignment sees the turned panorama.
    assert (
        by[("max_rotation_deg", "features", "alv_matched")]["aae_deg"]
        < 0.5 * by[("max_rotation_deg", "compass", "alv_matched")]["aae_deg"]
    )
    for m in METRICS:
        assert (
            by[("compass_error_deg", "features", "alv")][m] == by[("default", "features", "alv")][m]
        )
    assert (
        by[("compass_error_deg", "compass", "alv_matched")]["aae_deg"]
        > by[("default", "compass", "alv_matched")]["aae_deg"]
    )

    killed = {}

    class KillingBackend(DaskBackend):
        def result(self, future):
            value = super().result(future)
            if not killed and isinstance(value, dict):  # the first finished cell group
                pending = [k for keys in self.client.processing().values() for k in keys]
                pids = self.client.run(os.getpid)
                victim = sorted(pids.values())[0]
                os.kill(victim, signal.SIGKILL)
                killed["pid"], killed["pending"] = victim, len(pending)
            return value

    backend = KillingBackend("local", workers=2)
    try:
        assert backend.workers == 2
        dask_run = run_cells(spec, tmp_path / "dask", backend=backend)
        # evaluate on the same cluster (its features and matching as Dask tasks) equals
        # evaluate on its own process pool.
        settings = EvaluateSettings(
            align="features", features=spec.features[0].settings, figures=False
        )
        on_dask = run_evaluate(office, settings, tmp_path / "ev_dask", executor=backend.executor())
    finally:
        backend.close()
    on_pool = run_evaluate(office, settings, tmp_path / "ev_pool", workers=2)
    for name, want in on_pool.metrics["methods"].items():
        for k in ("aae_deg", "median_deg", "rr", "coverage", "n_pairs"):
            assert on_dask.metrics["methods"][name][k] == want[k], (name, k)
    assert killed and killed["pending"] > 0  # tasks were still in flight when it died
    s, d = records_by_key(serial), records_by_key(dask_run)
    assert s.keys() == d.keys()
    for key in s:
        assert s[key]["axes"] == d[key]["axes"]
        for m in METRICS:
            assert d[key]["metrics"][m] == pytest.approx(s[key]["metrics"][m], abs=1e-12), m

    # Resume: remove three finished cells; a rerun computes exactly those.
    cells = sorted((tmp_path / "dask" / "cells").glob("*.json"))
    assert len(cells) == 20
    for c in cells[:3]:
        c.unlink()
    again, paths = run_sweep(spec, tmp_path / "dask", backend=SerialBackend(), figures=False)
    assert (again.computed, again.skipped) == (3, 17)
    for key, rec in records_by_key(again).items():
        assert rec["metrics"]["aae_deg"] == pytest.approx(s[key]["metrics"]["aae_deg"], abs=1e-12)
    text = Path(paths["csv"]).read_text().splitlines()
    assert len(text) == 21 and text[0].startswith("dataset,homes_from,features,align,method")


@pytest.mark.parametrize(
    "perturbations,top,needle",
    [
        ("occlusion = [0.5]\nsmoke = [1]", {}, "unknown perturbation axis ['smoke']"),
        ("occlusion = []", {}, "perturbations.occlusion must be a non-empty list"),
        ("occlusion = [1.5]", {}, "occlusion=1.5 must be a finite number in [0, 1]"),
        ("", {"methods": ["alv", "teleport"]}, "unknown methods ['teleport']"),
        ("", {"methods": []}, "methods must be a non-empty list"),
        ("", {"alignments": ["magic"]}, "unknown alignments ['magic']"),
        ("", {"colour": 1}, "unknown key(s) ['colour']"),
        ("[alignment]\nguided_below = 50", {}, "verify without compass-guided passes"),
    ],
)
def test_bad_specs_are_one_error_line(office, tmp_path, perturbations, top, needle):
    base = {"methods": ["alv"], "alignments": ["compass"]}
    spec = write_spec(tmp_path / "bad.toml", office, perturbations, **{**base, **top})
    with pytest.raises(AlvimgError, match="bad.toml"):
        load_spec(spec)
    result = CliRunner().invoke(cli, ["sweep", str(spec), "-o", str(tmp_path / "o")])
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], lines
    assert not (tmp_path / "o").exists()


def test_missing_dataset_and_unreachable_scheduler(office, tmp_path, monkeypatch):
    monkeypatch.setattr("alvimg.parallel.CONNECT_TIMEOUT_S", 1.0)
    spec = write_spec(
        tmp_path / "s.toml", tmp_path / "nowhere", "", methods=["alv"], alignments=["compass"]
    )
    result = CliRunner().invoke(cli, ["sweep", str(spec)])
    assert result.exit_code == 2 and "nowhere" in result.output
    assert result.output.count("\n") == 1 and result.output.startswith("error:")
    spec = write_spec(tmp_path / "s.toml", office, "", methods=["alv"], alignments=["compass"])
    result = CliRunner().invoke(
        cli, ["sweep", str(spec), "--scheduler", "tcp://127.0.0.1:9", "-o", str(tmp_path / "o")]
    )
    assert result.exit_code == 2, result.output
    assert result.output.startswith("error: --scheduler tcp://127.0.0.1:9: cannot reach")
    assert not (tmp_path / "o").exists()
    result = CliRunner().invoke(
        cli,
        ["evaluate", str(office), "--scheduler", "tcp://127.0.0.1:9", "-o", str(tmp_path / "e")],
    )
    assert result.exit_code == 2 and result.output.startswith("error: --scheduler"), result.output


def test_cli_dry_run_and_serial_run_write_table_figures_report(office, tmp_path):
    spec = write_spec(
        tmp_path / "s.toml",
        office,
        "occlusion = [0.3, 0.6]",
        methods=["alv_matched"],
        alignments=["compass"],
    )
    out = tmp_path / "o"
    result = CliRunner().invoke(cli, ["sweep", str(spec), "-o", str(out), "--dry-run"])
    assert result.exit_code == 0, result.output
    assert result.output.count("todo ") == 3 and "3 cells, 0 done" in result.output
    result = CliRunner().invoke(
        cli, ["-q", "sweep", str(spec), "-o", str(out), "--scheduler", "serial"]
    )
    assert result.exit_code == 0, result.output
    assert (out / "results.csv").is_file() and (out / "report.md").is_file()
    assert (out / "sweep_office3_occlusion.png").is_file()
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 4
    result = CliRunner().invoke(cli, ["sweep", str(spec), "-o", str(out), "--dry-run"])
    assert "3 cells, 3 done, 0 to compute" in result.output


def test_task_plan_covers_every_pair_once_largest_first():
    from alvimg.sweep.runner import MIN_TASK_UNITS, TASKS_PER_WORKER, _Family, plan_chunks

    pairs = [(k, j) for k in range(30) for j in range(30) if k != j]
    half = [(k, j) for k, j in pairs if k < j]
    fams = [
        _Family(0, 0, pairs, ("occlusion",), False, False, 2.0),
        _Family(0, 0, half, ("none", "noise"), True, True, 4.0),
        _Family(0, 0, pairs, ("fake",), False, False, 2.0),
    ]
    total = sum(len(f.pairs) * f.units for f in fams)
    for workers in (2, 3, 32):
        tasks = plan_chunks(fams, workers)
        assert [f for f, _ in tasks][0] is fams[1]  # the costliest per pair first
        for f in fams:  # every pair exactly once, in order
            assert [x for g, part in tasks if g is f for x in part] == f.pairs
        units = [len(part) * f.units for f, part in tasks]
        assert max(units) <= max(total / (TASKS_PER_WORKER * workers), MIN_TASK_UNITS) + 4
        assert units[-1] <= MIN_TASK_UNITS + 2  # the tail is fine ...
        assert workers == 32 or units[0] > 3 * MIN_TASK_UNITS  # ... the head coarse
    assert [len(p) for _, p in plan_chunks(fams, 1)] == [len(half), len(pairs), len(pairs)]
    assert {len(p) for _, p in plan_chunks(fams, 2, chunk_pairs=100)} == {100, 70, 35}


def test_reverified_matches_equal_fresh_matching(office, tmp_path):
    """A bearings-only disturbance reuses the undisturbed matches (one fused task matches
    and verifies): the same as matching afresh (matching reads only descriptors), and
    mirrored undisturbed pairs are exact."""
    from alvimg.sweep import cells as cw
    from alvimg.sweep.runner import extract_features_cached, file_sha

    spec = load_spec(
        write_spec(tmp_path / "s.toml", office, "", methods=["alv"], alignments=["truth"])
    )
    prep = cw.prepare(str(office))
    shas = [file_sha(prep.combined.image_path(i)) for i in range(2 * prep.n)]
    feats = extract_features_cached(
        SerialBackend(), prep, shas, spec.features[0].settings, tmp_path
    )
    base = feats[: prep.n]
    pairs = cw.group_pairs(prep, np.arange(prep.n))
    lat = spec.features[0].settings.lat_band_deg
    args = (spec.seed, prep, lat)
    half = [(k, j) for k, j in pairs if k < j]
    undisturbed = cw.match_chunk(
        half, base, base, Perturbation(), *args, "k0", spec.matching, spec.alignment
    )
    full = cw.match_chunk(
        pairs, base, base, Perturbation(), *args, "k0", spec.matching, spec.alignment
    )[0]
    # Chunks travel between workers as a few concatenated arrays: lossless.
    import pickle

    back = pickle.loads(pickle.dumps(undisturbed[0], protocol=5))
    assert type(back) is cw.MatchChunk and len(back) == len(undisturbed[0]) == 36
    for (k, j, a), (k2, j2, b) in zip(undisturbed[0], back, strict=True):
        assert (k, j) == (k2, j2)
        for x, y in [(a.matches, b.matches), (a.inliers, b.inliers)]:
            np.testing.assert_array_equal(x, y)
            assert x.dtype == y.dtype
        ea, eb = a.estimate, b.estimate
        assert (ea.yaw_rad, ea.model, ea.n_matches, ea.n_inliers) == (
            eb.yaw_rad,
            eb.model,
            eb.n_matches,
            eb.n_inliers,
        )
        for x, y in [(ea.b_from_a, eb.b_from_a), (ea.translation, eb.translation)]:
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(ea.inliers, eb.inliers)
    mirrored, direct, n = PairStore(), PairStore(), prep.n
    cw.add_chunk(mirrored, n, undisturbed[0], mirror=True)
    cw.add_chunk(direct, n, full)
    for k, j, _ in undisturbed[0]:  # mirroring gives the reverse pair exactly
        rev, want = mirrored.oriented(j, n + k), direct.oriented(j, n + k)
        assert rev.swapped and want.swapped  # matched with view k (the current one) first
        np.testing.assert_array_equal(rev.verified_matches(), want.verified_matches())
        assert rev.delta_rad == want.delta_rad
        np.testing.assert_array_equal(rev.home_from_current()[0], want.home_from_current()[0])
    p = Perturbation(bearing_noise_deg=1.0, max_rotation_deg=60.0)
    fresh = cw.match_chunk(pairs, base, base, p, *args, "k1", spec.matching, spec.alignment)[0]
    # One fused task matches each unordered pair once and verifies it for both disturbances.
    fused = cw.match_verify_chunk(
        half, base, base, (Perturbation(), p), *args, "k1", spec.matching, spec.alignment, True
    )
    assert list(fused) == [Perturbation(), p]
    again = fused[p][0]
    # Homes from another condition (here: the current views keep only their 150 strongest
    # keypoints): every ordered pair is its own undisturbed matching.
    other = [cw.budget(f, 150) for f in base]
    fresh2 = cw.match_chunk(pairs, base, other, p, *args, "k3", spec.matching, spec.alignment)[0]
    again2 = cw.match_verify_chunk(
        pairs, base, other, (p,), *args, "k3", spec.matching, spec.alignment, False
    )[p][0]
    assert len(again) == len(again2) == len(pairs) == 72
    for want, got in [
        (fresh, again),
        (fresh2, again2),
        (undisturbed[0], fused[Perturbation()][0]),
    ]:
        got = {(k, j): pm for k, j, pm in got}
        assert len(got) == len(want)
        for k, j, a in want:
            b = got[(k, j)]
            np.testing.assert_array_equal(a.matches, b.matches)
            np.testing.assert_array_equal(a.inliers, b.inliers)
            assert a.estimate.yaw_rad == b.estimate.yaw_rad
            assert a.estimate.model == b.estimate.model
