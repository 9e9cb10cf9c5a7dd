"""Every console example in README.md runs as written and prints what the README shows.

The ```console blocks are run in order, in a temporary copy of the repository (tracked and
untracked, not ignored, files; the shared test data beside it where it exists, as CI lays it),
each ``$ `` line with bash from the copy's root and ``alvimg`` resolving to the copy's code.
What a command prints (stdout and stderr, as a user sees them) must equal the lines under it
in structure exactly: the same lines, the same words and punctuation, the same count of numbers
in the same places. Numbers are compared within a stated tolerance (:data:`INT_TOLERANCE`,
:data:`DECIMAL_ULPS`, :data:`RELATIVE_TOLERANCE`), because what SIFT (OpenCV's SIMD paths),
COLMAP and BLAS compute differs in the last digits from one CPU to the next: an answer that
moves 5.1 -> 5.2 deg, or an alignment count 62 -> 64, on another machine is the same behaviour,
while 5.1 -> 6.0 deg is not. Durations (``3.0 s``, ``0.41s``) may differ freely, since the
machine's speed is not the code's behaviour, and a line ``...`` stands for any lines. A
```python block followed by a ```text block is run with python at its place in that order,
and must print the text block.
"""

from __future__ import annotations

import os
import re
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from shared_data import SHARED

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

DURATION = re.compile(r"\b\d+(?:\.\d+)?( ?)s\b")
ELLIPSIS = "..."
# A number in printed output: optional sign, digits, optional decimals (not part of a word, so
# ids such as x03_y02 or 512x256 stay text). Each one printed may differ from the README's by
# at most max(tolerance floor, RELATIVE_TOLERANCE * |README's value|), where the floor is
# INT_TOLERANCE for an integer and DECIMAL_ULPS units of its last shown digit for a decimal.
NUMBER = re.compile(r"(?<![\w.])[-+]?\d+(?:\.\d+)?(?![\w.])")
INT_TOLERANCE = 2  # counts that follow matching (inliers, compass-guided pairs) move by a few
DECIMAL_ULPS = 3  # 5.1 deg may print as 4.8-5.4, 0.98 as 0.95-1.01
RELATIVE_TOLERANCE = 0.05


def fenced_blocks(markdown: str) -> list[tuple[str, list[str]]]:
    """Every fenced block as (language, lines), in order."""
    blocks, lang, lines = [], None, []
    for line in markdown.splitlines():
        if lang is None and line.startswith("```"):
            lang, lines = line[3:].strip(), []
        elif lang is not None and line.strip() == "```":
            blocks.append((lang, lines))
            lang = None
        elif lang is not None:
            lines.append(line)
    return blocks


def console_blocks(markdown: str) -> list[list[tuple[str, list[str]]]]:
    """The README's runnable examples: per block, (command, expected output lines) in order.

    A ```console block gives one command per ``$ `` line; a ```python block followed by a
    ```text block gives one ``python`` command whose output is the text block.
    """
    fenced = fenced_blocks(markdown)
    blocks = []
    for k, (lang, lines) in enumerate(fenced):
        if lang == "console":
            block: list[tuple[str, list[str]]] = []
            for line in lines:
                if line.startswith("$ "):
                    block.append((line[2:], []))
                elif block:
                    block[-1][1].append(line)
                else:
                    raise ValueError(f"README.md: console output before any command: {line!r}")
            blocks.append(block)
        elif lang == "python" and k + 1 < len(fenced) and fenced[k + 1][0] == "text":
            code = "\n".join(lines)
            blocks.append([(f"python - <<'README_PY'\n{code}\nREADME_PY", fenced[k + 1][1])])
    return blocks


def normalise(line: str) -> str:
    return DURATION.sub(r"<t>\1s", line.rstrip())


def number_tolerance(text: str) -> float:
    """How far a printed number may lie from the README's ``text`` (see :data:`NUMBER`)."""
    value = abs(float(text))
    decimals = len(text.split(".")[1]) if "." in text else 0
    floor = DECIMAL_ULPS * 10.0**-decimals if decimals else INT_TOLERANCE
    return max(floor, RELATIVE_TOLERANCE * value) + 1e-9


def line_matches(expected: str, actual: str) -> bool:
    """One line: the same text between the numbers, and each number within its tolerance.

    A number keeps its form: an integer in the README must print as an integer, a decimal with
    as many decimals (the format is the code's, exact on every machine).
    """
    if expected == actual:
        return True
    exp_text, act_text = NUMBER.split(expected), NUMBER.split(actual)
    if exp_text != act_text:
        return False
    for e, a in zip(NUMBER.findall(expected), NUMBER.findall(actual), strict=True):
        same_form = ("." in e) == ("." in a) and len(e.partition(".")[2]) == len(
            a.partition(".")[2]
        )
        if not same_form or abs(float(a) - float(e)) > number_tolerance(e):
            return False
    return True


def output_matches(expected: list[str], actual: list[str]) -> bool:
    """``actual`` matches ``expected`` line for line (:func:`line_matches`), ``...`` matching
    any run of lines."""
    exp = [normalise(x) for x in expected]
    act = [normalise(x) for x in actual]

    def match(i: int, j: int) -> bool:
        if i == len(exp):
            return j == len(act)
        if exp[i] == ELLIPSIS:
            return any(match(i + 1, k) for k in range(j, len(act) + 1))
        return j < len(act) and line_matches(exp[i], act[j]) and match(i + 1, j + 1)

    return match(0, 0)


