"""The Table 2 study: cells, statistics, outputs, resume, claims and the CLI, on tiny studies."""

from __future__ import annotations

import csv
import json
import math
import os

import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.cli import cli
from alvimg.errors import AlvimgError
from alvimg.sim.claims import evaluate_claims
from alvimg.sim.parameters import PARAMETERS, StudySettings, parameter_values
from alvimg.sim.schedule import cell_runs, simulate_cells, study_cells
from alvimg.sim.simulate import RunResults, simulate_runs
from alvimg.sim.stats import cell_stats, rank_sum_p
from alvimg.sim.study import run_study
from alvimg.utils import to_json


def _results(success, iterations, excess=None):
    success = np.asarray(success, bool)
    n = len(success)
    excess = np.zeros(n) if excess is None else np.asarray(excess, float)
    return RunResults(
        success=success,
        reason=np.where(success, 0, 1).astype(np.int8),
        iterations=np.asarray(iterations),
        driven_m=2.0 + excess,
        ideal_m=np.full(n, 2.0),
        mean_hv_m=np.linspace(0.01, 0.03, n),
        final_xy_m=np.zeros((n, 2)),
    )


def test_table2_values_and_the_default_cell_are_shared():
    study = StudySettings()
    cells = study_cells(study)
    assert sum(len(parameter_values(study, p.name)) for p in PARAMETERS) == len(cells) == 59
    # Table 2: 7 + 7 + 7 + 13 (+100,000) + 13 + 11 values; the default is one cell for all.
    assert len({c.key for c in cells.values()}) == 54
    assert cells[("noise", 0.0)] == cells[("removed", 0)] == cells[("wall_length", 5.0)]
    assert cells[("fake", 100_000)].settings.n_fake == 100_000
    assert cells[("rotation", math.pi)].settings.max_rotation_rad == pytest.approx(math.pi)
    # Seeds differ between cells, worlds and runs, and do not depend on the parameter name.
    runs = cell_runs(study, cells[("removed", 500)])
    assert len(runs) == 80 and len({r[1] for r in runs}) == 80


def test_rank_sum_matches_scipy_and_handles_degenerate_samples():
    from scipy.stats import mannwhitneyu

    a, b = [1, 4, 5, 9, 12], [2, 3, 3, 6]
    assert rank_sum_p(a, b) == pytest.approx(mannwhitneyu(a, b, alternative="two-sided").pvalue)
    assert rank_sum_p([1, 1, 1], [1, 1]) == 1.0
    assert math.isnan(rank_sum_p([], [1, 2]))


def test_cell_statistics_against_hand_counts():
    default = _results([1] * 20, np.arange(20, 40))
    # 5 of 20 succeed, with many more iterations: both differences are significant.
    cell = _results(
        [1] * 5 + [0] * 15,
        [100, 102, 104, 106, 108] + [2000] * 15,
        excess=[0.1, 0.2, 0.3, 0.4, 0.5] + [9.0] * 15,
    )
    stats = cell_stats(cell, default, alpha=0.05)
    assert stats["success_rate"] == 0.25 and stats["n_runs"] == 20
    assert stats["median_iterations"] == 104 and stats["median_excess_m"] == pytest.approx(0.3)
    assert stats["fail_iterations"] == 15
    assert stats["significant_success"] and stats["significant_iterations"]
    same = cell_stats(default, default, alpha=0.05)
    assert same["p_success"] == 1.0 and not same["significant_success"]
    assert same["mean_hv_m"] == pytest.approx(0.02)


def test_tiny_study_writes_every_output_and_resumes(tmp_path, monkeypatch):
    study = StudySettings(
        runs=3,
        worlds=(1, 4),
        parameters=("removed", "rotation"),
        values={"removed": (0, 500, 1000), "rotation": (0.0, math.pi)},
        extra_fake=(),
    )
    out = run_study(study, tmp_path / "out", workers=1)
    with open(tmp_path / "out" / "runs.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == (3 + 2) * 2 * 3 == out.n_runs + 2 * 3  # default listed under both
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())["summary"]
    assert len(summary) == (3 + 2) * 2
    by = {(r["parameter"], r["value"], r["world"]): r for r in summary}
    assert by[("removed", 0, 1)]["success_rate"] == 1.0
    assert by[("removed", 1000, 4)]["success_rate"] == 0.0
    assert by[("removed", 1000, 4)]["fail_blind"] == 3
    for name in (
        "simulate_removed.png",
        "simulate_rotation.png",
        "simulate_trajectory.png",
        "summary.csv",
        "settings.json",
    ):
        assert (tmp_path / "out" / name).stat().st_size > 0
    # The default rows of runs.csv are the same runs under both parameters.
    default = [(r["world"], r["run"], r["iterations"]) for r in rows if r["value"] in ("0", "0.0")]
    assert len(default) == 2 * 2 * 3 and len(set(default)) == 2 * 3

    # A rerun loads every cell from disk instead of simulating again.
    def boom(*args, **kwargs):
        raise AssertionError("simulated again")

    monkeypatch.setattr("alvimg.sim.schedule.simulate_runs", boom)
    again = run_study(study, tmp_path / "out", workers=1)
    assert to_json(again.summary) == to_json(out.summary)  # NaN-safe comparison


