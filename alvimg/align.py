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

Where headings are given (a compass), pairs that fail to verify are matched again with a
looser ratio and verified under the compass rotation (:func:`estimate_guided`: a yaw search
near the compass, the 2-DoF translation by two-point RANSAC), in every mode.

:func:`align_pairs` is the one dispatcher (``alvimg evaluate`` and the online agent): per
pair the yaw, a status, the model, the inliers and a confidence. A pair whose evidence is too
weak (fewer than ``min_inliers`` inliers; a visual compass below ``visual_min_confidence``)
is *not aligned*: methods that need the rotation give no direction there, instead of a
fallback of unknown error.

Everything returns a relative yaw ``delta = heading_current - heading_home`` (radians): the
current view's camera-frame bearings map to the home's camera frame by
``world_from_cam_yaw(delta)``.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np

from alvimg.conventions import Projection, wrap_pi
from alvimg.errors import AlvimgError
from alvimg.validate import (
    COUNT,
    FRACTION,
    LATITUDE,
    NON_NEGATIVE,
    POSITIVE_COUNT,
    Number,
    check_numbers,
    number_rules,
)

ALIGN_MODES = ("compass", "visual", "features", "none", "truth")


@number_rules(
    ransac_iterations=POSITIVE_COUNT,
    rotation_threshold_deg=Number(lo=0, lo_open=True, hi=180, unit="degrees"),
    epipolar_threshold_deg=Number(lo=0, lo_open=True, hi=90, unit="degrees"),
    min_inliers=Number(lo=3, whole=True),
    rotation_preference=NON_NEGATIVE,
    rotation_min_inliers=COUNT,
    guided_ratio=Number(lo=0, lo_open=True, hi=1),
    guided_threshold_deg=Number(lo=0, lo_open=True, hi=90, unit="degrees"),
    compass_tolerance_deg=Number(lo=0, hi=180, unit="degrees"),
    guided_below=COUNT,
    guided_gain=NON_NEGATIVE,
    guided_retry_ratio=FRACTION,
    loose_ratio=FRACTION,
    loose_chance_factor=NON_NEGATIVE,
    score_subset=POSITIVE_COUNT,
    seed=Number(whole=True),
    visual_width=Number(lo=16, hi=65536, whole=True, unit="pixels"),
    visual_lat_band_deg=LATITUDE,
    visual_min_confidence=FRACTION,
)
@dataclass(frozen=True)
class AlignSettings:
    """Rotation estimation settings (features mode) and the visual compass's image size."""

    ransac_iterations: int = 300  # hypotheses per model and pair
    rotation_threshold_deg: float = 1.0  # pure-rotation inlier: angle between R a and b
    epipolar_threshold_deg: float = 0.5  # essential inlier: angle of a bearing to its plane
    min_inliers: int = 12  # fewer inliers than this: the estimate fails (visible fallback)
    rotation_preference: float = 0.8  # pure rotation wins if it has >= this x essential inliers
    # A pure rotation also needs this many inliers: on a wide baseline a handful of matches on
    # distant or repeated structure fit a rotation by chance (a real pair 2.4 m apart was
    # taken for a pure rotation on 16 inliers, 145 deg wrong); every office render pair that
    # is not a rotation has essential inliers, and the rotation model never won there.
    rotation_min_inliers: int = 40
    # Compass-guided verification (where headings are given): pairs whose unguided estimate
    # fails are matched again with a looser ratio and verified against the epipolar
    # constraint with the compass rotation (only the 2-DoF translation unknown).
    guided: bool = True
    guided_ratio: float = 0.9  # Lowe ratio of the guided second matching pass
    guided_threshold_deg: float = 3.0  # epipolar inlier angle under the compass rotation
    compass_tolerance_deg: float = 15.0  # a feature yaw this far from the compass is rejected
    # Also try the guided pass on verified pairs with fewer inliers than this (0 = off); it
    # replaces the estimate if it agrees on the yaw and has guided_gain x its inliers.
    # evaluate turns it on (EVALUATE_ALIGNMENT: below 100, guided_ratio 0.95; measured there).
    # Here, at 50 with ratio 0.9 (alv_matched AAE, compass / features): night views against
    # day homes (office_conditions/night x office_grid) 8.8 / 8.5 -> 7.3 / 7.2 deg; at 100
    # with 0.95: 6.7 / 6.7 (at 50 with 0.95: 6.7 / 6.7; the wide-baseline office 6.6 / 7.4
    # against 5.9 / 6.7 at 100), and 6.4 / 6.4 (wide 6.1 / 6.8) with a weak pair's yaw
    # searched near its own (``near_yaw_rad``, a third of the CPU). Not from descriptor chance:
    # random correspondences among the same 0.95-ratio candidates (every tenth night x grid
    # pair) meet the guided test 5 times a pair (median; real matches 33), and adding 4
    # chance inliers a pair to the unguided matches makes alv_matched worse (8.8 -> 10.9
    # deg), not better.
    # The gain of 1.25 keeps HiSS where the looser-ratio matches add only a few inliers: on
    # tests/test_adversarial.py's 2 x 2 grid of 256 px panoramas (22-39 inliers a pair), a
    # gain of 1 made HiSS 8.2 -> 9.6 deg (mean of 6 RANSAC seeds); at 1.25 nothing there is
    # replaced, while night x grid keeps its gain (7.34 deg compass against 7.28 at 1).
    # Off in this default, and in alvimg sweep's cells, which verify without the guided
    # passes (the compass is one of the quantities a sweep disturbs: tests/test_sweep.py
    # checks that a rotation the compass does not see is still seen by features alignment,
    # which a compass-guided pass would undo).
    guided_below: int = 0
    guided_gain: float = 1.25
    # A pair that still fails after the guided pass is tried once more at this stricter
    # ratio (0 = off): fewer candidates, among which RANSAC finds a small set of inliers that
    # the looser ratio buries. evaluate: 0.9 after 0.95, measured there (night x grid
    # coverage 0.973 -> 0.982, AAE unchanged; the wide-baseline chain 0.917 -> 0.925).
    guided_retry_ratio: float = 0.0
    # Last guided pass, on pairs that still fail: every mutual nearest neighbour up to this
    # ratio (1 = no ratio test; 0 = off), verified under the compass like the guided pass.
    # Among so many candidates chance matches meet the epipolar test too (it constrains one
    # angle per match), so the pass must find loose_chance_factor x the chance level of
    # inliers (candidates x sin(epipolar_threshold)) and at least min_inliers. Measured on
    # night x grid (epipolar threshold 1 deg): random correspondences among the same
    # bearings (3 permutations of each of the 93 pairs that failed) never exceeded 2.6 x the
    # chance level; at 3 x, 60 of the 93 pairs are answered (alv_matched 8.8 deg, compass)
    # and none of the 279 permuted ones; coverage 0.922 -> 0.966.
    loose_ratio: float = 1.0
    loose_chance_factor: float = 3.0
    score_subset: int = 200  # RANSAC ranks hypotheses on at most this many matches
    seed: int = 0  # RANSAC sampling seed (estimates are reproducible)
    visual_width: int = 512  # the visual compass resamples panoramas to this width
    visual_lat_band_deg: tuple[float, float] = (-20.0, 20.0)  # rows the visual compass uses
    # A visual-compass yaw counts as aligned only at this normalised correlation or above (on
    # office_grid's 1,190 pairs: NCC >= 0.3 on 16% of them, median yaw error 4.5 deg, 1% over
    # 15 deg; all pairs: median 19.8 deg). Below it the pair is not aligned (no direction).
    visual_min_confidence: float = 0.3
    # Features mode: try the visual compass where features fail. Off: on a low-texture render
    # with 0.6-3 m spacing the fallback pairs that passed visual_min_confidence were still
    # 28 deg off on average (28 pairs); abstaining is the honest answer there.
    visual_fallback: bool = False

    def __post_init__(self) -> None:
        check_numbers(self, self.number_rules)


