"""Camera-riding content (alvimg.bodymask): found where it stays put, nowhere else.

Truth: a textured body painted at the same pixels of every rendered frame
(alvimg.render.rider), the rendering camera's exact headings, and the garden walk's operator
and pole in the bottom band of real frames.
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.bodymask import (
    BODY_MASK_PNG,
    BodyMaskSettings,
    StaticVotes,
    dataset_body_mask,
    detect_body_mask,
    mask_features,
)
from alvimg.conventions import angular_error
from alvimg.dataset import load_dataset

ROOT = Path(__file__).resolve().parents[1]


def _textured(rng, height: int, width: int) -> np.ndarray:
    import cv2

    noise = rng.normal(size=(height, width)).astype(np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), 1.5)
    return np.clip(128 + 300 * tex, 0, 255).astype(np.uint8)


def test_a_blob_that_stays_put_under_turns_is_found_and_nothing_else():
    rng = np.random.default_rng(3)
    scene = _textured(rng, 128, 256)
    blob = _textured(rng, 128, 256)
    inside = np.zeros((128, 256), bool)
    inside[100:, 40:120] = True
    plain, ridden = [], []
    for shift in rng.integers(10, 246, size=6):  # pure turns: every scene pixel moves
        frame = np.roll(scene, int(shift), axis=1)
        plain.append(frame)
        ridden.append(np.where(inside, blob, frame))
    settings = BodyMaskSettings(width=256)
    assert not detect_body_mask(plain, settings).found
    found = detect_body_mask(ridden, settings)
    masked = ~found.keep
    assert found.n_pairs == 15
    assert masked[inside].mean() > 0.95  # the blob
    # Outside it, only the margin around it (1.5% of the width, 4 px, and the smoothing).
    far = np.ones_like(inside)
    far[90:, 30:130] = False
    assert not masked[far].any()


def test_a_camera_standing_still_is_no_evidence():
    rng = np.random.default_rng(4)
    frame = _textured(rng, 128, 256)
    votes = StaticVotes(BodyMaskSettings(width=256))
    for _ in range(4):
        votes.add(frame)
    assert votes.n_pairs == 0 and not votes.mask().found


def test_a_blob_that_sways_a_few_degrees_is_found_by_the_sway_rule_only():
    rng = np.random.default_rng(5)
    scene = _textured(rng, 128, 256)
    blob = _textured(rng, 128, 256)
    inside = np.zeros((128, 256), bool)
    inside[100:, 40:120] = True
    frames = []
    for shift in rng.integers(10, 246, size=8):  # turns, and the blob sways up to 4.2 deg
        sway = int(rng.integers(-3, 4))
        on_camera = np.roll(inside, sway, axis=1)
        frames.append(np.where(on_camera, np.roll(blob, sway, axis=1), np.roll(scene, shift, 1)))
    fine = detect_body_mask(frames, BodyMaskSettings(width=256, sway_deg=0.0))
    found = detect_body_mask(frames, BodyMaskSettings(width=256))
    assert not fine.found  # it does not stay within 1.4 deg
    assert found.n_sway_pairs == 26 and (~found.keep)[inside].mean() > 0.95
    far = np.ones_like(inside)
    far[90:, 27:133] = False  # the sway, the smoothing and the margin
    assert not (~found.keep)[far].any()


@pytest.fixture(scope="module")
def rider_grids(office_dataset, tmp_path_factory):
    """A 3 x 3 office grid 1 m apart, 512 px, without a compass; and a copy with a rider.

    Without the compass the rotation comes from the images alone, as on the garden walk; a
    metre apart the scene shares fewer matches, so the rider's can outvote them.
    """
    from alvimg.render.rider import add_rider

    src = office_dataset(width=512, spacing=1.0, seed=1)
    base = tmp_path_factory.mktemp("rider")
    plain = base / "plain"
    shutil.copytree(src, plain)
    rows = list(csv.DictReader(open(plain / "captures.csv", newline="")))
    with open(plain / "captures.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, [k for k in rows[0] if k != "heading"])
        writer.writeheader()
        writer.writerows([{k: v for k, v in r.items() if k != "heading"} for r in rows])
    return plain, add_rider(plain, base / "rider")


@pytest.fixture(scope="module")
def swaying_rider(rider_grids, tmp_path_factory):
    """The plain grid with a rider that turns and nods by up to 3 degrees from frame to
    frame (alvimg.render.rider.sway_px), as an operator's head does."""
    from alvimg.render.rider import add_rider

    return add_rider(rider_grids[0], tmp_path_factory.mktemp("sway") / "rider", sway_deg=3.0)


