"""Small shared plumbing: atomic writes, settings hashing, progress bars, logging.

Every stage writes its outputs through :func:`atomic_path` so that an interrupted run never
leaves a half-written file where a finished one is expected, and uses :func:`progress` and
:func:`alvimg.parallel.parallel_map` so that ``--quiet`` and ``--workers`` mean the same everywhere.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import io
import json
import logging
import math
import os
import re
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

logger = logging.getLogger("alvimg")

T = TypeVar("T")
R = TypeVar("R")

_PROGRESS = {"enabled": True}


# --------------------------------------------------------------------------------------------
# Atomic output
# --------------------------------------------------------------------------------------------
@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically.

    The temporary file keeps ``path``'s suffix (or ``suffix``) so that writers that choose a
    format by extension (OpenCV, matplotlib, numpy) work on it. On error it is removed.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # The writer's pid is in the name, so that a later run can tell the leftovers of a
        # killed process (remove_stale_temporaries) from a live writer's file.
        fd, tmp = tempfile.mkstemp(
            prefix=f".{path.name}.{TEMP_MARK}{os.getpid()}.",
            suffix=suffix if suffix is not None else path.suffix,
            dir=path.parent,
        )
    except OSError as exc:
        raise _naming(exc, path) from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp creates files readable by the owner only; give outputs the usual mode.
        if tmp_path.exists():
            os.chmod(tmp_path, 0o666 & ~_UMASK)
        os.replace(tmp_path, path)
    except OSError as exc:  # disk full, file too large, read-only: name the output
        raise _naming(exc, path) from None
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


TEMP_MARK = "alvtmp"
_TEMP_RE = re.compile(rf"^\..+\.{TEMP_MARK}(\d+)\.[^/]*$")


def _naming(exc: OSError, path: Path) -> OSError:
    """The same OSError (errno kept), naming the output file instead of its temporary."""
    if exc.errno is None:
        return exc
    return type(exc)(exc.errno, exc.strerror, str(path))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_temporaries(*folders: str | os.PathLike) -> int:
    """Delete temporary files of :func:`atomic_path` left under ``folders`` by dead processes.

    A kill -9 (or a power cut) leaves the writer's temporary file beside its target; its
    name carries the writer's pid, so files of processes still running are kept. Returns the
    number removed.
    """
    removed = 0
    for folder in dict.fromkeys(Path(f) for f in folders):
        if not folder.is_dir():
            continue
        for path in folder.rglob(f".*.{TEMP_MARK}*"):
            m = _TEMP_RE.match(path.name)
            if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
                try:
                    path.unlink()
                    removed += 1
                except OSError:
                    pass
    if removed:
        logger.info("removed %d temporary file(s) left by an interrupted run", removed)
    return removed


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# Read once at import: os.umask can only be read by setting it, which would race with other
# threads creating files (the log importer writes images on a few threads).
_UMASK = _read_umask()


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically; returns ``path``."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns ``path``."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def _json_default(obj: Any):
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} to JSON")


def to_json(obj: Any, indent: int | None = 2) -> str:
    """JSON text of dataclasses, numpy arrays and scalars, and paths; NaN becomes null."""
    return json.dumps(_nan_to_none(obj), indent=indent, default=_json_default, sort_keys=False)


def _nan_to_none(obj: Any):
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, np.floating) and not np.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_nan_to_none(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _nan_to_none(dataclasses.asdict(obj))
    if isinstance(obj, np.ndarray):
        return _nan_to_none(obj.tolist())
    return obj


def csv_cell(value, spec: str = "") -> str:
    """One CSV cell by the project's one rule for unknowns: None, NaN and inf are empty.

    ``spec`` formats a known number (``".3f"``); other values are written with ``str``.
    """
    if value is None:
        return ""
    if isinstance(value, (float, np.floating)):
        return format(float(value), spec) if math.isfinite(value) else ""
    return format(value, spec) if spec else str(value)


UNKNOWN_TEXT = "—"  # an unknown number in printed text (tables, summaries, reports)


def number_text(value, spec: str = "", unit: str = "") -> str:
    """A number for people to read: ``spec`` formatted with ``unit``; unknown (None, NaN,
    inf) as an em dash, never ``nan``."""
    if value is None or not math.isfinite(float(value)):
        return UNKNOWN_TEXT
    return format(float(value), spec) + unit


def csv_text(header: Sequence[str], rows: Iterable[Sequence]) -> str:
    """CSV text of a header and rows of values, each cell by :func:`csv_cell`."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([csv_cell(v) for v in row] for row in rows)
    return buf.getvalue()


