"""Pair selection (evaluate --max-pair-distance, --home-every, --homes, --window-s / -m):
the selected pairs' answers are those of an all-pairs run, the KD-tree is a brute force's
equal, RR/CA walk on a selection, and chunked methods on Dask answer as the local pool."""

import csv
import json

import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.cli import cli
from alvimg.errors import AlvimgError
from alvimg.pairs.select import SelectionSettings, path_length_m, read_home_ids, select_pairs
from alvimg.scoring import ScoreSettings, walk_agents, walk_pairs
from alvimg.truth import median_spacing

METHODS = "alv_matched,alv,alv_balanced,hiss,hiss_3d,epipolar,warping_1d"


def brute_pairs(selection, ids, xy, t):
    s = path_length_m(xy)
    known = [i for i in range(len(xy)) if np.isfinite(xy[i]).all()]
    homes = known
    if selection.home_every is not None or selection.homes:
        homes = [
            i
            for i in known
            if (selection.home_every is not None and i % selection.home_every == 0)
            or ids[i] in selection.homes
        ]
    out = []
    for h in homes:
        for c in known:
            ok = h != c
            if selection.max_distance_m is not None:
                ok &= float(np.linalg.norm(xy[h] - xy[c])) <= selection.max_distance_m
            if selection.window_s is not None:
                ok &= abs(t[h] - t[c]) <= selection.window_s
            if selection.window_m is not None:
                ok &= abs(s[h] - s[c]) <= selection.window_m
            if ok:
                out.append((h, c))
    return out


@pytest.mark.parametrize(
    "selection",
    [
        SelectionSettings(max_distance_m=1.5),
        SelectionSettings(max_distance_m=1.0),  # on the lattice: pairs exactly 1 m apart count
        SelectionSettings(home_every=7, max_distance_m=2.0),
        SelectionSettings(window_s=3.0),
        SelectionSettings(window_m=2.5, home_every=5),
        SelectionSettings(homes=("c3", "c10"), max_distance_m=1.0, window_s=10.0),
        SelectionSettings(home_every=9),
    ],
)
def test_selection_equals_brute_force(selection):
    rng = np.random.default_rng(3)
    xy = np.vstack([rng.uniform(0, 8, (150, 2)), np.round(rng.uniform(0, 8, (50, 2)))])
    xy[[4, 77]] = np.nan  # unknown positions are never paired
    t = np.cumsum(rng.uniform(0.1, 1.0, len(xy)))
    ids = [f"c{i}" for i in range(len(xy))]
    hh, cc = select_pairs(selection, ids, xy, t)
    assert list(zip(hh.tolist(), cc.tolist(), strict=True)) == brute_pairs(selection, ids, xy, t)


def test_selection_errors_and_home_lists(tmp_path):
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    with pytest.raises(AlvimgError, match="no capture 'nope'"):
        select_pairs(SelectionSettings(homes=("a", "nope")), ["a", "b", "c"], xy)
    with pytest.raises(AlvimgError, match="needs a t"):
        select_pairs(SelectionSettings(window_s=1.0), ["a", "b", "c"], xy, np.full(3, np.nan))
    with pytest.raises(AlvimgError, match="must be a finite number > 0"):
        SelectionSettings(max_distance_m=0.0)
    listed = tmp_path / "homes.txt"
    listed.write_text("# homes\nx01_y00\n\nx02_y01  # the far one\n")
    assert read_home_ids(str(listed)) == ("x01_y00", "x02_y01")
    assert read_home_ids("a, b") == ("a", "b")
    assert np.allclose(path_length_m(np.array([[0, 0], [3, 4], [np.nan, 0], [3, 5]])), [0, 5, 5, 5])


def dense_walk(xy, home_ids, table, starts, step, radius, limit_x, spacing):
    """The homes x captures walk (alvimg's before the pair form), as a reference."""
    from alvimg.conventions import xy_from_compass

    k_n, n = table.shape
    home_xy = xy[home_ids][:, None, :]
    limit = limit_x * np.linalg.norm(xy[None] - home_xy, axis=-1)
    pos = np.broadcast_to(xy[None], (k_n, n, 2)).copy()
    walked, arrived, active = np.zeros((k_n, n)), np.zeros((k_n, n), bool), starts.copy()
    penalty = np.where(starts, 0.0, np.inf)
    for _ in range(int(np.ceil(np.max(np.where(starts, limit, 0.0)) / step)) + 1):
        kk, nn = np.nonzero(active)
        if not len(kk):
            break
        d = np.linalg.norm(pos[kk, nn][:, None, :] - xy[None], axis=-1)
        bearing = table[kk, np.argmin(d + penalty[kk], axis=-1)]
        stops = ~np.isfinite(bearing)
        active[kk[stops], nn[stops]] = False
        kk, nn, bearing = kk[~stops], nn[~stops], bearing[~stops]
        pos[kk, nn] += xy_from_compass(bearing) * step
        walked[kk, nn] += step
        reached = np.linalg.norm(pos[kk, nn] - home_xy[kk, 0], axis=-1) <= radius
        arrived[kk[reached], nn[reached]] = True
        active[kk, nn] = ~reached & (walked[kk, nn] < limit[kk, nn])
    n_starts = np.maximum(starts.sum(axis=1), 1)
    adjacent = np.linalg.norm(xy[:, None] - xy[None], axis=-1) <= 1.5 * spacing
    region = np.zeros((k_n, n), bool)
    region[np.arange(k_n), home_ids] = True
    for _ in range(n):
        grown = region | (arrived & ((region.astype(np.int32) @ adjacent) > 0))
        if np.array_equal(grown, region):
            break
        region = grown
    region[np.arange(k_n), home_ids] = False
    return arrived.sum(axis=1) / n_starts, region.sum(axis=1) / n_starts


