"""Parallax between two registered panoramas: do their images show that the camera moved?

Two captures that coincide in a model may be a camera that stood still (its images show no
parallax once the rotation between them is taken out) or a failed reconstruction (they do).
The parallax of a match is the angle between its two viewing rays in the world frame, the
rotations being the recovered ones; a point at distance ``D`` seen across a baseline ``b``
shows about ``b / D`` radians (times the sine of its angle to the baseline). The evidence is
the image's own: the pair's geometrically verified matches in COLMAP's database, not the
model's triangulated points (a collapsed model fits those to its own poses).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from alvimg.conventions import EQUIRECTANGULAR
from alvimg.poses.frames import alvimg_pixels_from_colmap


def pair_parallax_deg(pycolmap, database: Path, names: list[str], pairs, world_from_cam) -> dict:
    """Median de-rotated parallax (degrees) and the number of verified matches of pairs.

    Parameters
    ----------
    pycolmap : module
    database : path
        The COLMAP database (native route: one EQUIRECTANGULAR panorama per capture).
    names : list of str
        COLMAP image name of each capture index.
    pairs : iterable of (int, int)
        Capture index pairs.
    world_from_cam : ndarray of shape (N, 3, 3)
        Each capture's recovered camera-to-world rotation (alvimg camera frame).

    Returns
    -------
    dict
        ``{(i, j): (median_deg, n_matches)}`` with ``i < j``; NaN where the pair has no verified
        match or its images are not equirectangular panoramas (nothing then says that the
        camera stood still).
    """
    pairs = sorted({(min(i, j), max(i, j)) for i, j in pairs})
    out = {pair: (math.nan, 0) for pair in pairs}
    if not pairs:
        return out
    with pycolmap.Database.open(database) as db:
        images = {im.name: im for im in db.read_all_images()}
        rays = {}

        def rays_of(k):
            if k not in rays:
                im = images.get(names[k])
                cam = None if im is None else db.read_camera(im.camera_id)
                if cam is None or cam.model_name != "EQUIRECTANGULAR":
                    rays[k] = None
                else:
                    xy = np.asarray(db.read_keypoints(im.image_id), dtype=float)[:, :2]
                    u, v = alvimg_pixels_from_colmap(xy[:, 0], xy[:, 1])
                    b = EQUIRECTANGULAR.bearings_from_pixels(u, v, cam.width, cam.height)
                    rays[k] = b @ np.asarray(world_from_cam[k], dtype=float).T
            return rays[k]

        for i, j in pairs:
            r_i, r_j = rays_of(i), rays_of(j)
            if r_i is None or r_j is None:
                continue
            tvg = db.read_two_view_geometry(images[names[i]].image_id, images[names[j]].image_id)
            m = np.asarray(tvg.inlier_matches, dtype=np.int64).reshape(-1, 2)
            if not len(m):
                continue
            cos = np.clip(np.sum(r_i[m[:, 0]] * r_j[m[:, 1]], axis=1), -1.0, 1.0)
            out[(i, j)] = (float(np.median(np.degrees(np.arccos(cos)))), len(m))
    return out