def test_parser_and_matcher_know_their_rules():
    blocks = console_blocks("```console\n$ a\nx 1.5 s\n...\nz\n$ b\n```\n")
    assert blocks == [[("a", ["x 1.5 s", "...", "z"]), ("b", [])]]
    py = console_blocks("```python\nprint(1)\n```\n\n```text\n1\n```\n```python\nx=2\n```\n")
    assert py == [[("python - <<'README_PY'\nprint(1)\nREADME_PY", ["1"])]]
    assert output_matches(["x 1.5 s", "...", "z"], ["x 12.25 s", "y", "y", "z"])
    assert output_matches(["took 0.41s"], ["took 3s"])
    assert not output_matches(["a"], ["a", "b"])
    # Numbers within their tolerance, structure exact.
    assert output_matches(["AAE 4.8°"], ["AAE 4.9°"])
    assert not output_matches(["AAE 4.8°"], ["AAE 5.2°"])
    assert not output_matches(["AAE 4.8°"], ["AAE 4.80°"])  # the format is exact
    assert not output_matches(["AAE 4.8°"], ["AAE 4.8 deg"])
    assert not output_matches(
        ["62 essential, 10 compass-guided"], ["62 essential 10 compass-guided"]
    )
    assert output_matches(["x03_y02 512x256 9 frames"], ["x03_y02 512x256 9 frames"])
    assert not output_matches(["x03_y02"], ["x03_y03"])  # ids are text, not numbers


def _perturbed(line: str, factor: float, only: int | None = None) -> str:
    """``line`` with every number (or the ``only``-th) moved by ``factor`` times its
    tolerance, in its own format."""
    seen = iter(range(1 << 30))

    def move(m: re.Match) -> str:
        text = m.group(0)
        if only is not None and next(seen) != only:
            return text
        decimals = len(text.partition(".")[2])
        moved = float(text) + factor * (number_tolerance(text) - 1e-9)
        return f"{moved:.{decimals}f}"

    return NUMBER.sub(move, line)


def test_readme_comparison_allows_machine_digits_and_nothing_more():
    """The comparison that the README test uses, on the README's own expected outputs: every
    number moved within its tolerance still matches; any one number moved beyond it fails."""
    blocks = console_blocks(README.read_text(encoding="utf-8"))
    checked = 0
    for block in blocks:
        for _, expected in block:
            for k, line in enumerate(expected):
                if line == ELLIPSIS or not NUMBER.search(normalise(line)):
                    continue
                line = normalise(line)
                for factor in (0.9, -0.9):
                    within = [*expected[:k], _perturbed(line, factor), *expected[k + 1 :]]
                    assert output_matches(expected, within), (line, within[k])
                for n in range(len(NUMBER.findall(line))):
                    for factor in (2.5, -2.5):
                        beyond = [*expected[:k], _perturbed(line, factor, n), *expected[k + 1 :]]
                        assert not output_matches(expected, beyond), (line, beyond[k])
                checked += 1
    assert checked >= 20, f"only {checked} README lines with numbers"


def _copy_of_repository(dest: Path) -> Path:
    listed = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        check=True,
    ).stdout.split(b"\0")
    clone = dest / "alvimg"
    for rel in filter(None, (p.decode() for p in listed)):
        src = ROOT / rel
        if src.is_file():
            (clone / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, clone / rel)
    if SHARED.is_dir():
        (dest / "shared").symlink_to(SHARED.resolve())
    bin_dir = dest / "bin"
    bin_dir.mkdir()
    # `alvimg` runs the copy's code (python -m puts the working directory, the copy, first).
    (bin_dir / "alvimg").write_text(f'#!/bin/sh\nexec "{sys.executable}" -m alvimg "$@"\n')
    (bin_dir / "alvimg").chmod(0o755)
    return clone


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


@pytest.mark.slow
def test_readme_console_examples_run_as_written(tmp_path):
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs the git checkout to copy")
    blocks = console_blocks(README.read_text(encoding="utf-8"))
    assert blocks, "README.md has no console examples"
    clone = _copy_of_repository(tmp_path)
    env = {
        **os.environ,
        "PATH": f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}",
        "COLUMNS": "100",
        # `python tools/...` imports the copy's alvimg too, installed or not.
        "PYTHONPATH": os.pathsep.join(filter(None, [str(clone), os.environ.get("PYTHONPATH")])),
    }
    env.pop("ALVIMG_SHARED", None)
    failures = []
    for block in blocks:
        for command, expected in block:
            t0, cpu0 = time.perf_counter(), _children_cpu_s()
            proc = subprocess.run(
                ["bash", "-c", command],
                cwd=clone,
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                timeout=600,
                check=False,
            )
            wall, cpu = time.perf_counter() - t0, _children_cpu_s() - cpu0
            print(f"{wall:6.1f} s ({cpu:5.1f} s CPU)  $ {command.splitlines()[0][:80]}")
            actual = proc.stdout.splitlines()
            if proc.returncode != 0:
                failures.append(f"$ {command}\nexit {proc.returncode}\n{proc.stdout}")
            elif not output_matches(expected, actual):
                failures.append(
                    f"$ {command}\n--- README shows\n"
                    + "\n".join(expected)
                    + "\n--- printed\n"
                    + proc.stdout
                )
    assert not failures, "\n\n".join(failures)
