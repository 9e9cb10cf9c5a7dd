"""Stage 3, alignment: the rotation between a current and a home panorama.

ALV homing needs both views in one frame. Modes (``--align``):

- ``both`` (evaluate's default): the compass as a prior and the images where they tell the
  rotation (:func:`alvimg.pairs.both.align_both`: each pair's own verified rotation, else
  the headings of a rotation average over the pair graph anchored to the compass); without
  a heading column it is ``features``.
- ``compass``: the ``heading`` column of both captures.
- ``visual``: a rotational image-difference compass (:func:`visual_compass_yaws`): the column
  shift that minimises the sum of squared differences between two panoramas, found for every
  pair at once by FFT cross-correlation, with parabolic sub-column refinement.
- ``features``: matched SIFT bearings
  (:func:`alvimg.geometry.estimate.estimate_rotation`, verified per pair by
  :mod:`alvimg.pairs`): RANSAC over two models,
  a pure rotation (``b = R a``) and a rotation plus translation (essential matrix,
  ``b^T [t]x R a = 0``), refined on the inliers; the more parsimonious model that explains the
  matches wins. Parallax from the baseline between grid captures breaks a pure-rotation fit,
  which is why the essential model is there. The full 3-D rotation is estimated and its yaw
  used.
- ``none``: assume the current heading equals the home's.
- ``truth``: the true headings (``heading_true`` column, or ``heading`` when the dataset's
  ``heading_source`` is ``ground_truth``).

Where headings are given (a compass), pairs that fail to verify are matched again with a
looser ratio and verified under the compass rotation (:func:`alvimg.geometry.translation.estimate_guided`: a yaw search
near the compass, the 2-DoF translation by two-point RANSAC), in every mode.

:func:`align_pairs` is the dispatcher of the modes that decide pair by pair (``alvimg
evaluate`` and the online agent): per pair the yaw, a status, the model, the inliers and a
confidence; ``both``, which needs every pair's rotation at once (the pair graph), is
:func:`alvimg.pairs.both.align_both`, called by evaluate beside it. A pair whose evidence is too
weak (fewer than ``min_inliers`` inliers; a visual compass below ``visual_min_confidence``)
is *not aligned*: methods that need the rotation give no direction there, instead of a
fallback of unknown error.

Everything returns a relative yaw ``delta = heading_current - heading_home`` (radians): the
current view's camera-frame bearings map to the home's camera frame by
``world_from_cam_yaw(delta)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from alvimg.conventions import Projection, wrap_pi
from alvimg.errors import AlvimgError
from alvimg.geometry.ransac import count_confidence
from alvimg.geometry.settings import AlignSettings

ALIGN_MODES = ("both", "compass", "visual", "features", "none", "truth")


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


def visual_compass(spectra, homes, currents) -> tuple[np.ndarray, np.ndarray]:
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
    confidence : ndarray of shape (P,), in [0, 1]
        The normalised cross-correlation of the two mean-free bands at that shift (clipped at
        0): 1 for identical views, near 0 when no shift makes them alike. It measures how
        alike the views are, which is what a rotational image difference needs (on
        office_grid it separates good yaws from bad better than the peak's distinctness).
    """
    spectra = np.asarray(spectra)
    width = 2 * (spectra.shape[-1] - 1)
    homes = np.asarray(homes, dtype=np.intp)
    currents = np.asarray(currents, dtype=np.intp)
    # Each band's energy, sum_u I[u]^2, is its autocorrelation at lag 0.
    energy = np.fft.irfft(np.einsum("nrk,nrk->nk", spectra, np.conj(spectra)).real, n=width)[:, 0]
    out = np.empty(len(homes))
    conf = np.empty(len(homes))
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
        norm = np.sqrt(np.maximum(energy[h] * energy[c], 1e-30))
        conf[s : s + chunk] = np.clip(y1 / norm, 0.0, 1.0)
    return wrap_pi(out), conf


def visual_compass_yaws(spectra, homes, currents) -> np.ndarray:
    """The yaws of :func:`visual_compass` without their confidence."""
    return visual_compass(spectra, homes, currents)[0]


NOT_ALIGNED = "not_aligned"


