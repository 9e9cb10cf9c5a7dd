"""Fixtures shared by the test files: rendered grids with exact truth, each rendered once.

``office_dataset(**settings)`` renders :func:`alvimg.render.folder.make_test_dataset` once per
session for each distinct set of settings, so test files asking for the same grid share one
render. The folders are shared: a test that changes one must copy it first (the session checks
at its end that none was changed).
"""

from __future__ import annotations

from pathlib import Path

import pytest


def pytest_configure(config):
    # pytest-xdist (`-n auto --dist loadfile`, pyproject.toml's addopts) hands out whole test
    # files; by default it sorts them by their number of tests, which would start the long
    # files last. Keep the order below instead.
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


# The longest test files, longest first (CPU seconds of the whole file on this 2-core machine:
# README examples ~90, poses ~40, sweep ~29, end-to-end ~16), starting the long files first
# keeps either worker from getting one at the very end. xdist's `--dist loadfile` gives each
# worker a file and then queues one more behind it while it has <= 2 tests pending: the worker
# that starts test_readme.py (2 tests) also gets the third file in this order before anything
# else, and runs it only after the README's ~80 s. That third file is a short one
# (test_conventions.py, ~1 s), so the long ones go to the other worker meanwhile.
LONG_FILES_FIRST = (
    "test_readme.py",
    "test_poses.py",
    "test_conventions.py",
    "test_sweep.py",
    "test_end_to_end.py",
)


def pytest_collection_modifyitems(config, items):
    """Run :data:`LONG_FILES_FIRST` before the other files (the order within a file is kept)."""
    rank = {name: k for k, name in enumerate(LONG_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture(autouse=True)
def stage_cache(tmp_path_factory, monkeypatch) -> Path:
    """Every test's own stage cache (alvimg.store.cache_root without --cache): tests never
    write to the user's cache folder, nor share one another's cached answers."""
    folder = tmp_path_factory.mktemp("stage_cache")
    monkeypatch.setenv("ALVIMG_CACHE_DIR", str(folder))
    return folder


def _snapshot(root: Path) -> dict:
    return {
        p.relative_to(root).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in root.rglob("*")
        if p.is_file()
    }


@pytest.fixture(scope="session")
def office_dataset(tmp_path_factory):
    """A function ``office_dataset(scene="office", **settings) -> Path`` of rendered grids.

    ``settings`` are those of ``make_test_dataset`` (nx, ny, spacing, width, seed, headings,
    projection, compass_noise_deg); its defaults are a 3 x 3 grid, 0.5 m apart, 256 x 128
    equirectangular office panoramas, random headings, a 2-degree-noise compass.
    """
    capture = pytest.importorskip("alvimg.render.folder")
    rendered: dict[tuple, tuple[Path, dict]] = {}

    def make(scene: str = "office", **settings) -> Path:
        key = (scene, tuple(sorted(settings.items())))
        if key not in rendered:
            folder = tmp_path_factory.mktemp(f"{scene}_grid") / "ds"
            root = Path(capture.make_test_dataset(folder, scene, **settings))
            rendered[key] = (root, _snapshot(root))
        return rendered[key][0]

    yield make
    changed = [str(root) for root, before in rendered.values() if _snapshot(root) != before]
    assert not changed, f"a test changed the shared rendered datasets {changed}; copy them first"


@pytest.fixture(scope="session")
def office(office_dataset) -> Path:
    """The default grid: 3 x 3 office captures 0.5 m apart, 256 x 128 px, random headings."""
    return office_dataset()
