"""Verified pairs in memory (:class:`PairStore`, read home-first through
:meth:`PairStore.oriented`) and on disk (:class:`PairCache`, row files keyed on content).

A pair is verified once, unordered, in the order it was matched (view ``a`` then view
``b``: ``b ~ R a``); every consumer asks for it home-first, and only
:class:`OrientedPair` turns it around.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alvimg import store
from alvimg.geometry.estimate import RotationEstimate
from alvimg.geometry.rotation import yaw_from_rotation
from alvimg.pairs.verify import PairMatches

# Bump when the cached pair files change meaning (4: content keys; 5: guided; 6, 7: weak
# pairs re-verified near their own yaw; 8: a failed pair's stricter retry).
PAIRS_VERSION = 8
FLUSH_S = 5.0  # new pairs reach their row files at least this often (an interrupt loses less)
MODEL_CODES = {"failed": 0, "rotation": 1, "essential": 2, "guided": 3}


@dataclass(frozen=True)
class OrientedPair:
    """A verified pair seen home-first: what every consumer of a (home, current) pair reads.

    ``pair`` is stored as matched (``b ~ R a``); ``swapped`` is True where a is the current
    view and b the home.
    """

    pair: PairMatches
    swapped: bool

    @property
    def estimate(self) -> RotationEstimate:
        """The estimate as matched (``b ~ R a``)."""
        return self.pair.estimate

    @property
    def ok(self) -> bool:
        return self.pair.estimate.ok

    def verified_matches(self) -> np.ndarray:
        """The inlier matches (K, 2) as (keypoint in home, keypoint in current); none where
        verification failed (methods that need matches then give no direction rather than
        trust unverified ones)."""
        pm = self.pair
        keep = pm.inliers if pm.estimate.ok else np.zeros(len(pm.matches), bool)
        m = pm.matches[keep]
        return m[:, ::-1] if self.swapped else m

    @property
    def delta_rad(self) -> float:
        """``heading_current - heading_home`` (rad) of the estimate (the stored yaw is
        ``heading_a - heading_b``)."""
        yaw = self.pair.estimate.yaw_rad
        return yaw if self.swapped else -yaw

    def home_from_current(self) -> tuple[np.ndarray, np.ndarray]:
        """The rotation ``home_from_current`` (3, 3) and the unit translation towards home in
        the home frame (3,); (NaN, zeros) where verification failed."""
        est = self.pair.estimate
        if not est.ok:
            return np.full((3, 3), np.nan), np.zeros(3)
        # Stored: b ~ R a; t = a's centre seen from b (b's frame).
        r, t = np.asarray(est.b_from_a, float), np.asarray(est.translation, float)
        if self.swapped:  # a = current, b = home
            return r, -t
        return r.T, r.T @ t  # a = home, b = current


class PairStore:
    """Verified pairs of one run, each stored once as matched, read home-first."""

    def __init__(self) -> None:
        self._pairs: dict[tuple[int, int], tuple[int, PairMatches]] = {}

    def add(self, a: int, b: int, pm: PairMatches) -> None:
        """The pair of captures a and b, matched in that order (``b ~ R a``)."""
        self._pairs[(min(a, b), max(a, b))] = (a, pm)

    def oriented(self, home: int, current: int) -> OrientedPair:
        """The pair (home, current), home-first; KeyError if it was not verified."""
        a, pm = self._pairs[(min(home, current), max(home, current))]
        return OrientedPair(pm, swapped=a != home)

    def get(self, i: int, j: int) -> PairMatches | None:
        """The pair of captures i and j as matched, or None."""
        entry = self._pairs.get((min(i, j), max(i, j)))
        return None if entry is None else entry[1]

    def __len__(self) -> int:
        return len(self._pairs)

    def __contains__(self, key) -> bool:
        i, j = key
        return (min(i, j), max(i, j)) in self._pairs


def _write_row(path, row_key: str, row: dict[str, tuple[str, PairMatches]]) -> None:
    """One row file: every pair's arrays concatenated (few members load fast).

    ``row_key`` is the feature key of the row's image; ``row`` maps a partner's cache name to
    (its feature key, the pair).
    """
    names = sorted(row)
    pms = [row[n][1] for n in names]
    store.save_npz(
        path,
        row_key,
        PAIRS_VERSION,
        partner_keys=np.array([row[n][0] for n in names], dtype=str),
        partners=np.array(names, dtype=str),
        counts=np.array([len(p.matches) for p in pms], dtype=np.int64),
        matches=np.concatenate([p.matches for p in pms] or [np.zeros((0, 2))]).astype(np.int32),
        inliers=np.concatenate([p.inliers for p in pms] or [np.zeros(0, bool)]),
        rotation=np.array([p.estimate.b_from_a for p in pms]).reshape(-1, 3, 3),
        translation=np.array([p.estimate.translation for p in pms]).reshape(-1, 3),
        model=np.array([MODEL_CODES[p.estimate.model] for p in pms], dtype=np.int8),
    )


def _row_consistent(f: dict) -> bool:
    n = len(f["partners"])
    counts, matches = f["counts"], f["matches"]
    return (
        len(f["partner_keys"]) == n
        and counts.shape == (n,)
        and bool(np.all(counts >= 0))
        and int(counts.sum()) == len(matches) == len(f["inliers"])
        and matches.ndim == 2
        and matches.shape[1] == 2
        and f["rotation"].shape == (n, 3, 3)
        and f["translation"].shape == (n, 3)
        and f["model"].shape == (n,)
    )


def _read_row(path, row_key: str) -> dict[str, tuple[str, PairMatches]]:
    """The cached pairs of one row file: partner cache name -> (partner feature key, pair).

    {} when the file is missing, damaged, of another version, inconsistent, or made from
    other features of the row's image (:func:`alvimg.store.load_npz`).
    """
    f = store.load_npz(path, row_key, PAIRS_VERSION, check=_row_consistent)
    if f is None:
        return {}
    names, counts, partner_keys = f["partners"].tolist(), f["counts"], f["partner_keys"].tolist()
    matches, inliers, rotation = f["matches"].astype(np.intp), f["inliers"], f["rotation"]
    codes = {v: k for k, v in MODEL_CODES.items()}
    yaw = yaw_from_rotation(rotation)
    out, start = {}, 0
    for k, name in enumerate(names):
        stop = start + int(counts[k])
        inl = inliers[start:stop]
        est = RotationEstimate(
            rotation[k],
            float(yaw[k]),
            codes[int(f["model"][k])],
            stop - start,
            int(inl.sum()),
            inl,
            f["translation"][k],
        )
        out[name] = (partner_keys[k], PairMatches(matches[start:stop], inl, est))
        start = stop
    return out


def pairs_dir(cache_dir, feature_settings, match_settings, align_settings, prior=None):
    """The cache folder ``pairs-<key>`` of one setting, beside the feature folder.

    ``prior`` (e.g. the compass headings that guide verification) joins the key, so changed
    headings are never served pairs verified against the old ones; so does the source of
    matching and verification (:func:`verification_code_digest`), so changed code is never
    served pairs verified by the old.
    """
    from dataclasses import asdict

    from alvimg.features import settings_identity

    settings = [settings_identity(feature_settings), asdict(match_settings), asdict(align_settings)]
    inputs = (
        []
        if prior is None
        else [[None if not np.isfinite(v) else round(float(v), 9) for v in prior]]
    )
    key = store.key("pairs", PAIRS_VERSION, settings, inputs, verification_code_digest(), 10)
    return Path(cache_dir) / f"pairs-{key}"


def verification_code_digest() -> str:
    """The digest of the code that matches and verifies pairs: :mod:`alvimg.pairs.verify`
    and what it imports (descriptor matching, the geometry, the conventions), not the
    visual compass or the feature extraction (:func:`alvimg.store.code_digest`)."""
    return store.code_digest("alvimg.pairs.verify")


class PairCache:
    """The row files of one ``pairs-<hash>`` folder: row i holds the pairs (i, j), j > i.

    A row file holds every finished pair of image i, keyed by j's image path, so a rerun
    computes only the pairs it lacks. New results are collected with :meth:`add` and
    written by :meth:`flush` (merged with what the row file already holds).

    ``keys`` maps each capture index to its feature key (:func:`alvimg.features.feature_key`:
    the image's content and the feature settings). A row file made from other features of
    its image is ignored, and so is a pair whose partner's features changed; a cached pair
    whose keypoint indices do not fit the current features is not served either.
    """

    def __init__(self, dataset, pdir, keys: dict[int, str]):
        from alvimg.loading import safe_name

        self.dataset, self.pdir = dataset, Path(pdir)
        self.pdir.mkdir(parents=True, exist_ok=True)
        self.keys = keys
        self._name = safe_name
        self._rows: dict[int, dict[str, tuple[str, PairMatches]]] = {}
        self._dirty: set[int] = set()
        self._flushed = time.monotonic()

    def row_file(self, i: int):
        return self.pdir / f"{self._name(self.dataset.images[i])}.npz"

    def _row(self, i: int) -> dict[str, tuple[str, PairMatches]]:
        if i not in self._rows:
            self._rows[i] = _read_row(self.row_file(i), self.keys[i])
        return self._rows[i]

    def get(
        self, i: int, j: int, n_i: int | None = None, n_j: int | None = None
    ) -> PairMatches | None:
        """The cached pair (i, j), i < j, or None (not cached, or made from other features).

        ``n_i``, ``n_j``: keypoint counts of the current features; a pair whose match indices
        fall outside them is not served.
        """
        entry = self._row(i).get(self._name(self.dataset.images[j]))
        if entry is None or entry[0] != self.keys.get(j):
            return None
        pm = entry[1]
        if len(pm.matches) and (
            pm.matches.min() < 0
            or (n_i is not None and pm.matches[:, 0].max() >= n_i)
            or (n_j is not None and pm.matches[:, 1].max() >= n_j)
        ):
            return None
        return pm

    def add(self, i: int, j: int, pm: PairMatches) -> None:
        self._row(i)[self._name(self.dataset.images[j])] = (self.keys[j], pm)
        self._dirty.add(i)

    def flush(self) -> None:
        """Write every row that gained pairs since the last flush."""
        for i in sorted(self._dirty):
            _write_row(self.row_file(i), self.keys[i], self._rows[i])
        self._dirty.clear()
        self._flushed = time.monotonic()

    def flush_every(self, seconds: float) -> None:
        """Flush if the last flush is older than ``seconds`` (bounds the work a kill loses)."""
        if time.monotonic() - self._flushed > seconds:
            self.flush()