def rows_csv_text(rows: list[dict]) -> str:
    """CSV text of dict rows (columns from the first row); NaN and inf become empty cells."""
    columns = list(rows[0])
    return csv_text(columns, ([row.get(c) for c in columns] for row in rows))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON (see :func:`to_json`) to ``path`` atomically."""
    return atomic_write_text(path, to_json(obj) + "\n")


def read_json_state(path: str | os.PathLike) -> dict:
    """A JSON object written by an earlier run (a resume marker, a settings record), or {}.

    A missing, unreadable, corrupt or non-object file counts as no earlier run: the caller
    then redoes the work rather than failing on its own leftovers.
    """
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def file_digest(path: str | os.PathLike, length: int = 16) -> str:
    """A short hash of a file's bytes (BLAKE2b), for cache keys that follow the content.

    Reading is about 1 GB/s, far below the cost of the work a key guards (decoding and SIFT).
    """
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:  # hashlib.file_digest is Python 3.11+; this runs on 3.10
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:length]


def source_digest(*paths: str | os.PathLike) -> str:
    """A digest of source files' names and bytes, for caches whose answers follow the code
    (a changed file is never served an old result)."""
    h = hashlib.sha256()
    for path in paths:
        h.update(Path(path).name.encode())
        h.update(Path(path).read_bytes())
    return h.hexdigest()


def settings_hash(settings: Any, length: int = 10) -> str:
    """A short stable hash of a settings dataclass (or any JSON-able object), for cache keys."""
    text = json.dumps(_nan_to_none(settings), sort_keys=True, default=_json_default)
    return hashlib.sha256(text.encode()).hexdigest()[:length]


# --------------------------------------------------------------------------------------------
# Stage timings
# --------------------------------------------------------------------------------------------
class StageTimer:
    """Wall seconds of a run's named stages, in the order they are first recorded.

    ``with timer("features"): ...`` adds the block's seconds to ``timer.seconds["features"]``
    (also when it raises); :meth:`add` records seconds measured elsewhere; :meth:`elapsed` is
    the time since the timer was made.
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._start = time.perf_counter()

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t)

    def add(self, name: str, seconds: float) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + float(seconds)

    def elapsed(self) -> float:
        return time.perf_counter() - self._start


# --------------------------------------------------------------------------------------------
# Progress and logging
# --------------------------------------------------------------------------------------------
def set_progress(enabled: bool) -> None:
    """Turn progress bars on or off process-wide (the CLI's ``--quiet`` turns them off)."""
    _PROGRESS["enabled"] = bool(enabled)


def progress_enabled() -> bool:
    """Whether progress bars are drawn: enabled (not ``--quiet``) and stderr is a terminal."""
    return _PROGRESS["enabled"] and sys.stderr.isatty()


def progress(iterable: Iterable[T], total: int | None = None, desc: str = "", **kw) -> Iterable[T]:
    """A tqdm bar on stderr when enabled and stderr is a terminal; the bare iterable otherwise."""
    if not progress_enabled():
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=desc, leave=False, dynamic_ncols=True, **kw)


class _NoBar:
    """What :func:`progress_bar` gives when bars are off: every call does nothing."""

    total = n = 0

    def update(self, n: int = 1) -> None:
        pass

    def refresh(self) -> None:
        pass

    def close(self) -> None:
        pass


@contextlib.contextmanager
def progress_bar(total: int, desc: str, unit: str = "it", position: int | None = None):
    """A tqdm bar updated by hand (``bar.update(n)``; ``bar.total`` may be lowered as work
    turns out cached), for work that is not one iterable; a do-nothing bar when bars are off.
    """
    if not progress_enabled() or total <= 0:
        yield _NoBar()
        return
    from tqdm.auto import tqdm

    bar = tqdm(
        total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=True, position=position
    )
    try:
        yield bar
    finally:
        bar.close()


@contextlib.contextmanager
def progress_clock(desc: str):
    """A line that ticks the elapsed seconds while a call that reports no progress of its own
    runs (COLMAP's global mapper and exhaustive matcher: neither has a callback or a count)."""
    if not progress_enabled():
        yield
        return
    import threading

    from tqdm.auto import tqdm

    bar = tqdm(desc=desc, leave=False, bar_format="{desc}: {elapsed} (no count available)")
    stop = threading.Event()

    def tick() -> None:
        while not stop.wait(1.0):
            bar.refresh()

    thread = threading.Thread(target=tick, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
        bar.close()


def degrees_text(value: float, spec: str = ".1f") -> str:
    """An angle in degrees for people: ``4.3°``, or ``—`` where there is none (NaN: e.g. the
    AAE of a method that answered no pair)."""
    return number_text(value, spec, "°")


def setup_logging(verbosity: int) -> None:
    """0 or less: warnings only (a plain run prints what the command reports, and problems);
    1: info (cache hits, work folders); 2+: debug. Library code only logs; the CLI prints."""
    level = logging.WARNING if verbosity < 1 else logging.INFO if verbosity == 1 else logging.DEBUG
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s: %(message)s"))
    logger.handlers[:] = [handler]
    logger.setLevel(level)
    # Records still propagate: the root logger has no handler in a plain CLI run (so nothing
    # is printed twice), and test harnesses that listen at the root (pytest's caplog) see them.


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend (figures go to files, no screen).

    Imported on first use: matplotlib costs about a third of a second, which commands that draw
    nothing should not pay.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
