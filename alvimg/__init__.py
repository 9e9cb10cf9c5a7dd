"""alvimg: Average Landmark Vector visual homing on panoramic images.

The library under the ``alvimg`` command. Stages, one module each:

- :mod:`alvimg.conventions` - world frame, headings, panorama pixels <-> unit bearings
- :mod:`alvimg.alv` - the Average Landmark Vector and homing vectors
- :mod:`alvimg.dataset` - the dataset folder (captures.csv, dataset.json)
- :mod:`alvimg.loading` - images and GPano photos
- :mod:`alvimg.features` - seam-aware SIFT keypoints as unit bearings
- :mod:`alvimg.bodymask` - content that rides with the camera (operator, pole, robot body),
  found where it stays put while the scene moves, and masked
- :mod:`alvimg.align` - the alignment dispatcher (compass, visual compass, features)
- :mod:`alvimg.geometry` - two-view models of bearings (RANSAC, rotation, essential)
- :mod:`alvimg.pairs` - descriptor matching and verification of pairs, cached
- :mod:`alvimg.parallel` - worker pools and worker setup for every command
- :mod:`alvimg.homing` - homing methods behind one registry (ALV, matched ALV, HiSS, epipolar,
  min-warping, 1-D warping)
- :mod:`alvimg.evaluate`, :mod:`alvimg.report` - angular-error scoring and its report
- :mod:`alvimg.poses` - poses recovered with COLMAP, in the dataset's frame
- :mod:`alvimg.render` - synthetic panoramas with exact truth
- :mod:`alvimg.sim` (worlds, simulate, study) - the paper's simulation study
- :mod:`alvimg.logs`, :mod:`alvimg.online`, :mod:`alvimg.replay` - robot logs, online homing, replay

- :mod:`alvimg.truth` - the poses table and true homing bearings
- :mod:`alvimg.sweep` - parameter studies on images, serial or on Dask

Entry points, one per command (each takes typed settings and returns its result):

- ``alvimg.evaluate.run_evaluate(source, EvaluateSettings(...))`` - ``alvimg evaluate``
- ``alvimg.online.HomingAgent(home_image).home_direction(current_image)`` - ``alvimg home``
- ``alvimg.render.render_dataset`` - ``alvimg render``; ``alvimg.poses.run_poses`` - ``poses``
- ``alvimg.logs.import_source`` - ``import``; ``alvimg.sim.study.run_study`` - ``simulate``
- ``alvimg.sweep`` (``load_spec``, ``run_sweep``) - ``alvimg sweep``

Angles are radians inside the library (``*_rad``: compass-style, clockwise from north or from
the camera's forward direction) and degrees at the edges: files, the CLI and ``*_deg`` fields.
``alvimg.truth.true_bearing_deg(current_xy, home_xy)`` gives the true homing bearing.

Heavy stages are imported on use: ``import alvimg`` loads only numpy.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("alvimg")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

from alvimg.alv import (  # noqa: E402
    alv_ragged,
    average_landmark_vector,
    homing_direction,
    homing_vector,
)
from alvimg.conventions import Projection  # noqa: E402
from alvimg.dataset import Dataset, load_dataset, write_dataset  # noqa: E402
from alvimg.errors import AlvimgError, DatasetError  # noqa: E402

__all__ = [
    "AlvimgError",
    "Dataset",
    "DatasetError",
    "Projection",
    "__version__",
    "alv_ragged",
    "average_landmark_vector",
    "homing_direction",
    "homing_vector",
    "load_dataset",
    "write_dataset",
]
