"""Poses from the panoramas themselves: structure-from-motion with pycolmap, in the dataset frame.

Stages (each resumable; the COLMAP database keeps features and matches across reruns):

1. *prepare*: check the images (readable, sizes, no identical files); panoramas that are not an
   exact 2:1 full sphere (cylindrical or partial strips, slightly off sizes) are resampled to one,
   with a mask over the part the camera never saw.
2. *features* and *matches* into ``work/<route>-<hash>/database.db``: exhaustive for small
   datasets, pairs of nearby given positions (or of neighbours in capture order) for larger ones.
3. *mapping*: incremental or global (GLOMAP); the largest model is used, the rest reported.
4. *alignment*: COLMAP's frame to the dataset's: gravity from the camera up vectors (refined by
   the floor plane through the camera centres), then a 2-D similarity to the positions in
   ``captures.csv``, or, where too few are known, the first capture at the origin and the home's
   heading as reference (scale from ``spacing_m`` or left in units of the capture spacing).

Two routes to COLMAP: ``"native"`` runs SIFT and the mappers on the panoramas with COLMAP's
``EQUIRECTANGULAR`` camera model; ``"rig"`` is COLMAP's panorama example (``pycolmap.panorama``):
12 virtual 90x90 degree pinhole views per panorama tied by a rig, matched with rig verification.
``tools/bench_poses.py`` measures both. On ``datasets/office_grid`` (35 captures, 1024x512) the
default (native, OpenCV SIFT written into COLMAP's database, peak threshold 0.004, exhaustive
matching, global mapper) took under a third of the wall and CPU time of the rig example
(COLMAP's SIFT, exhaustive, incremental) and was at least as accurate (both sub-millimetre);
global mapping was more accurate than incremental, and OpenCV's SIFT about 3-5x faster than
pycolmap's CPU SIFT at similar accuracy.

Outputs in ``out``: ``poses.csv`` (``id,x,y,z,heading,registered,reproj_error,observations,
same_spot``), ``bearing_sd.csv`` (each pair's bearing sd from the model's covariance),
``sparse/`` (the COLMAP binary model, moved into the dataset frame), ``poses.png``,
``settings.json`` and ``report.json``.

Modules: :mod:`~alvimg.poses.settings` (:class:`PoseSettings`), :mod:`~alvimg.poses.frames`
(COLMAP <-> alvimg frames), :mod:`~alvimg.poses.similarity` (gravity, 2-D similarity, checks),
:mod:`~alvimg.poses.pairs`, :mod:`~alvimg.poses.colmap` (the pycolmap runner and work folder),
:mod:`~alvimg.poses.stage` (:func:`run_poses`, :func:`ensure_poses`, :func:`read_poses`, i.e. :func:`alvimg.truth.read_poses_table`),
:mod:`~alvimg.poses.result` (:class:`PosesResult`, ``poses.csv``), :mod:`~alvimg.poses.parallax`
(do coinciding captures' images show parallax: a camera standing still is one spot),
:mod:`~alvimg.poses.joint` (several datasets in one frame: :func:`run_joint_poses`) and
:mod:`~alvimg.poses.plot`. Everything public is importable from ``alvimg.poses``.
"""

from alvimg.poses.colmap import check_images, resample_to_equirectangular
from alvimg.poses.frames import (
    ALV_FROM_COLMAP_CAM,
    colmap_pixels_from_alvimg,
    headings_from_rotations,
    poses_from_colmap,
)
from alvimg.poses.joint import (
    ensure_joint_poses,
    find_joint_poses,
    joint_out_dir,
    run_joint_poses,
)
from alvimg.poses.pairs import choose_matching, neighbour_pairs, sequential_pairs
from alvimg.poses.plot import plot_poses
from alvimg.poses.settings import (
    EXTRACTORS,
    MAPPERS,
    MATCHINGS,
    ROUTES,
    PoseSettings,
)
from alvimg.poses.similarity import (
    Alignment,
    align_to_dataset,
    assess_reconstruction,
    compare_to_truth,
    gravity_up,
    rotation_between,
    umeyama_2d,
)
from alvimg.poses.stage import (
    PosesResult,
    cached_poses,
    check_quality,
    default_out_dir,
    ensure_poses,
    find_poses,
    run_poses,
)
from alvimg.truth import POSES_COLUMNS, POSES_CSV, read_poses_table

# The one poses.csv reader (alvimg.truth), under the name this package has always used.
read_poses = read_poses_table

__all__ = [
    "ALV_FROM_COLMAP_CAM",
    "EXTRACTORS",
    "MAPPERS",
    "MATCHINGS",
    "POSES_COLUMNS",
    "POSES_CSV",
    "ROUTES",
    "Alignment",
    "PoseSettings",
    "PosesResult",
    "align_to_dataset",
    "assess_reconstruction",
    "cached_poses",
    "check_images",
    "check_quality",
    "choose_matching",
    "colmap_pixels_from_alvimg",
    "compare_to_truth",
    "default_out_dir",
    "ensure_joint_poses",
    "find_joint_poses",
    "ensure_poses",
    "find_poses",
    "gravity_up",
    "headings_from_rotations",
    "joint_out_dir",
    "neighbour_pairs",
    "plot_poses",
    "poses_from_colmap",
    "read_poses",
    "read_poses_table",
    "resample_to_equirectangular",
    "rotation_between",
    "run_joint_poses",
    "run_poses",
    "sequential_pairs",
    "umeyama_2d",
]
