"""alvimg.store: cache keys, validated files, code digests that follow only their own code."""

from __future__ import annotations

import numpy as np
import pytest

from alvimg import store


def names(files) -> set[str]:
    return {p.relative_to(store.PACKAGE).as_posix() for p in files}


def test_pair_digest_follows_matching_and_geometry_not_the_compass_or_features():
    files = names(store.code_files("alvimg.pairs.verify"))
    assert {"pairs/verify.py", "pairs/matching.py", "geometry/estimate.py"} <= files
    assert {"geometry/translation.py", "geometry/ransac.py", "conventions.py"} <= files
    assert "pairs/decide.py" in files  # the images-decide rule changes which pairs verify
    # The visual compass, the feature extraction, the homing methods and the plumbing are
    # not what a verified pair depends on.
    for other in ("align.py", "features.py", "utils.py", "parallel.py", "homing/alv.py"):
        assert other not in files, other


def test_each_homing_method_digest_follows_only_its_own_files():
    from alvimg.homing import METHODS

    modules = {name: METHODS[name].__module__ for name in ("alv", "epipolar", "hiss")}
    files = {name: names(store.code_files(m)) for name, m in modules.items()}
    assert (
        "homing/epipolar.py" in files["epipolar"] and "geometry/cheirality.py" in files["epipolar"]
    )
    assert "homing/epipolar.py" not in files["alv"] | files["hiss"]
    assert "homing/hiss.py" not in files["alv"] | files["epipolar"]
    assert "homing/warping.py" not in set().union(*files.values())
    for f in files.values():
        assert "homing/base.py" in f and not any(n.startswith("pairs/") for n in f)


def test_a_changed_file_changes_only_the_digests_that_cover_it(monkeypatch, tmp_path):
    from pathlib import Path

    real = Path.read_bytes
    edited = store.PACKAGE / "homing" / "epipolar.py"

    def read_bytes(self):
        data = real(self)
        return data + b"# edited\n" if self == edited else data

    before = {m: store.code_digest(m) for m in ("alvimg.homing.epipolar", "alvimg.homing.alv")}
    before["pairs"] = store.code_digest("alvimg.pairs.verify")
    store.code_digest.cache_clear()
    monkeypatch.setattr(Path, "read_bytes", read_bytes)
    try:
        assert store.code_digest("alvimg.homing.epipolar") != before["alvimg.homing.epipolar"]
        assert store.code_digest("alvimg.homing.alv") == before["alvimg.homing.alv"]
        assert store.code_digest("alvimg.pairs.verify") == before["pairs"]
    finally:
        store.code_digest.cache_clear()


def test_key_covers_every_part():
    base = store.key("pairs", 1, {"a": 1.0}, ["x"], "code")
    assert store.key("pairs", 1, {"a": 1.0}, ["x"], "code") == base
    for other in (
        store.key("homing", 1, {"a": 1.0}, ["x"], "code"),
        store.key("pairs", 2, {"a": 1.0}, ["x"], "code"),
        store.key("pairs", 1, {"a": 2.0}, ["x"], "code"),
        store.key("pairs", 1, {"a": 1.0}, ["y"], "code"),
        store.key("pairs", 1, {"a": 1.0}, ["x"], "other"),
    ):
        assert other != base
    assert store.key("pairs", 1, {"a": float("nan")}) == store.key("pairs", 1, {"a": None})


def test_validated_npz_round_trip_and_rejection(tmp_path):
    path = tmp_path / "c.npz"
    store.save_npz(path, "k1", 3, x=np.arange(4))
    got = store.load_npz(path, "k1", 3)
    np.testing.assert_array_equal(got["x"], np.arange(4))
    assert set(got) == {"x"}
    assert store.load_npz(path, "k2", 3) is None  # another key
    assert store.load_npz(path, "k1", 4) is None  # another version
    assert store.load_npz(path, "k1", 3, check=lambda d: d["x"].shape == (5,)) is None
    assert store.load_npz(tmp_path / "missing.npz", "k1", 3) is None
    path.write_bytes(path.read_bytes()[:-20])  # truncated: damaged
    assert store.load_npz(path, "k1", 3) is None


def test_file_digest_follows_content_not_path(tmp_path):
    from alvimg.utils import file_digest

    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    a.write_bytes(b"x" * (3 << 20))  # more than one read block
    b.write_bytes(b"x" * (3 << 20))
    assert file_digest(a) == file_digest(b) and len(file_digest(a)) == 16
    b.write_bytes(b"x" * (3 << 20) + b"y")
    assert file_digest(a) != file_digest(b)


@pytest.mark.parametrize("explicit", [None, "given"])
def test_cache_root_prefers_the_option_then_the_environment(explicit, monkeypatch, tmp_path):
    monkeypatch.setenv(store.CACHE_ENV, str(tmp_path / "env"))
    want = tmp_path / "env" if explicit is None else tmp_path / "given"
    given = None if explicit is None else tmp_path / "given"
    assert store.cache_root(given) == want
    monkeypatch.delenv(store.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert store.cache_root(None) == tmp_path / "xdg" / "alvimg"
