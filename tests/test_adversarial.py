"""An adversarial user's corpus (issue 11), run through the CLI: every case gives the correct
result or one ``error:`` line with exit status 2; nothing is lost, and nothing damaged or stale
is trusted after a fault.

Truth comes from rendered scenes (exact poses): a rerun after a change must equal a fresh run
into a new folder, byte for byte.
"""

from __future__ import annotations

import csv
import io
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from alvimg.cli import cli

render = pytest.importorskip("alvimg.render")

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------
# Fixtures and helpers
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny(office_dataset):
    """A 2 x 2 grid (0.5 m) of 256 x 128 office panoramas: the cheapest dataset to score.

    The session's shared render (conftest; test_bad_input scores the same grid): tests that
    change it work on a copy.
    """
    return office_dataset(nx=2, ny=2)


def copy(src, tmp_path, name="ds"):
    root = tmp_path / name
    shutil.copytree(src, root)
    return root


def run(*args, ok=(0, 2)):
    """The CLI in this process; returns (exit code, output). Never a traceback."""
    result = CliRunner().invoke(cli, [str(a) for a in args])
    text = result.output
    assert "Traceback" not in text, text
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise result.exception
    assert result.exit_code in ok, text
    return result.exit_code, text


def evaluate(root, out, *extra):
    # Each output folder with a cache of its own, so that a new folder is a fresh run.
    cache = Path(out) / ".alvimg_cache"
    return run(
        "evaluate", root, "-o", out, "--cache", cache, "--workers", "1", "--no-figures", *extra
    )


