"""Fixtures shared by the test files: rendered grids with exact truth, each rendered once.

``office_dataset(**settings)`` renders :func:`alvimg.render.capture.make_test_dataset` once per
session for each distinct set of settings, so test files asking for the same grid share one
render. The folders are shared: a test that changes one must copy it first (the session checks
at its end that none was changed).
"""

from __future__ import annotations

from pathlib import Path

import pytest


def pytest_configure(config):
    # pytest-xdist (`-n auto --dist loadfile`, the README's test command) hands out whole test
    # files; by default it sorts them by their number of tests, which would start the long
    # files last. Keep the order below instead.
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    """test_readme.py (the longest file, about a third of the suite's CPU time) first, then
    the other files holding a test marked ``slow``, then the rest, so that spread over workers
    the long ones start at once rather than last (the order within a file is kept)."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: (item.path.name != "test_readme.py", item.path not in slow_files))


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
    capture = pytest.importorskip("alvimg.render.capture")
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