def _rider_footprint(dataset: Path, width: int, height: int, sway_deg: float) -> np.ndarray:
    """Pixels the rider covers in any frame of ``dataset`` (bool (height, width))."""
    from alvimg.render.rider import rider_layer, sway_px

    inside, _ = rider_layer(width, height)
    covered = np.zeros_like(inside)
    for frame in range(len(load_dataset(dataset))):
        du, dv = sway_px(width, height, sway_deg, 0, frame)
        covered |= np.roll(inside, (dv, du), axis=(0, 1))
    return covered


def test_a_swaying_rider_is_missed_by_the_fine_rule_and_found_by_the_sway_rule(swaying_rider):
    from alvimg.render.rider import rider_layer

    fine = dataset_body_mask(load_dataset(swaying_rider), BodyMaskSettings(sway_deg=0.0))
    found = dataset_body_mask(load_dataset(swaying_rider))
    assert fine.n_pairs == 36 and not fine.found  # measured: nothing
    masked = ~found.keep
    h, w = masked.shape
    # Measured 23.4% of the frame: the rider (18%), its sway and the margin.
    assert 0.15 < found.fraction < 0.3
    always, _ = rider_layer(w, h)
    lat_ok = np.arange(h) < h * (90 + 80) / 180  # the sway rule reads down to -80 deg
    assert masked[always & lat_ok[:, None]].mean() > 0.97
    # Beyond what the rider covers in any frame, at most 24 px (17 deg): the margin (8 px),
    # the sway rule's cells (4 px) and smoothing (8 px). Measured: at most 20 px.
    import cv2

    beyond = ~_rider_footprint(swaying_rider, w, h, 3.0)
    distance = cv2.distanceTransform(beyond.astype(np.uint8), cv2.DIST_L2, 5)
    assert distance[masked].max() <= 24


def test_swaying_rider_masked_rotation_error_near_zero_against_unmasked(swaying_rider, tmp_path):
    masked_out, unmasked_out = tmp_path / "masked", tmp_path / "unmasked"
    # Each pair's rotation from its own images (--no-guided): the second round under the
    # rotation chained through the pair graph would also outvote many a rider-fitted pair.
    args = ("--no-figures", "--no-guided")
    _, metrics = _evaluate(swaying_rider, masked_out, "--auto-mask", *args)
    _evaluate(swaying_rider, unmasked_out, "--no-auto-mask", *args)
    masked = _rotation_errors_deg(masked_out, swaying_rider)
    unmasked = _rotation_errors_deg(unmasked_out, swaying_rider)
    # Measured: mean 0.34 deg masked (60 of 72 pairs aligned), 17.7 deg unmasked (64 of 72),
    # which is also what the fine rule alone gives: it finds nothing here.
    assert masked.mean() < 1.0 and len(masked) >= 48
    assert unmasked.mean() > 10.0
    assert metrics["body_mask"]["found"] and metrics["body_mask"]["n_sway_pairs"] > 0