def one_error(code, text, *needles):
    """Exit 2 and exactly one ``error:`` line, containing every needle."""
    assert code == 2, text
    errors = [line for line in text.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, text
    for needle in needles:
        assert needle in errors[0], errors[0]
    return errors[0]


def metrics(out):
    return json.loads((Path(out) / "metrics.json").read_text())


def pairs_rows(out):
    return list(csv.DictReader(io.StringIO((Path(out) / "pairs.csv").read_text())))


def same_as_fresh(root, out, tmp_path, *extra) -> str:
    """Rerun into ``out`` (which holds an earlier run's caches) and into a new folder; the
    two pairs.csv must be identical. Returns the rerun's pairs.csv text."""
    evaluate(root, out, *extra)
    fresh = tmp_path / "fresh"
    evaluate(root, fresh, *extra)
    text = (Path(out) / "pairs.csv").read_text()
    assert text == (fresh / "pairs.csv").read_text()
    return text


def edit_csv(root, fn):
    rows = list(csv.DictReader(io.StringIO((root / "captures.csv").read_text())))
    rows = fn(rows)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    (root / "captures.csv").write_text(buf.getvalue())


def image(root, name="x00_y00"):
    return root / "images" / f"{name}.jpg"


# ---------------------------------------------------------------------------------------------
# 1-3, bit flips: caches keyed on content, verified before trust
# ---------------------------------------------------------------------------------------------
def _blur(root):
    p = image(root, "x01_y00")
    cv2.imwrite(str(p), cv2.GaussianBlur(cv2.imread(str(p)), (0, 0), 2.5))


def _new_fov(root):
    meta = json.loads((root / "dataset.json").read_text())
    meta["vertical_fov_deg"] = [-80.0, 80.0]  # same image size, other bearings
    (root / "dataset.json").write_text(json.dumps(meta))


def _shuffle_image_contents(root):
    """Two captures' images swapped: same paths, sizes and (reset) times, other content."""
    a, b = image(root, "x00_y00"), image(root, "x01_y01")
    st = a.stat()
    data_a, data_b = a.read_bytes(), b.read_bytes()
    a.write_bytes(data_b)
    b.write_bytes(data_a)
    os.utime(a, ns=(st.st_atime_ns, st.st_mtime_ns))


CHANGED_INPUT = {
    "image blurred in place": _blur,
    "vertical_fov_deg changed": _new_fov,
    "image contents swapped, mtime kept": _shuffle_image_contents,
}


@pytest.mark.parametrize("case", list(CHANGED_INPUT))
def test_changed_input_is_never_served_a_stale_cache(tiny, tmp_path, case):
    root = copy(tiny, tmp_path)
    evaluate(root, tmp_path / "out")
    before = (tmp_path / "out" / "pairs.csv").read_text()
    CHANGED_INPUT[case](root)
    assert same_as_fresh(root, tmp_path / "out", tmp_path) != before  # the change matters


def test_mask_contents_are_part_of_the_feature_key(tiny, tmp_path):
    root = copy(tiny, tmp_path)
    mask = tmp_path / "mask.png"
    keep = np.full((128, 256), 255, np.uint8)
    cv2.imwrite(str(mask), keep)
    evaluate(root, tmp_path / "out", "--mask", mask)
    before = pairs_rows(tmp_path / "out")
    keep[:, 64:192] = 0  # same file name, half the panorama masked now
    cv2.imwrite(str(mask), keep)
    same_as_fresh(root, tmp_path / "out", tmp_path, "--mask", mask)
    after = pairs_rows(tmp_path / "out")
    assert sum(int(r["n_features_home"]) for r in after) < sum(
        int(r["n_features_home"]) for r in before
    )


def _flip_a_bit(path: Path, where: float = 0.5):
    data = bytearray(path.read_bytes())
    data[int(len(data) * where)] ^= 0x10
    path.write_bytes(bytes(data))


DAMAGED_CACHE = {
    "feature file bit-flipped": ("features-*/*.npz", _flip_a_bit),
    "feature file truncated": ("features-*/*.npz", lambda p: p.write_bytes(p.read_bytes()[:300])),
    "pair row bit-flipped": ("pairs-*/*.npz", _flip_a_bit),
    "pair row truncated": ("pairs-*/*.npz", lambda p: p.write_bytes(p.read_bytes()[:100])),
}


@pytest.mark.parametrize("case", list(DAMAGED_CACHE))
def test_damaged_cache_files_are_recomputed(tiny, tmp_path, case):
    root = copy(tiny, tmp_path)
    evaluate(root, tmp_path / "out")
    pattern, damage = DAMAGED_CACHE[case]
    files = sorted((tmp_path / "out" / ".alvimg_cache").glob(pattern))
    assert files
    before = (tmp_path / "out" / "pairs.csv").read_text()
    for p in files[:3]:
        damage(p)
    assert same_as_fresh(root, tmp_path / "out", tmp_path) == before


def test_pair_cache_checks_match_indices(tiny, tmp_path):
    """A cached pair whose keypoint indices do not fit the current features is not served."""
    from alvimg.dataset import load_dataset
    from alvimg.evaluate import EvaluateSettings
    from alvimg.features import plan_dataset_features
    from alvimg.geometry.estimate import estimate_rotation
    from alvimg.pairs.cache import PairCache, pairs_dir
    from alvimg.pairs.verify import PairMatches

    ds = load_dataset(tiny)
    s = EvaluateSettings()
    keys = plan_dataset_features(ds, s.features, tmp_path / "c").keys
    cache = PairCache(ds, pairs_dir(tmp_path / "c", s.features, s.matching, s.alignment), keys)
    m = np.array([[0, 5], [3, 900]])
    b = np.array([[0.0, 1, 0], [1, 0, 0]])
    est = estimate_rotation(b, b)
    cache.add(0, 1, PairMatches(m, np.ones(2, bool), est))
    cache.flush()
    again = PairCache(ds, cache.pdir, keys)
    assert again.get(0, 1, 10, 1000) is not None
    assert again.get(0, 1, 10, 900) is None  # index 900 in a 900-keypoint image
    assert again.get(0, 1, 3, 1000) is None
    changed = {**keys, 1: "another image"}
    assert PairCache(ds, cache.pdir, changed).get(0, 1, 10, 1000) is None


# ---------------------------------------------------------------------------------------------
# 7: home with no features, a transparent snapshot, JSON without NaN; 10: absurd headings
# ---------------------------------------------------------------------------------------------
def _black(path):
    cv2.imwrite(str(path), np.zeros((128, 256), np.uint8))


def _transparent(path, src):
    rgba = np.zeros((128, 256, 4), np.uint8)
    rgba[..., :3] = cv2.imread(str(src))
    cv2.imwrite(str(path), rgba)  # alpha 0 everywhere: nothing may be used


@pytest.mark.parametrize("which", ["black snapshot", "transparent snapshot", "black current"])
@pytest.mark.parametrize("as_json", [False, True])
def test_home_without_features_says_no_direction(tiny, tmp_path, which, as_json):
    good = image(tiny, "x01_y01")
    bad = tmp_path / "bad.png"
    if which == "transparent snapshot":
        _transparent(bad, good)
    else:
        _black(bad)
    snapshot, current = (good, bad) if which == "black current" else (bad, good)
    args = ["home", snapshot, current, "--heading", "10", "--home-heading", "0"]
    code, text = run(*args, *(["--json"] if as_json else []))
    assert code == 0, text
    out = [line for line in text.splitlines() if not line.startswith(("WARNING", "INFO"))]
    assert len(out) == 1
    if as_json:
        result = json.loads(out[0], parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
        assert result["bearing_world_deg"] is None and result["bearing_robot_deg"] is None
        assert "no keypoints" in result["no_direction"]
    else:
        assert out[0].startswith("home: no direction (no keypoints in the")
        assert " deg" not in out[0]


@pytest.mark.parametrize(
    "option, value",
    [("--heading", "1e308"), ("--heading", "nan"), ("--home-heading", "-inf")],
)
def test_home_refuses_absurd_headings(tiny, option, value):
    a, b = image(tiny, "x01_y01"), image(tiny, "x00_y00")
    heading = ["--heading", "10", "--home-heading", "0"]
    heading[heading.index(option) + 1] = value
    one_error(*run("home", a, b, *heading), option, "finite number in [-100000, 100000] (degrees)")


def test_home_compass_alignment_prints_no_inlier_count(tiny):
    a, b = image(tiny, "x01_y01"), image(tiny, "x00_y00")
    code, text = run("home", a, b, "--heading", "10", "--home-heading", "0")
    assert code == 0 and "align compass" in text and "inliers" not in text, text
    code, text = run("home", a, b, "--align", "features")
    assert code == 0 and "inliers)" in text, text


# ---------------------------------------------------------------------------------------------
# 8: a JPEG cut in half with an end marker is a bad image; 11: mixed image sizes
# ---------------------------------------------------------------------------------------------
def test_jpeg_with_decoder_warnings_is_a_bad_image(tiny, tmp_path):
    root = copy(tiny, tmp_path)
    p = image(root)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2] + b"\xff\xd9")  # structurally complete, data missing
    code, text = evaluate(root, tmp_path / "out")
    assert code == 0, text
    warning = next(line for line in text.splitlines() if "damaged JPEG data" in line)
    assert warning.startswith("WARNING") and "x00_y00.jpg" in warning
    assert metrics(tmp_path / "out")["dataset"]["n_used"] == 3


