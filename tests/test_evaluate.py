"""Scoring (AAE, RR) against known answers, the walls labels, and the pipeline end to end."""

import csv
import json
import shutil

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.alv import homing_direction
from alvimg.cli import cli
from alvimg.conventions import angular_error, bearings_from_angles, rotate_bearings_yaw
from alvimg.dataset import load_dataset
from alvimg.errors import AlvimgError
from alvimg.evaluate import EvaluateSettings, run_evaluate
from alvimg.features import Features, FeatureSettings, extract_features
from alvimg.homing import DEFAULT_METHODS, PairSet, homing_alv, homing_directions
from alvimg.loading import read_image
from alvimg.scoring import ScoreSettings, return_ratio, summarise_errors
from alvimg.truth import poses_for_dataset, true_bearings, true_headings_deg

render = pytest.importorskip("alvimg.render")


@pytest.fixture(scope="module")
def walls(office_dataset):
    # 512 px: the blobs must span a few pixels for SIFT to localise them well.
    return office_dataset("walls", width=512)


def test_summary_metrics_by_hand():
    err = np.deg2rad([10.0, 30.0, 50.0, 100.0, 20.0])
    home = np.array([0, 0, 0, 1, 1])
    m = summarise_errors(err, home)
    assert m["aae_deg"] == pytest.approx(((10 + 30 + 50) / 3 + (100 + 20) / 2) / 2)
    assert m["median_deg"] == pytest.approx(30.0)
    assert m["frac_under_45"] == pytest.approx(3 / 5)
    assert m["frac_under_90"] == pytest.approx(4 / 5)


def test_the_both_line_counts_graph_guided_pairs_where_they_are():
    """Under --align both the pairs verified under the pair graph's rotation are counted with
    the compass-guided ones where a compass guided the rest, and with the pairs aligned by
    their images where there is no compass (both then aligns by the images alone)."""
    from types import SimpleNamespace

    from alvimg.pairs.both import GRAPH_GUIDED
    from alvimg.summary import align_line, align_summary

    def line(status, model):
        n = len(status)
        alignment = SimpleNamespace(
            status=np.array(status, dtype=object),
            model=np.array(model, dtype=object),
            n_inliers=np.full(n, 60),
            aligned=np.ones(n, bool),
            compass_disagreement_rad=np.zeros(n),
        )
        return align_line(align_summary("both", alignment))

    model = ["essential", "essential", GRAPH_GUIDED, GRAPH_GUIDED]
    no_compass = line(["features"] * 4, model)
    assert no_compass.startswith(
        "both alignment: 4 pairs by their images (0 of them against the compass, 2 under the "
        "pair graph's rotation), 0 compass-guided, 0 from"
    ), no_compass
    compass = line(["features", "features", "guided", "guided"], model)
    assert compass.startswith(
        "both alignment: 2 pairs by their images (0 of them against the compass), 2 "
        "compass-guided (2 of them under the pair graph's rotation), 0 from"
    ), compass


def grid_xy(n=5, spacing=0.5):
    g = np.arange(n) * spacing
    return np.array([(x, y) for y in g for x in g])


def test_return_ratio_perfect_reversed_and_sideways():
    xy = grid_xy()
    n = len(xy)
    homes = np.array([12, 0])
    truth = np.full((2, n), np.nan)
    for k, h in enumerate(homes):
        d = xy[h] - xy
        truth[k] = np.arctan2(d[:, 0], d[:, 1])
        truth[k, h] = np.nan
    rr, used = return_ratio(xy, homes, truth)
    np.testing.assert_array_equal(rr, [1.0, 1.0])
    assert used["step_m"] == pytest.approx(0.25) and used["radius_m"] == pytest.approx(0.25)
    rr, _ = return_ratio(xy, homes, truth + np.pi)
    np.testing.assert_array_equal(rr, [0.0, 0.0])
    # 60 degrees off everywhere: from the centre home the agent spirals in; 100 degrees off:
    # it never arrives.
    assert return_ratio(xy, homes, truth + np.deg2rad(60))[0][0] > 0.5
    assert return_ratio(xy, homes, truth + np.deg2rad(100))[0].max() == 0.0
    # A tighter path limit fails the spiralling agents.
    tight = return_ratio(xy, homes, truth + np.deg2rad(60), ScoreSettings(rr_limit=1.05))[0]
    assert tight[0] < return_ratio(xy, homes, truth + np.deg2rad(60))[0][0]


