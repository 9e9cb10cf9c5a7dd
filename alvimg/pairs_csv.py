"""``pairs.csv``, the table ``evaluate`` writes: one row per method and scored pair, with the
pair's alignment, matches and truth (:data:`PAIRS_COLUMNS`); an unknown cell is empty."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from alvimg.utils import atomic_write_text, csv_cell

PAIRS_COLUMNS = (
    "method",
    "home",
    "current",
    "true_bearing_deg",
    "true_bearing_sd_deg",
    "est_bearing_deg",
    "error_deg",
    "homing_length",
    "align",
    "delta_deg",
    "align_model",
    "align_inliers",
    "align_status",
    "aligned",
    "align_confidence",
    "compass_disagreement_deg",
    "images_decide",
    "n_features_home",
    "n_features_current",
    "n_matches",
    "n_used",
    "confidence",
    "answered",
)


def write_pairs_csv(path, dataset, align, sp, pairs, alignment, scores, truth_sd_deg=None) -> Path:
    """``pairs.csv``: one row per method and scored pair (columns :data:`PAIRS_COLUMNS`).

    ``sp`` is the run's :class:`alvimg.evaluate.ScoredPairs` (``home``, ``current``: capture
    indices, (P,)); ``truth_sd_deg`` (P,): the sd of each pair's true bearing (:meth:`Poses.bearing_sd_deg`;
    the column is empty where it is unknown).

    Formatted column by column from Python floats (a numpy scalar per cell cost most of the
    time), with the per-pair columns shared by every method.
    """
    home, current, delta = sp.home, sp.current, pairs.delta_rad
    n_feat = np.array([0 if f is None else len(f) for f in pairs.features])
    ids = np.asarray(dataset.ids, dtype=object)

    def fmt(values, spec, keep=None):
        text = [csv_cell(v, spec) for v in np.asarray(values, float).tolist()]
        return text if keep is None else [t if k else "" for t, k in zip(text, keep, strict=True)]

    def ints(values):
        return [int(v) for v in np.asarray(values).tolist()]

    aligned = np.asarray(alignment.aligned, bool).tolist()
    p = len(home)
    disagreement = (
        np.full(p, np.nan)
        if alignment.compass_disagreement_rad is None
        else alignment.compass_disagreement_rad
    )
    decide = np.zeros(p, bool) if alignment.images_decide is None else alignment.images_decide
    shared = {
        "home": ids[home].tolist(),
        "current": ids[current].tolist(),
        "align": [align] * len(home),
        "delta_deg": fmt(np.rad2deg(delta), ".3f", aligned),
        "align_model": list(alignment.model),
        "align_inliers": ints(alignment.n_inliers),
        "align_status": list(alignment.status),
        "aligned": ints(alignment.aligned),
        "align_confidence": fmt(alignment.confidence, ".3f"),
        "compass_disagreement_deg": fmt(np.rad2deg(disagreement), ".3f", np.isfinite(disagreement)),
        "images_decide": ints(decide),
        "n_features_home": ints(n_feat[home]),
        "n_features_current": ints(n_feat[current]),
        "n_matches": ints(pairs.matches_per_pair),
        "true_bearing_sd_deg": [""] * len(home)
        if truth_sd_deg is None
        else fmt(truth_sd_deg, ".3f", np.isfinite(truth_sd_deg).tolist()),
    }
    rows = io.StringIO()
    writer = csv.writer(rows, lineterminator="\n")
    writer.writerow(PAIRS_COLUMNS)
    for name, s in scores.items():
        answered = np.asarray(s.answered, bool).tolist()
        columns = {
            **shared,
            "method": [name] * len(home),
            "true_bearing_deg": fmt(np.rad2deg(s.truth_rad), ".3f"),
            "est_bearing_deg": fmt(np.rad2deg(s.est_rad), ".3f", answered),
            "error_deg": fmt(np.rad2deg(s.err_rad), ".3f", answered),
            "homing_length": fmt(s.length, ".6f"),
            "n_used": ints(s.n_used),
            "confidence": fmt(s.confidence, ".4f"),
            "answered": ints(answered),
        }
        writer.writerows(zip(*(columns[c] for c in PAIRS_COLUMNS), strict=True))
    return atomic_write_text(path, rows.getvalue())
