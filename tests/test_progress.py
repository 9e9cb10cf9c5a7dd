"""Progress bars: every long stage has one with a total that its work reaches; the summary's
time line fits 100 columns."""

from __future__ import annotations

import contextlib
import json

import pytest
from click.testing import CliRunner

from alvimg.cli import cli
from alvimg.summary import time_line


class _Recorder:
    """Stands in for :func:`alvimg.utils.progress_bar`: records each bar's total and count."""

    def __init__(self):
        self.bars: list[dict] = []

    @contextlib.contextmanager
    def __call__(self, total, desc, unit="it", position=None):
        bar = _Bar(total)
        try:
            yield bar
        finally:
            self.bars.append({"desc": desc, "total": bar.total, "n": bar.n})

    def of(self, desc):
        return [b for b in self.bars if b["desc"] == desc]


class _Bar:
    def __init__(self, total):
        self.total, self.n = total, 0

    def update(self, n=1):
        self.n += n

    def refresh(self):
        pass


class _Iterables:
    """Stands in for :func:`alvimg.utils.progress`: records each iterable bar's total and count."""

    def __init__(self):
        self.bars: list[dict] = []

    def __call__(self, iterable, total=None, desc="", **kw):
        bar = {"desc": desc, "total": total, "n": 0}
        self.bars.append(bar)
        for item in iterable:
            bar["n"] += 1
            yield item


@pytest.fixture
def recorded(monkeypatch):
    import alvimg.homing.epipolar
    import alvimg.homing.warping
    import alvimg.utils

    bars, iterables = _Recorder(), _Iterables()
    monkeypatch.setattr(alvimg.utils, "progress_bar", bars)
    monkeypatch.setattr(alvimg.homing.epipolar, "progress_bar", bars)
    monkeypatch.setattr(alvimg.homing.warping, "progress", iterables)
    return bars, iterables


def _evaluate(*args):
    result = CliRunner().invoke(cli, ["evaluate", *map(str, args)])
    assert result.exit_code == 0, result.output
    return result


def test_features_match_and_methods_have_bars_that_reach_their_totals(office, tmp_path, recorded):
    bars, iterables = recorded
    out, cache = tmp_path / "out", tmp_path / "cache"
    _evaluate(office, "-o", out, "--cache", cache, "-j", "1", "--no-figures")
    # 9 captures: 9 images to extract, 36 pairs to match, 72 ordered pairs for epipolar.
    assert bars.of("features") == [{"desc": "features", "total": 9, "n": 9}]
    assert bars.of("match") == [{"desc": "match", "total": 36, "n": 36}]
    assert bars.of("epipolar") == [{"desc": "epipolar", "total": 72, "n": 72}]
    bars.bars.clear()
    # A warm rerun: nothing to extract or match (totals lowered to what is left: none).
    _evaluate(
        office, "-o", out / "all", "--cache", cache, "-j", "1", "--no-figures", "--methods", "all"
    )
    assert bars.of("features") == [{"desc": "features", "total": 0, "n": 0}]
    assert bars.of("match") == [{"desc": "match", "total": 0, "n": 0}]
    assert {"desc": "min_warping", "total": 72, "n": 72} in iterables.bars
    assert {"desc": "warping_1d", "total": 72, "n": 72} in iterables.bars


def test_one_home_counts_only_its_pairs(office, tmp_path, recorded):
    bars, _ = recorded
    _evaluate(office, "-o", tmp_path / "o", "--home", "x01_y01", "-j", "1", "--no-figures")
    assert bars.of("match") == [{"desc": "match", "total": 8, "n": 8}]


def test_time_line_fits_100_columns_with_the_detail_in_metrics(office, tmp_path):
    out = tmp_path / "out"
    result = _evaluate(office, "-o", out, "-j", "1", "--methods", "all")
    line = next(x for x in result.output.splitlines() if x.startswith("time: "))
    assert len(line) <= 100, line
    timings = json.loads((out / "metrics.json").read_text())["timings_s"]
    methods = [k for k in timings if k.startswith("method_")]
    from alvimg.homing import METHODS

    assert len(methods) == len(METHODS)  # every method's own time is in metrics.json
    shown = dict(part.rsplit(" ", 2)[:2] for part in line[len("time: ") :].split(", "))
    assert float(shown["methods"]) == pytest.approx(sum(timings[k] for k in methods), abs=0.5)
    assert float(shown["total"]) == pytest.approx(timings["total"], abs=0.5)


def test_time_line_names_the_main_stages_in_order():
    t = {"load": 0.01, "features": 1.46, "match": 1.5, "method_alv": 0.2, "method_hiss": 0.14}
    t |= {"write": 0.03, "report": 0.5, "total": 3.9}
    assert (
        time_line(t)
        == "time: features 1.5 s, match 1.5 s, methods 0.3 s, report 0.5 s, total 3.9 s"
    )


def test_time_line_names_poses_and_align_when_they_took_a_while():
    t = {"poses": 95.25, "features": 12.0, "match": 30.0, "align": 0.7, "total": 140.0}
    line = time_line({**t, "method_epipolar": 1.0, "report": 2.0})
    assert line == (
        "time: poses 95 s, features 12 s, match 30 s, align 0.7 s, methods 1.0 s, "
        "report 2.0 s, total 140 s"
    )
    assert len(line) <= 100
