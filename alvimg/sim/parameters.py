"""Table 2 of the paper as data, and the settings of a study over it.

:data:`PARAMETERS` lists every Table 2 row (the SimSettings field it sets, its values, the
second experiment's italic values); :class:`StudySettings` says which rows, worlds, runs and
seed a study runs. Nothing here simulates: :mod:`alvimg.sim.schedule` turns a study into cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from alvimg.errors import AlvimgError
from alvimg.sim.simulate import SimSettings
from alvimg.validate import COUNT, POSITIVE_COUNT, Number, check_numbers, number_rules

WORLDS = (1, 2, 3, 4)


@dataclass(frozen=True)
class Parameter:
    """One row of Table 2."""

    name: str  # short name used in files and on the command line
    field: str  # the SimSettings field it sets
    values: tuple  # tested values (first and second experiment)
    label: str  # axis label
    italic: tuple = ()  # values of the second experiment (Table 2's italics)


PARAMETERS = (
    Parameter(
        "wall_length", "wall_length_m", (3.0, 5.0, 10.0, 15.0, 20.0, 30.0, 50.0), "wall length (m)"
    ),
    Parameter(
        "noise",
        "noise_sd_m",
        (0.0, 0.001, 0.01, 0.05, 0.1, 0.5, 1.0),
        "sd of the Gaussian noise on feature positions (m)",
    ),
    Parameter(
        "features",
        "n_features",
        (20, 40, 100, 500, 1000, 5000, 10000),
        "number of features per world",
    ),
    Parameter(
        "fake",
        "n_fake",
        (0, 1, 5, 10, 20, 50, 500, 700, 900, 950, 980, 990, 995),
        "number of added fake features",
        italic=(500, 700, 900, 950, 980, 990, 995),
    ),
    Parameter(
        "removed",
        "n_removed",
        (0, 1, 5, 10, 20, 50, 500, 700, 900, 950, 980, 990, 995),
        "number of removed features",
        italic=(500, 700, 900, 950, 980, 990, 995),
    ),
    Parameter(
        "rotation",
        "max_rotation_rad",
        tuple(k * math.pi / 10 for k in range(11)),
        "maximum random rotation of the panorama (rad)",
    ),
)
PARAMETER_BY_NAME = {p.name: p for p in PARAMETERS}


@number_rules(
    runs=POSITIVE_COUNT,
    extra_fake=COUNT,
    seed=Number(whole=True),
    alpha=Number(lo=0, hi=1, lo_open=True, hi_open=True),
    chunk_points=POSITIVE_COUNT,
)
@dataclass(frozen=True)
class StudySettings:
    """What the study runs; the defaults are the paper's study."""

    runs: int = 20  # runs per parameter value and world (sec. 4: "twenty times")
    worlds: tuple[int, ...] = WORLDS  # Table 1 worlds to run
    parameters: tuple[str, ...] = tuple(p.name for p in PARAMETERS)  # Table 2 rows to run
    extra_fake: tuple[int, ...] = (100_000,)  # sec. 4.2: fake-feature counts beyond Table 2
    values: dict = field(default_factory=dict)  # parameter name -> values run instead of Table 2's
    seed: int = 2007  # base seed; each run's generator is keyed by (seed, cell, world, run)
    alpha: float = 0.05  # significance level of the rank-sum tests (sec. 4)
    base: SimSettings = field(default_factory=SimSettings)  # the bold defaults and model choices
    chunk_points: int = 65536  # runs x points per lockstep batch (memory bound)
    # Projection arithmetic of the batched engine: float32 is ~15% faster overall and agrees
    # with the float64 plain loop in every run's success (4237 of 4240 iteration counts).
    dtype: str = "float32"

    def __post_init__(self) -> None:
        unknown = [p for p in self.parameters if p not in PARAMETER_BY_NAME]
        if unknown:
            raise AlvimgError(
                f"unknown study parameters {unknown}; choose from {sorted(PARAMETER_BY_NAME)}"
            )
        unknown = [p for p in self.values if p not in PARAMETER_BY_NAME]
        if unknown:
            raise AlvimgError(f"values given for unknown parameters {unknown}")
        bad = [w for w in self.worlds if w not in WORLDS]
        if bad or not self.worlds:
            raise AlvimgError(f"worlds={list(self.worlds)} must be a non-empty subset of {WORLDS}")
        check_numbers(self, self.number_rules)
        for name, values in self.values.items():  # each value as the model would take it
            for value in values:
                try:
                    replace(self.base, **{PARAMETER_BY_NAME[name].field: value})
                except AlvimgError as exc:
                    raise AlvimgError(f"values of {name}: {value!r}: {exc}") from None
        if self.dtype not in ("float32", "float64"):
            raise AlvimgError(f"dtype={self.dtype!r} must be 'float32' or 'float64'")


def parameter_values(study: StudySettings, name: str) -> tuple:
    """The values the study runs for a parameter (Table 2, plus the extra fake counts)."""
    p = PARAMETER_BY_NAME[name]
    values = tuple(study.values.get(name, p.values))
    values += tuple(study.extra_fake) if name == "fake" else ()
    default = getattr(study.base, p.field)
    # The default is the reference of every test, so it is always run.
    return values if default in values else (default, *values)


def value_label(name: str, value) -> str:
    """A parameter value as the report and the plots print it (rotations in fractions of pi)."""
    if name == "rotation":
        k = round(value / math.pi * 10)
        return {0: "0", 1: "π/10", 10: "π"}.get(k, f"{k}π/10")
    return f"{value:g}"
