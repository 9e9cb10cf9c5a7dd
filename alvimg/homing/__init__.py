"""Stage 4, homing: homing vectors for many (home, current) pairs at once, behind one registry.

A homing method takes a :class:`PairSet` (which captures, the relative yaw that aligns the
current view to the home's camera frame, the verified matches, and the images for holistic
methods) and returns a :class:`HomingResult`: per pair a homing vector in the HOME camera
frame (and, for orientation-invariant methods, in the current frame), the landmarks used, a
confidence and whether it answered at all. :func:`homing_directions` turns home-frame vectors
into world compass bearings with the home's heading. Methods (``METHODS``; ``METHOD_INFO``
says what each needs):

- ``alv``: the plain Average Landmark Vector over every keypoint (Lambrinos et al. 2000;
  Goldhoorn et al. 2007, eqs. 1-2): ``ALV(current) - ALV(home)``.
- ``alv_matched``: the same difference over the landmarks matched between the two views only;
  ``alv_balanced`` weighs those landmarks by their inverse density in azimuth;
  ``alv_layout`` undoes the turn their layout gives the difference (landmarks crowded ahead
  and behind along a walk), under the ALV's equal-distance assumption.
- ``hiss``: Homing in Scale Space as Churchill and Vardy define it (azimuths, counts times
  unit group means, current frame, no alignment); ``hiss_3d`` alvimg's earlier 3-D form.
- ``epipolar``: the translation direction from the matches given the rotation (RANSAC +
  least squares on ``t . (h x c) = 0``), abstaining when weak.
- ``min_warping``: holistic min-warping (Moller, Krzykawski and Gerstmayr 2010) with its own
  compass; ``warping_1d``: Franz et al.'s (1998) 1-D warping of the horizon.

New methods register in ``METHODS`` and ``METHOD_INFO``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from alvimg.alv import homing_direction
from alvimg.conventions import wrap_2pi
from alvimg.homing.alv import (
    homing_alv,
    homing_alv_balanced,
    homing_alv_layout,
    homing_alv_matched,
)
from alvimg.homing.base import HomingResult, PairSet, PanoramaStore, gather
from alvimg.homing.epipolar import EpipolarSettings, homing_epipolar
from alvimg.homing.hiss import homing_hiss, homing_hiss_3d

__all__ = [
    "DEFAULT_METHODS",
    "EpipolarSettings",
    "HomingResult",
    "GEOMETRIC_METHODS",
    "IMAGE_METHODS",
    "MATCH_METHODS",
    "METHODS",
    "METHOD_INFO",
    "MethodInfo",
    "PairSet",
    "PanoramaStore",
    "gather",
    "homing_alv",
    "homing_alv_balanced",
    "homing_alv_layout",
    "homing_alv_matched",
    "homing_directions",
    "homing_epipolar",
    "homing_hiss",
    "homing_hiss_3d",
    "resolve_methods",
    "world_bearings",
]


@dataclass(frozen=True)
class MethodInfo:
    """What a registered homing method needs, and whether a default evaluate scores it."""

    fn: Callable[[PairSet], HomingResult]  # the method
    matches: bool  # needs verified descriptor matches
    alignment: bool  # needs the rotation between the views (abstains on unaligned pairs)
    images: bool  # needs the panoramas (holistic; PairSet.panoramas)
    default: bool  # scored by a default evaluate (cheap given the features)
    summary: str  # one line for --help and the report
    # estimates the translation from the matches' geometry, as structure from motion does:
    # scored against poses recovered from the same images it is only self-consistent
    geometric: bool = False


METHOD_INFO: dict[str, MethodInfo] = {
    "alv": MethodInfo(homing_alv, False, True, False, True, "ALV over every keypoint"),
    "alv_matched": MethodInfo(
        homing_alv_matched, True, True, False, True, "ALV over the matched landmarks"
    ),
    "alv_balanced": MethodInfo(
        homing_alv_balanced, True, True, False, False, "matched ALV, balanced in azimuth"
    ),
    "alv_layout": MethodInfo(
        homing_alv_layout, True, True, False, True, "matched ALV, its layout's bias undone"
    ),
    "hiss": MethodInfo(
        homing_hiss, True, False, False, True, "HiSS, Churchill and Vardy's reference form"
    ),
    "hiss_3d": MethodInfo(
        homing_hiss_3d, True, True, False, False, "HiSS over aligned 3-D bearings (older)"
    ),
    "epipolar": MethodInfo(
        homing_epipolar,
        True,
        True,
        False,
        True,
        "translation from matches, given the rotation",
        geometric=True,
    ),
}


def _register_warping() -> None:
    from alvimg.homing.warping import homing_min_warping, homing_warping_1d

    METHOD_INFO["min_warping"] = MethodInfo(
        homing_min_warping, False, False, True, False, "min-warping with its own compass"
    )
    METHOD_INFO["warping_1d"] = MethodInfo(
        homing_warping_1d, False, False, True, False, "1-D warping of the horizon (Franz 1998)"
    )


_register_warping()

METHODS: dict[str, Callable[[PairSet], HomingResult]] = {k: v.fn for k, v in METHOD_INFO.items()}
MATCH_METHODS = tuple(k for k, v in METHOD_INFO.items() if v.matches)
IMAGE_METHODS = tuple(k for k, v in METHOD_INFO.items() if v.images)
GEOMETRIC_METHODS = tuple(k for k, v in METHOD_INFO.items() if v.geometric)
DEFAULT_METHODS = tuple(k for k, v in METHOD_INFO.items() if v.default)


def resolve_methods(spec) -> tuple[str, ...]:
    """Method names from ``"all"``, ``"default"``, a comma-separated string or a sequence.

    Raises
    ------
    AlvimgError
        Naming the unknown method(s) and the known ones.
    """
    from alvimg.errors import AlvimgError

    items = [spec] if isinstance(spec, str) else list(spec)
    names: list[str] = []
    for item in items:
        for name in str(item).split(","):
            name = name.strip()
            if name == "all":
                names += list(METHODS)
            elif name == "default":
                names += list(DEFAULT_METHODS)
            elif name:
                names.append(name)
    unknown = [n for n in names if n not in METHODS]
    if unknown:
        raise AlvimgError(
            f"unknown homing method(s) {', '.join(unknown)}; known: {', '.join(METHODS)}, "
            f"all, default"
        )
    return tuple(dict.fromkeys(names))


def homing_directions(vectors_home_frame, home_heading_rad) -> tuple[np.ndarray, np.ndarray]:
    """World compass bearings (rad, [0, 2 pi)) and floor lengths of home-frame homing vectors.

    Parameters
    ----------
    vectors_home_frame : ndarray of shape (P, 3)
    home_heading_rad : ndarray of shape (P,)
        The home capture's heading (compass, or the one recovered by the pose source).
    """
    bearing_home_frame, length = homing_direction(vectors_home_frame)
    return wrap_2pi(bearing_home_frame + np.asarray(home_heading_rad)), length


def world_bearings(result: HomingResult, home_heading_rad, current_heading_rad):
    """World compass bearings and floor lengths of a result, in the frame it was found in.

    Orientation-invariant results (``vectors_current``) go through the current heading
    (where known), the others through the home's, so that an orientation-invariant method
    never inherits an alignment's error.

    Parameters
    ----------
    result : HomingResult
    home_heading_rad, current_heading_rad : ndarray of shape (P,)
        Reference headings of the homes and the current captures (NaN where unknown).

    Returns
    -------
    bearing_rad, length : ndarray of shape (P,)
    """
    est, length = homing_directions(result.vectors, home_heading_rad)
    if result.vectors_current is not None:
        cur = np.asarray(current_heading_rad, dtype=float)
        est_c, length_c = homing_directions(result.vectors_current, np.nan_to_num(cur))
        known = np.isfinite(cur)
        est = np.where(known, est_c, est)
        length = np.where(known, length_c, length)
    return est, length