def label_features(root, cid, projection, w, h):
    rows = [r for r in csv.DictReader(open(root / "labels" / f"{cid}.csv")) if r["visible"] == "1"]
    # The labels give pixel indices, like OpenCV keypoints: lon = ((u + 0.5) / W) 360 - 180.
    uv = np.array([[float(r["u"]), float(r["v"])] for r in rows])
    world = bearings_from_angles(
        np.deg2rad([float(r["bearing_deg"]) for r in rows]),
        np.deg2rad([float(r["lat_deg"]) for r in rows]),
    )
    n = len(uv)
    f = Features(
        uv,
        projection.bearings_from_pixels(uv[:, 0], uv[:, 1], w, h),
        np.zeros((n, 128), np.float32),
        np.ones(n, np.float32),
        np.ones(n, np.float32),
        w,
        h,
    )
    return f, world, uv


def test_truth_alignment_matches_independent_alv_from_labels(walls):
    ds = load_dataset(walls)
    w, h = 512, 256
    labelled = [label_features(walls, cid, ds.projection, w, h) for cid in ds.ids]
    n = len(ds)
    hh, cc = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    off = hh != cc
    home, current = hh[off], cc[off]
    heading = np.deg2rad(true_headings_deg(ds))
    # The pipeline: camera-frame bearings from label pixels, truth derotation, plain ALV.
    pairs = PairSet(
        home,
        current,
        heading[current] - heading[home],
        [f for f, _, _ in labelled],
        np.zeros(0, int),
        np.zeros(0, int),
        np.zeros(0, int),
    )
    vec, _ = homing_alv(pairs)
    est, _ = homing_directions(vec, heading[home])
    # Independent: the renderer's world bearings of the same labels.
    alv_world = np.array([wb.mean(axis=0) for _, wb, _ in labelled])
    expected, _ = homing_direction(alv_world[current] - alv_world[home])
    diff = np.degrees(angular_error(est, expected))
    assert diff.max() < 0.05
    truth = true_bearings(ds.positions_xy, home, current)
    assert np.degrees(angular_error(est, truth)).mean() < 5.0  # ALV works on the labels
    # SIFT keypoints on the labelled blobs, derotated with the true heading, point where the
    # renderer says those blobs are (pixel conventions agree end to end).
    from scipy.spatial import cKDTree

    for i in (0, 4):
        f = extract_features(
            read_image(ds.image_path(i)),
            ds.projection,
            FeatureSettings(max_features=0, lat_band_deg=(-80, 80)),
        )
        _, world, uv = labelled[i]
        d, j = cKDTree(uv).query(f.uv)
        close = d < 1.0
        assert close.sum() >= 100
        kp_world = rotate_bearings_yaw(f.bearings_cam[close], heading[i])
        ang = np.degrees(np.arccos(np.clip(np.sum(kp_world * world[j[close]], axis=1), -1, 1)))
        assert np.median(ang) < 0.25  # 0.35 px


def run_cli(*args):
    result = CliRunner().invoke(cli, ["evaluate", *map(str, args)])
    assert result.exit_code == 0, result.output
    return result