def test_one_larger_image_is_warned_and_scales_normalised(tiny, tmp_path):
    root = copy(tiny, tmp_path)
    evaluate(root, tmp_path / "uniform")
    p = image(root)
    cv2.imwrite(str(p), cv2.resize(cv2.imread(str(p)), (512, 256), interpolation=cv2.INTER_CUBIC))
    code, text = evaluate(root, tmp_path / "out")
    assert code == 0 and "differ in size" in text and "x00_y00 (512x256)" in text, text
    uniform = metrics(tmp_path / "uniform")["methods"]["hiss"]["aae_deg"]
    mixed = metrics(tmp_path / "out")["methods"]["hiss"]["aae_deg"]
    # Unnormalised, HiSS read the big image as near everything: 10.1 -> 74.7 deg measured
    # here (14.0 -> 38.8 on a 3 x 3 grid); normalised 9.8.
    assert mixed < uniform + 3.0, (mixed, uniform)


# ---------------------------------------------------------------------------------------------
# 9: captures at one position; 10: --rr-* ranges and absurd headings in captures.csv
# ---------------------------------------------------------------------------------------------
def test_two_captures_at_one_position_are_not_scored_against_each_other(tiny, tmp_path):
    root = copy(tiny, tmp_path)
    shutil.copy(image(root, "x00_y00"), image(root, "twin"))
    twin = {"id": "twin", "image": "images/twin.jpg"}
    edit_csv(root, lambda rows: rows + [{**rows[0], **twin}])
    code, text = evaluate(root, tmp_path / "out")
    assert code == 0, text
    m = metrics(tmp_path / "out")
    assert any("left out 2 of 20 pair(s)" in w and "share one position" in w for w in m["warnings"])
    pairs = {(r["home"], r["current"]) for r in pairs_rows(tmp_path / "out")}
    assert ("twin", "x00_y00") not in pairs and ("x00_y00", "twin") not in pairs
    assert ("twin", "x01_y01") in pairs
    assert m["methods"]["alv_matched"]["n_pairs"] == 18
    assert np.isfinite(m["methods"]["alv_matched"]["rr"])


def test_every_capture_at_one_position_is_one_error(tiny, tmp_path):
    root = copy(tiny, tmp_path)
    edit_csv(root, lambda rows: [{**r, "x": "1.0", "y": "2.0"} for r in rows])
    one_error(*evaluate(root, tmp_path / "out"), "no pair of usable captures at two")


