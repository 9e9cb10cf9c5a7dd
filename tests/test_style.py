"""The code stays as ``ruff format`` writes it and ``ruff check`` passes (run by ``.ci/run``
through the test suite, so the README's one test command covers lint too)."""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

ruff = shutil.which("ruff")


@pytest.mark.skipif(ruff is None, reason="ruff is installed by the [dev] extra")
@pytest.mark.parametrize("args", [["format", "--check"], ["check"]], ids=["format", "check"])
def test_ruff_clean(args):
    result = subprocess.run(
        [ruff, *args, "."], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stdout + result.stderr
