"""Stage 3, alignment: the rotation between a current and a home panorama.

ALV homing needs both views in one frame. Modes (``--align``):

- ``compass``: the ``heading`` column of both captures.
- ``visual``: a rotational image-difference compass (:func:`visual_compass_yaws`): the column
  shift that minimises the sum of squared differences between two panoramas, found for every
  pair at once by FFT cross-correlation, with parabolic sub-column refinement.
- ``features``: matched SIFT bearings (:func:`estimate_rotation`): RANSAC over two models,
  a pure rotation (``b = R a``) and a rotation plus translation (essential matrix,
  ``b^T [t]x R a = 0``), refined on the inliers; the more parsimonious model that explains the
  matches wins. Parallax from the baseline between grid captures breaks a pure-rotation fit,
  which is why the essential model is there. The full 3-D rotation is estimated and its yaw
  used.
- ``none``: assume the current heading equals the home's.
- ``truth``: the true headings (``heading_true`` column, or ``heading`` when the dataset's
  ``heading_source`` is ``ground_truth``).

Everything returns a relative yaw ``delta = heading_current - heading_home`` (radians): the
current view's camera-frame bearings map to the home's camera frame by
``world_from_cam_yaw(delta)``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from alvimg.conventions import Projection, wrap_pi
from alvimg.errors import AlvimgError

ALIGN_MODES = ("compass", "visual", "features", "none", "truth")


@dataclass(frozen=True)
class AlignSettings:
    """Rotation estimation settings (features mode) and the visual compass's image size."""

    ransac_iterations: int = 300  # hypotheses per model and pair
    rotation_threshold_deg: float = 1.0  # pure-rotation inlier: angle between R a and b
    epipolar_threshold_deg: float = 0.5  # essential inlier: angle of a bearing to its plane
    min_inliers: int = 12  # fewer inliers than this: the estimate fails (visible fallback)
    rotation_preference: float = 0.8  # pure rotation wins if it has >= this x essential inliers
    score_subset: int = 200  # RANSAC ranks hypotheses on at most this many matches
    seed: int = 0  # RANSAC sampling seed (estimates are reproducible)
    visual_width: int = 512  # the visual compass resamples panoramas to this width
    visual_lat_band_deg: tuple[float, float] = (-20.0, 20.0)  # rows the visual compass uses

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "visual_lat_band_deg", tuple(float(a) for a in self.visual_lat_band_deg)
        )
        if self.ransac_iterations < 1 or self.min_inliers < 3:
            raise AlvimgError(
                f"ransac_iterations={self.ransac_iterations} must be >= 1 and "
                f"min_inliers={self.min_inliers} >= 3"
            )


@dataclass
class RotationEstimate:
    """The rotation taking bearings of view ``a`` to view ``b`` (``b ~ R a``).

    Attributes
    ----------
    b_from_a : ndarray of shape (3, 3)
    yaw_rad : float
        Yaw part of ``b_from_a`` as a heading difference: ``heading_a - heading_b``.
    model : "rotation", "essential" or "failed"
    n_matches, n_inliers : int
    inliers : ndarray of bool, shape (M,)
    translation : ndarray of shape (3,)
        Unit direction of view a's centre seen from view b (b's frame); zeros for rotation.
    """

    b_from_a: np.ndarray
    yaw_rad: float
    model: str
    n_matches: int
    n_inliers: int
    inliers: np.ndarray
    translation: np.ndarray

    @property
    def ok(self) -> bool:
        return self.model != "failed"


def yaw_from_rotation(b_from_a) -> np.ndarray:
    """Heading difference ``heading_a - heading_b`` (rad) of rotations ``(..., 3, 3)``.

    ``world_from_cam_yaw(delta)`` is ``[[c, s, 0], [-s, c, 0], [0, 0, 1]]``; this is the
    least-squares yaw of any rotation in that form.
    """
    r = np.asarray(b_from_a, dtype=float)
    return wrap_pi(np.arctan2(r[..., 0, 1] - r[..., 1, 0], r[..., 0, 0] + r[..., 1, 1]))