@pytest.mark.parametrize(
    "option, value", [("--rr-step", "-1"), ("--rr-radius", "-0.5"), ("--rr-limit", "0")]
)
def test_return_ratio_options_are_range_checked(tiny, tmp_path, option, value):
    one_error(*evaluate(tiny, tmp_path / "out", option, value), option, "must be a finite")


@pytest.mark.parametrize("column, value", [("heading", "1e300"), ("x", "-1e30")])
def test_absurd_values_in_captures_csv_are_one_error(tiny, tmp_path, column, value):
    root = copy(tiny, tmp_path)
    edit_csv(root, lambda rows: [{**rows[0], column: value}] + rows[1:])
    one_error(*evaluate(root, tmp_path / "out"), "captures.csv: line 2", "out of range")


# ---------------------------------------------------------------------------------------------
# 12: captures with unknown positions are left out with a warning
# ---------------------------------------------------------------------------------------------
def _poses_file(root, tmp_path, fn):
    rows = list(csv.DictReader(io.StringIO((root / "captures.csv").read_text())))
    lines = ["id,x,y,z,heading,registered"]
    for r in rows:
        lines.append(f"{r['id']},{r['x']},{r['y']},{r['z']},{r['heading_true']},1")
    path = tmp_path / "poses.csv"
    path.write_text("\n".join(fn(lines)) + "\n")
    return path


def _empty_x(root, tmp_path):
    edit_csv(root, lambda rows: [{**rows[0], "x": ""}] + rows[1:])
    return []


UNKNOWN_POSITION = {
    "empty x cell": _empty_x,
    "registered=0 row": lambda root, tmp: [
        "--poses",
        _poses_file(root, tmp, lambda ls: [ls[0], ls[1].rsplit(",", 1)[0] + ",0"] + ls[2:]),
    ],
    "registered=0 row, empty cells": lambda root, tmp: [
        "--poses",
        _poses_file(root, tmp, lambda ls: [ls[0], "x00_y00,,,,,0"] + ls[2:]),
    ],
    "row missing from the poses file": lambda root, tmp: [
        "--poses",
        _poses_file(root, tmp, lambda ls: [ls[0]] + ls[2:]),
    ],
}


@pytest.mark.parametrize("case", list(UNKNOWN_POSITION))
def test_unknown_positions_are_left_out_with_a_warning(tiny, tmp_path, case):
    root = copy(tiny, tmp_path)
    extra = UNKNOWN_POSITION[case](root, tmp_path)
    code, text = evaluate(root, tmp_path / "out", *extra)
    assert code == 0, text
    assert "x00_y00" in next(line for line in text.splitlines() if line.startswith("WARNING"))
    m = metrics(tmp_path / "out")
    assert m["dataset"]["n_used"] == 3
    assert all(np.isfinite(m["methods"][k]["rr"]) for k in m["methods"])
    assert "x00_y00" not in {r["current"] for r in pairs_rows(tmp_path / "out")}


def test_poses_file_with_a_short_row_is_one_error(tiny, tmp_path):
    root = copy(tiny, tmp_path)
    poses = _poses_file(root, tmp_path, lambda ls: [ls[0], "x00_y00,0.5"] + ls[2:])
    one_error(*evaluate(root, tmp_path / "out", "--poses", poses), "poses.csv: line 2", "fields")


# ---------------------------------------------------------------------------------------------
# Tracebacks where one error line is promised
# ---------------------------------------------------------------------------------------------
def _json_folder(root):
    (root / "dataset.json").unlink()
    (root / "dataset.json").mkdir()


def _deep_json(root):
    (root / "dataset.json").write_text("[" * 100_000 + "]" * 100_000)


FATAL = {
    "dataset.json is a folder": (_json_folder, "dataset.json: not a file"),
    "dataset.json nested 100k deep": (_deep_json, "nested too deeply"),
}


@pytest.mark.parametrize("case", list(FATAL))
def test_fatal_dataset_json_is_one_error(tiny, tmp_path, case):
    root = copy(tiny, tmp_path)
    damage, message = FATAL[case]
    damage(root)
    one_error(*evaluate(root, tmp_path / "out"), message)


def test_out_that_is_a_file_is_one_error(tiny, tmp_path):
    (tmp_path / "out").write_text("my notes")
    one_error(*evaluate(tiny, tmp_path / "out"), "--out", "not a folder")
    assert (tmp_path / "out").read_text() == "my notes"


