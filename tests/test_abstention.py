"""Scoring methods that may give no direction: coverage, AAE90, bands, RR and CA."""

import numpy as np
import pytest

from alvimg.scoring import abstention_metrics, walk_agents
from alvimg.summary import summary_text


def test_abstention_metrics_by_hand():
    err = np.deg2rad([10.0, 30.0, 50.0, 100.0, 20.0, 0.0])
    answered = np.array([True, True, False, True, True, False])
    home = np.array([0, 0, 0, 1, 1, 1])
    dist = np.array([0.5, 1.0, 1.5, 2.5, 0.6, 3.0])
    m = abstention_metrics(err, answered, home, dist)
    assert m["coverage"] == pytest.approx(4 / 6)
    assert m["n_no_direction"] == 2 and m["n_pairs"] == 6 and m["n_answered"] == 4
    assert m["aae_deg"] == pytest.approx(((10 + 30) / 2 + (100 + 20) / 2) / 2)
    assert m["aae90_deg"] == pytest.approx(((10 + 30 + 90) / 3 + (100 + 20 + 90) / 3) / 2)
    assert m["median_deg"] == pytest.approx(25.0)
    assert m["frac_under_45"] == pytest.approx(3 / 6)  # abstentions are not under 45
    bands = m["aae_by_distance_deg"]
    assert list(bands) == ["0-0.75", "0.75-1.25", "1.25-2", ">=2"]
    assert bands["0-0.75"] == pytest.approx((10 + 20) / 2)  # per home, then over homes
    assert bands["0.75-1.25"] == pytest.approx(30.0)
    assert np.isnan(bands["1.25-2"])  # its only pair abstained
    assert bands[">=2"] == pytest.approx(100.0)
    assert m["coverage_by_distance"]["1.25-2"] == 0.0
    assert m["median_below_2m_deg"] == pytest.approx(20.0)


def test_the_printed_table_carries_aae90_beside_aae():
    """The CLI's table shows AAE over the answered pairs and AAE90 (abstentions as 90 deg),
    the figure the two differ by where a method abstains, in 100 columns."""
    err = np.deg2rad([10.0, 30.0, 50.0, 100.0, 20.0, 0.0])
    answered = np.array([True, True, False, True, True, False])
    m = abstention_metrics(err, answered, np.array([0, 0, 0, 1, 1, 1]), np.ones(6))
    metrics = {
        "dataset": {"name": "grid", "n_used": 6},
        "homes": [0, 1],
        "align": "features",
        "poses": "captures.csv",
        "scoring_headings": "captures.csv",
        "method": "alv_layout",
        "methods": {"alv_layout": {**m, "rr": 0.5, "ca": 0.5}},
        "align_summary": {"mode": "truth"},
        "warnings": [],
    }
    lines = summary_text(metrics).splitlines()
    header = next(k for k, line in enumerate(lines) if line.startswith("method"))
    assert lines[header].split()[:3] == ["method", "AAE", "AAE90"]
    row = lines[header + 1].split()
    assert row[0] == "*alv_layout"
    assert row[1] == f"{m['aae_deg']:.1f}°" and row[2] == f"{m['aae90_deg']:.1f}°"
    assert row[1] != row[2] and row[-2] == f"{4 / 6:.2f}"
    assert max(len(line) for line in lines) <= 100


def grid(n=5, spacing=0.5):
    g = np.arange(n) * spacing
    return np.array([(x, y) for y in g for x in g])


def truth_table(xy, homes):
    table = np.full((len(homes), len(xy)), np.nan)
    starts = np.ones(table.shape, bool)
    for k, h in enumerate(homes):
        d = xy[h] - xy
        table[k] = np.arctan2(d[:, 0], d[:, 1])
        table[k, h] = np.nan
        starts[k, h] = False
    return table, starts


def test_agents_stop_where_there_is_no_direction():
    xy = grid()
    homes = np.array([12])
    table, starts = truth_table(xy, homes)
    rr, ca, used = walk_agents(xy, homes, table, starts)
    assert rr[0] == 1.0 and ca[0] == 1.0
    assert used["step_m"] == pytest.approx(0.25)
    corner = table.copy()
    corner[0, 0] = np.nan  # one start abstains: that agent fails where it stands
    rr, ca, _ = walk_agents(xy, homes, corner, starts)
    assert rr[0] == pytest.approx(23 / 24) and ca[0] == pytest.approx(23 / 24)
    ring = table.copy()
    ring[0, [6, 7, 8, 11, 13, 16, 17, 18]] = np.nan  # no direction around home
    rr, ca, _ = walk_agents(xy, homes, ring, starts)
    assert rr[0] == 0.0 and ca[0] == 0.0  # every agent must cross the ring, and stops there


def test_catchment_is_the_connected_region_around_home():
    # A start far from home that arrives but is cut off from home by failing starts counts
    # towards RR, not towards the catchment area.
    xy = grid()
    homes = np.array([0])  # a corner home
    table, starts = truth_table(xy, homes)
    wrong = table.copy()
    wrong[0, [1, 5, 6]] = table[0, [1, 5, 6]] + np.pi  # its neighbours point away
    rr, ca, _ = walk_agents(xy, homes, wrong, starts)
    assert ca[0] == 0.0  # no arriving start touches home
    assert rr[0] < 1.0