@pytest.fixture(scope="module")
def street_walk(tmp_path_factory):
    """A forward walk down a rendered street (8 captures 2 m apart, headings along it): the
    facades ahead and the sky stay within a few degrees between near captures."""
    render = pytest.importorskip("alvimg.render")
    from alvimg.render.street import StreetSettings

    root = tmp_path_factory.mktemp("street") / "ds"
    return render.render_dataset(
        root,
        StreetSettings(seed=0),
        render.CaptureSettings(layout="line", headings="travel", nx=8, spacing=2.0),
        render.RenderSettings(width=512),
        workers=1,
    )


def test_a_forward_walk_past_distant_structure_masks_nothing_but_its_rider(street_walk, tmp_path):
    from alvimg.render.rider import add_rider

    plain = dataset_body_mask(load_dataset(street_walk))
    # The sway rule counts the pairs whose scene moved past 6 degrees (measured 24 of 28).
    assert plain.n_pairs > 20 and plain.n_sway_pairs > 20 and not plain.found
    ridden = add_rider(street_walk, tmp_path / "rider", sway_deg=3.0)
    found = dataset_body_mask(load_dataset(ridden))
    assert 0.15 < found.fraction < 0.3  # measured 22.6%


def _rotation_errors_deg(out: Path, dataset: Path) -> np.ndarray:
    """Features-aligned rotation error of every aligned pair against the true headings."""
    truth = {
        r["id"]: float(r["heading_true"]) for r in csv.DictReader(open(dataset / "captures.csv"))
    }
    rows = [r for r in csv.DictReader(open(out / "pairs.csv")) if r["method"] == "alv_matched"]
    ok = [r for r in rows if r["aligned"] in ("1", "True", "true")]
    est = np.deg2rad([float(r["delta_deg"]) for r in ok])
    true = np.deg2rad([truth[r["current"]] - truth[r["home"]] for r in ok])
    return np.rad2deg(angular_error(est, true))


def _evaluate(dataset: Path, out: Path, *extra: str):
    from alvimg.cli import cli

    args = ["evaluate", str(dataset), "-o", str(out), "--align", "features", "-j", "1"]
    run = CliRunner().invoke(cli, [*args, "--methods", "alv_matched", *extra])
    assert run.exit_code == 0, run.output
    return run.output, json.loads((out / "metrics.json").read_text())


def test_rider_masked_rotation_error_near_zero_against_unmasked(rider_grids, tmp_path):
    from alvimg.features import load_mask
    from alvimg.loading import read_image

    _, rider = rider_grids
    masked_out, unmasked_out = tmp_path / "masked", tmp_path / "unmasked"
    # Each pair's rotation from its own images (--no-guided), as in the swaying case below.
    printed, metrics = _evaluate(rider, masked_out, "--auto-mask", "--no-guided")
    _, unmasked_metrics = _evaluate(
        rider, unmasked_out, "--no-auto-mask", "--no-figures", "--no-guided"
    )
    masked = _rotation_errors_deg(masked_out, rider)
    unmasked = _rotation_errors_deg(unmasked_out, rider)
    # Measured: mean 0.33 deg masked (60 of 72 pairs aligned), 22.8 deg unmasked (66 of 72).
    assert masked.mean() < 1.0 and len(masked) >= 48
    assert unmasked.mean() > 10.0
    body = metrics["body_mask"]
    # The rider covers 15% of the rows, up to 23% behind the camera; plus the margin.
    assert body["found"] and 0.15 < body["fraction"] < 0.3
    assert f"camera-riding content masked: {100 * body['fraction']:.1f}%" in printed
    # The mask at the panoramas' size, white = keep, and the report's figure beside it.
    written = read_image(masked_out / BODY_MASK_PNG)
    assert written.shape == (256, 512) and set(np.unique(written)) == {0, 255}
    assert (written == 0).mean() == pytest.approx(body["fraction"], abs=0.01)
    assert load_mask(masked_out / BODY_MASK_PNG, 512, 256).mean() < 0.85
    assert "![camera_body](camera_body.png)" in (masked_out / "report.md").read_text()
    assert (masked_out / "camera_body.png").is_file()
    # A warm rerun finds the same mask (cached) and the same numbers.
    _, again = _evaluate(rider, masked_out, "--auto-mask", "--no-guided")
    assert again["methods"] == metrics["methods"] and again["body_mask"] == body
    # --no-auto-mask: no search, no mask file.
    assert unmasked_metrics["body_mask"] is None
    assert not (unmasked_out / BODY_MASK_PNG).exists()