def test_every_align_mode_end_to_end(office, tmp_path):
    cache = tmp_path / "cache"
    aae = {}
    for mode in ("compass", "features", "truth", "visual", "none"):
        out = tmp_path / mode
        args = [office, "--align", mode, "-o", out, "--cache", cache, "--workers", "1"]
        if mode != "compass":
            args.append("--no-figures")
        result = run_cli(*args)
        assert "alv_matched" in result.output and "AAE" in result.output
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["settings"]["align"] == mode
        assert metrics["return_ratio"]["step_m"] == pytest.approx(0.25)
        aae[mode] = {k: v["aae_deg"] for k, v in metrics["methods"].items()}
        rows = list(csv.DictReader(open(out / "pairs.csv")))
        assert len(rows) == len(metrics["methods"]) * 9 * 8
        m = [r for r in rows if r["method"] == "alv_matched"]
        # Scoring: error = wrapped difference of the two bearings in the file.
        for r in [r for r in m if r["est_bearing_deg"]][:10]:
            e = abs((float(r["est_bearing_deg"]) - float(r["true_bearing_deg"]) + 180) % 360 - 180)
            assert e == pytest.approx(float(r["error_deg"]), abs=2e-3)
    for name in (
        "vector_field",
        "aae_map",
        "error_cumulative",
        "aae_by_distance",
        "vector_fields",
    ):
        assert (tmp_path / "compass" / f"{name}.png").stat().st_size > 10_000
        assert f"({name}.png)" in (tmp_path / "compass" / "report.md").read_text()
    for mode in ("compass", "features", "truth"):
        assert aae[mode]["alv_matched"] < 15, (mode, aae[mode])
    assert aae["none"]["alv_matched"] > aae["truth"]["alv_matched"] + 10  # random headings


def test_rerun_uses_the_cache_and_home_option(office, tmp_path):
    cache = tmp_path / "cache"
    run_cli(office, "-o", tmp_path / "a", "--cache", cache, "--workers", "1", "--no-figures")
    files = sorted(p for p in cache.rglob("*.npz"))
    # One per image, one per row of pairs (the last has none), one per default method; and
    # the rows of the pairs that --align both verified again under the pair graph's headings.
    assert len(list(cache.glob("features-*/*.npz"))) == 9
    assert len(list(cache.glob("homing/*.npz"))) == len(DEFAULT_METHODS)
    rows = sorted(len(list(d.glob("*.npz"))) for d in cache.glob("pairs-*"))
    assert rows[-1] == 8 and len(rows) <= 2
    stamps = [p.stat().st_mtime_ns for p in files]
    result = run_cli(
        office,
        "-o",
        tmp_path / "b",
        "--cache",
        cache,
        "--home",
        "x01_y01",
        "--workers",
        "1",
        "--no-figures",
    )
    assert [p.stat().st_mtime_ns for p in files] == stamps
    metrics = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert metrics["homes"] == ["x01_y01"]
    assert metrics["methods"]["alv_matched"]["n_pairs"] == 8
    assert "1 home(s)" in result.output
    # A damaged cached method result is recomputed, to the same numbers.
    first = json.loads((tmp_path / "a" / "metrics.json").read_text())["methods"]
    epipolar = next(p for p in files if p.parent.name == "homing" and "epipolar" in p.name)
    epipolar.write_bytes(epipolar.read_bytes()[:100])
    run_cli(office, "-o", tmp_path / "a", "--cache", cache, "--workers", "1", "--no-figures")
    again = json.loads((tmp_path / "a" / "metrics.json").read_text())["methods"]
    assert again["epipolar"]["aae_deg"] == first["epipolar"]["aae_deg"]
    assert again["epipolar"]["coverage"] == first["epipolar"]["coverage"]
    assert np.load(epipolar)["vectors"].shape == (72, 3)


class _Bearings:
    """The part of Features that epipolar reads: unit bearings (N, 3) in the camera frame."""

    def __init__(self, bearings_cam):
        self.bearings_cam = bearings_cam

    def __len__(self):
        return len(self.bearings_cam)


