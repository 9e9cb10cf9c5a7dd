"""One validation layer for numbers (issue 21): every command's numeric options, every settings
class, sweep spec values and CSV columns refuse nan, inf and out-of-range values in one line
naming what is wrong, before any work starts.

The option tests are generated from the commands themselves, so a new option that bypasses
the rule (a plain ``type=float``) fails here.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import click
import cv2
import numpy as np
import pytest
from cli_commands import leaf_commands
from click.testing import CliRunner

from alvimg.align import AlignSettings
from alvimg.cli import cli
from alvimg.cli.common import NumberType, resolve_workers
from alvimg.dataset import load_dataset
from alvimg.errors import AlvimgError
from alvimg.evaluate import EvaluateSettings
from alvimg.features import FeatureSettings
from alvimg.logs.bags import ExportSettings
from alvimg.logs.common import ImportSettings
from alvimg.pairs.matching import MatchSettings
from alvimg.parallel import default_workers
from alvimg.poses.settings import PoseSettings
from alvimg.render.capture import CaptureSettings, MeshSettings
from alvimg.render.conditions import ConditionSettings
from alvimg.render.office import OfficeSettings
from alvimg.render.raycast import RenderSettings
from alvimg.render.walls import WallsSettings
from alvimg.scoring import ScoreSettings
from alvimg.sim.parameters import StudySettings
from alvimg.sim.simulate import SimSettings
from alvimg.sweep.perturb import Perturbation
from alvimg.validate import COUNT, DEGREES, WORKERS, Number

REPO = Path(__file__).resolve().parents[1]


COMMANDS = list(leaf_commands())
NUMERIC_OPTIONS = [
    (path, p)
    for path, cmd in COMMANDS
    for p in cmd.params
    if isinstance(p, click.Option) and isinstance(p.type, NumberType)
]


def one_error(args, *needles):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    text = result.output
    assert "Traceback" not in text, text
    assert result.exit_code == 2, text
    errors = [line for line in text.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, text
    for needle in needles:
        assert needle in errors[0], errors[0]
    return errors[0]


# ---------------------------------------------------------------------------------------------
# The rule itself
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "rule, value, ok",
    [
        (COUNT, 0, True),
        (COUNT, 3.0, True),
        (COUNT, -5, False),
        (COUNT, 1.5, False),
        (COUNT, math.inf, False),
        (Number(lo=0, lo_open=True, hi=1), 1, True),
        (Number(lo=0, lo_open=True, hi=1), 0, False),
        (Number(lo=0, lo_open=True, hi=1), math.nan, False),
        (DEGREES, 359.0, True),
        (DEGREES, -math.inf, False),
        (WORKERS, -1, True),
        (WORKERS, 0, True),
        (WORKERS, -2, False),
        (Number(), "12", False),  # text is never a number here
        (Number(), True, False),
    ],
)
def test_number_rule(rule, value, ok):
    assert (rule.problem(value) is None) is ok
    if not ok:
        with pytest.raises(AlvimgError, match=r"^x="):
            rule.check(value, "x")


def test_rule_says_what_it_wants():
    assert Number(lo=0, lo_open=True, hi=1).describe() == "a finite number in (0, 1]"
    assert COUNT.describe() == "a whole number >= 0"
    assert DEGREES.describe().endswith("(degrees)")
    assert WORKERS.describe() == "a whole number >= 1, or 0 or -1"


# ---------------------------------------------------------------------------------------------
# Every numeric option of every command
# ---------------------------------------------------------------------------------------------
def test_every_numeric_option_is_checked_by_a_rule():
    """No option takes a bare int or float (click's own types accept nan, inf and -5)."""
    loose = [
        (" ".join(path), p.opts)
        for path, cmd in COMMANDS
        for p in cmd.params
        if isinstance(p.type, (click.types.IntParamType, click.types.FloatParamType, click.Tuple))
        and not getattr(p, "count", False)  # -v/-vv: a count of uses, not a number typed
    ]
    assert not loose, loose
    assert len(NUMERIC_OPTIONS) > 80  # the generator sees the commands' options


def _bad_values(rule: Number) -> list[str]:
    bad = ["nan", "inf", "twelve"]
    if rule.lo is not None:
        bad.append(f"{rule.lo:g}" if rule.lo_open else f"{rule.lo - 1:g}")
    if rule.hi is not None:
        bad.append(f"{rule.hi + 1:g}")
    if rule.whole:
        bad.append("1.5")
    return [b for b in bad if b not in {f"{a:g}" for a in rule.allowed}]


@pytest.mark.parametrize(
    "path, param", NUMERIC_OPTIONS, ids=[f"{' '.join(c)} {p.opts[-1]}" for c, p in NUMERIC_OPTIONS]
)
def test_every_numeric_option_refuses_bad_numbers_in_one_line(path, param):
    flag = max(param.opts, key=len)
    for bad in _bad_values(param.type.rule):
        one_error([*path, flag, *([bad] * param.nargs)], flag, repr(bad))


def test_issue_cases_name_what_is_wrong():
    one_error(
        ["evaluate", "x", "--match-features", "-5"], "--match-features", "whole number >= 8, or 0"
    )
    one_error(["evaluate", "x", "--contrast-threshold", "-1"], "--contrast-threshold", "(0, 1]")
    one_error(["evaluate", "x", "--contrast-threshold", "nan"], "--contrast-threshold")
    one_error(["simulate", "--start-xy", "nan", "0"], "--start-xy", "metres")
    one_error(["render", "walls", "-o", "x", "--compass-noise", "nan"], "--compass-noise")
    one_error(["render", "walls", "-o", "x", "--heading-deg", "inf"], "--heading-deg", "degrees")


# ---------------------------------------------------------------------------------------------
# Every settings class: the library refuses what the options refuse
# ---------------------------------------------------------------------------------------------
SETTINGS = {
    FeatureSettings: {},
    MatchSettings: {},
    AlignSettings: {},
    ScoreSettings: {},
    EvaluateSettings: {},
    SimSettings: {},
    StudySettings: {},
    CaptureSettings: {},
    RenderSettings: {},
    ConditionSettings: {},
    WallsSettings: {},
    OfficeSettings: {},
    MeshSettings: {"path": "x.glb"},
    ImportSettings: {},
    ExportSettings: {},
    PoseSettings: {},
    Perturbation: {},
}
FIELDS = [(cls, name) for cls in SETTINGS for name in cls.number_rules]


@pytest.mark.parametrize("cls, name", FIELDS, ids=[f"{c.__name__}.{n}" for c, n in FIELDS])
def test_settings_refuse_non_finite_numbers(cls, name):
    kw = SETTINGS[cls]
    cls(**kw)  # the defaults keep every rule
    default = getattr(cls(**kw), name)
    for bad in (math.nan, math.inf):
        value = tuple(bad for _ in default) if isinstance(default, tuple) else bad
        with pytest.raises(AlvimgError, match=name):
            cls(**{**kw, name: value})


def test_fields_with_rules_exist():
    for cls in SETTINGS:
        names = {f.name for f in dataclasses.fields(cls)}
        assert set(cls.number_rules) <= names, cls


def test_simulate_values_and_extra_counts_are_checked_up_front():
    with pytest.raises(AlvimgError, match="values of fake"):
        StudySettings(values={"fake": (math.inf,)})
    one_error(["simulate", "--extra-fake", "inf"], "extra_fake", "whole number")


# ---------------------------------------------------------------------------------------------
# -j/--workers: one meaning
# ---------------------------------------------------------------------------------------------
WORKER_COMMANDS = [path for path, cmd in COMMANDS if any("--workers" in p.opts for p in cmd.params)]


@pytest.mark.parametrize("path", WORKER_COMMANDS, ids=[" ".join(p) for p in WORKER_COMMANDS])
def test_workers_option_means_the_same_everywhere(path):
    cmd = dict(COMMANDS)[path]
    param = next(p for p in cmd.params if "--workers" in p.opts)
    assert param.opts[0] == "-j" and isinstance(param.type, NumberType)
    assert param.type.rule == WORKERS
    assert "0 or -1 for every core" in param.help
    one_error([*path, "-j", "-2"], "--workers")


def test_resolve_workers():
    assert resolve_workers(None) == resolve_workers(0) == resolve_workers(-1) == default_workers()
    assert resolve_workers(3) == 3
    assert resolve_workers(-1, every_core=-1) == -1  # COLMAP's own "every core"


# ---------------------------------------------------------------------------------------------
# Sweep spec values: the same rule, checked when the spec is read
# ---------------------------------------------------------------------------------------------
SPEC_HEAD = 'methods = ["alv"]\nalignments = ["compass"]\n\n[[datasets]]\npath = "{}"\n'


@pytest.mark.parametrize(
    "line, needle",
    [
        ("fake = [inf]", "fake"),
        ("bearing_noise_deg = [nan]", "bearing_noise_deg"),
        ("occlusion = [1.5]", "occlusion"),
        ("max_keypoints = [-3]", "max_keypoints"),
    ],
)
def test_sweep_spec_values_are_refused_up_front(tmp_path, office, line, needle):
    spec = tmp_path / "s.toml"
    spec.write_text(f"{SPEC_HEAD.format(office)}\n[perturbations]\n{line}\n")
    error = one_error(["sweep", spec, "--dry-run"], str(spec), needle)
    assert "captures.csv" not in error


def test_sweep_spec_feature_value_names_the_spec(tmp_path, office):
    spec = tmp_path / "s.toml"
    spec.write_text(f"{SPEC_HEAD.format(office)}\n[[features]]\ncontrast_threshold = nan\n")
    error = one_error(["sweep", spec, "--dry-run"], str(spec), "contrast_threshold")
    assert "image" not in error


# ---------------------------------------------------------------------------------------------
# CSV columns
# ---------------------------------------------------------------------------------------------
def _edit_header(root: Path, column: str, values) -> None:
    path = root / "captures.csv"
    lines = path.read_text().splitlines()
    lines[0] += f",{column}"
    for i, value in enumerate(values, start=1):
        lines[i] += f",{value}"
    path.write_text("\n".join(lines) + "\n")


def test_export_heading_column_of_text_is_one_error(office, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(office, root)
    n = len((root / "captures.csv").read_text().splitlines()) - 1
    _edit_header(root, "note", ["north-ish"] * n)
    one_error(
        ["export", root, "-o", tmp_path / "x.mcap", "--heading-column", "note"],
        "captures.csv",
        "note",
        "not a number",
    )


def test_a_huge_cell_in_captures_csv_is_read(office, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(office, root)
    n = len((root / "captures.csv").read_text().splitlines()) - 1
    _edit_header(root, "note", ["x" * 200_000] + [""] * (n - 1))
    ds = load_dataset(root)
    assert len(ds.extra["note"][0]) == 200_000 and len(ds) == n


def _latin1_warning(caplog, name):
    return [r for r in caplog.records if name in r.getMessage() and "Latin-1" in r.getMessage()]


def test_latin1_captures_csv_is_read_with_a_warning(office, tmp_path, caplog):
    root = tmp_path / "ds"
    shutil.copytree(office, root)
    n = len((root / "captures.csv").read_text().splitlines()) - 1
    _edit_header(root, "note", ["café 20°"] * n)
    path = root / "captures.csv"
    path.write_bytes(path.read_text(encoding="utf-8").encode("latin-1"))
    with caplog.at_level("WARNING", logger="alvimg"):
        ds = load_dataset(root)
    assert ds.extra["note"][0] == "café 20°"
    assert _latin1_warning(caplog, str(path))


def test_latin1_tum_and_bob_tables_import(tmp_path, caplog):
    pytest.importorskip("rosbags")
    images = [np.random.default_rng(i).integers(0, 255, (64, 128, 3), np.uint8) for i in range(3)]
    tum = tmp_path / "tum"
    (tum / "rgb").mkdir(parents=True)
    lines = ["# caméra panoramique, 20°", "# timestamp filename"]
    for i, image in enumerate(images):
        cv2.imwrite(str(tum / "rgb" / f"{i}.png"), image)
        lines.append(f"{i + 0.5:.6f} rgb/{i}.png")
    (tum / "rgb.txt").write_bytes("\n".join(lines).encode("latin-1") + b"\n")
    (tum / "groundtruth.txt").write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        + "".join(f"{t:.6f} {t:.1f} 0 0 0 0 0 1\n" for t in range(4))
    )
    bob = tmp_path / "bob"
    bob.mkdir()
    (bob / "database_metadata.yaml").write_text(
        "%YAML:1.0\n---\nmetadata:\n   type: route\n   camera:\n      name: pixpro_usb\n"
        "      resolution: [ 128, 64 ]\n      isPanoramic: 1\n   needsUnwrapping: 0\n"
    )
    rows = ["X [mm], Y [mm], Z [mm], Heading [degrees], Filename, Remarque"]
    for i, image in enumerate(images):
        cv2.imwrite(str(bob / f"image_{i:05d}.png"), image)
        rows.append(f"{100 * i}, 0, 0, 90, image_{i:05d}.png, près de l'entrée")
    (bob / "database_entries.csv").write_bytes("\n".join(rows).encode("latin-1") + b"\n")
    for source, table in ((tum, "rgb.txt"), (bob, "database_entries.csv")):
        caplog.clear()
        with caplog.at_level("WARNING", logger="alvimg"):
            result = CliRunner().invoke(
                cli, ["import", str(source), "-o", str(tmp_path / f"{source.name}_out")]
            )
        assert result.exit_code == 0, result.output
        assert _latin1_warning(caplog, table), caplog.text
        assert len(load_dataset(tmp_path / f"{source.name}_out")) == 3
    assert load_dataset(tmp_path / "bob_out").extra["Remarque"][0] == "près de l'entrée"


@pytest.mark.parametrize("column", ["heading", "heading_true"])
def test_headings_that_look_like_radians_are_warned_about(office, tmp_path, caplog, column):
    root = tmp_path / "ds"
    shutil.copytree(office, root)
    ds = load_dataset(root)
    radians = np.deg2rad(ds.heading_deg % 360)
    lines = (root / "captures.csv").read_text().splitlines()
    col = lines[0].split(",").index(column)
    for i, value in enumerate(radians, start=1):
        cells = lines[i].split(",")
        cells[col] = f"{value:.4f}"
        lines[i] = ",".join(cells)
    (root / "captures.csv").write_text("\n".join(lines) + "\n")
    with caplog.at_level("WARNING", logger="alvimg"):
        from alvimg.truth import true_headings_deg

        true_headings_deg(load_dataset(root))
    hits = [r for r in caplog.records if "are they radians?" in r.getMessage()]
    assert len(hits) == 1 and f"'{column}'" in hits[0].getMessage()
    caplog.clear()
    with caplog.at_level("WARNING", logger="alvimg"):
        load_dataset(office)  # degrees: no warning
    assert not [r for r in caplog.records if "radians" in r.getMessage()]


@pytest.mark.parametrize(
    "table, needle",
    [
        ("x,y\n0,nan\n", "y='nan' is not finite"),
        ("x,y,heading\n0,0,inf\n", "heading='inf' is not finite"),
        ("x,y\n1e30,0\n", "x='1e30' is out of range"),
    ],
)
def test_render_positions_csv_follows_the_captures_csv_rules(tmp_path, table, needle):
    positions = tmp_path / "positions.csv"
    positions.write_text(table)
    args = ["render", "walls", "-o", tmp_path / "w", "--width", "64", "--layout", "csv"]
    one_error([*args, "--positions", positions, "--headings", "given"], "positions.csv", needle)


@pytest.mark.parametrize("cell, needle", [("inf", "is not finite"), ("1e300", "is out of range")])
def test_poses_csv_numbers_follow_the_captures_csv_rules(tmp_path, cell, needle):
    from alvimg.truth import read_poses_table

    path = tmp_path / "poses.csv"
    header = "id,x,y,z,heading,registered,reproj_error,observations\n"
    path.write_text(header + f"a,0,0,0,{cell},1,0.5,10\nb,1,1,0,{cell},0,,\n")
    with pytest.raises(AlvimgError, match=f"line 2: heading='{cell}' {needle}"):
        read_poses_table(path)
    path.write_text(header + f"a,0,0,0,10,1,0.5,10\nb,1,1,0,{cell},0,,\n")  # unregistered
    assert read_poses_table(path).registered.tolist() == [True, False]


def test_sweep_homes_from_is_checked_when_the_spec_is_read(tmp_path, office):
    import csv as csv_module

    other = tmp_path / "other"
    shutil.copytree(office, other)
    with open(other / "captures.csv", newline="") as f:
        rows = list(csv_module.DictReader(f))
    for row in rows:  # neither the ids nor the positions pair with the office's
        row["id"] = "other_" + row["id"]
        row["x"] = str(float(row["x"]) + 100.0)
    with open(other / "captures.csv", "w", newline="") as f:
        writer = csv_module.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    meta = json.loads((other / "dataset.json").read_text())
    meta["home"] = "other_" + meta["home"]
    (other / "dataset.json").write_text(json.dumps(meta))
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC_HEAD.format(office) + f'homes_from = "{other}"\n')
    one_error(["sweep", spec, "--dry-run"], f"{spec}: datasets[0]", "by id or by position")


def test_sweep_features_that_find_nothing_name_the_spec_and_the_table(tmp_path, office):
    spec = tmp_path / "s.toml"
    spec.write_text(
        SPEC_HEAD.format(office) + '\n[[features]]\nname = "blind"\ncontrast_threshold = 1.0\n'
    )
    args = ["sweep", spec, "-o", tmp_path / "out", "--scheduler", "serial", "--no-figures"]
    error = one_error(args, str(spec), "features 'blind'", "0 usable capture(s)")
    assert "captures.csv" not in error


def test_a_keypoint_budget_below_the_minimum_is_refused_up_front():
    with pytest.raises(AlvimgError, match=r"max_features=3 must be a whole number >= 8, or 0"):
        FeatureSettings(max_features=3)
    assert FeatureSettings(max_features=0).max_features == 0
