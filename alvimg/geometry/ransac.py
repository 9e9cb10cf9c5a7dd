"""Batched adaptive RANSAC over matched bearings, and the sampling it draws from."""

from __future__ import annotations

import numpy as np


def outer9(b, a) -> np.ndarray:
    """Per-match products ``b_i a_j`` at index ``3 i + j``: (..., N, 3) x 2 -> (..., N, 9).

    One row of the 8-point system ``b^T E a = 0``; for a matrix ``X`` (3, 3), ``b^T X a`` is
    ``X.reshape(9) @ row``, so a whole batch of hypotheses is tested on every match by one
    matrix product instead of batched 3 x 3 products per match.
    """
    return (b[..., :, None] * a[..., None, :]).reshape(*a.shape[:-1], 9)


class Matches:
    """Matched bearings (M, 3) of views a and b with the products the models need.

    ``ba`` (:func:`outer9` of b and a) gives ``b . R a`` and ``b^T E a``; ``aa`` and ``bb``
    give ``|E a|^2 = a^T (E^T E) a`` and ``|E^T b|^2``.
    """

    def __init__(self, a, b):
        self.a, self.b = a, b
        self.ba, self.aa, self.bb = outer9(b, a), outer9(a, a), outer9(b, b)

    def __len__(self) -> int:
        return len(self.a)

    def __getitem__(self, idx) -> Matches:
        out = Matches.__new__(Matches)
        out.a, out.b, out.ba, out.aa, out.bb = (
            self.a[idx],
            self.b[idx],
            self.ba[idx],
            self.aa[idx],
            self.bb[idx],
        )
        return out


def hypotheses_needed(w: float, size: int, confidence: float = 0.999) -> float:
    """Samples ``k`` after which all ``k`` missing an all-inlier sample of ``size`` matches
    is less likely than ``1 - confidence``, at inlier ratio ``w``: ``(1 - w^size)^k <
    1 - confidence`` (0 when every sample is all inliers)."""
    p_good = w**size
    return np.log(1 - confidence) / np.log1p(-p_good) if p_good < 1 else 0


def count_confidence(n, half: float) -> np.ndarray:
    """``n / (n + half)``: a confidence in [0, 1) from a count of supporting matches or
    landmarks (0.5 at ``half``); the one formula of the alignment's and the methods'."""
    n = np.asarray(n, dtype=float)
    return n / (n + half)


def samples(rng, m: int, k: int, size: int) -> np.ndarray:
    """Up to ``k`` random sets of ``size`` distinct indices out of ``m``: shape (<=k, size).

    Drawn with replacement and rows with a repeated index dropped, which is vectorised and,
    for the match counts here, loses few rows.
    """
    idx = rng.integers(0, m, size=(k, size))
    srt = np.sort(idx, axis=1)
    distinct = (srt[:, 1:] != srt[:, :-1]).all(axis=1)  # np.diff's checks cost a fifth
    return idx[distinct] if distinct.any() else np.argsort(rng.random((1, m)))[:, :size]


def ransac(
    fit,
    inliers_of,
    size,
    threshold,
    data,
    iterations,
    rng,
    confidence=0.999,
    pool=None,
    max_hypotheses=None,
    batch=50,
):
    """Batched adaptive RANSAC: the best model of ``fit`` and its inliers over all matches.

    ``data`` is (every match, the subset that ranks hypotheses), both :class:`Matches`;
    ``fit`` maps :func:`outer9` rows (..., N, 9) to models (..., 3, 3) and ``inliers_of``
    (models, matches, threshold) to inlier masks. Hypotheses come in batches of ``batch``
    (or ``max_hypotheses`` if fewer), drawn from ``pool`` (match indices; default all);
    sampling stops once a batch-best inlier ratio makes another good sample unlikely to be
    missed (:func:`hypotheses_needed`) or after ``max_hypotheses`` (default
    ``iterations``). The winner is refit on its inliers up to three times (until they no
    longer change).
    """
    full, scored = data
    m, n_sub = len(full), len(scored)
    cap = max_hypotheses or iterations
    best, best_count, drawn, needed = None, -1, 0, cap
    while drawn < min(needed, cap):
        n_draw = min(batch, cap)
        sample = samples(rng, m if pool is None else len(pool), n_draw, size)
        if pool is not None:
            sample = pool[sample]
        drawn += n_draw
        hyp = fit(full.ba[sample])
        counts = inliers_of(hyp, scored, threshold).sum(axis=-1)
        k = int(counts.argmax())
        if counts[k] > best_count:
            best, best_count = hyp[k], int(counts[k])
            needed = hypotheses_needed(max(best_count / n_sub, 1e-9), size, confidence)
    model = best
    inliers = inliers_of(model, full, threshold)
    for _ in range(3):
        if inliers.sum() < size:
            break
        model = fit(full.ba[inliers])
        refit = inliers_of(model, full, threshold)
        if np.array_equal(refit, inliers):
            break  # converged: another refit would give this model and these inliers again
        inliers = refit
    return model, inliers