@pytest.mark.parametrize(
    "args, needle",
    [
        (["evaluate", "--nope"], "No such option"),
        (["evaluate"], "Missing argument"),
        (["evaluate", "x", "--align", "sideways"], "Invalid value for '--align'"),
        (["home", "/no/such.png", "/no/such.png"], "does not exist"),
        (["nosuchcommand"], "No such command"),
    ],
)
def test_click_usage_errors_are_one_line(args, needle):
    code, text = run(*args)
    line = one_error(code, text, needle)
    assert text.strip() == line  # no Usage/Try lines


def _mount(tmp_path, options):
    point = tmp_path / "mnt"
    point.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(point)], capture_output=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.decode().strip()})")
    return point


@pytest.fixture
def tiny_disk(tmp_path):
    point = _mount(tmp_path, "size=64k")
    yield point
    subprocess.run(["umount", str(point)], check=False)


@pytest.fixture
def read_only_disk(tmp_path):
    point = _mount(tmp_path, "size=1m,ro")
    yield point
    subprocess.run(["umount", str(point)], check=False)


def test_full_disk_is_one_error_naming_the_file(tiny, tiny_disk):
    code, text = evaluate(tiny, tiny_disk / "out")
    one_error(code, text, str(tiny_disk / "out"), "No space left on device")
    leftovers = [p for p in tiny_disk.rglob("*") if ".alvtmp" in p.name]
    assert not leftovers  # no half-written file stays behind


FULL_DISK_COMMANDS = {
    "poses": lambda ds, out: ("poses", ds, "-o", out),
    "render": lambda ds, out: ("render", "walls", "-o", out, "--width", "64", "--nx", "2"),
    "replay": lambda ds, out: ("replay", ds, "-o", out, "-j", "1"),
    "export": lambda ds, out: ("export", ds, "-o", out / "run.mcap"),
    "simulate": lambda ds, out: ("simulate", "-o", out, "--runs", "1", "--worlds", "1"),
}


@pytest.mark.parametrize("command", list(FULL_DISK_COMMANDS))
def test_full_disk_is_one_no_space_line_in_every_command(tiny, tiny_disk, command):
    if command == "poses":
        pytest.importorskip("pycolmap")
    if command == "export":
        pytest.importorskip("rosbags")
    out = tiny_disk / "out"
    if command == "export":
        out.mkdir()
    one_error(*run(*FULL_DISK_COMMANDS[command](tiny, out)), "No space left on device")
    fds = Path("/proc/self/fd")
    if fds.is_dir():  # nothing left open on the full disk (it could not be unmounted)
        targets = []
        for fd in fds.iterdir():
            try:
                targets.append(os.readlink(fd))
            except OSError:
                continue
        assert not [t for t in targets if t.startswith(str(tiny_disk))], targets


def test_read_only_out_is_one_error(tiny, read_only_disk):
    one_error(*evaluate(tiny, read_only_disk / "out"), str(read_only_disk), "Read-only")


def test_file_size_limit_is_one_error(tiny, tmp_path):
    """``ulimit -f``: writes fail with EFBIG (Python ignores SIGXFSZ)."""

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    cmd = [sys.executable, "-m", "alvimg", "evaluate", str(tiny), "-o", str(tmp_path / "out")]
    done = subprocess.run(
        [*cmd, "--workers", "1", "--no-figures"],
        capture_output=True,
        text=True,
        cwd=REPO,
        preexec_fn=limit,
        timeout=120,
    )
    one_error(done.returncode, done.stdout + done.stderr, "File too large")
    assert "Traceback" not in done.stderr


# ---------------------------------------------------------------------------------------------
# Memory: a 16000 x 8000 panorama
# ---------------------------------------------------------------------------------------------
def test_huge_panorama_is_read_at_the_working_size_with_bounded_memory(tiny, tmp_path):
    grey = cv2.imread(str(image(tiny, "x01_y01")), cv2.IMREAD_GRAYSCALE)
    big = cv2.resize(grey, (16000, 8000), interpolation=cv2.INTER_LINEAR)
    cv2.imwrite(str(tmp_path / "big.jpg"), big, [cv2.IMWRITE_JPEG_QUALITY, 80])
    del big
    code = (
        "import resource, subprocess, sys; "
        "p = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
        "print(p.returncode); print(p.stdout.strip()); print(p.stderr.strip()[-500:]); "
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)"
    )
    snapshot = tmp_path / "big.jpg"
    current = image(tiny, "x00_y00")
    # A working width of 1536 keeps the test fast; the default (3072) peaks at 1.3 GB.
    home = [sys.executable, "-m", "alvimg", "home", snapshot, current, "--max-width", "1536"]
    done = subprocess.run(
        [sys.executable, "-c", code, *home],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=180,
    )
    rc, out, *_, peak_kb = done.stdout.strip().splitlines()
    assert rc == "0", done.stdout
    assert out.startswith("home ") and "° (robot)" in out, done.stdout
    assert int(peak_kb) < 2_000_000, f"peak RSS {int(peak_kb) / 1e6:.2f} GB"


