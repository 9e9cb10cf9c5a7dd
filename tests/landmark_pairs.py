"""A :class:`~alvimg.homing.PairSet` of landmarks seen from known poses, every landmark matched
in every view: the exact input of the matched-landmark homing methods."""

import numpy as np

from alvimg.alv import normalize
from alvimg.conventions import world_from_cam_yaw
from alvimg.features import Features
from alvimg.homing import PairSet


def pairs_of_landmarks(landmarks, xy, headings, delta_error_rad: float = 0.0) -> PairSet:
    """Capture 0 is home, every other capture a current view (camera-frame bearings of each
    capture's heading); each pair's alignment is the true turn plus ``delta_error_rad`` (a
    compass that far off)."""
    n = len(landmarks)
    feats = []
    for p, h in zip(xy, headings, strict=True):
        b = normalize(landmarks - np.r_[p, 0.0]) @ world_from_cam_yaw(h)
        ones = np.ones(n, np.float32)
        feats.append(
            Features(np.zeros((n, 2)), b, np.zeros((n, 128), np.float32), ones, ones, 512, 256)
        )
    k = len(xy) - 1
    home, current = np.zeros(k, int), np.arange(1, k + 1)
    ids = np.arange(n)
    delta = headings[current] - headings[home] + delta_error_rad
    return PairSet(
        home, current, delta, feats, np.repeat(np.arange(k), n), np.tile(ids, k), np.tile(ids, k)
    )
