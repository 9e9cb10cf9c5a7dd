"""The command group itself: version, help, error handling."""

import subprocess
import sys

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
    # (parallel_map and the features/matching pool both come from utils.process_pool).
    code = (
        "import cv2, numpy as np\n"
        "from alvimg.features import worker_pool\n"
        "from alvimg.utils import parallel_map\n"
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