@pytest.mark.parametrize("which", ["render", "office_grid"])
def test_nothing_is_masked_without_a_rider(rider_grids, which):
    root = rider_grids[0] if which == "render" else ROOT / "datasets" / "office_grid"
    found = dataset_body_mask(load_dataset(root))
    assert found.n_pairs > 0 and not found.found


def test_the_online_agent_finds_the_rider_over_the_frames_it_sees(rider_grids):
    from alvimg.online import HomingAgent, OnlineSettings

    rider = load_dataset(rider_grids[1])
    agent = HomingAgent(rider.image_path(0), settings=OnlineSettings(align="features"))
    for i in range(1, len(rider)):
        result = agent.home_direction(rider.image_path(i))
    body = agent.body_mask()
    assert body.found and 0.15 < body.fraction < 0.3
    assert result.n_home_features < len(agent.home_features)  # the home's rider keypoints go
    keep = body.keep_at(agent.home_features.width, agent.home_features.height)
    kept = mask_features(agent.home_features, keep)
    rows = np.rint(kept.uv[:, 1]).astype(int).clip(0, keep.shape[0] - 1)
    cols = np.rint(kept.uv[:, 0]).astype(int) % keep.shape[1]
    assert keep[rows, cols].all()


@pytest.fixture(scope="module")
def garden():
    root = ROOT / "datasets" / "garden_walk"
    if not (root / "captures.csv").is_file():
        pytest.skip(f"dataset absent: {root}")
    return load_dataset(root)


def test_garden_walk_mask_covers_the_bottom_band_only(garden):
    """The operator's head and shoulders sway 2-4 degrees against the camera between frames
    (6-17 degrees of longitude at -60 to -80 degrees latitude): the fine rule alone finds the
    pole and the hands (3.9% of the frame), the sway rule the heads and shoulders too."""
    found = dataset_body_mask(garden)
    fine = dataset_body_mask(garden, BodyMaskSettings(sway_deg=0.0))
    masked, height = ~found.keep, found.keep.shape[0]
    assert found.n_pairs == 44  # frames 01 and 02 from one spot say nothing
    assert found.n_sway_pairs >= 30  # measured 40: short steps leave the scene within 6 deg
    # Nothing above the operator's head (its top at 81% of the height).
    assert not masked[: int(0.8 * height)].any()
    # Measured: 7.9% of the frame, 39% of the rows below 80% of the height; 3.9% without
    # the sway rule.
    assert 0.06 < found.fraction < 0.1 and fine.fraction < 0.05
    assert masked[int(0.8 * height) :].mean() > 0.3
    # The operator's head behind the camera's right (longitude 100-180, latitude -60 to -80).
    rows = slice(int(0.83 * height), int(0.93 * height))
    head = masked[rows, int(0.78 * masked.shape[1]) :]
    assert head.mean() > 0.8 and (~fine.keep)[rows, int(0.78 * masked.shape[1]) :].mean() < 0.5