def test_image_above_the_pixel_limit_is_refused_from_its_header(tmp_path):
    # A PNG header claiming 30000 x 30000 pixels: refused before any decoding.
    import struct
    import zlib

    from alvimg.errors import DatasetError
    from alvimg.loading import read_image

    ihdr = struct.pack(">IIBBBBB", 30000, 30000, 8, 0, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    png = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + chunk
    png += struct.pack(">I", zlib.crc32(chunk)) + b"\x00\x00\x00\x00IEND\xaeB`\x82"
    (tmp_path / "huge.png").write_bytes(png)
    with pytest.raises(DatasetError, match="huge.png: image .*too large"):
        read_image(tmp_path / "huge.png")


# ---------------------------------------------------------------------------------------------
# Logs and importers
# ---------------------------------------------------------------------------------------------
def _euroc(root, frames, n=3):
    mav = root / "mav0"
    (mav / "cam0" / "data").mkdir(parents=True)
    lines = ["#timestamp [ns],filename"]
    for i in range(n):
        cv2.imwrite(str(mav / "cam0" / "data" / f"{i}.png"), frames[i % len(frames)])
        lines.append(f"{1000 + i * 50_000_000},{i}.png")
    (mav / "cam0" / "data.csv").write_text("\n".join(lines) + "\n")


def test_pinhole_frames_are_refused_at_import(tmp_path):
    rng = np.random.default_rng(0)
    _euroc(tmp_path / "seq", [rng.integers(0, 255, (480, 752), np.uint8)])
    code, text = run("import", tmp_path / "seq", tmp_path / "out")
    one_error(code, text, "752x480", "not a panorama", "--vertical-fov")
    assert not (tmp_path / "out").exists()  # nothing half-made stays behind
    # The same log with its real projection given is imported.
    code, text = run(
        "import", tmp_path / "seq", tmp_path / "out", "--projection", "cylindrical",
        "--vertical-fov", "-30", "30",
    )  # fmt: skip
    assert code == 0 and "3 frames" in text, text


def _bob_route(root, size=(720, 150), metadata_extra=""):
    """A bob_robotics route: headings written as bob's RouteContinuous computes them."""
    root.mkdir()
    (root / "database_metadata.yaml").write_text(
        "%YAML:1.0\n---\nmetadata:\n   type: route\n   camera:\n      name: opengl\n"
        f"      resolution: [ {size[0]}, {size[1]} ]\n      isPanoramic: 0\n"
        f"   needsUnwrapping: 0\n{metadata_extra}"
    )
    xy_mm = np.array([[0, 0], [300, 0], [300, 400], [0, 800], [-500, 800]], float)
    lines = ["X [mm], Y [mm], Z [mm], Heading [degrees], Filename"]
    rng = np.random.default_rng(1)
    for i in range(len(xy_mm) - 1):
        d = xy_mm[i + 1] - xy_mm[i]
        # bob: heading = 90 deg + atan2(y0 - y1, x1 - x0), the segment's direction
        bob_heading = 90.0 + np.rad2deg(np.arctan2(-d[1], d[0]))
        name = f"image_{i:05d}.png"
        cv2.imwrite(str(root / name), rng.integers(0, 255, (size[1], size[0], 3), np.uint8))
        lines.append(f"{xy_mm[i, 0]:g}, {xy_mm[i, 1]:g}, 10, {bob_heading:.6f}, {name}")
    (root / "database_entries.csv").write_text("\n".join(lines) + "\n")
    travel = np.rad2deg(np.arctan2(*np.diff(xy_mm, axis=0).T)) % 360  # compass of travel
    return travel


def test_bob_route_headings_are_the_direction_of_travel(tmp_path):
    travel = _bob_route(tmp_path / "db", size=(256, 128))
    code, text = run("import", tmp_path / "db", tmp_path / "out")
    assert code == 0, text
    from alvimg.dataset import load_dataset

    ds = load_dataset(tmp_path / "out")
    np.testing.assert_allclose(ds.heading_deg, travel, atol=1e-4)


def test_bob_strip_needs_its_field_of_view(tmp_path):
    _bob_route(tmp_path / "db")  # 720 x 150, like bob's ant-world routes
    one_error(*run("import", tmp_path / "db", tmp_path / "out"), "720x150", "--vertical-fov")
    code, text = run("import", tmp_path / "db", tmp_path / "out", "--vertical-fov", "-60", "15")
    assert code == 0 and "4 frames" in text, text


def test_bob_raw_camera_images_are_refused(tmp_path):
    root = tmp_path / "db"
    _bob_route(root, size=(256, 128))
    meta = (root / "database_metadata.yaml").read_text()
    (root / "database_metadata.yaml").write_text(meta.replace("needsUnwrapping: 0", ""))
    meta = (root / "database_metadata.yaml").read_text()
    (root / "database_metadata.yaml").write_text(meta.replace("isPanoramic: 0", "isPanoramic: 1"))
    one_error(*run("import", root, tmp_path / "out"), "raw panoramic-camera images")


def test_list_of_a_bag_without_messages_says_so(tmp_path):
    pytest.importorskip("rosbags")
    from alvimg.logs.bags import BagWriter

    with BagWriter(tmp_path / "empty", "sqlite3"):
        pass
    code, text = run("import", tmp_path / "empty", "--list")
    assert code == 0 and "no messages" in text, text


def test_frames_sharing_a_stamp_with_several_poses_get_none(tmp_path):
    """Four frames and four different poses at one stamp: which belongs to which is unknown."""
    root = tmp_path / "tum"
    (root / "rgb").mkdir(parents=True)
    rng = np.random.default_rng(2)
    lines, gt = [], []
    for i in range(4):
        cv2.imwrite(str(root / "rgb" / f"{i}.png"), rng.integers(0, 255, (64, 128), np.uint8))
        lines.append(f"5.0 rgb/{i}.png")
        gt.append(f"5.0 {i} {2 * i} 0 0 0 0 1")
    cv2.imwrite(str(root / "rgb" / "4.png"), rng.integers(0, 255, (64, 128), np.uint8))
    lines.append("9.0 rgb/4.png")
    gt.append("9.0 7 7 0 0 0 0 1")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    code, text = run("import", root, tmp_path / "out")
    assert code == 0 and "several different position samples" in text, text
    from alvimg.dataset import load_dataset

    ds = load_dataset(tmp_path / "out")
    assert np.isnan(ds.x[:4]).all() and ds.x[4] == 7.0


# ---------------------------------------------------------------------------------------------
# kill -9: no orphan workers; stale temporaries cleaned on the next run
# ---------------------------------------------------------------------------------------------
def _alive(pid):
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "\nState:\tZ" not in status  # a zombie has exited


POOL_SCRIPT = """
import sys, time
from alvimg.parallel import process_pool
pool = process_pool(2)  # the pool every stage uses (features, matching, evaluate)
jobs = [pool.submit(time.sleep, 120) for _ in range(2)]  # busy workers
print(" ".join(str(p) for p in pool._processes), flush=True)
time.sleep(120)
"""


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_kill_9_of_the_parent_leaves_no_worker_behind():
    """Busy pool workers exit when their parent is killed with SIGKILL (measured before the
    fix: both still sleeping in their job after the kill)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", POOL_SCRIPT], cwd=REPO, stdout=subprocess.PIPE, text=True
    )
    workers = [int(p) for p in proc.stdout.readline().split()]
    try:
        assert len(workers) == 2
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.monotonic() + 20  # the jobs would run for 120 s
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_alive(w) for w in workers)
    finally:
        for w in workers:
            try:
                os.kill(w, signal.SIGKILL)
            except OSError:
                pass


def test_temporaries_of_a_killed_run_are_cleaned_up(tiny, tmp_path):
    out = tmp_path / "out"
    evaluate(tiny, out)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()  # fmt: skip
    stale = out / ".alvimg_cache" / f".x00_y00.npz.alvtmp{dead}.q1w2e3.npz"
    live = out / f".pairs.csv.alvtmp{os.getppid()}.r4t5y6.csv"  # a running process's file
    stale.write_bytes(b"half")
    live.write_bytes(b"half")
    evaluate(tiny, out)
    assert not stale.exists() and live.exists()


# ---------------------------------------------------------------------------------------------
# Contract: strips of any aspect; wording
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kind, fov, size", [("cylindrical", (-35.0, 35.0), (256, 64)), ("equirectangular", (-60.0, 60.0), (256, 96))]
)  # fmt: skip
def test_strips_of_any_aspect_are_accepted(tmp_path, kind, fov, size):
    from alvimg.conventions import Projection

    root = render.make_test_dataset(
        tmp_path / "ds", "office", 2, 2, projection=Projection(kind, fov)
    )
    for p in (root / "images").iterdir():  # another aspect than square pixels give
        cv2.imwrite(str(p), cv2.resize(cv2.imread(str(p)), size, interpolation=cv2.INTER_AREA))
    code, text = evaluate(root, tmp_path / "out")
    assert code == 0, text
    assert "accepted; rows follow vertical_fov_deg" in text
    assert metrics(tmp_path / "out")["dataset"]["n_used"] == 4


def test_summary_names_heading_true_only_when_present(tiny, tmp_path):
    root = copy(tiny, tmp_path)
    code, text = evaluate(root, tmp_path / "a")
    assert "poses=captures.csv x, y, heading_true" in text
    # No heading_true column, headings declared ground truth: they are the truth used.
    edit_csv(root, lambda rows: [{k: v for k, v in r.items() if k != "heading_true"} for r in rows])
    meta = json.loads((root / "dataset.json").read_text())
    (root / "dataset.json").write_text(json.dumps({**meta, "heading_source": "ground_truth"}))
    code, text = evaluate(root, tmp_path / "b")
    assert code == 0 and "poses=captures.csv x, y, heading (ground truth)" in text, text
    assert "heading_true" not in text


def test_size_message_says_an_equirectangular(tiny, tmp_path):
    root = copy(tiny, tmp_path)
    cv2.imwrite(str(image(root)), np.zeros((100, 256, 3), np.uint8))
    code, text = evaluate(root, tmp_path / "out")
    assert code == 0 and "but an equirectangular panorama" in text, text


def test_long_ids_stay_clear_of_the_colour_bar(tiny, tmp_path, monkeypatch):
    import alvimg.report as report

    root = copy(tiny, tmp_path)
    prefix = "warehouse_route_2024_06_13_session_b_capture_"
    edit_csv(root, lambda rows: [{**r, "id": prefix + r["id"]} for r in rows])
    meta = json.loads((root / "dataset.json").read_text())
    meta["home"] = prefix + meta["home"]
    (root / "dataset.json").write_text(json.dumps(meta))
    overlaps = []
    save = report._save

    def checking_save(fig, path):
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        bars = [ax for ax in fig.axes if ax.get_label() == "<colorbar>"]
        titles = [ax.title.get_window_extent(renderer) for ax in fig.axes if ax.get_title()]
        for k, title in enumerate(titles):
            others = titles[k + 1 :] + [bar.get_window_extent(renderer) for bar in bars]
            if any(title.overlaps(other) for other in others):
                overlaps.append(Path(path).name)
        return save(fig, path)

    monkeypatch.setattr(report, "_save", checking_save)
    draw = report._draw_figures  # only the figures with a home id in their titles
    monkeypatch.setattr(
        report,
        "_draw_figures",
        lambda figures, workers: draw(
            {k: v for k, v in figures.items() if k.stem in ("vector_field", "vector_fields")}, 1
        ),
    )
    run("evaluate", root, "-o", tmp_path / "out", "--workers", "1")
    assert (tmp_path / "out" / "vector_field.png").is_file()
    assert (tmp_path / "out" / "vector_fields.png").is_file()
    assert not overlaps, overlaps


def test_temporaries_of_a_killed_import_are_cleaned_up(tmp_path):
    rng = np.random.default_rng(3)
    _euroc(tmp_path / "seq", [rng.integers(0, 255, (64, 128), np.uint8)])
    run("import", tmp_path / "seq", tmp_path / "out")
    stale = tmp_path / "out" / "images" / ".1.png.alvtmp4194303.xqulc8vs.png"
    stale.write_bytes(b"half an image")
    code, text = run("import", tmp_path / "seq", tmp_path / "out")  # the same import: resumes
    assert code == 0 and not stale.exists(), text


def test_a_far_outlier_does_not_make_the_return_ratio_walk_for_ever():
    """One capture 1e6 m from a 0.5 m grid: 1.2e7 steps at 0.25 m; capped, it fails there."""
    from alvimg.scoring import ScoreSettings, return_ratio

    xy = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5], [0.5, 0.5], [1e6, 0.0]])
    home = np.array([0])
    bearings = np.zeros((1, 5))  # everyone walks north, away from home at (0, 0)
    bearings[0, 0] = np.nan
    t0 = time.monotonic()
    rr, used = return_ratio(xy, home, bearings, ScoreSettings())
    assert time.monotonic() - t0 < 30 and rr[0] == 0.0 and used["step_m"] == 0.25
