"""alvimg.parallel: worker counts, the inline executor and background calls."""

from __future__ import annotations

import os

import pytest

from alvimg.errors import AlvimgError
from alvimg.parallel import default_workers, in_background, resolve_workers, worker_pool


def test_resolve_workers_maps_zero_and_minus_one_to_every_core():
    cores = os.cpu_count() or 1
    assert default_workers() == cores  # every core, as the CLI's help says
    assert resolve_workers(None) == resolve_workers(0) == resolve_workers(-1) == cores
    assert resolve_workers(3) == 3
    with pytest.raises(AlvimgError, match="-2"):
        resolve_workers(-2)


def test_one_worker_runs_inline_and_delivers_errors_as_a_pool_would():
    pool = worker_pool(1)
    assert pool.submit(pow, 2, 10).result() == 1024
    failed = pool.submit(int, "x")
    with pytest.raises(ValueError):
        failed.result()
    assert list(pool.map(abs, [-1, 2])) == [1, 2]
    pool.shutdown()


def test_in_background_returns_the_result_and_the_error():
    assert in_background(lambda: 42, "answer")() == 42
    with pytest.raises(ZeroDivisionError):
        in_background(lambda: 1 / 0, "fails")()
