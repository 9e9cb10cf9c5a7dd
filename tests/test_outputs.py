"""Outputs that do not surprise: an earlier run is not silently replaced, COLMAP does not
start unannounced, SIGTERM ends a run as Ctrl-C does, the summary says which headings score."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from alvimg.cli import cli

ROOT = Path(__file__).resolve().parents[1]


def _evaluate(*args):
    return CliRunner().invoke(cli, ["evaluate", *map(str, args)])


def test_a_different_earlier_run_is_kept_unless_overwrite(office, tmp_path):
    out, cache = tmp_path / "out", tmp_path / "cache"
    common = [office, "-o", out, "--cache", cache, "-j", "1", "--no-figures"]
    first = _evaluate(*common)
    assert first.exit_code == 0, first.output
    again = _evaluate(*common)  # the same run: resumes
    assert again.exit_code == 0, again.output
    before = (out / "metrics.json").read_text()
    other = _evaluate(*common, "--align", "features")
    assert other.exit_code == 2
    line = other.output.strip()
    assert line.startswith(f"error: {out}: holds an earlier evaluate run") and "\n" not in line
    assert "align: both -> features" in line and "--overwrite" in line
    assert json.loads((out / "metrics.json").read_text()) == json.loads(before)
    replaced = _evaluate(*common, "--align", "features", "--overwrite")
    assert replaced.exit_code == 0, replaced.output
    assert json.loads((out / "metrics.json").read_text())["align"] == "features"
    # Figures on or off draw the same numbers: a rerun, not another run.
    drawn = _evaluate(office, "-o", out, "--cache", cache, "-j", "1", "--align", "features")
    assert drawn.exit_code == 0, drawn.output


def test_the_summary_says_which_headings_score(office, tmp_path):
    import csv
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(office, copy)
    rows = list(csv.DictReader(open(copy / "captures.csv")))
    with open(copy / "captures.csv", "w", newline="") as f:
        columns = [c for c in rows[0] if c != "heading_true"]
        writer = csv.DictWriter(f, columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    cases = {
        (office, "features"): "the heading_true column (ground truth)",
        (office, "compass"): "the heading column (the compass",
        (copy, "features"): "the heading column (a compass: no heading_true column, so its "
        "error enters every score)",
    }
    for k, ((source, align), expected) in enumerate(cases.items()):
        out = tmp_path / f"out_{k}"
        result = _evaluate(source, "--align", align, "-o", out, "-j", "1", "--no-figures")
        assert result.exit_code == 0, result.output
        second = result.output.splitlines()[1]
        assert second.startswith("scored with the homes' headings from " + expected), second
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["scoring_headings"].startswith(expected)


def test_colmap_is_announced_before_it_runs(office, tmp_path, monkeypatch):
    import alvimg.cli.evaluate as command
    import alvimg.poses
    from alvimg.errors import AlvimgError

    def stop(*args, **kwargs):
        raise AlvimgError("stopped before the run")

    monkeypatch.setattr(command, "run_evaluate", stop)
    result = _evaluate(office, "--poses", "colmap", "-o", tmp_path / "o")
    lines = result.output.splitlines()
    assert lines[0].startswith("--poses colmap: no poses of ds yet; running COLMAP first"), lines
    assert lines[1] == "error: stopped before the run"
    # Poses already there (an earlier `alvimg poses` or cached): nothing to announce.
    monkeypatch.setattr(alvimg.poses, "find_poses", lambda *a, **k: tmp_path / "poses.csv")
    result = _evaluate(office, "--poses", "colmap", "-o", tmp_path / "o")
    assert result.output.splitlines() == ["error: stopped before the run"]
    # --homes-from: the joint poses of both (an earlier `alvimg poses A B`), not B's own.
    homes = shutil.copytree(office, tmp_path / "homes")
    args = ("--poses", "colmap", "--homes-from", homes, "-o", tmp_path / "o")
    lines = _evaluate(office, *args).output.splitlines()
    assert lines[0].startswith(
        f"--poses colmap: no joint poses of homes and {Path(office).name} yet; running COLMAP "
        "first (minutes; `alvimg poses "
    ), lines
    assert lines[0].endswith(f"homes {Path(office)}` does this step on its own)"), lines
    monkeypatch.setattr(alvimg.poses, "find_joint_poses", lambda *a, **k: tmp_path / "AB")
    assert _evaluate(office, *args).output.splitlines() == ["error: stopped before the run"]


# A CLI run whose work is replaced by a wait: in Python (the handler runs at once), or in
# native code that never looks at signals (a long SQLite query), after pycolmap's import
# (which installs glog's SIGTERM handler: a native stack trace).
_STUCK = """
import sqlite3, sys, time
import alvimg.evaluate
from alvimg.cli import main
from alvimg.poses.colmap import import_pycolmap

MODE = sys.argv.pop()

def stuck(*args, **kwargs):
    import_pycolmap()
    print("started", flush=True)
    if MODE == "native":
        sqlite3.connect(":memory:").execute(
            "WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x + 1 FROM c) "
            "SELECT count(*) FROM (SELECT x FROM c LIMIT 4000000000)"
        ).fetchall()
    else:
        time.sleep(120)

alvimg.evaluate.load_poses = stuck
main()
"""


@pytest.mark.parametrize("where", ["python", "native"])
def test_sigterm_ends_a_run_with_one_line(office, tmp_path, where):
    pytest.importorskip("pycolmap")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    args = ["evaluate", str(office), "-o", str(tmp_path / "out"), where]
    proc = subprocess.Popen(
        [sys.executable, "-c", _STUCK, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    assert proc.stdout.readline() == "started\n"
    t0 = time.perf_counter()
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    seconds = time.perf_counter() - t0
    assert proc.returncode == 143, (out, err)
    assert err == "terminated (SIGTERM): finished work is kept; rerun the command to resume\n"
    from alvimg.cli import SIGTERM_GRACE_S

    # Python code stops at once; native code by the end of the grace period at the latest.
    assert seconds < (2.0 if where == "python" else SIGTERM_GRACE_S + 3.0), seconds
