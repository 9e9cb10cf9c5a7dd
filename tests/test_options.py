"""One option vocabulary (issue 24, item 4), checked over every command: global options after
the command too, the projection options wherever the input can be a log, no spelling with two
meanings, one flag for figures and one for replacing output, ``°`` in printed units."""

from __future__ import annotations

import collections
import json
from pathlib import Path

import click
import cv2
import numpy as np
import pytest
from cli_commands import leaf_commands
from click.testing import CliRunner

from alvimg.cli import cli
from alvimg.cli.common import NumberType
from alvimg.dataset import load_dataset

COMMANDS = dict(leaf_commands())
IDS = [" ".join(p) for p in COMMANDS]


def flags(cmd, hidden=False) -> set[str]:
    return {
        o
        for p in cmd.params
        if isinstance(p, click.Option) and (hidden or not p.hidden)
        for o in p.opts + p.secondary_opts
    }


def invoke(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert "Traceback" not in result.output, result.output
    return result


@pytest.mark.parametrize("path", list(COMMANDS), ids=IDS)
def test_global_options_are_accepted_after_every_command(path):
    assert {"-q", "--quiet", "-v", "--verbose"} <= flags(COMMANDS[path])
    result = invoke(*path, "-q", "-vv", "--help")
    assert result.exit_code == 0, result.output


def test_verbosity_after_the_command_takes_effect(tmp_path):
    args = ("render", "walls", "--width", "64", "--nx", "1", "--ny", "1")
    loud = invoke(*args, "-o", tmp_path / "a", "-v")
    assert loud.exit_code == 0 and "rendering 1 of 1 captures" in loud.output, loud.output
    quiet = invoke(*args, "-o", tmp_path / "b", "-q")
    assert quiet.exit_code == 0 and quiet.output.startswith("wrote 1 captures"), quiet.output


def _kind(param) -> tuple:
    t = param.type
    if isinstance(t, NumberType):
        return ("number", t.rule.whole, t.rule.unit, param.nargs)
    if isinstance(t, click.Choice):
        return ("choice",)
    return (type(t).__name__, param.is_flag, param.nargs)


def test_no_option_spelling_has_two_meanings():
    kinds = collections.defaultdict(set)
    for cmd in COMMANDS.values():
        for p in cmd.params:
            if isinstance(p, click.Option) and not p.hidden:
                for o in p.opts + p.secondary_opts:
                    kinds[o].add(_kind(p))
    assert {o: k for o, k in kinds.items() if len(k) > 1} == {}
    assert "--mask" not in flags(COMMANDS[("render", "office")])  # degrees are --mask-deg now


LOG_COMMANDS = [("evaluate",), ("replay",), ("poses",)]


@pytest.mark.parametrize("path", LOG_COMMANDS, ids=[p[0] for p in LOG_COMMANDS])
def test_projection_options_wherever_the_input_can_be_a_log(path, office, tmp_path):
    assert {"--projection", "--vertical-fov"} <= flags(COMMANDS[path])
    result = invoke(*path, office, "-o", tmp_path / "o", "--projection", "cylindrical")
    assert result.exit_code == 2 and "dataset.json" in result.output, result.output


def _cylindrical_tum(root: Path) -> None:
    (root / "rgb").mkdir(parents=True)
    lines = ["# timestamp filename"]
    for i in range(3):
        image = np.random.default_rng(i).integers(0, 255, (64, 200, 3), np.uint8)
        cv2.imwrite(str(root / "rgb" / f"{i}.png"), cv2.resize(image[::4, ::4], (200, 64)))
        lines.append(f"{i + 0.5:.6f} rgb/{i}.png")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    (root / "groundtruth.txt").write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        + "".join(f"{t:.6f} {t:.1f} 0 0 0 0 0 1\n" for t in range(4))
    )


def test_replay_imports_a_log_with_the_projection_options(tmp_path):
    pytest.importorskip("rosbags")
    tum = tmp_path / "tum"
    _cylindrical_tum(tum)
    out = tmp_path / "r"
    args = ("replay", tum, "-o", out, "--no-figures", "-j", "1", "--align", "none")
    result = invoke(*args, "--projection", "cylindrical", "--vertical-fov", "-45", "45")
    assert result.exit_code == 0, result.output
    dataset = json.loads((out / "replay.json").read_text())["dataset"]
    projection = load_dataset(dataset).projection
    assert projection.kind == "cylindrical" and projection.vertical_fov_deg == (-45.0, 45.0)


@pytest.mark.parametrize(
    "path, flag",
    [(("evaluate",), "--no-figures"), (("sweep",), "--no-figures")]
    + [(("replay",), "--no-figures")]
    + [((c,), "--overwrite") for c in ("poses", "export")]
    + [(("render", s), "--overwrite") for s in ("walls", "office", "mesh")],
)
def test_one_flag_for_figures_and_one_for_replacing_output(path, flag):
    assert flag in flags(COMMANDS[path])
    shown = flags(COMMANDS[path])
    assert not {"--no-plot", "--force"} & shown  # the old spellings are hidden aliases


def test_old_spellings_still_work_with_a_deprecation_line(office, tmp_path):
    result = invoke("replay", office, "-o", tmp_path / "r", "--no-plot", "-j", "1")
    assert result.exit_code == 0, result.output
    assert "warning: --no-plot is deprecated; use --no-figures" in result.output
    assert not (tmp_path / "r" / "homing.png").exists()
    assert "°" in result.output and " deg" not in result.output  # one unit spelling


@pytest.mark.parametrize("command", ["evaluate", "home", "replay"])
def test_bad_method_lists_only_methods(command, office):
    image = next(iter((office / "images").iterdir()))
    args = {"evaluate": [office], "home": [image, image], "replay": [office]}[command]
    result = invoke(command, *args, "--method", "teleport")
    assert result.exit_code == 2
    assert "alv_matched" in result.output
    assert "default" not in result.output and "'all'" not in result.output


def test_simulate_no_figures_skips_the_plots(tmp_path):
    out = tmp_path / "sim"
    args = ("simulate", "-o", out, "--runs", "1", "--worlds", "1", "--parameters", "noise")
    result = invoke(*args, "--extra-fake", "", "--no-figures", "-j", "1")
    assert result.exit_code == 0, result.output
    assert (out / "summary.csv").is_file() and not list(out.glob("*.png"))
    result = invoke("simulate", "--paper", "--no-figures")
    assert result.exit_code == 2 and "drop --no-figures" in result.output
