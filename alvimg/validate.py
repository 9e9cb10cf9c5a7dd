"""One rule for every number a user gives: finite, whole where it counts, in range, with units.

The same :class:`Number` rule checks a settings field (in the settings' ``__post_init__``,
through :func:`check_numbers`), the click option that fills it (``alvimg.cli.common`` builds
its parameter type from the settings' ``number_rules``), a sweep spec's value (the spec
builds the settings) and a CSV cell (:func:`alvimg.dataset.parse_number` takes a rule), so a
bad number is refused in one line naming the option, key or file and the value, before any
work starts.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from alvimg.conventions import MAX_ABS_HEADING_DEG
from alvimg.errors import AlvimgError


@dataclass(frozen=True)
class Number:
    """What one number must be. ``None`` ends are unbounded; ``allowed`` values pass as well."""

    lo: float | None = None  # least value (inclusive unless lo_open)
    hi: float | None = None  # largest value (inclusive unless hi_open)
    lo_open: bool = False  # lo itself is refused
    hi_open: bool = False  # hi itself is refused
    whole: bool = False  # an integer (a float like 3.0 is taken as 3)
    unit: str = ""  # printed after the range ("degrees", "metres", "pixels")
    allowed: tuple[float, ...] = ()  # values accepted outside the range (e.g. -1 = every core)

    def describe(self) -> str:
        """The rule in words: ``a whole number >= 0``, ``a finite number in (0, 1] degrees``."""
        kind = "a whole number" if self.whole else "a finite number"
        if self.lo is not None and self.hi is not None:
            left, right = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
            text = f"{kind} in {left}{self.lo:g}, {self.hi:g}{right}"
        elif self.lo is not None:
            text = f"{kind} {'>' if self.lo_open else '>='} {self.lo:g}"
        elif self.hi is not None:
            text = f"{kind} {'<' if self.hi_open else '<='} {self.hi:g}"
        else:
            text = kind
        if self.unit:
            text += f" ({self.unit})"
        if self.allowed:
            text += f", or {' or '.join(f'{a:g}' for a in self.allowed)}"
        return text

    def problem(self, value) -> str | None:
        """Why ``value`` breaks the rule, or None when it keeps it."""
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            return f"must be {self.describe()}, not text"
        x = float(value)
        if not math.isfinite(x):
            return f"must be {self.describe()}"
        if self.allowed and x in self.allowed:
            return None
        if self.whole and x != int(x):
            return f"must be {self.describe()}"
        if self.lo is not None and (x < self.lo or (self.lo_open and x == self.lo)):
            return f"must be {self.describe()}"
        if self.hi is not None and (x > self.hi or (self.hi_open and x == self.hi)):
            return f"must be {self.describe()}"
        return None

    def check(self, value, name: str):
        """``value`` as an int (whole) or float; :class:`AlvimgError` naming ``name`` if bad."""
        why = self.problem(value)
        if why is not None:
            raise AlvimgError(f"{name}={value!r} {why}")
        return int(value) if self.whole else float(value)


# The rules most fields use.
FINITE = Number()
COUNT = Number(lo=0, whole=True)  # a count where 0 means "none" or "all"
POSITIVE_COUNT = Number(lo=1, whole=True)
NON_NEGATIVE = Number(lo=0)
POSITIVE = Number(lo=0, lo_open=True)
FRACTION = Number(lo=0, hi=1)
METRES = Number(unit="metres")
NON_NEGATIVE_METRES = Number(lo=0, unit="metres")
POSITIVE_METRES = Number(lo=0, lo_open=True, unit="metres")
# A heading or angle; larger magnitudes are input errors (float rounding alone moves them).
DEGREES = Number(lo=-MAX_ABS_HEADING_DEG, hi=MAX_ABS_HEADING_DEG, unit="degrees")
NON_NEGATIVE_DEGREES = Number(lo=0, hi=360, unit="degrees")  # an error sd or a spread
LATITUDE = Number(lo=-90, hi=90, unit="degrees")
SECONDS = Number(lo=0, unit="seconds")
WORKERS = Number(lo=1, whole=True, allowed=(0, -1))  # 0 or -1: every core
MIN_KEYPOINTS = 8  # a capture with fewer SIFT keypoints is skipped (blank panorama)
# A keypoint budget below MIN_KEYPOINTS would skip every capture: refused up front (0 = all).
KEYPOINT_BUDGET = Number(lo=MIN_KEYPOINTS, whole=True, allowed=(0,))


def check_numbers(settings, rules: Mapping[str, Number]) -> None:
    """Check (and normalise to int/float) the fields of frozen dataclass ``settings``.

    ``rules`` maps a field name to its :class:`Number`; a field holding ``None`` is skipped
    (an optional value left out), a tuple or list is checked element by element.
    """
    for name, rule in rules.items():
        value = getattr(settings, name)
        if value is None:
            continue
        if isinstance(value, (tuple, list)):
            value = tuple(rule.check(v, f"{name}[{i}]") for i, v in enumerate(value))
        else:
            value = rule.check(value, name)
        object.__setattr__(settings, name, value)


def number_rules(**rules: Number):
    """Class decorator: record a settings class's :class:`Number` rules as ``number_rules``.

    The class's ``__post_init__`` calls ``check_numbers(self, self.number_rules)``; the CLI
    reads the same mapping to type the option that fills each field.
    """

    def decorate(cls):
        cls.number_rules = {**getattr(cls, "number_rules", {}), **rules}
        return cls

    return decorate
