"""How sure the recovered truth is: each pair's true bearing and its standard deviation.

On real data the truth of a homing score is the poses COLMAP recovered from the same images.
Its uncertainty comes from the reconstruction's own covariance: pycolmap 4.2's
``estimate_ba_covariance`` (the bundle adjustment's inverse Hessian) gives each pair's
relative-pose covariance (``get_cam2_cov_from_cam1``). The gauge is a minimal one: one
capture's pose held constant, the scale left to the covariance's damping (it moves a
baseline along itself, which turns no bearing). A pair's relative pose does not depend on
which capture is held, so each pair is read from a run that holds neither of its two
(:data:`ANCHORS` runs cover every pair). COLMAP's three-point gauge fixes nine coordinates
for a seven-dimensional gauge and ties every camera to the three points it picks: on one
model of five garden frames at 1024 px it gave 0.25 deg read back from disk and 84 or 247 deg
in memory (the points picked follow the order in memory), where one capture held gives
0.04-0.06 deg whichever it is. The translation block, scaled by the reprojection noise
(COLMAP's residuals count as 1 px; the model's mean reprojection error, as a Rayleigh mean, is
``sigma * sqrt(pi / 2)``), is propagated to the compass bearing of the baseline in the dataset
frame. The rotation of the frame itself (gravity, the heading reference) is not included: it
turns every bearing alike and is no part of a pair's error.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from alvimg.utils import atomic_write_text, logger

ANCHORS = 3  # captures held in turn: every pair misses one of them
METHOD = (
    "pycolmap estimate_ba_covariance: each pair's relative-pose translation covariance, "
    "scaled by the reprojection noise, propagated to the baseline's compass bearing"
)


def pair_bearing_sd_deg(pycolmap, rec, index_of_name: dict, rotation_to_dataset) -> dict:
    """Standard deviation (degrees) of the compass bearing between every two registered
    captures, from the model's covariance.

    Parameters
    ----------
    pycolmap : module
    rec : pycolmap.Reconstruction
        The model, in COLMAP's frame, as the mapper's bundle adjustment left it.
    index_of_name : dict
        COLMAP image name -> capture index.
    rotation_to_dataset : ndarray of shape (3, 3)
        COLMAP world to dataset frame (z up), :class:`~alvimg.poses.similarity.Alignment`.

    Returns
    -------
    dict
        ``{(i, j): sd_deg}`` with ``i < j`` (capture indices); empty when pycolmap cannot
        estimate the covariance (a warning says so).
    """
    images = {
        index_of_name[im.name]: im
        for im in rec.images.values()
        if im.has_pose and im.name in index_of_name
    }
    order = sorted(images)
    covs = [(k, _covariance_holding(pycolmap, rec, images, k)) for k in order[:ANCHORS]]
    covs = [(k, cov) for k, cov in covs if cov is not None]
    if not covs:
        logger.warning("poses: pycolmap could not estimate the covariance; no bearing sd")
        return {}
    sigma_px = rec.compute_mean_reprojection_error() / math.sqrt(math.pi / 2)
    rot = np.asarray(rotation_to_dataset, float)
    poses = {k: images[k].cam_from_world() for k in order}
    out = {}
    for a, i in enumerate(order):
        for j in order[a + 1 :]:
            cov = next((cov for k, cov in covs if k not in (i, j)), None)
            if cov is None:
                continue
            c6 = cov.get_cam2_cov_from_cam1(
                images[i].image_id, poses[i], images[j].image_id, poses[j]
            )
            if c6 is None:
                continue
            r_j = poses[j].rotation.matrix()
            centre_i = -poses[i].rotation.matrix().T @ np.asarray(poses[i].translation)
            centre_j = -r_j.T @ np.asarray(poses[j].translation)
            t_ji = r_j @ (centre_i - centre_j)  # translation of cam_j_from_cam_i
            m = rot @ r_j.T  # cam_j frame -> dataset frame
            d = m @ t_ji
            h2 = d[0] ** 2 + d[1] ** 2
            if h2 <= 0:
                continue
            g = np.array([d[1], -d[0], 0.0]) / h2  # gradient of atan2(dx, dy)
            var = g @ m @ (np.asarray(c6)[3:, 3:] * sigma_px**2) @ m.T @ g
            out[(i, j)] = math.degrees(math.sqrt(max(float(var), 0.0)))
    return out


def _covariance_holding(pycolmap, rec, images: dict, anchor: int):
    """pycolmap's covariance of the model with capture ``anchor``'s pose held constant (the
    scale left to the damping), or None where it cannot be estimated (a warning says why)."""
    try:
        config = pycolmap.BundleAdjustmentConfig()
        for im in images.values():
            config.add_image(im.image_id)
        config.set_constant_rig_from_world_pose(images[anchor].frame_id)
        adjuster = pycolmap.create_default_ceres_bundle_adjuster(
            pycolmap.BundleAdjustmentOptions(), config, rec
        )
        return pycolmap.estimate_ba_covariance(pycolmap.BACovarianceOptions(), rec, adjuster)
    except (RuntimeError, ValueError) as exc:
        logger.warning("poses: no covariance of the reconstruction (%s)", exc)
        return None


def write_bearing_sd_csv(path: Path, ids: list[str], sd_deg: dict) -> Path:
    """``bearing_sd.csv``: ``id_a,id_b,bearing_sd_deg`` for every pair with an estimate."""
    lines = ["id_a,id_b,bearing_sd_deg"]
    lines += [f"{ids[i]},{ids[j]},{sd:.6g}" for (i, j), sd in sorted(sd_deg.items())]
    return atomic_write_text(path, "\n".join(lines) + "\n")