# --------------------------------------------------------------------------------------------
# Model fitting, batched over hypotheses
# --------------------------------------------------------------------------------------------
def kabsch(a, b, weights=None) -> np.ndarray:
    """Rotations ``(..., 3, 3)`` minimising ``sum w |b - R a|^2`` for bearings ``(..., N, 3)``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if weights is not None:
        b = b * np.asarray(weights, dtype=float)[..., None]
    m = np.einsum("...ni,...nj->...ij", b, a)
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def _essential_8pt(a, b, weights=None) -> np.ndarray:
    """Essential matrices ``(..., 3, 3)`` with ``b^T E a = 0`` from bearings ``(..., N, 3)``."""
    rows = (b[..., :, None] * a[..., None, :]).reshape(*a.shape[:-1], 9)
    if weights is not None:
        rows = rows * np.asarray(weights, dtype=float)[..., None]
    if rows.shape[-2] == 8:
        # Minimal samples: the null vector of the 8 x 9 rows is the last column of the
        # complete QR of their transpose (the same vector, a third of the eigh time).
        e = np.linalg.qr(np.swapaxes(rows, -1, -2), mode="complete")[0][..., :, 8]
    else:
        # The least-squares null vector: rows^T rows' eigenvector of the smallest eigenvalue.
        e = np.linalg.eigh(np.swapaxes(rows, -1, -2) @ rows)[1][..., :, 0]
    e = e.reshape(*a.shape[:-2], 3, 3)
    # Project onto the essential manifold: two equal singular values, one zero.
    u, _, vt = np.linalg.svd(e)
    return u @ np.diag([1.0, 1.0, 0.0]) @ vt


def _rotation_residual(r, a, b) -> np.ndarray:
    """Angle (rad) between ``R a`` and ``b``; r (..., 3, 3), a and b (M, 3) -> (..., M)."""
    cos = np.sum((r @ a.T) * b.T, axis=-2)
    return np.arccos(np.clip(cos, -1.0, 1.0))


def _epipolar_residual(e, a, b) -> np.ndarray:
    """Larger angle (rad) of ``a`` and ``b`` to their epipolar planes; e (..., 3, 3)."""
    n_b = e @ a.T  # (..., 3, M): epipolar plane normals in b's frame
    n_a = np.swapaxes(e, -1, -2) @ b.T  # ... and in a's frame
    alg = np.abs(np.sum(n_b * b.T, axis=-2))  # |b^T E a|, the same from both sides
    eps = 1e-12
    s_b = alg / np.sqrt(np.sum(n_b * n_b, axis=-2) + eps)
    s_a = alg / np.sqrt(np.sum(n_a * n_a, axis=-2) + eps)
    return np.arcsin(np.clip(np.maximum(s_a, s_b), 0.0, 1.0))


def _decompose_essential(e, a, b) -> tuple[np.ndarray, np.ndarray]:
    """The (R, t) of ``E = [t]x R`` that puts the most points in front of both views."""
    u, _, vt = np.linalg.svd(e)
    if np.linalg.det(u) < 0:
        u = -u
    if np.linalg.det(vt) < 0:
        vt = -vt
    w = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    best, best_count = None, -1
    for r in (u @ w @ vt, u @ w.T @ vt):
        for t in (u[:, 2], -u[:, 2]):
            # Depths of lam_b b = lam_a R a + t, least squares per point.
            ra = a @ r.T
            c = np.einsum("mi,mi->m", b, ra)
            bt, rt = b @ t, ra @ t
            det = np.maximum(1.0 - c**2, 1e-12)
            lam_b = (bt - c * rt) / det
            lam_a = (c * bt - rt) / det
            count = int(np.count_nonzero((lam_a > 0) & (lam_b > 0)))
            if count > best_count:
                best, best_count = (r, t), count
    return best


def estimate_rotation(
    bearings_a, bearings_b, settings: AlignSettings = AlignSettings(), rng=None
) -> RotationEstimate:
    """The rotation between two views from matched bearing pairs, robust to outliers.

    Parameters
    ----------
    bearings_a, bearings_b : ndarray of shape (M, 3)
        Unit bearings of the same M landmarks in view a's and view b's camera frames.
    settings : RANSAC thresholds and iterations.
    rng : numpy Generator (default: seeded from ``settings.seed``).

    Returns
    -------
    RotationEstimate
        ``model == "failed"`` (identity rotation) when fewer than ``settings.min_inliers``
        matches fit either model.
    """
    a = np.asarray(bearings_a, dtype=float)
    b = np.asarray(bearings_b, dtype=float)
    m = len(a)
    failed = RotationEstimate(np.eye(3), 0.0, "failed", m, 0, np.zeros(m, bool), np.zeros(3))
    if m < max(settings.min_inliers, 8):
        return failed
    rng = np.random.default_rng(settings.seed) if rng is None else rng
    thr_rot = np.deg2rad(settings.rotation_threshold_deg)
    thr_epi = np.deg2rad(settings.epipolar_threshold_deg)

    # Hypotheses are scored on a random subset (enough to rank them) and the winner is
    # refined on every match.
    sub = rng.permutation(m)[: settings.score_subset] if m > settings.score_subset else slice(None)
    data = (a, b, a[sub], b[sub])
    # Rotation + translation from the 8-point essential matrix, then a pure rotation from
    # 3-point Kabsch (2 would do; 3 is better conditioned). Matches that fit a pure rotation
    # also fit every essential matrix [t]x R, so rotation hypotheses are drawn from the
    # essential inliers; and the rotation model only wins when it explains most of them,
    # when one batch of hypotheses finds it almost surely.
    e, epi_inliers = _ransac(_essential_8pt, _epipolar_residual, 8, thr_epi, data, settings, rng)
    pool = np.flatnonzero(epi_inliers) if epi_inliers.sum() >= 8 else None
    r, rot_inliers = _ransac(
        kabsch,
        _rotation_residual,
        3,
        thr_rot,
        data,
        settings,
        rng,
        pool=pool,
        max_hypotheses=50 if pool is not None else None,
    )
    n_rot, n_epi = int(rot_inliers.sum()), int(epi_inliers.sum())

    if n_rot >= settings.min_inliers and n_rot >= settings.rotation_preference * n_epi:
        return RotationEstimate(
            r, float(yaw_from_rotation(r)), "rotation", m, n_rot, rot_inliers, np.zeros(3)
        )
    if n_epi >= settings.min_inliers:
        r_e, t = _decompose_essential(e, a[epi_inliers], b[epi_inliers])
        return RotationEstimate(
            r_e, float(yaw_from_rotation(r_e)), "essential", m, n_epi, epi_inliers, t
        )
    return failed


def _ransac(
    fit,
    residual,
    size,
    threshold,
    data,
    settings,
    rng,
    confidence=0.999,
    pool=None,
    max_hypotheses=None,
):
    """Batched adaptive RANSAC: the best model of ``fit`` and its inliers over all matches.

    Hypotheses come in batches of 50, drawn from ``pool`` (match indices; default all);
    sampling stops once a batch-best inlier ratio ``w`` makes another good sample unlikely to
    be missed (``(1 - w^size)^k < 1 - confidence``) or after ``max_hypotheses`` (default
    ``settings.ransac_iterations``). The winner is refit on its inliers up to three times
    (until they no longer change).
    """
    a, b, a_sub, b_sub = data
    m, n_sub = len(a), len(a_sub)
    cap = max_hypotheses or settings.ransac_iterations
    best, best_count, drawn, needed = None, -1, 0, cap
    while drawn < min(needed, cap):
        sample = _samples(rng, m if pool is None else len(pool), 50, size)
        if pool is not None:
            sample = pool[sample]
        drawn += 50
        hyp = fit(a[sample], b[sample])
        counts = (residual(hyp, a_sub, b_sub) < threshold).sum(axis=-1)
        k = int(counts.argmax())
        if counts[k] > best_count:
            best, best_count = hyp[k], int(counts[k])
            w = max(best_count / n_sub, 1e-9)
            p_good = w**size
            needed = np.log(1 - confidence) / np.log1p(-p_good) if p_good < 1 else 0
    model = best
    inliers = residual(model, a, b) < threshold
    for _ in range(3):
        if inliers.sum() < size:
            break
        model = fit(a[inliers], b[inliers])
        refit = residual(model, a, b) < threshold
        if np.array_equal(refit, inliers):
            break  # converged: another refit would give this model and these inliers again
        inliers = refit
    return model, inliers


def _samples(rng, m: int, k: int, size: int) -> np.ndarray:
    """Up to ``k`` random sets of ``size`` distinct indices out of ``m``: shape (<=k, size).

    Drawn with replacement and rows with a repeated index dropped, which is vectorised and,
    for the match counts here, loses few rows.
    """
    idx = rng.integers(0, m, size=(k, size))
    srt = np.sort(idx, axis=1)
    distinct = (np.diff(srt, axis=1) > 0).all(axis=1)
    return idx[distinct] if distinct.any() else np.argsort(rng.random((1, m)))[:, :size]


# --------------------------------------------------------------------------------------------
# Visual compass
# --------------------------------------------------------------------------------------------
def visual_compass_spectra(
    images: list[np.ndarray], projection: Projection, settings: AlignSettings = AlignSettings()
) -> np.ndarray:
    """Row spectra of each panorama's latitude band, the visual compass's input.

    Parameters
    ----------
    images : list of ndarray (H, W), uint8
        Grey panoramas, all in ``projection`` (sizes may differ).

    Returns
    -------
    spectra : ndarray of shape (n, R, K), complex
        rfft along the columns of the mean-free, band-limited image at ``visual_width``.
    """
    import cv2

    width = settings.visual_width
    lo, hi = np.deg2rad(settings.visual_lat_band_deg)
    out = []
    for img in images:
        height = max(1, int(round(img.shape[0] * width / img.shape[1])))
        small = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32)
        lat = projection.lat_from_row(np.arange(height), height)
        band = small[(lat >= lo) & (lat <= hi)]
        band = band - band.mean(axis=1, keepdims=True)
        out.append(np.fft.rfft(band, axis=1))
    rows = min(s.shape[0] for s in out)
    return np.stack([s[:rows] for s in out])


def visual_compass_yaws(spectra, homes, currents) -> np.ndarray:
    """Relative yaws ``heading_current - heading_home`` (rad) by rotational image difference.

    Parameters
    ----------
    spectra : ndarray (n, R, K) from :func:`visual_compass_spectra`
    homes, currents : ndarray of int, shape (P,)
        Index pairs.

    Returns
    -------
    delta : ndarray of shape (P,), radians in [-pi, pi)
        The shift s (as an angle) minimising ``sum (I_cur[u - s] - I_home[u])^2``, refined to
        sub-column precision with a parabola through the best three shifts.
    """
    spectra = np.asarray(spectra)
    width = 2 * (spectra.shape[-1] - 1)
    homes = np.asarray(homes, dtype=np.intp)
    currents = np.asarray(currents, dtype=np.intp)
    out = np.empty(len(homes))
    chunk = 256  # bounded memory for many pairs
    for s in range(0, len(homes), chunk):
        h, c = homes[s : s + chunk], currents[s : s + chunk]
        cross = np.einsum("prk,prk->pk", spectra[h], np.conj(spectra[c]))
        # corr[p, s] = sum_u I_home[u] I_cur[u - s]; SSD = const - 2 corr.
        corr = np.fft.irfft(cross, n=width, axis=-1)
        k = corr.argmax(axis=-1)
        rows = np.arange(len(k))
        y0, y1, y2 = corr[rows, k - 1], corr[rows, k], corr[rows, (k + 1) % width]
        denom = y0 - 2.0 * y1 + y2
        frac = np.where(np.abs(denom) > 1e-12, 0.5 * (y0 - y2) / np.where(denom == 0, 1, denom), 0)
        out[s : s + chunk] = (k + np.clip(frac, -0.5, 0.5)) * (2.0 * np.pi / width)
    return wrap_pi(out)


# --------------------------------------------------------------------------------------------
# Matching and verifying every pair of a dataset, cached
# --------------------------------------------------------------------------------------------
PAIRS_VERSION = 4  # bump when the cached pair files change meaning (4: content keys)
FLUSH_S = 5.0  # new pairs reach their row files at least this often (an interrupt loses less)
MODEL_CODES = {"failed": 0, "rotation": 1, "essential": 2}


@dataclass
class PairMatches:
    """Verified matches between captures i and j (i < j), and the rotation ``j_from_i``.

    ``matches`` (M, 2) holds keypoint indices (in i, in j); ``inliers`` (M,) marks those that
    fit the estimated model; ``estimate`` is the rotation ``R`` with ``b_j ~ R b_i``.
    """

    matches: np.ndarray
    inliers: np.ndarray
    estimate: RotationEstimate


def _write_row(path, row_key: str, row: dict[str, tuple[str, PairMatches]]) -> None:
    """One row file: every pair's arrays concatenated (few members load fast).

    ``row_key`` is the feature key of the row's image; ``row`` maps a partner's cache name to
    (its feature key, the pair).
    """
    from alvimg.utils import atomic_path

    names = sorted(row)
    pms = [row[n][1] for n in names]
    counts = np.array([len(p.matches) for p in pms], dtype=np.int64)
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(
            tmp,
            version=np.array(PAIRS_VERSION),
            key=np.array(row_key),
            partner_keys=np.array([row[n][0] for n in names], dtype=str),
            partners=np.array(names, dtype=str),
            counts=counts,
            matches=np.concatenate([p.matches for p in pms] or [np.zeros((0, 2))]).astype(np.int32),
            inliers=np.concatenate([p.inliers for p in pms] or [np.zeros(0, bool)]),
            rotation=np.array([p.estimate.b_from_a for p in pms]).reshape(-1, 3, 3),
            translation=np.array([p.estimate.translation for p in pms]).reshape(-1, 3),
            model=np.array([MODEL_CODES[p.estimate.model] for p in pms], dtype=np.int8),
        )


def _read_row(path, row_key: str) -> dict[str, tuple[str, PairMatches]]:
    """The cached pairs of one row file: partner cache name -> (partner feature key, pair).

    {} when the file is missing, damaged (every member is read, which checks its CRC), of
    another version, inconsistent, or made from other features of the row's image.
    """
    from pathlib import Path

    if not Path(path).is_file():
        return {}
    try:
        with np.load(path) as f:
            if int(f["version"]) != PAIRS_VERSION or str(f["key"]) != row_key:
                return {}
            names, counts = f["partners"].tolist(), f["counts"]
            partner_keys = f["partner_keys"].tolist()
            matches, inliers = f["matches"].astype(np.intp), f["inliers"]
            rotation, translation, model = f["rotation"], f["translation"], f["model"]
        n = len(names)
        consistent = (
            len(partner_keys) == n
            and counts.shape == (n,)
            and np.all(counts >= 0)
            and int(counts.sum()) == len(matches) == len(inliers)
            and matches.ndim == 2
            and matches.shape[1] == 2
            and rotation.shape == (n, 3, 3)
            and translation.shape == (n, 3)
            and model.shape == (n,)
        )
    except Exception:  # a damaged cache file is simply redone
        return {}
    if not consistent:
        return {}
    codes = {v: k for k, v in MODEL_CODES.items()}
    yaw = yaw_from_rotation(rotation)
    out, start = {}, 0
    for k, name in enumerate(names):
        stop = start + int(counts[k])
        inl = inliers[start:stop]
        est = RotationEstimate(
            rotation[k],
            float(yaw[k]),
            codes[int(model[k])],
            stop - start,
            int(inl.sum()),
            inl,
            translation[k],
        )
        out[name] = (partner_keys[k], PairMatches(matches[start:stop], inl, est))
        start = stop
    return out


def pairs_dir(cache_dir, feature_settings, match_settings, align_settings):
    """The cache folder ``pairs-<hash>`` of one setting, beside the feature folder."""
    from dataclasses import asdict
    from pathlib import Path

    from alvimg.utils import settings_hash

    key = settings_hash(
        (PAIRS_VERSION, asdict(feature_settings), asdict(match_settings), asdict(align_settings))
    )
    return Path(cache_dir) / f"pairs-{key}"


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
        from pathlib import Path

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


def match_pairs_job(job, match_settings, align_settings) -> list[tuple[int, int, PairMatches]]:
    """Worker: match and verify pairs ``(i, j)``, i < j, from their feature files.

    ``job`` is a list of ``(i, file_i, j, file_j)``. Feature files go through a per-process
    memo, so a worker reads each image once however many pairs it appears in.
    """
    from alvimg.features import load_features_memo, match_features, single_threaded_worker

    single_threaded_worker()
    out = []
    for i, file_i, j, file_j in job:
        fi, fj = load_features_memo(file_i), load_features_memo(file_j)
        m = match_features(fi, fj, match_settings)
        # The seed depends on the pair only, so results do not depend on the work split.
        est = estimate_rotation(
            fi.bearings_cam[m[:, 0]],
            fj.bearings_cam[m[:, 1]],
            align_settings,
            rng=np.random.default_rng((align_settings.seed, i, j)),
        )
        out.append((i, j, PairMatches(m, est.inliers, est)))
    return out


def pair_jobs(pairs, feature_file, size: int = 8) -> list[list[tuple]]:
    """Pairs ``(i, j)`` cut into jobs of at most ``size``, grouped by image for the memo."""
    pairs = sorted(pairs)
    return [
        [(i, feature_file(i), j, feature_file(j)) for i, j in pairs[k : k + size]]
        for k in range(0, len(pairs), size)
    ]