def test_cells_match_a_direct_simulation():
    study = StudySettings(
        runs=2, worlds=(2,), parameters=("noise",), values={"noise": (0.0, 0.1)}, extra_fake=()
    )
    cell = study_cells(study)[("noise", 0.1)]
    runs = cell_runs(study, cell)
    direct = simulate_runs([r[0] for r in runs], [r[1] for r in runs], dtype=study.dtype)
    cached = simulate_cells(study, [cell])[cell.key]
    np.testing.assert_array_equal(cached.iterations, direct.iterations)
    assert all(r[0].noise_sd_m == 0.1 and r[0].world == 2 for r in runs)


def _summary_row(parameter, value, world, rate, **extra):
    row = {
        "parameter": parameter,
        "value": value,
        "world": world,
        "success_rate": rate,
        "significant_success": False,
        "median_iterations": 50.0,
        "mean_hv_m": 0.02,
        "sd_hv_m": 0.005,
    }
    row.update(extra)
    return row


def test_claims_are_judged_against_the_paper():
    paper = {950: [0.60, 0.35, 0.40, 0.15], 990: [0.0, 0.15, 0.10, 0.0]}
    rows = [
        _summary_row("removed", v, w + 1, rates[w]) for v, rates in paper.items() for w in range(4)
    ]
    rows += [_summary_row("removed", 0, w, 1.0) for w in (1, 2, 3, 4)]
    claims = {c["claim"]: c for c in evaluate_claims(rows)}
    assert claims["95% of the features removed"]["verdict"] == "reproduced"
    assert claims["99% of the features removed"]["verdict"] == "reproduced"
    worse = [dict(r, success_rate=1.0) if r["value"] == 950 else r for r in rows]
    claims = {c["claim"]: c for c in evaluate_claims(worse)}
    assert claims["95% of the features removed"]["verdict"] == "not reproduced"
    assert "100/100/100/100%" in claims["95% of the features removed"]["ours"]


def test_report_and_cli_end_to_end(tmp_path):
    runner = CliRunner()
    out = tmp_path / "sim"
    report = tmp_path / "docs" / "reproduction.md"
    args = [
        "-q",
        "simulate",
        "--parameters",
        "rotation",
        "--values",
        "rotation=0,3.14159",
        "--worlds",
        "1",
        "--worlds",
        "3",
        "--runs",
        "2",
        "--extra-fake",
        "",
        "-j",
        "1",
        "-o",
        str(out),
        "--report",
        str(report),
    ]
    result = runner.invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert "simulated 8 runs" in result.output
    text = report.read_text()
    assert "| value | world 1 | world 3 |" in text
    assert (tmp_path / "docs" / "figures" / "simulate_rotation.png").exists()
    assert "figures/simulate_trajectory.png" in text
    assert "arrival_radius_m" in text  # the model choices travel with the report
    assert " s with " not in text  # no timing: an unchanged study leaves the file alone

    # A rerun (from the cache, so only the timing differs) rewrites neither report nor figures.
    stamps = {p: p.stat().st_mtime_ns for p in [report, *report.parent.glob("figures/*.png")]}
    for p in stamps:
        os.utime(p, ns=(1, 1))
    assert runner.invoke(cli, args).exit_code == 0
    assert all(p.stat().st_mtime_ns == 1 for p in stamps)

    # The spellings before 0.2 still work, each with one deprecation line.
    old = ["-q", "simulate", "--parameters", "rotation", "--values", "rotation=0,3.14159"]
    old += ["--worlds", "1,3", "--runs", "2", "--extra-fake", "", "--workers", "1"]
    old += ["--out", str(out), "--fov", "-30,30", "--projection", "cylinder"]
    result = runner.invoke(cli, old)
    assert result.exit_code == 0, result.output
    assert "simulated 8 runs" in result.output and "(2 of 2 cells from the cache)" in result.output
    assert "warning: --worlds '1,3' is deprecated" in result.output
    assert "warning: --fov 'A,B' is deprecated; use --vertical-fov A B" in result.output
    assert "warning: --projection cylinder is deprecated" in result.output

    bad = runner.invoke(cli, ["simulate", "--paper", "--runs", "3", "--out", str(out)])
    assert bad.exit_code == 2 and bad.output.startswith("error:")
    bad = runner.invoke(cli, ["simulate", "--parameters", "speed", "--out", str(out)])
    assert bad.exit_code == 2 and "--parameters 'speed' must be one of wall_length" in bad.output
    bad = runner.invoke(cli, ["simulate", "--fov", "30", "--out", str(out)])
    assert bad.exit_code == 2 and "--fov" in bad.output
    bad = runner.invoke(cli, ["simulate", "--worlds", "5", "--out", str(out)])
    assert bad.exit_code == 2 and bad.output.startswith("error: --worlds '5' must be one of 1")


def test_study_settings_are_validated():
    with pytest.raises(AlvimgError):
        StudySettings(worlds=(5,))
    with pytest.raises(AlvimgError):
        StudySettings(runs=0)
    with pytest.raises(AlvimgError, match="whole number"):
        study_cells(StudySettings(parameters=("removed",), values={"removed": (2.5,)}))
    with pytest.raises(AlvimgError, match="unknown parameters"):
        StudySettings(values={"speed": (1.0,)})
