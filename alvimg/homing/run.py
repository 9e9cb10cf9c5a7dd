"""Running registered homing methods over a :class:`~alvimg.homing.PairSet`, cached.

A method's answer depends only on what the PairSet holds (the captures' features, the
verified matches, the alignment's rotations) and on the method's code and settings, so it
is stored under a key of exactly those (:func:`pairs_digest`, :func:`homing_cache_file`): a
rerun with nothing changed reads it back instead of recomputing (``epipolar``'s RANSAC
was most of a warm rerun).
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

HOMING_CACHE_VERSION = 2  # bump when the cached method results change meaning


def pairs_digest(pairs, content) -> str:
    """A content key of what homing methods read: every array of the PairSet, and
    ``content``, per capture its feature file's content key and image width (None where
    unused)."""
    import hashlib

    h = hashlib.sha256(repr(content).encode())
    for arr in (
        pairs.home,
        pairs.current,
        pairs.delta_rad,
        pairs.is_aligned,
        pairs.match_pair,
        pairs.match_home,
        pairs.match_current,
        pairs.home_from_current,
        pairs.translation_home,
    ):
        a = np.ascontiguousarray(np.zeros(0) if arr is None else arr)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def method_code_digest(name: str) -> str:
    """The digest of method ``name``'s own code: its module and what that imports (the
    homing base, the ALV, the conventions; not the other methods, not the pair stage)."""
    import inspect

    from alvimg import store
    from alvimg.homing import METHODS
    from alvimg.utils import file_digest

    method = METHODS[name]
    if not method.__module__.startswith("alvimg."):  # registered from outside the package
        return file_digest(inspect.getsourcefile(method))
    return store.code_digest(method.__module__)


def homing_cache_file(name: str, digest: str, cache_dir) -> Path:
    """The cache file of method ``name``'s answer for the pairs of :func:`pairs_digest`.

    The key also covers the method: its name, its signature with the default settings, and
    its own source code (:func:`method_code_digest`).
    """
    import inspect

    from alvimg import store
    from alvimg.homing import METHODS

    fn = METHODS[name]
    key = store.key(
        f"homing:{name}",
        HOMING_CACHE_VERSION,
        f"{fn.__qualname__}{inspect.signature(fn)}",
        [digest],
        method_code_digest(name),
    )
    return Path(cache_dir) / "homing" / f"{name}-{key}.npz"


def _save_homing(path: Path, res) -> None:
    from alvimg import store

    arrays = {
        "vectors": res.vectors,
        "n_used": res.n_used,
        "confidence": res.confidence,
        "answered": res.answered,
    }
    if res.vectors_current is not None:
        arrays["vectors_current"] = res.vectors_current
    arrays.update({f"extra_{k}": np.asarray(v) for k, v in res.extra.items()})
    store.save_npz(path, path.stem, HOMING_CACHE_VERSION, **arrays)


def _load_homing(path: Path, n_pairs: int):
    """The cached HomingResult, or None (missing, damaged, or not of ``n_pairs`` pairs)."""
    from alvimg import store
    from alvimg.homing import HomingResult

    def shapes_ok(d) -> bool:
        return d["vectors"].shape == (n_pairs, 3) and all(
            d[k].shape == (n_pairs,) for k in ("n_used", "confidence", "answered")
        )

    d = store.load_npz(path, path.stem, HOMING_CACHE_VERSION, check=shapes_ok)
    if d is None:
        return None
    return HomingResult(
        d["vectors"],
        d["n_used"],
        d["confidence"],
        d["answered"].astype(bool),
        vectors_current=d.get("vectors_current"),
        extra={k[len("extra_") :]: v for k, v in d.items() if k.startswith("extra_")},
    )


def homing_result(name: str, pairs, cache_dir, digest: str, executor=None):
    """Method ``name``'s :class:`~alvimg.homing.HomingResult` for ``pairs``, cached on disk
    under their :func:`pairs_digest` ``digest``.

    A method that takes an ``executor`` (``epipolar``) solves its batches on it; any other
    solves a large set (:data:`~alvimg.homing.chunks.CHUNK_PAIRS` pairs or more) there in
    chunks (:func:`~alvimg.homing.chunks.homing_in_chunks`: the same answers).
    """
    from alvimg.homing import METHODS
    from alvimg.homing.chunks import homing_in_chunks

    path = homing_cache_file(name, digest, cache_dir)
    res = _load_homing(path, len(pairs))
    if res is None:
        fn = METHODS[name]
        if _uses_pool(name, executor):
            res = fn(pairs, executor=executor)
        elif _in_chunks(pairs, executor):
            res = homing_in_chunks(name, pairs, executor)
        else:
            res = fn(pairs)
        _save_homing(path, res)
    return res


def _in_chunks(pairs, executor) -> bool:
    """Whether a method without an executor of its own solves ``pairs`` in chunks there."""
    from alvimg.homing.chunks import CHUNK_PAIRS

    return executor is not None and len(pairs) >= CHUNK_PAIRS


def _uses_pool(name: str, executor) -> bool:
    """Whether method ``name`` solves its batches on ``executor`` (it takes one, and one is
    given)."""
    import inspect

    from alvimg.homing import METHODS

    return executor is not None and "executor" in inspect.signature(METHODS[name]).parameters


def start_homing_result(name: str, pairs, cache_dir, digest: str, executor=None):
    """:func:`homing_result` begun now; the function returned gives the result.

    A method that solves its batches on ``executor`` (``epipolar``) and is not cached yet runs
    in a thread from here on, which mostly waits on the executor's workers: the caller
    computes other methods meanwhile instead of leaving the workers idle and then waiting on
    them. Any other method is computed (or read from the cache) when the function is called.
    """
    from alvimg.parallel import in_background

    run = functools.partial(homing_result, name, pairs, cache_dir, digest, executor)
    on_executor = _uses_pool(name, executor) or _in_chunks(pairs, executor)
    if not on_executor or homing_cache_file(name, digest, cache_dir).is_file():
        return run
    start = getattr(executor, "start", None)  # a LazyPool forks its workers here, not in the
    if start is not None:  # thread (a fork copies only the thread that forks)
        start()
    return in_background(run, name)


def panorama_store(dataset):
    """The dataset's grey panoramas for holistic methods, read once each when first needed."""
    from alvimg.homing import PanoramaStore

    paths = tuple(str(dataset.image_path(i)) for i in range(len(dataset)))
    # A partial, not a lambda: chunks of pairs travel to workers with their store.
    return PanoramaStore(functools.partial(_read_panorama, paths), dataset.projection)


def _read_panorama(paths: tuple[str, ...], i: int):
    from alvimg.loading import read_image

    return read_image(paths[i])
