"""One cache abstraction for every stage: keys, validated files, code digests, where caches live.

A stage's cached answer is stored under :func:`key` of what it depends on: the stage's
``kind`` and format ``version``, its settings, its inputs' content (:func:`file_digest` of
files, not their paths) and the digest of the code that computes it (:func:`code_digest`:
the stage's module and every alvimg module it imports, nothing else). :func:`save_npz` and
:func:`load_npz` write and read such a file atomically, and a file whose key, version or
arrays do not check out is treated as missing (the work is redone, never served stale).

Caches are content-keyed, so one cache can serve every output folder: :func:`cache_root` is
the user's cache directory (``ALVIMG_CACHE_DIR``, else ``$XDG_CACHE_HOME/alvimg``, else the
platform's user cache folder) unless a command is given ``--cache``.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import os
from pathlib import Path

import numpy as np

from alvimg.utils import atomic_path, file_digest, settings_hash

PACKAGE = Path(__file__).resolve().parent
CACHE_ENV = "ALVIMG_CACHE_DIR"  # overrides the user cache folder (tests set it)

__all__ = [
    "CACHE_ENV",
    "cache_root",
    "code_digest",
    "code_files",
    "file_digest",
    "key",
    "load_npz",
    "save_npz",
]


def cache_root(explicit: str | os.PathLike | None = None) -> Path:
    """Where the stage caches live: ``explicit`` (``--cache``) if given, else the user's cache
    folder for alvimg (shared by every output folder: the caches are keyed on content)."""
    if explicit is not None:
        return Path(explicit)
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg:
        return Path(xdg) / "alvimg"
    try:
        import platformdirs
    except ImportError:
        return Path.home() / ".cache" / "alvimg"
    return Path(platformdirs.user_cache_dir("alvimg", appauthor=False))


def key(kind: str, version: int, settings=None, inputs=(), code: str = "", length: int = 20) -> str:
    """The cache key of one stage's answer: a hash of all it depends on.

    Parameters
    ----------
    kind : the stage ("pairs", "homing:epipolar", ...), so two stages never share a key
    version : the stage's file format version (bump when a cached file changes meaning)
    settings : JSON-able settings (dataclasses as ``asdict``), NaN allowed
    inputs : JSON-able content keys of the inputs (:func:`file_digest` of files, digests of
        arrays, other keys)
    code : :func:`code_digest` of the code that computes it
    """
    return settings_hash([kind, int(version), settings, list(inputs), code], length=length)


def save_npz(path: str | os.PathLike, cache_key: str, version: int, **arrays) -> Path:
    """Write ``arrays`` atomically to ``path`` with the key and version that
    :func:`load_npz` checks."""
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, _key=np.array(cache_key), _version=np.array(int(version)), **arrays)
    return Path(path)


def load_npz(path: str | os.PathLike, cache_key: str, version: int, check=None) -> dict | None:
    """The arrays of a cache file written by :func:`save_npz`, or None.

    None when the file is missing, damaged (every member is read, which checks its CRC), of
    another version or key, or when ``check(arrays)`` (shapes, consistency) is false.
    """
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with np.load(path) as f:
            arrays = {k: f[k] for k in f.files}
        if int(arrays.pop("_version")) != int(version) or str(arrays.pop("_key")) != cache_key:
            return None
        if check is not None and not check(arrays):
            return None
    except Exception:  # a damaged cache file is simply redone
        return None
    return arrays


def _module_file(name: str) -> Path | None:
    """The source file of alvimg module ``name`` (a package's ``__init__.py``), or None."""
    rel = Path(*name.split(".")[1:])
    for path in (PACKAGE / rel.with_suffix(".py"), PACKAGE / rel / "__init__.py"):
        if path.is_file():
            return path
    return None


def _imports(path: Path) -> set[str]:
    """The alvimg modules ``path`` imports anywhere (functions too; not under TYPE_CHECKING).

    ``from alvimg.a import b`` is an edge to ``alvimg.a.b`` where that is a module, else to
    ``alvimg.a``; a package's ``__init__`` is not followed through for its submodules.
    """
    tree = ast.parse(path.read_text(encoding="utf-8"))
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(
            node.test, "id", getattr(node.test, "attr", "")
        ) == ("TYPE_CHECKING"):
            skip.update(id(n) for child in node.body for n in ast.walk(child))
    found = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [f"{node.module}.{a.name}" for a in node.names]
            names = [n if _module_file(n) else node.module for n in names]
        else:
            continue
        found.update(n for n in names if n == "alvimg" or n.startswith("alvimg."))
    return {n for n in found if _module_file(n) is not None}


@functools.cache
def code_files(*modules: str) -> tuple[Path, ...]:
    """The source files of ``modules`` (``"alvimg.pairs.verify"``) and of every alvimg module
    they import, at any depth, sorted: exactly the code their answers can depend on."""
    seen: set[str] = set()
    todo = list(modules)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = _module_file(name)
        if path is None:
            raise ValueError(f"{name}: not a module of alvimg")
        seen.add(name)
        todo.extend(_imports(path) - seen)
    return tuple(sorted({_module_file(n) for n in seen}))


@functools.cache
def code_digest(*modules: str) -> str:
    """A digest of :func:`code_files` (names relative to the package, and bytes): changed code
    is never served an old answer. Read once per process, as the code it describes is."""
    h = hashlib.sha256()
    for path in code_files(*modules):
        h.update(path.relative_to(PACKAGE).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()