def test_epipolar_on_a_pool_gives_the_serial_answer():
    from alvimg.homing.epipolar import homing_epipolar
    from alvimg.parallel import worker_pool

    rng = np.random.default_rng(5)
    landmarks = rng.uniform([-4, -4, -1], [4, 4, 2], (300, 3))
    pos = np.c_[rng.uniform(-1, 1, (12, 2)), np.zeros(12)]
    feats = []
    for p in pos:
        v = landmarks - p
        feats.append(_Bearings(v / np.linalg.norm(v, axis=1, keepdims=True)))
    hh, cc = np.nonzero(~np.eye(12, dtype=bool))  # 132 ordered pairs: three batches of 64
    mp, mk = [], []
    for k in range(len(hh)):
        m = rng.choice(300, size=rng.integers(15, 80), replace=False)
        mp.append(np.full(len(m), k))
        mk.append(m)
    mp, mk = np.concatenate(mp), np.concatenate(mk)
    pairs = PairSet(hh, cc, np.zeros(len(hh)), feats, mp, mk, mk)
    serial = homing_epipolar(pairs)
    pool = worker_pool(2)
    try:
        pooled = homing_epipolar(pairs, executor=pool)
    finally:
        pool.shutdown()
    for name in ("vectors", "n_used", "confidence", "answered"):
        np.testing.assert_array_equal(getattr(pooled, name), getattr(serial, name))
    for name, value in serial.extra.items():
        np.testing.assert_array_equal(pooled.extra[name], value)
    # Exact bearings: every pair answers, along the true direction towards home.
    true = pos[hh] - pos[cc]
    true /= np.linalg.norm(true, axis=1, keepdims=True)
    assert serial.answered.all()
    cos = np.sum(serial.vectors * true, axis=1)
    assert np.rad2deg(np.arccos(np.clip(cos, -1, 1))).max() < 0.5


def test_poses_file_leaves_out_unregistered(office, tmp_path):
    ds = load_dataset(office)
    poses = tmp_path / "poses.csv"
    lines = ["id,x,y,z,heading,registered,reproj_error,observations"]
    for i, cid in enumerate(ds.ids):
        reg = 0 if cid == "x02_y02" else 1
        lines.append(f"{cid},{ds.x[i]},{ds.y[i]},1.2,{ds.extra['heading_true'][i]},{reg},0.5,100")
    poses.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    r = run_evaluate(
        office,
        EvaluateSettings(poses=str(poses), align="features", figures=False),
        out_dir=out,
        cache_dir=tmp_path / "cache",
        workers=1,
    )
    assert r.metrics["dataset"]["n_used"] == 8
    assert any("x02_y02" in w for w in r.metrics["warnings"])
    assert r.metrics["methods"]["alv_matched"]["n_pairs"] == 8 * 7
    assert r.metrics["methods"]["alv_matched"]["aae_deg"] < 15


def test_poses_file_bad_number_names_line_and_value(office, tmp_path):
    ds = load_dataset(office)
    poses = tmp_path / "poses.csv"
    lines = ["id,x,y,z,heading,registered,reproj_error,observations"]
    lines += [f"{cid},{ds.x[i]},{ds.y[i]},1.2,0,1,0.5,100" for i, cid in enumerate(ds.ids)]
    lines[3] = lines[3].replace(f",{ds.y[2]},", ",north,", 1)
    poses.write_text("\n".join(lines) + "\n")
    with pytest.raises(AlvimgError, match=r"poses\.csv: line 4: .*y='north'"):
        poses_for_dataset(poses, ds)


def test_inputs_are_not_modified(office, tmp_path, stage_cache):
    copy = tmp_path / "ro"
    shutil.copytree(office, copy)
    before = {p: p.stat().st_mtime_ns for p in copy.rglob("*")}
    run_cli(copy, "-o", tmp_path / "out", "--workers", "1", "--no-figures")
    assert {p: p.stat().st_mtime_ns for p in copy.rglob("*")} == before
    assert not (tmp_path / "out" / ".alvimg_cache").exists()  # the shared cache instead
    assert any(stage_cache.glob("features-*"))


def test_colmap_poses_score_without_a_compass(office, tmp_path):
    pytest.importorskip("alvimg.poses")
    r = run_evaluate(
        office,
        EvaluateSettings(poses="colmap", align="features", figures=False),
        out_dir=tmp_path / "out",
        workers=1,
    )
    assert r.metrics["poses"].endswith("poses.csv")
    assert r.metrics["dataset"]["n_used"] == 9
    assert r.metrics["methods"]["alv_matched"]["aae_deg"] < 15