def test_garden_walk_same_pixel_matches_drop_with_the_mask(garden):
    """Ratio-test matches of the 21 pairs 2-4 frames apart, 1024 px, every latitude: within
    3 px of the same pixel, measured 87 -> 25; in the bottom 20% of the frame within 30 px
    (5 deg, the operator's sway), 180 -> 44 (111 with the fine rule alone)."""
    from alvimg.features import FeatureSettings, extract_features
    from alvimg.loading import read_image
    from alvimg.pairs.matching import MatchSettings, match_features

    settings = FeatureSettings(max_width=1024, lat_band_deg=(-90.0, 90.0))
    greys = [
        read_image(garden.image_path(i), garden.projection, max_width=1024)
        for i in range(len(garden))
    ]
    keep = dataset_body_mask(garden).keep_at(greys[0].shape[1], greys[0].shape[0])
    totals = []
    for mask in (None, keep):
        feats = [extract_features(g, garden.projection, settings, mask=mask) for g in greys]
        same = swaying = 0
        for i in range(len(feats)):
            for j in range(i + 2, min(len(feats), i + 5)):
                m = match_features(feats[i], feats[j], MatchSettings())
                d = feats[i].uv[m[:, 0]] - feats[j].uv[m[:, 1]]
                d[:, 0] = (d[:, 0] + feats[i].width / 2) % feats[i].width - feats[i].width / 2
                moved_px = np.hypot(*d.T)
                low = feats[i].uv[m[:, 0], 1] > 0.8 * feats[i].height
                same += int((moved_px < 3).sum())
                swaying += int(((moved_px < 30) & low).sum())
        totals.append((same, swaying))
    (same_before, swaying_before), (same_after, swaying_after) = totals
    assert same_before >= 40 and same_after <= same_before / 2
    assert swaying_before >= 100 and swaying_after <= swaying_before / 3


def test_replay_masks_the_rider_found_over_the_log(rider_grids, tmp_path):
    from alvimg.features import FeatureSettings
    from alvimg.online import OnlineSettings
    from alvimg.replay import replay

    for auto in (True, False):
        settings = OnlineSettings(align="features", features=FeatureSettings(auto_mask=auto))
        replay(rider_grids[1], None, tmp_path / str(auto), settings, workers=1, plot=False)
        written = json.loads((tmp_path / str(auto) / "replay.json").read_text())["settings"]
        assert (tmp_path / str(auto) / BODY_MASK_PNG).is_file() == auto
        assert written["features"]["mask"].endswith(BODY_MASK_PNG) == auto


def test_home_takes_the_mask_evaluate_wrote(rider_grids, tmp_path):
    from alvimg.bodymask import write_mask_png
    from alvimg.cli import cli
    from alvimg.render.rider import rider_layer

    rider = load_dataset(rider_grids[1])
    inside, _ = rider_layer(512, 256)
    mask = write_mask_png(tmp_path / BODY_MASK_PNG, ~inside)
    pair = [str(rider.image_path(0)), str(rider.image_path(4))]
    counts = {}
    for extra in ([], ["--mask", str(mask)], ["--no-auto-mask"]):
        run = CliRunner().invoke(cli, ["home", *pair, "--align", "features", "--json", *extra])
        assert run.exit_code == 0, run.output
        counts[" ".join(extra[:1])] = json.loads(run.output)["n_home_features"]
    # Two frames are no sequence: nothing is found by itself; the given mask removes the rider.
    assert counts["--mask"] < counts[""] == counts["--no-auto-mask"]


def test_a_rider_carrying_most_of_the_texture_is_still_found(office_dataset, tmp_path):
    """The paper's blank walls with sparse blobs: the rider holds most of the informative
    pixels, so only 41-48% of them move between frames (a still camera: a few percent)."""
    from alvimg.render.rider import add_rider

    walls = office_dataset("walls", width=512, spacing=1.0, seed=2)
    assert not dataset_body_mask(load_dataset(walls)).found
    found = dataset_body_mask(load_dataset(add_rider(walls, tmp_path / "rider")))
    assert found.n_pairs == 36 and 0.15 < found.fraction < 0.3


@pytest.mark.parametrize(
    "bad",
    [
        {"width": 8},
        {"static_deg": 0.0},
        {"min_moved_fraction": 0.0},
        {"min_pairs": 0},
        {"sway_deg": 1.0},
        {"sway_width": 1024},
        {"max_lat_deg": -90.0},
        {"sway_min_static_fraction": 1.5},
    ],
)
def test_bad_settings_are_one_line_errors(bad):
    from alvimg.errors import AlvimgError

    with pytest.raises(AlvimgError, match=next(iter(bad))):
        BodyMaskSettings(**bad)