@dataclass
class PairAlignment:
    """The relative yaw of P (home, current) pairs and the evidence behind each.

    Attributes
    ----------
    delta_rad : ndarray of shape (P,)
        ``heading_current - heading_home`` (rad, [-pi, pi)); NaN where not aligned.
    aligned : ndarray of bool, shape (P,)
        False where the evidence was too weak: methods that need the rotation abstain there.
    status : ndarray of str, shape (P,)
        ``compass``, ``truth``, ``none``, ``visual``, ``features``, ``fallback:visual`` (the
        features failed and a confident visual compass took over) or ``not_aligned``.
    model : ndarray of str, shape (P,)
        The feature model (``rotation``, ``essential``, ``guided``, ``failed``); "" otherwise.
    n_inliers : ndarray of int, shape (P,)
        Matches that fit the feature model (0 when none was estimated).
    confidence : ndarray of shape (P,), in [0, 1]
        1 for given headings (compass, truth, none: trusted as given); for the visual compass
        its normalised correlation; for features ``n / (n + min_inliers)`` of the n inliers
        (0.5 at the acceptance limit), 0 where the estimate failed.
    compass_disagreement_rad, images_decide, graph : optional
        What :mod:`alvimg.pairs.decide` and :mod:`alvimg.pairs.both` add (evaluate, every mode with a heading column).
    """

    delta_rad: np.ndarray
    aligned: np.ndarray
    status: np.ndarray
    model: np.ndarray
    n_inliers: np.ndarray
    confidence: np.ndarray
    # Per pair, the images' yaw minus the compass's (rad); NaN where either is unknown.
    compass_disagreement_rad: np.ndarray | None = None
    # Per pair, whether the images alone determined the rotation (alvimg.pairs.decide).
    images_decide: np.ndarray | None = None
    # The rotation average over the pair graph (alvimg.pairs.rotation_average.YawAverage)
    # where a heading column exists, else None.
    graph: object = None


def feature_confidence(n_inliers, ok, settings: AlignSettings = AlignSettings()) -> np.ndarray:
    """Confidence ``n / (n + min_inliers)`` of feature rotations with n inliers; 0 if not ok."""
    return np.where(ok, count_confidence(n_inliers, settings.min_inliers), 0.0)


def align_pairs(
    mode: str,
    home,
    current,
    settings: AlignSettings = AlignSettings(),
    headings_rad=None,
    feature_yaw=None,
    feature_model=None,
    feature_inliers=None,
    visual=None,
) -> PairAlignment:
    """Relative yaws of (home, current) pairs by one alignment mode, with abstention.

    Parameters
    ----------
    mode : one of :data:`ALIGN_MODES` (``truth`` is ``compass`` with the true headings)
    home, current : ndarray of int, shape (P,)
        Capture indices.
    headings_rad : ndarray of shape (N,), compass radians per capture (compass, truth)
    feature_yaw, feature_model, feature_inliers : ndarrays of shape (P,) (features)
        Each pair's feature estimate, yaw already as ``heading_current - heading_home``.
    visual : callable (home, current) -> (delta_rad, confidence), optional
        The visual compass on index arrays; called only for the pairs that need it (every
        pair in ``visual`` mode, the failed ones in ``features`` mode).

    Returns
    -------
    PairAlignment
        A pair whose evidence is below ``settings`` (fewer than ``min_inliers`` feature
        inliers, a visual confidence below ``visual_min_confidence``) is not aligned: NaN
        delta, never a silent fallback of unknown error.
    """
    home = np.asarray(home, dtype=np.intp)
    current = np.asarray(current, dtype=np.intp)
    p = len(home)
    out = PairAlignment(
        np.zeros(p),
        np.ones(p, bool),
        np.full(p, mode, dtype=object),
        np.full(p, "", dtype=object),
        np.zeros(p, np.intp),
        np.ones(p),
    )
    if mode in ("compass", "truth"):
        h = np.asarray(headings_rad, dtype=float)
        out.delta_rad = wrap_pi(h[current] - h[home])
        return out
    if mode == "none":
        return out
    todo = np.ones(p, bool)
    if mode == "features":
        out.model = np.asarray(feature_model, dtype=object).copy()
        out.n_inliers = np.asarray(feature_inliers, dtype=np.intp).copy()
        ok = out.model != "failed"
        out.delta_rad = np.where(ok, wrap_pi(np.asarray(feature_yaw, dtype=float)), np.nan)
        out.confidence = feature_confidence(out.n_inliers, ok, settings)
        todo = ~ok if settings.visual_fallback else np.zeros(p, bool)
        out.aligned = ok
        out.status[~ok] = NOT_ALIGNED
    elif mode == "both":
        raise AlvimgError("align both needs the pair graph: alvimg.pairs.both.align_both")
    elif mode != "visual":
        raise AlvimgError(f"align mode {mode!r} is not one of {', '.join(ALIGN_MODES)}")
    if todo.any():
        if visual is None:
            raise AlvimgError(f"align {mode}: the visual compass needs the images")
        yaw, conf = (np.asarray(v, dtype=float) for v in visual(home[todo], current[todo]))
        good = conf >= settings.visual_min_confidence
        idx = np.flatnonzero(todo)
        out.delta_rad[idx] = np.where(good, yaw, np.nan)
        out.confidence[idx] = conf
        out.aligned[idx] = good
        out.status[idx] = np.where(
            good, "fallback:visual" if mode == "features" else "visual", NOT_ALIGNED
        )
    return out