def test_loose_gpano_photos_with_a_poses_file(office, tmp_path):
    from test_loading import gpano_xmp, jpeg_with_xmp

    ds = load_dataset(office)
    photos = tmp_path / "photos"
    photos.mkdir()
    lines = ["id,x,y,z,heading,registered,reproj_error,observations"]
    for i, cid in enumerate(ds.ids):
        img = cv2.imread(str(ds.image_path(i)))
        xmp = gpano_xmp(float(ds.heading_deg[i]), full=(256, 128), crop=(256, 128))
        jpeg_with_xmp(photos / f"{cid}.jpg", img, xmp)
        lines.append(f"{cid},{ds.x[i]},{ds.y[i]},1.2,{ds.extra['heading_true'][i]},1,0,0")
    (tmp_path / "poses.csv").write_text("\n".join(lines) + "\n")
    r = run_evaluate(
        photos,
        EvaluateSettings(poses=str(tmp_path / "poses.csv"), figures=False),
        out_dir=tmp_path / "out",
        workers=1,
    )
    assert r.metrics["dataset"]["n_used"] == 9
    # Compass alignment from the photos' PoseHeadingDegrees.
    assert r.metrics["methods"]["alv_matched"]["aae_deg"] < 15


def test_cylindrical_strip_end_to_end(tmp_path):
    from alvimg.conventions import Projection

    root = render.make_test_dataset(
        tmp_path / "cyl",
        "office",
        nx=3,
        ny=3,
        width=256,
        projection=Projection("cylindrical", (-40, 40)),
    )
    for align in ("compass", "features"):
        r = run_evaluate(
            root,
            EvaluateSettings(align=align, figures=False),
            out_dir=tmp_path / align,
            cache_dir=tmp_path / "cache",
            workers=1,
        )
        assert r.metrics["dataset"]["projection"]["projection"] == "cylindrical"
        assert r.metrics["methods"]["alv_matched"]["aae_deg"] < 15, align


