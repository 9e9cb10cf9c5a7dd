"""One rule for unknown values (issue 21): an empty cell in every CSV the project writes, an
em dash in every printed table; never ``nan``."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.cli import cli
from alvimg.utils import csv_cell, csv_text, number_text, rows_csv_text


def run(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result.output


def cells(path):
    with open(path, newline="") as f:
        return [c for row in csv.reader(f) for c in row]


def no_nan(values):
    return not [c for c in values if c.strip().lower() in ("nan", "inf", "-inf", "none")]


@pytest.mark.parametrize("value", [None, math.nan, math.inf, -math.inf, np.float32("nan")])
def test_unknown_is_an_empty_cell_and_a_dash(value):
    assert csv_cell(value) == "" and csv_cell(value, ".3f") == ""
    assert number_text(value, ".2f") == "—"
    assert csv_text(["a", "b"], [[value, 1.5]]) == "a,b\n,1.5\n"
    assert rows_csv_text([{"a": value, "b": "x"}]) == "a,b\n,x\n"


def test_known_values_keep_their_format():
    assert csv_cell(1.23456, ".3f") == "1.235" and csv_cell(3) == "3" and csv_cell("x") == "x"
    assert number_text(5.04, ".1f", "°") == "5.0°"


def test_replay_csv_leaves_unknowns_empty(office, tmp_path):
    run("replay", office, "-o", tmp_path / "r", "--no-figures", "-j", "1")
    values = cells(tmp_path / "r" / "homing.csv")
    assert no_nan(values), [c for c in values if "nan" in c.lower()][:5]
    assert "" in values  # compass alignment has no confidence: the cells are there, empty


def test_evaluate_outputs_and_summary_with_two_captures(office_dataset, tmp_path):
    two = office_dataset(nx=2, ny=1)
    text = run("evaluate", two, "-o", tmp_path / "e", "-j", "1")
    assert "nan" not in text.lower(), text
    table = [line for line in text.splitlines() if line.startswith("*")]
    assert table and "—" in table[0], text  # return ratio needs more than two captures
    assert no_nan(cells(tmp_path / "e" / "pairs.csv"))
    report = (tmp_path / "e" / "report.md").read_text()
    assert "nan" not in report.lower() and "| —" in report
