"""How ``alvimg poses`` runs: :class:`PoseSettings`, and its choices."""

from __future__ import annotations

from dataclasses import dataclass

from alvimg.errors import AlvimgError
from alvimg.validate import (
    COUNT,
    FRACTION,
    NON_NEGATIVE_DEGREES,
    POSITIVE,
    POSITIVE_COUNT,
    POSITIVE_METRES,
    WORKERS,
    Number,
    check_numbers,
    number_rules,
)

ROUTES = ("native", "rig")
EXTRACTORS = ("opencv", "colmap")
MATCHINGS = ("auto", "exhaustive", "neighbours", "sequential")
MAPPERS = ("global", "incremental")
FORMAT_VERSION = 2  # bump when the meaning of the outputs changes (invalidates cached results)


@number_rules(
    exhaustive_max=POSITIVE_COUNT,
    neighbours=POSITIVE_COUNT,
    sequential_overlap=POSITIVE_COUNT,
    max_num_features=POSITIVE_COUNT,
    peak_threshold=POSITIVE,
    min_keypoints=COUNT,
    min_known_positions=Number(lo=2, whole=True),
    spacing_m=POSITIVE_METRES,
    seed=Number(whole=True),
    num_threads=WORKERS,
    min_registered_fraction=FRACTION,
    max_fit_rmse_fraction=FRACTION,
    collapse_fraction=FRACTION,
    position_sd_m=POSITIVE_METRES,
    max_fit_rmse_sd=POSITIVE,
    same_spot_parallax_deg=NON_NEGATIVE_DEGREES,
    max_same_spot_fraction=FRACTION,
)
@dataclass(frozen=True)
class PoseSettings:
    """How ``alvimg poses`` runs COLMAP and puts the result into the dataset frame."""

    route: str = "native"  # "native" (EQUIRECTANGULAR camera) or "rig" (12 virtual pinhole views)
    matching: str = "auto"  # "auto", "exhaustive", "neighbours" (given positions), "sequential"
    exhaustive_max: int = 40  # "auto" matches exhaustively up to this many captures
    neighbours: int = 10  # "neighbours": pairs with this many nearest given positions per capture
    sequential_overlap: int = 10  # "sequential": pairs with this many following captures
    mapper: str = "global"  # "global" (GLOMAP) or "incremental"
    extractor: str = "opencv"  # SIFT of "opencv" (~5x faster) or "colmap" (pycolmap's CPU SIFT)
    max_num_features: int = 8192  # SIFT keypoints per panorama (per virtual view on "rig")
    peak_threshold: float = 0.004  # SIFT peak threshold (COLMAP's is 0.0067); 0.0015: weak texture
    min_keypoints: int = 100  # captures with fewer SIFT keypoints are reported as textureless
    # Where keypoints may lie (native route), as evaluate's FeatureSettings has them: a mask
    # image (non-zero = keep; resized to each panorama; e.g. the camera's own body) and a
    # latitude band (degrees).
    mask: str = ""
    lat_band_deg: tuple[float, float] = (-90.0, 90.0)
    min_known_positions: int = 3  # fewer given positions than this: anchor on the first capture
    spacing_m: float | None = None  # without positions: metres per median neighbour distance
    seed: int = 0  # COLMAP's random seed
    num_threads: int = -1  # COLMAP threads (-1: all cores)
    # A reconstruction is refused (outputs kept, exit 2) when one of these checks fails:
    min_registered_fraction: float = 0.5  # fewer captures registered than this fraction
    max_fit_rmse_fraction: float = 0.25  # fit RMSE to given positions above this x spacing
    # Given positions' accuracy (sd per axis, metres) where captures.csv has no position_sd
    # column (or an empty cell); with one, the fit RMSE is compared with it instead:
    position_sd_m: float | None = None
    max_fit_rmse_sd: float = 3.0  # fit RMSE above this x sqrt(2) x position sd: refused
    collapse_fraction: float = 0.1  # a capture this much closer to a neighbour than given
    # ... unless its images show less parallax than this (median over the verified matches,
    # rotation taken out): the camera stood still, one spot (reported, not refused)
    same_spot_parallax_deg: float = 0.2
    max_same_spot_fraction: float = 0.5  # more of the captures on shared spots: collapsed
    allow_partial: bool = False  # use a reconstruction that fails the checks (a warning only)

    def __post_init__(self) -> None:
        for name, allowed in (
            ("route", ROUTES),
            ("matching", MATCHINGS),
            ("mapper", MAPPERS),
            ("extractor", EXTRACTORS),
        ):
            if getattr(self, name) not in allowed:
                raise AlvimgError(f"{name}={getattr(self, name)!r} is not one of {allowed}")
        lo, hi = (float(a) for a in self.lat_band_deg)
        object.__setattr__(self, "lat_band_deg", (lo, hi))
        if not -90.0 <= lo < hi <= 90.0:
            raise AlvimgError(f"lat_band_deg={[lo, hi]} must satisfy -90 <= lo < hi <= 90")
        if self.route == "rig" and (self.mask or (lo, hi) != (-90.0, 90.0)):
            raise AlvimgError("mask and lat_band_deg work on the native route; use --route native")
        check_numbers(self, self.number_rules)

    def features_key(self) -> dict:
        """The settings that decide the COLMAP database (features and matches)."""
        keys = (
            "route",
            "extractor",
            "max_num_features",
            "peak_threshold",
            "mask",
            "lat_band_deg",
            "matching",
            "exhaustive_max",
            "neighbours",
            "sequential_overlap",
        )
        return {k: getattr(self, k) for k in keys}
