"""How ``alvimg poses`` runs: :class:`PoseSettings`, and its choices."""

from __future__ import annotations

from dataclasses import dataclass

from alvimg.errors import AlvimgError
from alvimg.validate import (
    COUNT,
    FRACTION,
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
FORMAT_VERSION = 1  # bump when the meaning of the outputs changes (invalidates cached results)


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
    min_known_positions: int = 3  # fewer given positions than this: anchor on the first capture
    spacing_m: float | None = None  # without positions: metres per median neighbour distance
    seed: int = 0  # COLMAP's random seed
    num_threads: int = -1  # COLMAP threads (-1: all cores)
    # A reconstruction is refused (outputs kept, exit 2) when one of these checks fails:
    min_registered_fraction: float = 0.5  # fewer captures registered than this fraction
    max_fit_rmse_fraction: float = 0.25  # fit RMSE to given positions above this x spacing
    collapse_fraction: float = 0.1  # a capture this much closer to a neighbour than given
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
        check_numbers(self, self.number_rules)

    def features_key(self) -> dict:
        """The settings that decide the COLMAP database (features and matches)."""
        keys = (
            "route",
            "extractor",
            "max_num_features",
            "peak_threshold",
            "matching",
            "exhaustive_max",
            "neighbours",
            "sequential_overlap",
        )
        return {k: getattr(self, k) for k in keys}
