"""Where the team's shared test data lies: ``../shared`` beside the repository (as CI lays it).

Tests that read it skip cleanly when it is absent. ``ALVIMG_SHARED`` overrides the location.
"""

import os
from pathlib import Path

SHARED = Path(os.environ.get("ALVIMG_SHARED", Path(__file__).resolve().parents[2] / "shared"))
REAL_PANORAMAS = SHARED / "real_panoramas"
SMALL_HOUSE = SHARED / "scenes" / "small_house.glb"
