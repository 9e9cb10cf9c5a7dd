"""Which ordered (home, current) pairs a run scores: all of them, or a selection.

A homing study of a long log or a large grid needs only the pairs within reach of each home.
:class:`SelectionSettings` says which (what :class:`alvimg.pairs.pipeline.PairSelection` then
reads and matches): homes every K-th capture or from a list, and current views
within a distance of the home (a KD-tree on the positions), within a time window of it (the
``t`` column) or within a path-length window along the sequence (the captures' order). The
criteria given all hold for a selected pair. :func:`select_pairs` returns the pairs in the
order an all-pairs run scores them (by home, then current view, in capture order), so a
selected pair's answers are those of the same pair in an all-pairs run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alvimg.errors import AlvimgError, DatasetError
from alvimg.validate import POSITIVE_COUNT, POSITIVE_METRES, Number, check_numbers, number_rules

__all__ = [
    "SelectionSettings",
    "path_length_m",
    "read_home_ids",
    "select_pairs",
    "select_run_pairs",
]


@number_rules(
    max_distance_m=POSITIVE_METRES,
    home_every=POSITIVE_COUNT,
    window_s=Number(lo=0, lo_open=True, unit="seconds"),
    window_m=POSITIVE_METRES,
)
@dataclass(frozen=True)
class SelectionSettings:
    """The pairs ``evaluate`` scores; the defaults select every ordered pair.

    Attributes
    ----------
    max_distance_m : float, optional
        Only current views at most this far from the home (metres, on the scoring positions).
    home_every : int, optional
        Homes are the captures ``0, K, 2K, ...`` (capture order, e.g. every K-th log frame).
    homes : tuple of str
        Homes by capture id (with ``home_every``: the union); empty = every capture.
    window_s : float, optional
        Only current views whose ``t`` is within this many seconds of the home's.
    window_m : float, optional
        Only current views within this path length (metres, along the captures in order)
        of the home.
    """

    max_distance_m: float | None = None
    home_every: int | None = None
    homes: tuple[str, ...] = ()
    window_s: float | None = None
    window_m: float | None = None

    def __post_init__(self) -> None:
        check_numbers(self, self.number_rules)
        object.__setattr__(self, "homes", tuple(self.homes))

    @property
    def active(self) -> bool:
        """Whether anything is left out (False: every ordered pair is scored)."""
        return self != SelectionSettings()

    def describe(self) -> str:
        """One line for the summary: what the selection keeps."""
        parts = []
        if self.home_every is not None:
            parts.append(f"a home every {self.home_every} captures")
        if self.homes:
            parts.append(f"{len(self.homes)} listed home(s)")
        if self.max_distance_m is not None:
            parts.append(f"within {self.max_distance_m:g} m")
        if self.window_s is not None:
            parts.append(f"within {self.window_s:g} s")
        if self.window_m is not None:
            parts.append(f"within {self.window_m:g} m of path")
        return ", ".join(parts) if parts else "every pair"


def read_home_ids(value: str) -> tuple[str, ...]:
    """Home ids from ``ID,ID,...`` or, when ``value`` names a file, one id a line (``#``
    comments and blank lines skipped)."""
    path = Path(value)
    if path.is_file():
        lines = path.read_text().splitlines()
        ids = tuple(s for s in (ln.split("#", 1)[0].strip() for ln in lines) if s)
        if not ids:
            raise AlvimgError(f"--homes {path}: no capture id in the file")
        return ids
    ids = tuple(s.strip() for s in value.split(",") if s.strip())
    if not ids:
        raise AlvimgError(f"--homes {value!r}: no capture id (give ID,ID or a file)")
    return ids


def path_length_m(xy: np.ndarray) -> np.ndarray:
    """Distance travelled (metres) to each capture along the captures in order ``(N,)``;
    a step to or from an unknown (NaN) position counts as none."""
    step = np.linalg.norm(np.diff(np.asarray(xy, float), axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(np.where(np.isfinite(step), step, 0.0))])


def _window_pairs(value, homes, currents, half_width):
    """Flat (home, current) capture indices with ``|value[c] - value[h]| <= half_width``."""
    order = np.argsort(value[currents], kind="stable")
    cur_sorted, v_sorted = currents[order], value[currents][order]
    lo = np.searchsorted(v_sorted, value[homes] - half_width, side="left")
    hi = np.searchsorted(v_sorted, value[homes] + half_width, side="right")
    counts = hi - lo
    rows = np.repeat(np.arange(len(homes)), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return homes[rows], cur_sorted[lo[rows] + offsets]


def _radius_pairs(xy, homes, currents, radius_m):
    """Flat (home, current) capture indices within ``radius_m``, through a KD-tree."""
    from scipy.spatial import cKDTree

    if not len(homes) or not len(currents):
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    tree = cKDTree(xy[currents])
    # A slightly larger ball, then the exact test below: the same pairs as a brute force.
    found = tree.query_ball_point(xy[homes], radius_m * (1 + 1e-9) + 1e-12)
    counts = np.array([len(f) for f in found], dtype=np.intp)
    flat = np.fromiter((j for f in found for j in f), dtype=np.intp, count=int(counts.sum()))
    return np.repeat(homes, counts), currents[flat]


def select_pairs(
    selection: SelectionSettings,
    ids,
    xy,
    t=None,
    home_candidates=None,
    current_candidates=None,
    source: str = "the dataset",
) -> tuple[np.ndarray, np.ndarray]:
    """The selected ordered pairs ``(home, current)``, by home then current in capture order.

    Parameters
    ----------
    selection : SelectionSettings
    ids : sequence of str, the captures' ids (for ``selection.homes``).
    xy : ndarray (N, 2), the scoring positions (metres; NaN = unknown).
    t : ndarray (N,), optional, timestamps (seconds; needed for ``window_s``).
    home_candidates, current_candidates : ndarray of int, optional
        The captures that may be homes and current views (default: those with a position).
    source : the dataset's name in error messages.

    Returns
    -------
    home, current : ndarray of int, shape (P,); a capture is never paired with itself.

    Raises
    ------
    DatasetError
        A listed home is unknown, or a window needs timestamps the dataset lacks.
    """
    xy = np.asarray(xy, float)
    known = np.flatnonzero(np.isfinite(xy).all(axis=1))
    homes = known if home_candidates is None else np.asarray(home_candidates, np.intp)
    currents = known if current_candidates is None else np.asarray(current_candidates, np.intp)
    if selection.window_s is not None:
        t = None if t is None else np.asarray(t, float)
        if t is None or not np.isfinite(t[np.r_[homes, currents]]).all():
            raise DatasetError(
                f"--window-s: {source} needs a t (timestamp) column filled for every capture"
            )
    if selection.home_every is not None or selection.homes:
        chosen = np.zeros(len(xy), bool)
        if selection.home_every is not None:
            chosen[:: selection.home_every] = True
        index = {cid: i for i, cid in enumerate(ids)}
        missing = [h for h in selection.homes if h not in index]
        if missing:
            raise DatasetError(
                f"--homes: {source} has no capture {missing[0]!r}"
                + (f" (and {len(missing) - 1} more unknown)" if len(missing) > 1 else "")
            )
        chosen[[index[h] for h in selection.homes]] = True
        homes = homes[chosen[homes]]
    if selection.max_distance_m is not None:
        hh, cc = _radius_pairs(xy, homes, currents, selection.max_distance_m)
    elif selection.window_s is not None or selection.window_m is not None:
        value, half = (
            (t, selection.window_s)
            if selection.window_s is not None
            else (path_length_m(xy), selection.window_m)
        )
        hh, cc = _window_pairs(value, homes, currents, half)
    else:
        hh, cc = np.repeat(homes, len(currents)), np.tile(currents, len(homes))
    keep = hh != cc
    if selection.max_distance_m is not None:
        keep &= np.linalg.norm(xy[hh] - xy[cc], axis=1) <= selection.max_distance_m
    if selection.window_s is not None:
        keep &= np.abs(t[hh] - t[cc]) <= selection.window_s
    if selection.window_m is not None:
        s = path_length_m(xy)
        keep &= np.abs(s[hh] - s[cc]) <= selection.window_m
    hh, cc = hh[keep], cc[keep]
    order = np.lexsort((cc, hh))
    return hh[order], cc[order]


def select_run_pairs(selection: SelectionSettings, dataset, xy, ok, n_homes=None, home_only=None):
    """:func:`select_pairs` for an evaluate run, before any feature is extracted.

    Homes and current views are the captures with a position (``ok``); in a cross-condition
    run (``n_homes``) the homes are captures ``0 .. n_homes - 1`` and the current views the
    rest; ``home_only`` (``--home``) is then the one home.
    """
    cap = np.flatnonzero(ok)
    homes, currents = cap, cap
    if n_homes is not None:
        homes, currents = cap[cap < n_homes], cap[cap >= n_homes]
    if home_only is not None:
        homes = np.array([home_only], np.intp) if ok[home_only] else np.zeros(0, np.intp)
    home, current = select_pairs(
        selection, dataset.ids, xy, dataset.t, homes, currents, source=str(dataset.root)
    )
    if not len(home):
        raise DatasetError(
            f"{dataset.root}: the pair selection ({selection.describe()}) keeps no pair of "
            f"captures with a position"
        )
    return home, current
