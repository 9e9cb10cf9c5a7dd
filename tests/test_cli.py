"""The command group itself: version, help, error handling."""

import subprocess
import sys

import click
from click.testing import CliRunner

from alvimg import __version__
from alvimg.cli import cli


def test_version_and_help():
    runner = CliRunner()
    result = runner.invoke(cli, ["--version"])
    assert result.exit_code == 0 and __version__ in result.output
    result = runner.invoke(cli, ["--help"])
    assert result.exit_code == 0 and "Average Landmark Vector" in result.output


def test_console_script_runs_as_a_module():
    out = subprocess.run(
        [sys.executable, "-m", "alvimg", "--version"], capture_output=True, text=True, check=True
    )
    assert __version__ in out.stdout


def test_atomic_outputs_get_the_usual_file_mode(tmp_path):
    import os

    from alvimg.utils import atomic_write_text

    path = atomic_write_text(tmp_path / "out.txt", "hello")
    mask = os.umask(0)
    os.umask(mask)
    assert path.read_text() == "hello"
    assert (path.stat().st_mode & 0o777) == (0o666 & ~mask)
    assert list(tmp_path.iterdir()) == [path]


def test_read_json_state_treats_leftovers_as_no_earlier_run(tmp_path):
    from alvimg.utils import atomic_write_json, read_json_state

    assert read_json_state(atomic_write_json(tmp_path / "ok.json", {"key": "abc"})) == {
        "key": "abc"
    }
    assert read_json_state(tmp_path / "missing.json") == {}
    (tmp_path / "torn.json").write_text('{"key": "ab')  # an interrupted non-atomic writer
    assert read_json_state(tmp_path / "torn.json") == {}
    (tmp_path / "list.json").write_text("[1, 2]")
    assert read_json_state(tmp_path / "list.json") == {}
    (tmp_path / "bytes.json").write_bytes(b"\xff\xfe\x00")
    assert read_json_state(tmp_path / "bytes.json") == {}


def test_process_pools_after_opencv_threads_ran_do_not_hang():
    # Forked workers once hung when this process had run OpenCV's thread pool first
    # (parallel_map and the features/matching pool both come from parallel.process_pool).
    code = (
        "import cv2, numpy as np\n"
        "from alvimg.parallel import parallel_map, worker_pool\n"
        "cv2.setNumThreads(2)\n"
        "cv2.GaussianBlur(np.zeros((1500, 1500), np.uint8), (0, 0), 3)\n"
        "assert parallel_map(cv2.setNumThreads, [1, 1, 1, 1], workers=2) == [None] * 4\n"
        "assert parallel_map(abs, [-1, -2, 3], workers=2) == [1, 2, 3]\n"
        "pool = worker_pool(2)\n"
        "assert list(pool.map(cv2.setNumThreads, [1, 1, 1])) == [None] * 3\n"
        "pool.shutdown()\n"
        "assert cv2.getNumThreads() == 2  # this process's setting is given back\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], timeout=120, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def _render_walls(*args):
    """A tiny walls render through the CLI (one 32 px capture, in this process)."""
    tiny = ["--nx", "1", "--ny", "1", "--width", "32", "--supersample", "1", "--n-features", "20"]
    return CliRunner().invoke(cli, ["-q", "render", "walls", *tiny, "-j", "1", *args])


def test_render_writes_to_dash_o_and_the_positional_out_is_deprecated(tmp_path):
    new, old = tmp_path / "new", tmp_path / "old"
    result = _render_walls("-o", str(new))
    assert result.exit_code == 0, result.output
    assert result.output.startswith(f"wrote 1 captures (32x16 equirectangular) to {new} in ")
    assert "warning" not in result.output
    result = _render_walls(str(old))
    assert result.exit_code == 0, result.output
    assert "warning: a positional OUT is deprecated; use -o/--out OUT" in result.output
    # The same render either way.
    assert (old / "images" / "x00_y00.jpg").read_bytes() == (
        new / "images" / "x00_y00.jpg"
    ).read_bytes()
    result = _render_walls(str(old), "-o", str(new))
    assert result.exit_code == 2 and "error: give the output once" in result.output
    result = _render_walls()
    assert result.exit_code == 2 and "error: render needs an output: -o/--out OUT" in result.output


def test_render_vertical_fov_and_its_deprecated_vfov_spelling(tmp_path):
    from alvimg.conventions import Projection
    from alvimg.dataset import load_dataset

    strip = ["--projection", "cylindrical"]
    result = _render_walls(*strip, "--vertical-fov", "-30", "30", "-o", str(tmp_path / "new"))
    assert result.exit_code == 0 and "warning" not in result.output, result.output
    result = _render_walls(*strip, "--vfov", "-30", "30", "-o", str(tmp_path / "old"))
    assert result.exit_code == 0, result.output
    assert "warning: --vfov LO HI is deprecated; use --vertical-fov LO HI" in result.output
    for name in ("new", "old"):
        assert load_dataset(tmp_path / name).projection == Projection("cylindrical", (-30, 30))
    # Without one, a cylinder gets the library's default extent.
    assert _render_walls(*strip, "-o", str(tmp_path / "default")).exit_code == 0
    default = load_dataset(tmp_path / "default").projection
    assert default == Projection("cylindrical", (-45.0, 45.0))
    result = _render_walls("--vertical-fov", "-30", "30", "--vfov", "-20", "20", "-o", "x")
    assert result.exit_code == 2 and "give the vertical field of view once" in result.output


def test_render_and_export_options_are_settings_fields_with_the_library_defaults():
    import dataclasses

    from alvimg.cli.export import export_cmd
    from alvimg.cli.render import render
    from alvimg.logs.bags import ExportSettings
    from alvimg.render import (
        CaptureSettings,
        ConditionSettings,
        MeshSettings,
        OfficeSettings,
        RenderSettings,
        WallsSettings,
    )

    def defaults(*classes):
        """Field defaults; a name in several classes is the first's (camera_height, seed)."""
        out = {}
        for cls in classes:
            instance = cls(**({"path": "m.glb"} if cls is MeshSettings else {}))
            for f in dataclasses.fields(cls):
                out.setdefault(f.name, getattr(instance, f.name))
        out["projection"] = RenderSettings().projection.kind  # --projection gives its kind
        return out

    common = (CaptureSettings, ConditionSettings, RenderSettings)
    checked = 0
    for command, classes in (
        (render.commands["walls"], (*common, WallsSettings)),
        (render.commands["office"], (*common, OfficeSettings)),
        (render.commands["mesh"], (*common, MeshSettings)),
        (export_cmd, (ExportSettings,)),
    ):
        library = defaults(*classes)
        for param in command.params:
            if isinstance(param, click.Option) and param.name in library:
                default = param.default
                want = library[param.name]
                if isinstance(want, tuple) and default is not None:
                    default = tuple(default)
                assert default == want, (command.name, param.name)
                assert param.show_default or want is None, (command.name, param.name)
                checked += 1
    assert checked >= 60