def test_walk_on_selected_pairs_equals_the_dense_walk():
    rng = np.random.default_rng(5)
    for trial in range(12):
        n = int(rng.integers(8, 60))
        xy = rng.uniform(0, 5, (n, 2))
        homes = np.sort(rng.choice(n, size=int(rng.integers(1, n)), replace=False))
        table = np.array([np.arctan2(*(xy[h] - xy).T) for h in homes])
        table += rng.normal(0, 0.6, table.shape)
        table[rng.random(table.shape) < 0.1] = np.nan
        starts = rng.random(table.shape) < (0.8 if trial % 2 else 0.2)
        starts[np.arange(len(homes)), homes] = False
        rr, ca, used = walk_agents(xy, homes, table, starts)
        want = dense_walk(
            xy, homes, table, starts, used["step_m"], used["radius_m"], 3.0, used["spacing_m"]
        )
        assert np.array_equal(rr, want[0]) and np.array_equal(ca, want[1])
        # One home walked alone from its own pairs: the same figures.
        kk, nn = np.nonzero(starts)
        one = kk == 0
        rr1, ca1, _ = walk_pairs(
            xy, homes[:1], kk[one], nn[one], table[0, nn[one]], ScoreSettings(), used["spacing_m"]
        )
        assert rr1[0] == rr[0] and ca1[0] == ca[0]


def test_median_spacing_equals_brute_force():
    rng = np.random.default_rng(2)
    for trial in range(40):
        xy = rng.uniform(0, 3, (int(rng.integers(1, 90)), 2))
        if trial % 2:
            xy = np.vstack([xy] * int(rng.integers(2, 12)))  # repeated captures at one spot
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
        d[d <= 1e-6] = np.inf
        nearest = d.min(axis=1)
        nearest = nearest[np.isfinite(nearest)]
        assert median_spacing(xy) == (float(np.median(nearest)) if len(nearest) else 0.0)


def _rows(path):
    with open(path) as f:
        return {(r["method"], r["home"], r["current"]): r for r in csv.DictReader(f)}


def _evaluate(args):
    result = CliRunner().invoke(cli, ["evaluate", *args])
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture(scope="module")
def grid_runs(office_dataset, tmp_path_factory):
    """A 4 x 4 grid scored over every pair and over a selection (one shared cache)."""
    root = office_dataset(nx=4, ny=4)
    out = tmp_path_factory.mktemp("scale")
    common = [str(root), "--methods", METHODS, "--no-figures", "-j", "2"]
    common += ["--cache", str(out / "cache")]
    _evaluate([*common, "-o", str(out / "all")])
    selected = ["--max-pair-distance", "0.8", "--home-every", "3"]
    text = _evaluate([*common, *selected, "-o", str(out / "sel")])
    return root, out, common, selected, text


def test_selected_pairs_answer_as_in_the_all_pairs_run(grid_runs):
    root, out, _, _, text = grid_runs
    every, chosen = _rows(out / "all" / "pairs.csv"), _rows(out / "sel" / "pairs.csv")
    xy = {
        r["id"]: np.array([float(r["x"]), float(r["y"])])
        for r in csv.DictReader(open(root / "captures.csv"))
    }
    ids = list(xy)
    homes = {ids[i] for i in range(0, len(ids), 3)}
    want = {(h, c) for h in homes for c in ids if h != c and np.linalg.norm(xy[h] - xy[c]) <= 0.8}
    assert {(h, c) for _, h, c in chosen} == want
    for key, row in chosen.items():
        if key[0] != "epipolar":
            assert row == every[key], key
    # Epipolar's RANSAC draws from one stream over the run's pairs (seeded by their count):
    # the same pair gets other samples in another selection, so it agrees within RANSAC noise.
    err = [
        abs(float(r["error_deg"] or 0) - float(every[k]["error_deg"] or 0))
        for k, r in chosen.items()
        if k[0] == "epipolar"
    ]
    assert np.median(err) < 0.5
    metrics = json.loads((out / "sel" / "metrics.json").read_text())
    selection = metrics["pair_selection"]
    assert selection["max_distance_m"] == 0.8 and selection["home_every"] == 3
    assert selection["n_pairs"] == len(want) and selection["n_homes"] == len(homes)
    assert metrics["methods"]["alv"]["n_pairs"] == len(want)
    assert np.isfinite(metrics["methods"]["alv_matched"]["rr"])
    assert f"AAE over the {len(want)} selected pairs" in text


def test_selected_methods_on_dask_in_chunks_answer_as_the_local_pool(grid_runs, monkeypatch):
    pytest.importorskip("dask.distributed")
    import alvimg.homing.chunks as chunks

    _, out, common, selected, _ = grid_runs
    monkeypatch.setattr(chunks, "CHUNK_PAIRS", 7)  # several chunks of the selection's pairs
    cache = ["--cache", str(out / "dask_cache")]  # cold: every method computed there
    _evaluate([*common, *cache, *selected, "-o", str(out / "dask"), "--scheduler", "local"])
    assert (out / "dask" / "pairs.csv").read_bytes() == (out / "sel" / "pairs.csv").read_bytes()


def test_bad_selection_is_one_error_line(grid_runs, tmp_path):
    root, *_ = grid_runs
    for args, match in (
        (["--homes", "x01_y00,nope"], "no capture 'nope'"),
        (["--window-s", "2"], "needs a t"),
        (["--max-pair-distance", "0.1"], "keeps no pair"),
    ):
        result = CliRunner().invoke(
            cli, ["evaluate", str(root), "--no-figures", "-o", str(tmp_path), *args]
        )
        assert result.exit_code != 0 and match in result.output, result.output
        assert "Traceback" not in result.output