def test_the_rider_sways_within_its_bound_and_not_without_one():
    from alvimg.render.rider import paint_rider, sway_px

    shifts = np.array([sway_px(512, 256, 3.0, 0, frame) for frame in range(40)])
    # 3 deg is 4.3 columns and 4.3 rows at 512 x 256; drawn anew each frame, seeded.
    assert np.abs(shifts).max() <= 4 and len({tuple(x) for x in shifts}) > 20
    assert (shifts == [sway_px(512, 256, 3.0, 0, frame) for frame in range(40)]).all()
    assert sway_px(512, 256, 0.0, 0, 7) == (0, 0)
    blank = np.zeros((256, 512, 3), np.uint8)
    assert (paint_rider(blank, frame=1) == paint_rider(blank, frame=2)).all()
    one, two = (paint_rider(blank, sway_deg=3.0, frame=f) for f in (1, 2))
    du, dv = np.subtract(sway_px(512, 256, 3.0, 0, 2), sway_px(512, 256, 3.0, 0, 1))
    rows = slice(224, 248)  # inside the rider in every frame: the same texture, moved
    assert (np.roll(one, (dv, du), axis=(0, 1))[rows] == two[rows]).all()


def test_poses_masks_the_rider_for_colmap_and_leaves_a_riderless_set_alone(rider_grids, tmp_path):
    from alvimg.dataset import load_dataset
    from alvimg.features import load_mask
    from alvimg.poses import PoseSettings
    from alvimg.poses.stage import with_body_mask

    plain, rider = rider_grids
    same, none_found = with_body_mask(load_dataset(plain), PoseSettings(), tmp_path / "p")
    assert same == PoseSettings() and not none_found.found
    masked, body = with_body_mask(load_dataset(rider), PoseSettings(), tmp_path / "r")
    assert body.found and masked.mask == str((tmp_path / "r" / BODY_MASK_PNG).resolve())
    keep = load_mask(masked.mask, 512, 256)
    # The rider covers the bottom rows behind the camera: masked there, the sky kept.
    assert not keep[-5:].all() and keep[:20].all()
    assert (~keep).mean() == pytest.approx(body.fraction, abs=0.01)


def test_a_joint_reconstruction_masks_the_rider_over_both_passes(rider_grids, tmp_path):
    """`alvimg poses A B` (and evaluate's joint poses) mask what rides with the camera in
    both passes, as `alvimg poses A` does for one."""
    from alvimg.dataset import load_dataset
    from alvimg.features import load_mask
    from alvimg.poses import PoseSettings
    from alvimg.poses.joint import masked_joint
    from alvimg.poses.stage import with_body_mask

    plain, rider = rider_grids
    second = shutil.copytree(rider, tmp_path / "second")
    passes = [load_dataset(rider), load_dataset(second)]
    joint, masked, body = masked_joint(passes, tmp_path / "AB", PoseSettings())
    assert len(joint) == 18 and body.found
    assert masked.mask == str((tmp_path / "AB" / BODY_MASK_PNG).resolve())
    _, alone = with_body_mask(passes[0], PoseSettings(), tmp_path / "A")
    keep = load_mask(masked.mask, 512, 256)
    assert not keep[-5:].all() and keep[:20].all()
    assert body.fraction == pytest.approx(alone.fraction, abs=0.01)
    # --no-auto-mask, and two passes without a rider: the settings come back unchanged.
    assert masked_joint(passes, tmp_path / "AB", PoseSettings(), auto_mask=False)[1:] == (
        PoseSettings(),
        None,
    )
    other = shutil.copytree(plain, tmp_path / "plain2")
    riderless = [load_dataset(plain), load_dataset(other)]
    _, same, nothing = masked_joint(riderless, tmp_path / "CD", PoseSettings())
    assert same == PoseSettings() and not nothing.found
