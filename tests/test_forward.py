"""Forward motion past distant structure: the model choice (GRIC) and a rendered street walk."""

import csv

import numpy as np
import pytest

from alvimg.conventions import world_from_cam_yaw
from alvimg.evaluate import EvaluateSettings, run_evaluate
from alvimg.geometry.estimate import estimate_rotation
from alvimg.geometry.model_select import choose_model, gric, rotation_distance_sq
from alvimg.geometry.rotation import rotation_residual
from alvimg.geometry.settings import AlignSettings

STEP_M = 1.0
YAW_B_DEG = 3.0


def walk_views(far_m, n_far, n_near, step_m, noise_deg, outliers, seed):
    """Bearings of landmarks seen from a (origin, heading 0) and b (``step_m`` north, heading
    ``YAW_B_DEG``): ``n_far`` facade points ``far_m`` away in every direction (0-10 m up),
    ``n_near`` ground points 2-6 m away 1.7 m below; Gaussian bearing noise; a fraction of
    b's bearings shuffled (outliers). Returns a, b, the true ``b_from_a`` and the unit
    direction of a's centre seen from b (b's frame)."""
    rng = np.random.default_rng(seed)
    az, d = rng.uniform(0, 2 * np.pi, n_far), rng.uniform(*far_m, n_far)
    far = np.column_stack([d * np.sin(az), d * np.cos(az), rng.uniform(-1.0, 10.0, n_far)])
    az, d = rng.uniform(0, 2 * np.pi, n_near), rng.uniform(2.0, 6.0, n_near)
    near = np.column_stack([d * np.sin(az), d * np.cos(az), np.full(n_near, -1.7)])
    points = np.vstack([far, near])
    centre_b = np.array([0.0, step_m, 0.0])
    world_from_b = world_from_cam_yaw(np.deg2rad(YAW_B_DEG))

    def noisy(v):
        v = v / np.linalg.norm(v, axis=1, keepdims=True)
        v = v + rng.normal(0.0, np.deg2rad(noise_deg), v.shape)
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    a, b = noisy(points), noisy((points - centre_b) @ world_from_b)
    idx = rng.permutation(len(a))[: int(outliers * len(a))]
    b[idx] = b[rng.permutation(idx)]
    t_true = world_from_b.T @ -centre_b
    return a, b, world_from_b.T, t_true / max(np.linalg.norm(t_true), 1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_forward_step_past_distant_landmarks_is_essential(seed):
    # A 1 m step past facades 40-100 m away and a little near ground: most true matches fit
    # the true rotation within the rotation threshold (the counts would call it a rotation).
    a, b, b_from_a, t_true = walk_views((40.0, 100.0), 300, 20, STEP_M, 0.05, 0.2, seed)
    s = AlignSettings()
    good = rotation_residual(b_from_a, a, b) < np.deg2rad(5.0)  # the true matches
    fits = rotation_residual(b_from_a, a, b) < np.deg2rad(s.rotation_threshold_deg)
    assert fits[good].mean() >= s.rotation_preference
    est = estimate_rotation(a, b, s)
    assert est.model == "essential"
    assert est.gric_margin > 0
    angle = np.rad2deg(np.arccos(np.clip(est.translation @ t_true, -1, 1)))
    assert angle < 20, f"direction of travel {angle:.1f} deg off"
    assert abs(np.rad2deg(est.yaw_rad) + YAW_B_DEG) < 0.5  # yaw = heading_a - heading_b


@pytest.mark.parametrize("seed, noise_deg, outliers", [(0, 0.05, 0.2), (1, 0.1, 0.4)])
def test_pure_rotation_is_rotation(seed, noise_deg, outliers):
    a, b, b_from_a, _ = walk_views((3.0, 30.0), 300, 60, 0.0, noise_deg, outliers, seed)
    est = estimate_rotation(a, b, AlignSettings())
    assert est.model == "rotation"
    assert est.gric_margin < 0
    assert abs(np.rad2deg(est.yaw_rad) + YAW_B_DEG) < 0.2


def test_gric_by_hand():
    # Four matches, two at the cap: sum of min(e^2 / s^2, 2 (4 - d)) + log(4) d n + log(4 n) k.
    res = np.array([0.0, 1.0, 9.0, 100.0])
    assert gric(res, 1.0, 2, 3) == pytest.approx(0 + 1 + 4 + 4 + np.log(4) * 8 + np.log(16) * 3)
    assert gric(res, 2.0, 3, 5) == pytest.approx(0 + 0.25 + 2 + 2 + np.log(4) * 12 + np.log(16) * 5)
    r = world_from_cam_yaw(0.3)
    a = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    assert rotation_distance_sq(r, a, a @ r.T) == pytest.approx([0, 0], abs=1e-24)


def test_choose_model_on_exact_rotation_prefers_rotation():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(200, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    r = world_from_cam_yaw(0.5)
    b = a @ r.T
    tx = np.array([[0, 0, 1.0], [0, 0, 0], [-1.0, 0, 0]])  # [t]x of t = (0, 1, 0)
    every = np.ones(200, bool)
    choice = choose_model(a, b, r, tx @ r, every, every, np.deg2rad(0.02))
    assert choice.model == "rotation"
    assert choice.sigma_rad == pytest.approx(np.deg2rad(0.02))


# --------------------------------------------------------------------------------------------
# A rendered forward walk down a street
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def street(tmp_path_factory):
    render = pytest.importorskip("alvimg.render")
    from alvimg.render.street import StreetSettings

    root = tmp_path_factory.mktemp("street") / "ds"
    render.render_dataset(
        root,
        StreetSettings(seed=0),
        render.CaptureSettings(
            layout="line", headings="travel", nx=8, spacing=2.0, compass_noise_deg=2.0
        ),
        render.RenderSettings(width=1024),
        workers=1,
    )
    return root


def test_street_walk_moves_forward_along_the_line(street):
    rows = list(csv.DictReader((street / "captures.csv").open()))
    xy = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    steps = np.hypot(*np.diff(xy, axis=0).T)
    assert np.all((steps >= 1.0) & (steps <= 3.0))
    assert np.allclose(xy[:, 0], 0.0) and np.all(np.diff(xy[:, 1]) > 0)  # north along x = 0
    turns = np.array([(float(r["heading_true"]) + 180) % 360 - 180 for r in rows])
    assert np.all(np.abs(turns) < 10)


@pytest.mark.parametrize("align", ["compass", "features"])
def test_street_walk_is_homed_forward(street, tmp_path, align):
    r = run_evaluate(
        street,
        EvaluateSettings(align=align, figures=False),
        out_dir=tmp_path / "out",
        cache_dir=tmp_path / "cache",
        workers=1,
    )
    rows = list(csv.DictReader((tmp_path / "out" / "pairs.csv").open()))
    assert {r["align_model"] for r in rows} <= {"essential", "guided"}  # never "rotation"
    xy = {
        c["id"]: (float(c["x"]), float(c["y"]))
        for c in csv.DictReader((street / "captures.csv").open())
    }
    best = None
    for method in r.metrics["methods"]:
        mine = [row for row in rows if row["method"] == method]
        answered = np.mean([row["answered"] in ("1", "True") for row in mine])
        far = [
            float(row["error_deg"])
            for row in mine
            if np.hypot(*np.subtract(xy[row["home"]], xy[row["current"]])) >= 3.0
            and row["error_deg"] != ""
        ]
        if answered >= 0.9 and far and (best is None or np.median(far) < best):
            best = float(np.median(far))
    assert best is not None and best <= 25.0


def test_rider_is_at_the_same_pixels_in_every_capture(tmp_path):
    render = pytest.importorskip("alvimg.render")
    from alvimg.render.street import StreetSettings

    root = render.render_dataset(
        tmp_path / "ds",
        StreetSettings(seed=3, kerb_objects=0),
        render.CaptureSettings(
            layout="line", headings="travel", nx=3, spacing=2.0, turn_deg=20.0, depth=True
        ),
        render.RenderSettings(width=128, supersample=1),
        workers=1,
        conditions=render.ConditionSettings(rider=True, seed=3),
    )
    depth = [np.load(root / "depth" / f"l0{k}.npy") for k in range(3)]
    rider = [d < 2.0 for d in depth]  # nothing else is within 2 m of the camera
    assert 0.1 < rider[0].mean() < 0.25  # the bottom of the frame, as on the garden walk
    for other in rider[1:]:
        assert np.mean(other != rider[0]) < 0.002
    for other in depth[1:]:
        both = rider[0] & (other < 2.0)
        np.testing.assert_allclose(other[both], depth[0][both], atol=0.01)