@dataclass
class RotationEstimate:
    """The rotation taking bearings of view ``a`` to view ``b`` (``b ~ R a``).

    Attributes
    ----------
    b_from_a : ndarray of shape (3, 3)
    yaw_rad : float
        Yaw part of ``b_from_a`` as a heading difference: ``heading_a - heading_b``.
    model : "rotation", "essential", "guided" (:func:`estimate_guided`) or "failed"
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
    return _kabsch_from_rows(_outer9(b, a))


def _outer9(b, a) -> np.ndarray:
    """Per-match products ``b_i a_j`` at index ``3 i + j``: (..., N, 3) x 2 -> (..., N, 9).

    One row of the 8-point system ``b^T E a = 0``; for a matrix ``X`` (3, 3), ``b^T X a`` is
    ``X.reshape(9) @ row``, so a whole batch of hypotheses is tested on every match by one
    matrix product instead of batched 3 x 3 products per match.
    """
    return (b[..., :, None] * a[..., None, :]).reshape(*a.shape[:-1], 9)


class _Matches:
    """Matched bearings (M, 3) of views a and b with the products the models need.

    ``ba`` (:func:`_outer9` of b and a) gives ``b . R a`` and ``b^T E a``; ``aa`` and ``bb``
    give ``|E a|^2 = a^T (E^T E) a`` and ``|E^T b|^2``.
    """

    def __init__(self, a, b):
        self.a, self.b = a, b
        self.ba, self.aa, self.bb = _outer9(b, a), _outer9(a, a), _outer9(b, b)

    def __len__(self) -> int:
        return len(self.a)

    def __getitem__(self, idx) -> _Matches:
        out = _Matches.__new__(_Matches)
        out.a, out.b, out.ba, out.aa, out.bb = (
            self.a[idx],
            self.b[idx],
            self.ba[idx],
            self.aa[idx],
            self.bb[idx],
        )
        return out


def _cross(p, q) -> np.ndarray:
    """``np.cross`` of (..., 3) arrays, without its axis handling (a tenth of its time)."""
    p0, p1, p2 = p[..., 0], p[..., 1], p[..., 2]
    q0, q1, q2 = q[..., 0], q[..., 1], q[..., 2]
    return np.stack([p1 * q2 - p2 * q1, p2 * q0 - p0 * q2, p0 * q1 - p1 * q0], axis=-1)


def _kabsch_from_rows(rows) -> np.ndarray:
    """:func:`kabsch` from the :func:`_outer9` rows (..., N, 9) of its matches (b, a).

    With ``M = sum b a^T = U S V^T``, Kabsch's ``R = U diag(1, 1, d) V^T`` is ``u1 v1^T +
    u2 v2^T + det(V) (u1 x u2) v3^T`` with ``u_i = M v_i / s_i``: only the eigenvectors of
    the symmetric ``M^T M`` are needed, which a batched eigh finds in half the time of a
    batched SVD (the same rotations to rounding). Degenerate samples (``s2 = 0``) give NaN
    models, which no inlier test accepts.
    """
    m = rows.sum(axis=-2).reshape(*rows.shape[:-2], 3, 3)  # sum_n b_n a_n^T
    lam, v = np.linalg.eigh(np.swapaxes(m, -1, -2) @ m)  # ascending: v[..., 2] is v1
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (m @ v[..., :, 1:]) / np.sqrt(lam[..., None, 1:])  # (..., 3, 2): u2, u1
    # det(V) (u1 x u2), with V = (v1, v2, v3): eigh's columns come as (v3, v2, v1).
    u3 = _cross(u[..., :, 1], u[..., :, 0]) * -np.linalg.det(v)[..., None]
    return u @ np.swapaxes(v[..., :, 1:], -1, -2) + u3[..., :, None] * v[..., None, :, 0]


def _qr_null(rows) -> np.ndarray:
    """Unit null vectors (..., 9) of minimal 8-point rows (..., 8, 9).

    The last column of the complete QR of their transpose: the same vector as an eigh of
    ``rows^T rows``, in a third of the time (and faster than a batched LU solve with the
    exactly singular samples it would have to set aside: a match twice in one sample).
    """
    return np.linalg.qr(np.swapaxes(rows, -1, -2), mode="complete")[0][..., :, 8]


def _essential_from_rows(rows) -> np.ndarray:
    """Essential matrices ``(..., 3, 3)`` from 8-point rows (..., N, 9) (:func:`_outer9`)."""
    if rows.shape[-2] == 8:
        e = _qr_null(rows)  # minimal samples
    else:
        # The least-squares null vector: rows^T rows' eigenvector of the smallest eigenvalue.
        e = np.linalg.eigh(np.swapaxes(rows, -1, -2) @ rows)[1][..., :, 0]
    e = e.reshape(*rows.shape[:-2], 3, 3)
    # Project onto the essential manifold (two equal singular values, one zero): with
    # E = U S V^T, U diag(1, 1, 0) V^T = E (v1 v1^T / s1 + v2 v2^T / s2), from the
    # eigenvectors of E^T E (half the time of a batched SVD, the same to rounding).
    lam, v = np.linalg.eigh(np.swapaxes(e, -1, -2) @ e)
    v12 = v[..., :, 1:]
    with np.errstate(divide="ignore", invalid="ignore"):
        return (e @ (v12 / np.sqrt(lam[..., None, 1:]))) @ np.swapaxes(v12, -1, -2)


def _essential_8pt(a, b, weights=None) -> np.ndarray:
    """Essential matrices ``(..., 3, 3)`` with ``b^T E a = 0`` from bearings ``(..., N, 3)``."""
    rows = _outer9(np.asarray(b, dtype=float), np.asarray(a, dtype=float))
    if weights is not None:
        rows = rows * np.asarray(weights, dtype=float)[..., None]
    return _essential_from_rows(rows)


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


def _rotation_inliers(r, m: _Matches, threshold: float) -> np.ndarray:
    """``_rotation_residual(r, m.a, m.b) < threshold`` as one product: (..., M) bool."""
    cos = r.reshape(*r.shape[:-2], 9) @ m.ba.T
    return cos > np.cos(threshold)


def _epipolar_inliers(e, m: _Matches, threshold: float) -> np.ndarray:
    """``_epipolar_residual(e, m.a, m.b) < threshold`` by three products: (..., M) bool.

    The larger angle is under the threshold iff ``(b^T E a)^2 < sin^2(threshold) (min(|E a|^2,
    |E^T b|^2) + eps)``: no square roots or arcsines, and the hypotheses meet the matches in
    matrix products of (..., 9) with (9, M).
    """
    lead = e.shape[:-2]
    et = np.swapaxes(e, -1, -2)
    alg = e.reshape(*lead, 9) @ m.ba.T
    nb2 = (et @ e).reshape(*lead, 9) @ m.aa.T  # |E a|^2
    na2 = (e @ et).reshape(*lead, 9) @ m.bb.T  # |E^T b|^2
    return alg * alg < np.sin(threshold) ** 2 * (np.minimum(na2, nb2) + 1e-12)


_W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _decompose_essential(e, a, b) -> tuple[np.ndarray, np.ndarray]:
    """The (R, t) of ``E = [t]x R`` that puts the most points in front of both views."""
    u, _, vt = np.linalg.svd(e)
    if np.linalg.det(u) < 0:
        u = -u
    if np.linalg.det(vt) < 0:
        vt = -vt
    # The four candidates in the order (W, t), (W, -t), (W^T, t), (W^T, -t); ties go to the
    # first.
    r1, r2 = u @ _W @ vt, u @ _W.T @ vt
    r = np.stack([r1, r1, r2, r2])  # (4, 3, 3)
    t = np.stack([u[:, 2], -u[:, 2], u[:, 2], -u[:, 2]])  # (4, 3)
    # Depths of lam_b b = lam_a R a + t, least squares per point.
    ra = a @ np.swapaxes(r, -1, -2)  # (4, M, 3)
    c = np.einsum("mi,kmi->km", b, ra)
    bt, rt = t @ b.T, np.einsum("kmi,ki->km", ra, t)
    det = np.maximum(1.0 - c**2, 1e-12)
    lam_b = (bt - c * rt) / det
    lam_a = (c * bt - rt) / det
    k = int(np.argmax(np.count_nonzero((lam_a > 0) & (lam_b > 0), axis=1)))
    return r[k], t[k]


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
    matches = _Matches(a, b)
    data = (matches, matches[sub])
    # Rotation + translation from the 8-point essential matrix, then a pure rotation from
    # 3-point Kabsch (2 would do; 3 is better conditioned). Matches that fit a pure rotation
    # also fit every essential matrix [t]x R, so rotation hypotheses are drawn from the
    # essential inliers; and the rotation model only wins when it explains most of them,
    # when a few hypotheses find it almost surely (:func:`_rotation_hypotheses`).
    e, epi_inliers = _ransac(
        _essential_from_rows, _epipolar_inliers, 8, thr_epi, data, settings, rng
    )
    pool = np.flatnonzero(epi_inliers) if epi_inliers.sum() >= 8 else None
    r, rot_inliers = _ransac(
        _kabsch_from_rows,
        _rotation_inliers,
        3,
        thr_rot,
        data,
        settings,
        rng,
        pool=pool,
        max_hypotheses=_rotation_hypotheses(settings) if pool is not None else None,
    )
    n_rot, n_epi = int(rot_inliers.sum()), int(epi_inliers.sum())

    if (
        n_rot >= max(settings.min_inliers, settings.rotation_min_inliers)
        and n_rot >= settings.rotation_preference * n_epi
    ):
        return RotationEstimate(
            r, float(yaw_from_rotation(r)), "rotation", m, n_rot, rot_inliers, np.zeros(3)
        )
    if n_epi >= settings.min_inliers:
        r_e, t = _decompose_essential(e, a[epi_inliers], b[epi_inliers])
        return RotationEstimate(
            r_e, float(yaw_from_rotation(r_e)), "essential", m, n_epi, epi_inliers, t
        )
    return failed


def _translation_2pt(a, b, weights=None) -> np.ndarray:
    """Translations ``(..., 3)`` (unit) with ``b . (t x a) = 0`` for rotated bearings (..., N, 3).

    With the rotation known (``a`` already rotated into b's frame) each match says that t lies
    in the plane normal to ``a x b``; two matches fix it (the cross product of the normals),
    more give the least-squares null vector.
    """
    n = np.cross(a, b)
    if n.shape[-2] == 2:
        t = np.cross(n[..., 0, :], n[..., 1, :])
    else:
        t = np.linalg.eigh(np.swapaxes(n, -1, -2) @ n)[1][..., :, 0]
    return t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)


def _translation_residual(t, a, b) -> np.ndarray:
    """Angle (rad) of ``b`` to the epipolar plane through ``t`` and rotated ``a``; (..., M)."""
    n = np.cross(a[None] if np.ndim(t) > 1 else a, t[..., None, :])  # (..., M, 3)
    alg = np.abs(np.sum(n * b, axis=-1))
    return np.arcsin(np.clip(alg / np.maximum(np.linalg.norm(n, axis=-1), 1e-12), 0.0, 1.0))


def estimate_guided(
    bearings_a,
    bearings_b,
    b_from_a_prior,
    settings: AlignSettings = AlignSettings(),
    rng=None,
    near_yaw_rad: float | None = None,
) -> RotationEstimate:
    """The rotation between two level views, given an approximate yaw (a compass).

    With the rotation known, only the direction of the translation is unknown (2 DoF): two
    matches make a hypothesis, so far fewer inliers suffice than for an unguided essential
    matrix, whose 8-point samples are also degenerate when the matched points lie on one
    plane (a wall: the usual case across a sparse room). The compass's error is absorbed by
    a search over the yaw within ``compass_tolerance_deg`` of the prior (coarse steps at
    ``guided_threshold_deg``, then fine steps at ``epipolar_threshold_deg``), each yaw
    scored by a two-point translation RANSAC; the yaw with the most inliers is the
    features' own estimate.

    Parameters
    ----------
    bearings_a, bearings_b : ndarray of shape (M, 3)
        Unit bearings of the matches in view a's and view b's camera frames.
    b_from_a_prior : ndarray of shape (3, 3)
        The prior rotation (``b ~ R a``), e.g. ``world_from_cam_yaw(heading_a - heading_b)``;
        only its yaw is used (the views are taken as level, as a robot's or a tripod's are).
    near_yaw_rad : float, optional
        A yaw already estimated (within the compass tolerance of the prior): the coarse
        stage is skipped and the fine one searches within half of ``guided_threshold_deg``
        of it. A re-verification of a weak estimate uses it, as only a guided yaw that
        agrees with the estimate's can replace it (measured on night x grid and the
        wide-baseline office: alv_matched as good as with the whole search or better, at a
        third of its CPU).

    Returns
    -------
    RotationEstimate
        ``model == "guided"`` (a yaw-only rotation, the translation and the inliers), or
        ``"failed"`` with fewer than ``min_inliers`` inliers.
    """
    from alvimg.conventions import world_from_cam_yaw

    a = np.asarray(bearings_a, dtype=float)
    b = np.asarray(bearings_b, dtype=float)
    m = len(a)
    failed = RotationEstimate(np.eye(3), 0.0, "failed", m, 0, np.zeros(m, bool), np.zeros(3))
    if m < max(settings.min_inliers, 2):
        return failed
    rng = np.random.default_rng(settings.seed) if rng is None else rng
    prior = float(yaw_from_rotation(b_from_a_prior))
    sub = rng.permutation(m)[: settings.score_subset] if m > settings.score_subset else slice(None)
    tol = np.deg2rad(settings.compass_tolerance_deg)
    coarse = np.deg2rad(settings.guided_threshold_deg)
    # Every yaw of a stage is scored at once, on the same two-point samples.
    if near_yaw_rad is None:
        yaws = prior + np.arange(-tol, tol + 1e-9, coarse)
        counts = _guided_fits(yaws, a, b, sub, coarse, settings, rng)[0]
        best = yaws[int(np.argmax(counts))]
    else:
        best = prior + float(wrap_pi(near_yaw_rad - prior))
    fine = np.deg2rad(settings.epipolar_threshold_deg)
    span = coarse if near_yaw_rad is None else coarse / 2
    yaws = best + np.arange(-span, span + 1e-9, fine / 2)
    counts, ts, inls = _guided_fits(yaws, a, b, sub, fine, settings, rng)
    k = int(np.argmax(counts))
    n_in = int(counts[k])
    # A best yaw at the edge of the search is a fit of the search range, not of the views.
    if n_in < settings.min_inliers or abs(wrap_pi(yaws[k] - prior)) > tol - coarse:
        return failed
    yaw = float(wrap_pi(yaws[k]))
    return RotationEstimate(world_from_cam_yaw(yaw), yaw, "guided", m, n_in, inls[k], ts[k])


def _guided_fits(yaws, a, b, sub, threshold, settings, rng):
    """Two-point translation RANSAC at each of Y yaws at once, on shared samples.

    Parameters
    ----------
    yaws : ndarray (Y,), radians (``heading_a - heading_b`` candidates)
    a, b : ndarray (M, 3), matched bearings in views a and b
    sub : index of the matches that rank hypotheses
    threshold : inlier angle (rad) of a bearing to its epipolar plane

    Returns
    -------
    counts : ndarray (Y,) of int
        Each yaw's winner is refit on its inliers (least squares, up to three times) and
        only the inliers in front of both views count (:func:`_front_facing`).
    ts : ndarray (Y, 3), unit translations; inliers : ndarray (Y, M) of bool
    """
    from alvimg.conventions import world_from_cam_yaw

    a_rot = a @ np.swapaxes(world_from_cam_yaw(yaws), -1, -2)  # (Y, M, 3)
    n = np.cross(a_rot, b[None])  # each match's epipolar constraint: t . n = 0
    # Transposed (Y, 3, M) for batched matrix products with hypotheses (Y, K, 3).
    n_t, a_t = np.swapaxes(n, -1, -2), np.swapaxes(a_rot, -1, -2)
    n_sub_t, a_sub_t = n_t[..., sub], a_t[..., sub]
    sin2 = np.sin(threshold) ** 2

    def inliers_of(t, nn_t, aa_t):  # t (Y, K, 3) against matches (Y, 3, S) -> (Y, K, S)
        # |t . n| < sin(thr) |t x a| with |t x a|^2 = 1 - (t . a)^2 for unit t and a.
        alg, along = t @ nn_t, t @ aa_t
        return alg * alg < sin2 * (1.0 - along * along)

    m, s = len(a), n_sub_t.shape[-1]
    best_t = np.zeros((len(yaws), 3))
    best_count = np.full(len(yaws), -1)
    # Shared samples: at least a third of the cap, as each yaw of its own would draw.
    drawn, needed, cap = 0, settings.ransac_iterations, settings.ransac_iterations
    floor = cap // 3
    while drawn < min(max(needed, floor), cap):
        sample = _samples(rng, m, 50, 2)
        drawn += 50
        t = np.cross(n[:, sample[:, 0]], n[:, sample[:, 1]])  # (Y, K, 3)
        norm = np.linalg.norm(t, axis=-1, keepdims=True)
        t /= np.maximum(norm, 1e-12)
        counts = inliers_of(t, n_sub_t, a_sub_t).sum(axis=-1)  # (Y, K)
        # Two matches on one epipolar plane (or one without parallax) fix no direction; a
        # zero t would count every match as an inlier.
        counts[norm[..., 0] < 1e-9] = -1
        k = counts.argmax(axis=1)
        top = counts[np.arange(len(yaws)), k]
        better = top > best_count
        best_t[better] = t[better, k[better]]
        best_count = np.where(better, top, best_count)
        w = max(int(best_count.max()) / max(s, 1), 1e-9)
        needed = np.log(1 - 0.999) / np.log1p(-(w**2)) if w < 1 else 0
    inl = inliers_of(best_t[:, None], n_t, a_t)[:, 0]  # (Y, M)
    t = best_t
    for _ in range(3):
        normal = np.einsum("ym,ymi,ymj->yij", inl.astype(float), n, n)
        t_new = np.linalg.eigh(normal)[1][..., :, 0]
        t_new *= np.where(np.sum(t_new * t, axis=-1) < 0, -1.0, 1.0)[:, None]
        usable = inl.sum(axis=1) >= 2
        t = np.where(usable[:, None], t_new, t)
        refit_inl = inliers_of(t[:, None], n_t, a_t)[:, 0]
        if np.array_equal(refit_inl, inl):
            break
        inl = refit_inl
    counts = np.zeros(len(yaws), np.intp)
    ts = np.zeros((len(yaws), 3))
    keep = np.zeros_like(inl)
    for y in range(len(yaws)):
        # The epipolar constraint holds for t and -t: keep the sign that puts the inliers
        # in front of both views, and only those (a wrong yaw rarely satisfies both).
        ts[y], front = _front_facing(t[y], a_rot[y], b)
        keep[y] = inl[y] & front
        counts[y] = keep[y].sum()
    return counts, ts, keep


def _front_facing(t, a_rot, b) -> tuple[np.ndarray, np.ndarray]:
    """The sign of ``t`` that puts most matches in front of both views, and those matches.

    Depths solve ``lam_b b = lam_a a_rot + t`` in least squares per match (``a_rot``: view
    a's bearings rotated into b's frame; ``t``: a's centre seen from b).
    """
    c = np.einsum("mi,mi->m", b, a_rot)
    det = np.maximum(1.0 - c**2, 1e-12)
    best = None
    for sign in (1.0, -1.0):
        bt, at = b @ (sign * t), a_rot @ (sign * t)
        lam_b = (bt - c * at) / det
        lam_a = (c * bt - at) / det
        front = (lam_a > 0) & (lam_b > 0)
        if best is None or front.sum() > best[1].sum():
            best = (sign * t, front)
    return best


def _rotation_hypotheses(settings: AlignSettings, confidence: float = 0.999) -> int:
    """Rotation hypotheses drawn from the essential inliers (the pool), in one batch.

    The rotation model wins only with ``rotation_preference`` x the essential inliers, so
    then nearly that fraction of the pool fits it; a 3-point sample is all rotation inliers
    with probability ``w^3``, taken with 0.1 less than that fraction for rotation inliers
    outside the pool (0.7^3 = 0.34 at the default 0.8), and ``k`` samples all miss with
    probability ``(1 - w^3)^k < 1 - confidence``: 17 hypotheses at the defaults (there were
    50, three times the cost, for a miss rate below 1e-9 instead of 1e-3).
    """
    w = min(max(settings.rotation_preference - 0.1, 0.05), 0.99)
    return int(np.ceil(np.log(1 - confidence) / np.log1p(-(w**3))))


def _ransac(
    fit,
    inliers_of,
    size,
    threshold,
    data,
    settings,
    rng,
    confidence=0.999,
    pool=None,
    max_hypotheses=None,
    batch=50,
):
    """Batched adaptive RANSAC: the best model of ``fit`` and its inliers over all matches.

    ``data`` is (every match, the subset that ranks hypotheses), both :class:`_Matches`;
    ``fit`` maps :func:`_outer9` rows (..., N, 9) to models (..., 3, 3) and ``inliers_of``
    (models, matches, threshold) to inlier masks. Hypotheses come in batches of ``batch``
    (or ``max_hypotheses`` if fewer), drawn from ``pool`` (match indices; default all);
    sampling stops once a batch-best inlier ratio ``w`` makes another good sample unlikely
    to be missed (``(1 - w^size)^k < 1 - confidence``) or after ``max_hypotheses`` (default
    ``settings.ransac_iterations``). The winner is refit on its inliers up to three times
    (until they no longer change).
    """
    full, scored = data
    m, n_sub = len(full), len(scored)
    cap = max_hypotheses or settings.ransac_iterations
    best, best_count, drawn, needed = None, -1, 0, cap
    while drawn < min(needed, cap):
        n_draw = min(batch, cap)
        sample = _samples(rng, m if pool is None else len(pool), n_draw, size)
        if pool is not None:
            sample = pool[sample]
        drawn += n_draw
        hyp = fit(full.ba[sample])
        counts = inliers_of(hyp, scored, threshold).sum(axis=-1)
        k = int(counts.argmax())
        if counts[k] > best_count:
            best, best_count = hyp[k], int(counts[k])
            w = max(best_count / n_sub, 1e-9)
            p_good = w**size
            needed = np.log(1 - confidence) / np.log1p(-p_good) if p_good < 1 else 0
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


def _samples(rng, m: int, k: int, size: int) -> np.ndarray:
    """Up to ``k`` random sets of ``size`` distinct indices out of ``m``: shape (<=k, size).

    Drawn with replacement and rows with a repeated index dropped, which is vectorised and,
    for the match counts here, loses few rows.
    """
    idx = rng.integers(0, m, size=(k, size))
    srt = np.sort(idx, axis=1)
    distinct = (srt[:, 1:] != srt[:, :-1]).all(axis=1)  # np.diff's checks cost a fifth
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


# --------------------------------------------------------------------------------------------
# One alignment dispatcher (evaluate and the online agent)
# --------------------------------------------------------------------------------------------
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
    """

    delta_rad: np.ndarray
    aligned: np.ndarray
    status: np.ndarray
    model: np.ndarray
    n_inliers: np.ndarray
    confidence: np.ndarray


def feature_confidence(n_inliers, ok, settings: AlignSettings = AlignSettings()) -> np.ndarray:
    """Confidence ``n / (n + min_inliers)`` of feature rotations with n inliers; 0 if not ok."""
    n = np.asarray(n_inliers, dtype=float)
    return np.where(ok, n / (n + settings.min_inliers), 0.0)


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


# --------------------------------------------------------------------------------------------
# Matching and verifying every pair of a dataset, cached
# --------------------------------------------------------------------------------------------
# Bump when the cached pair files change meaning (4: content keys; 5: guided; 6, 7: weak
# pairs re-verified near their own yaw; 8: a failed pair's stricter retry).
PAIRS_VERSION = 8
FLUSH_S = 5.0  # new pairs reach their row files at least this often (an interrupt loses less)
MODEL_CODES = {"failed": 0, "rotation": 1, "essential": 2, "guided": 3}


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


def pairs_dir(cache_dir, feature_settings, match_settings, align_settings, prior=None):
    """The cache folder ``pairs-<hash>`` of one setting, beside the feature folder.

    ``prior`` (e.g. the compass headings that guide verification) joins the key, so changed
    headings are never served pairs verified against the old ones; so does the source of
    matching and verification (:func:`_verification_code_digest`), so changed code is never
    served pairs verified by the old.
    """
    from dataclasses import asdict
    from pathlib import Path

    from alvimg.utils import settings_hash

    parts = (
        PAIRS_VERSION,
        _verification_code_digest(),
        asdict(feature_settings),
        asdict(match_settings),
        asdict(align_settings),
    )
    if prior is not None:
        parts = (*parts, [None if not np.isfinite(v) else round(float(v), 9) for v in prior])
    key = settings_hash(parts)
    return Path(cache_dir) / f"pairs-{key}"


@functools.cache
def _verification_code_digest() -> str:
    """A digest of the source that matches and verifies pairs: this module, the descriptor
    matching (alvimg.features) and the frame conventions; read once per process, as the code
    it describes is."""
    from pathlib import Path

    from alvimg.utils import source_digest

    root = Path(__file__).resolve().parent
    return source_digest(root / "align.py", root / "features.py", root / "conventions.py")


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


def match_and_verify(
    fa,
    fb,
    match_settings,
    align_settings: AlignSettings = AlignSettings(),
    prior_yaw=np.nan,
    rng=None,
    matches=None,
) -> PairMatches:
    """Match two feature sets and verify the matches with a rotation model.

    Parameters
    ----------
    fa, fb : alvimg.features.Features
        The two views (a, b); the estimate is ``b ~ R a``.
    prior_yaw : float
        ``heading_a - heading_b`` (rad) from a compass, or NaN. Where it is given, a pair
        whose unguided estimate fails or contradicts it (by more than
        ``compass_tolerance_deg``) is matched again with ``guided_ratio`` and verified by
        :func:`estimate_guided` (so is one with fewer than ``guided_below`` inliers, its yaw
        searched near its own); one that still fails is tried at ``guided_retry_ratio``
        and then gets a last pass with ``loose_ratio``, accepted only well above
        the chance level of its many candidates (``loose_chance_factor``). The nearest
        neighbours are computed once for every pass.
    rng : numpy Generator (default: seeded from ``align_settings.seed``).
    matches : ndarray (M, 2), optional
        The first pass's matches if already known (``match_features`` with
        ``match_settings``); the descriptors are then compared only if a guided pass runs.
    """
    from dataclasses import replace

    from alvimg.conventions import world_from_cam_yaw
    from alvimg.features import NearestNeighbours

    rng = np.random.default_rng(align_settings.seed) if rng is None else rng
    memo: list = []

    def neighbours() -> NearestNeighbours:
        if not memo:
            memo.append(NearestNeighbours(fa, fb, match_settings))
        return memo[0]

    m = neighbours().matches(match_settings.ratio) if matches is None else matches
    est = estimate_rotation(fa.bearings_cam[m[:, 0]], fb.bearings_cam[m[:, 1]], align_settings, rng)
    if not align_settings.guided or not np.isfinite(prior_yaw):
        return PairMatches(m, est.inliers, est)
    prior = world_from_cam_yaw(prior_yaw)
    tol = np.deg2rad(align_settings.compass_tolerance_deg)
    contradicted = est.ok and abs(wrap_pi(est.yaw_rad - prior_yaw)) > tol
    weak = est.n_inliers < align_settings.guided_below

    def under_compass(mg, settings=align_settings, near_yaw_rad=None) -> RotationEstimate:
        """Matches ``mg`` verified by :func:`estimate_guided` under the compass."""
        a, b = fa.bearings_cam[mg[:, 0]], fb.bearings_cam[mg[:, 1]]
        return estimate_guided(a, b, prior, settings, rng, near_yaw_rad=near_yaw_rad)

    if not est.ok or weak or contradicted:
        m2 = neighbours().matches(align_settings.guided_ratio)
        # A weak estimate gives way only to a guided yaw that agrees with its own.
        guided = under_compass(
            m2, near_yaw_rad=est.yaw_rad if est.ok and not contradicted else None
        )
        # A weak estimate gives way only to a guided one that agrees with its yaw and has
        # more inliers; a contradicted one always goes (even for no estimate at all).
        agrees = est.ok and abs(wrap_pi(guided.yaw_rad - est.yaw_rad)) <= np.deg2rad(
            align_settings.guided_threshold_deg
        )
        if contradicted or (
            guided.ok
            and (
                not est.ok
                or (agrees and guided.n_inliers >= align_settings.guided_gain * est.n_inliers)
            )
        ):
            m, est = m2, guided
        retry = align_settings.guided_retry_ratio
        if not est.ok and 0 < retry < align_settings.guided_ratio:
            m2 = neighbours().matches(retry)
            guided = under_compass(m2)
            if guided.ok:
                m, est = m2, guided
    if not est.ok and align_settings.loose_ratio > align_settings.guided_ratio:
        m3 = neighbours().matches(align_settings.loose_ratio)
        chance = len(m3) * np.sin(np.deg2rad(align_settings.epipolar_threshold_deg))
        need = max(
            align_settings.min_inliers, int(np.ceil(align_settings.loose_chance_factor * chance))
        )
        loose = under_compass(m3, replace(align_settings, min_inliers=need))
        if loose.ok:
            m, est = m3, loose
    return PairMatches(m, est.inliers, est)


def match_pairs_job(job, match_settings, align_settings) -> list[tuple[int, int, PairMatches]]:
    """Worker: match and verify pairs ``(i, j)``, i < j, from their feature files.

    ``job`` is a list of ``(i, file_i, j, file_j)`` or ``(i, file_i, j, file_j, prior_yaw)``
    with ``prior_yaw = heading_i - heading_j`` (rad; NaN = none), see
    :func:`match_and_verify`. Feature files go through a per-process memo, so a worker reads
    each image once however many pairs it appears in.
    """
    from alvimg.features import load_features_memo, single_threaded_worker

    single_threaded_worker()
    out = []
    for i, file_i, j, file_j, *rest in job:
        fi, fj = load_features_memo(file_i), load_features_memo(file_j)
        # The seed depends on the pair only, so results do not depend on the work split.
        rng = np.random.default_rng((align_settings.seed, i, j))
        prior = rest[0] if rest else np.nan
        out.append((i, j, match_and_verify(fi, fj, match_settings, align_settings, prior, rng)))
    return out


def pair_jobs(pairs, feature_file, size: int = 8, prior=None) -> list[list[tuple]]:
    """Pairs ``(i, j)`` cut into jobs of at most ``size``, grouped by image for the memo.

    ``prior(i, j)``, if given, is the prior yaw ``heading_i - heading_j`` (rad) of a pair.
    """
    pairs = sorted(pairs)
    extra = (lambda i, j: ()) if prior is None else (lambda i, j: (prior(i, j),))
    return [
        [(i, feature_file(i), j, feature_file(j), *extra(i, j)) for i, j in pairs[k : k + size]]
        for k in range(0, len(pairs), size)
    ]