def test_interrupted_matching_resumes_without_redoing_pairs(office, tmp_path, monkeypatch):
    import alvimg.pairs.verify as verify

    real = verify.estimate_rotation
    calls = {"n": 0}

    def failing_after_20(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 20:
            raise KeyboardInterrupt  # as if the user pressed Ctrl-C mid-run
        return real(*args, **kwargs)

    settings = EvaluateSettings(figures=False)
    monkeypatch.setattr(verify, "estimate_rotation", failing_after_20)
    with pytest.raises(KeyboardInterrupt):
        run_evaluate(office, settings, out_dir=tmp_path / "a", cache_dir=tmp_path / "c", workers=1)
    # The pairs finished before the interrupt reached their row files ...
    monkeypatch.setattr(verify, "estimate_rotation", real)
    from alvimg.features import plan_dataset_features
    from alvimg.pairs.cache import PairCache
    from alvimg.pairs.pipeline import pair_cache_dir

    ds = load_dataset(office)
    cache = PairCache(
        ds,
        pair_cache_dir(ds, settings, tmp_path / "c"),
        plan_dataset_features(ds, settings.features, tmp_path / "c").keys,
    )
    done = [(i, j) for i in range(9) for j in range(i + 1, 9) if cache.get(i, j) is not None]
    assert 0 < len(done) < 36  # the job in flight is lost, not the finished ones
    # ... and a rerun computes only the other 36 - len(done) pairs, with the same result as
    # an uninterrupted run.
    calls["n"] = 0

    def counting(*args, **kwargs):
        calls["n"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(verify, "estimate_rotation", counting)
    resumed = run_evaluate(
        office, settings, out_dir=tmp_path / "a", cache_dir=tmp_path / "c", workers=1
    )
    assert calls["n"] == 36 - len(done)
    fresh = run_evaluate(
        office, settings, out_dir=tmp_path / "b", cache_dir=tmp_path / "d", workers=1
    )
    assert (
        resumed.metrics["methods"]["alv_matched"]["aae_deg"]
        == fresh.metrics["methods"]["alv_matched"]["aae_deg"]
    )
    assert (tmp_path / "a" / "pairs.csv").read_text() == (tmp_path / "b" / "pairs.csv").read_text()


# --------------------------------------------------------------------------------------------
# Cross-condition: homes from one dataset, current views from another
# --------------------------------------------------------------------------------------------
def _copy_dataset(src, dst, ids=None, dx=0.0, projection=None):
    """A copy of a dataset folder with renamed ids, shifted x, or another projection."""
    shutil.copytree(src, dst)
    rows = list(csv.DictReader(open(dst / "captures.csv")))
    for k, row in enumerate(rows):
        if ids is not None:
            row["id"] = ids(k, row["id"])
        row["x"] = repr(float(row["x"]) + dx)
    with open(dst / "captures.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    meta = json.loads((dst / "dataset.json").read_text())
    meta.update(projection or {})
    if ids is not None:
        meta.pop("home", None)  # the default goal's id is gone
    (dst / "dataset.json").write_text(json.dumps(meta))
    return dst


def test_homes_from_pairs_by_position_and_leaves_the_same_spot_out(office, tmp_path):
    copy = _copy_dataset(office, tmp_path / "copy", ids=lambda k, i: f"cur{k}")
    cache = tmp_path / "cache"
    plain = run_evaluate(office, EvaluateSettings(figures=False), tmp_path / "p", cache, workers=1)
    cross = run_evaluate(
        copy,
        EvaluateSettings(figures=False, homes_from=str(office)),
        tmp_path / "x",
        cache,
        workers=1,
    )
    m = cross.metrics
    # 9 homes x 9 current views, the 9 at their home's own spot left out.
    assert m["n_same_spot"] == 9 and m["methods"]["alv_matched"]["n_pairs"] == 72
    assert m["homes_from"]["n_homes"] == 9
    rows = [r for r in csv.DictReader(open(cross.pairs_csv)) if r["method"] == "alv_matched"]
    # Both copies carry the same dataset name, so the homes' ids get the prefix "homes:".
    assert all(r["home"].startswith("homes:") for r in rows)
    assert all(r["current"].startswith("cur") for r in rows)
    # The same images: the score is the plain run's, up to matching order.
    a, b = (r.metrics["methods"]["alv_matched"]["aae_deg"] for r in (plain, cross))
    assert abs(a - b) < 1.0, (a, b)
    assert m["return_ratio"]["spacing_m"] == pytest.approx(0.5)


def test_one_cross_condition_home_reads_only_its_own_image(office, tmp_path):
    copy = _copy_dataset(office, tmp_path / "copy", ids=lambda k, i: f"cur{k}")
    home_id = load_dataset(office).ids[4]
    runs = {}
    for home in (None, home_id):
        cache = tmp_path / f"cache_{home}"
        # The strict compass: under --align both a home's world heading comes from the
        # rotation average over every scored pair, so it moves with the set of homes.
        settings = EvaluateSettings(
            figures=False, homes_from=str(office), home=home, align="compass"
        )
        runs[home] = run_evaluate(copy, settings, tmp_path / f"x_{home}", cache, workers=1)
        files = [f.name for f in cache.glob("features-*/*.npz")]
        n_homes = sum(f"{office.name}_images" in f and "copy" not in f for f in files)
        assert (n_homes, sum("copy" in f for f in files)) == ((9, 9) if home is None else (1, 9))
    one = runs[home_id].metrics["methods"]["alv_matched"]
    every = runs[None].metrics["methods"]["alv_matched"]["aae_per_home_deg"]
    assert one["n_pairs"] == 8  # the current view at the home's own spot is left out
    assert one["aae_deg"] == pytest.approx(next(v for k, v in every.items() if k.endswith(home_id)))


def test_same_spot_pairs_in_one_dataset_are_left_out(office, tmp_path):
    twin = tmp_path / "twin"
    shutil.copytree(office, twin)
    with open(twin / "captures.csv") as f:
        lines = f.read().splitlines()
    first = lines[1].split(",")
    first[0] = "twin"
    (twin / "captures.csv").write_text("\n".join([*lines, ",".join(first)]) + "\n")
    r = run_evaluate(twin, EvaluateSettings(figures=False), tmp_path / "o", workers=1)
    assert r.metrics["n_same_spot"] == 2  # (x, twin) and (twin, x)
    assert r.metrics["methods"]["alv_matched"]["n_pairs"] == 10 * 9 - 2
    assert any("share one position" in w for w in r.metrics["warnings"])


@pytest.mark.parametrize(
    "case, match",
    [
        ("far", "none of its 9 captures matches"),
        ("frame", "not in the same frame"),
        ("projection", "projection"),
    ],
)
def test_homes_from_bad_input_is_one_error_line(office, tmp_path, case, match):
    if case == "far":
        homes = _copy_dataset(office, tmp_path / "h", ids=lambda k, i: f"h{k}", dx=10.0)
    elif case == "frame":
        homes = _copy_dataset(office, tmp_path / "h", dx=1.0)
    else:
        homes = _copy_dataset(
            office,
            tmp_path / "h",
            projection={"projection": "cylindrical", "vertical_fov_deg": [-40, 40]},
        )
    result = CliRunner().invoke(
        cli, ["evaluate", str(office), "--homes-from", str(homes), "-o", str(tmp_path / "o")]
    )
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and match in lines[0], lines


def test_several_homes_from_give_a_condition_table(office, tmp_path):
    copy = _copy_dataset(office, tmp_path / "night", ids=lambda k, i: f"n{k}")
    out = tmp_path / "cross"
    args = [office, "--homes-from", copy, "--homes-from", office, "-o", out]
    result = run_cli(*args, "--workers", "1", "--no-figures", "--cache", tmp_path / "c")
    table = json.loads((out / "conditions.json").read_text())
    names = table["names"]
    assert len(names) == 3 and len(set(names)) == 3  # office given twice: a distinct name
    aae = np.array(table["aae_deg"])
    assert aae.shape == (3, 3) and np.isfinite(aae).all() and (aae < 15).all()
    # The same images under both names: every cell scores the same views.
    assert aae.max() - aae.min() < 1.5
    assert "homes \\ current" in result.output and (out / "conditions.md").is_file()


def test_auto_mask_and_guided_options_reach_the_settings(office, tmp_path):
    args = ["--no-auto-mask", "--no-guided", "--no-figures", "--workers", "1"]
    run_cli(office, "-o", tmp_path / "o", "--align", "features", *args)
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["settings"]["features"]["auto_mask"] is False
    assert metrics["settings"]["alignment"]["guided"] is False
    assert metrics["align_summary"]["n_guided_model"] == 0
    assert EvaluateSettings().features.auto_mask and EvaluateSettings().alignment.guided


def test_a_warm_rerun_forks_no_worker_pool(office, tmp_path, monkeypatch, stage_cache):
    import alvimg.parallel

    settings = EvaluateSettings(figures=False)
    first = run_evaluate(office, settings, tmp_path / "a", workers=2).metrics
    assert len(list((stage_cache / "homing").glob("*.npz"))) == len(DEFAULT_METHODS)

    def no_pool(workers=None):
        raise AssertionError("a rerun with everything cached started a worker pool")

    monkeypatch.setattr(alvimg.parallel, "worker_pool", no_pool)
    again = run_evaluate(office, settings, tmp_path / "a", workers=2).metrics
    for name, m in first["methods"].items():
        assert again["methods"][name]["aae_deg"] == m["aae_deg"], name
        assert again["methods"][name]["coverage"] == m["coverage"], name


def test_method_cache_key_follows_pairs_code_and_method(monkeypatch, tmp_path):
    from alvimg.homing import run

    feats = [_Bearings(np.eye(3)), _Bearings(np.eye(3))]
    idx = np.array([0, 1, 2])
    pairs = PairSet(np.array([0]), np.array([1]), np.zeros(1), feats, idx * 0, idx, idx)
    content = [("key0", 512), ("key1", 512)]
    d = run.pairs_digest(pairs, content)
    turned = PairSet(np.array([0]), np.array([1]), np.ones(1), feats, idx * 0, idx, idx)
    assert run.pairs_digest(turned, content) != d  # another alignment
    assert run.pairs_digest(pairs, [("key0", 512), ("other", 512)]) != d  # other features
    key = run.homing_cache_file("epipolar", d, tmp_path)
    assert run.homing_cache_file("alv_matched", d, tmp_path) != key
    monkeypatch.setattr(run, "method_code_digest", lambda name: "changed code")
    assert run.homing_cache_file("epipolar", d, tmp_path) != key


def test_report_figures_drawn_once_match_savefig_tight(tmp_path):
    """The report's one-draw tight crop has savefig(bbox_inches="tight")'s size and draws
    the same; content past the canvas (which a crop would cut) makes it decline."""
    from PIL import Image

    from alvimg.report import FIGURE_DPI, _save, tight_image
    from alvimg.utils import pyplot

    plt = pyplot()

    def figure(text_x):
        fig, ax = plt.subplots(figsize=(4.0, 3.0))
        fig.subplots_adjust(left=0.2)
        ax.plot([0, 1, 2], [0, 1, 0], lw=2)
        ax.set_title("a title")
        ax.set_ylabel("y label")
        fig.text(text_x, 0.5, "text", fontsize=9)
        return fig

    for text_x, inside in ((0.9, True), (1.05, False)):
        fig = figure(text_x)
        ref = tmp_path / "ref.png"
        fig.savefig(ref, dpi=FIGURE_DPI, bbox_inches="tight")
        theirs = np.asarray(Image.open(ref).convert("RGBA")).astype(int)
        mine = tight_image(fig)
        _save(fig, tmp_path / "mine.png")  # what the report writes
        written = np.asarray(Image.open(tmp_path / "mine.png").convert("RGBA")).astype(int)
        plt.close(fig)
        assert written.shape == theirs.shape
        if not inside:  # past the right edge: savefig's own way
            assert mine is None
            assert np.array_equal(written, theirs)
            continue
        mine = mine.astype(int)
        assert np.array_equal(written, mine)
        assert mine.shape == theirs.shape
        # The same drawing up to the anti-aliasing of a sub-pixel shift: ink in the same
        # places (within a pixel), about as much of it.
        ink_mine, ink_theirs = mine[..., :3].min(-1) < 128, theirs[..., :3].min(-1) < 128
        near = ink_theirs.copy()
        for axis in (0, 1):
            near |= np.roll(ink_theirs, 1, axis) | np.roll(ink_theirs, -1, axis)
        assert ink_mine.sum() > 500
        assert (ink_mine & ~near).sum() <= 0.01 * ink_mine.sum()
        assert abs(int(ink_mine.sum()) - int(ink_theirs.sum())) <= 0.1 * ink_theirs.sum()


def test_weak_pairs_are_reverified_under_the_compass(office, tmp_path):
    """evaluate's default re-verifies pairs on fewer than ``guided_below`` inliers at the
    looser ``guided_ratio`` under the compass: more of the shared landmarks matched and a
    smaller alv_matched AAE (truth: the grid's positions); ``--guided-below 0`` is off."""
    runs = {}
    for below in (0, EvaluateSettings().alignment.guided_below):
        out = tmp_path / f"g{below}"
        args = ["--guided-below", below, "--align", "features", "--no-figures", "--workers", "1"]
        run_cli(office, "-o", out, *args)
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["settings"]["alignment"]["guided_below"] == below
        with open(out / "pairs.csv", newline="") as f:
            rows = [r for r in csv.DictReader(f) if r["method"] == "alv_matched"]
        runs[below] = (metrics, rows)
    (off, off_rows), (on, on_rows) = runs[0], runs[100]
    assert off["align_summary"]["n_guided_model"] < on["align_summary"]["n_guided_model"]
    n_off = sum(int(r["n_matches"]) for r in off_rows)
    n_on = sum(int(r["n_matches"]) for r in on_rows)
    assert n_on > 1.05 * n_off  # measured 1790 -> 1982
    aae = {k: m["methods"]["alv_matched"]["aae_deg"] for k, (m, _) in runs.items()}
    assert aae[100] < aae[0], aae  # measured 5.32 -> 4.80 deg


@pytest.mark.parametrize(
    "option,value", [("--guided-below", "-1"), ("--guided-ratio", "0"), ("--guided-ratio", "1.5")]
)
def test_bad_guided_values_are_one_error_line(office, tmp_path, option, value):
    result = CliRunner().invoke(cli, ["evaluate", str(office), option, value])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and option in lines[0], lines
