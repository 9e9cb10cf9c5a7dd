"""Statistics of a study: per-cell rates and medians, rank-sum tests, the summary rows.

:func:`summarize` turns simulated cells into one row per (parameter, value, world);
:class:`Lookup` reads those rows back for the claims and the report.
"""

from __future__ import annotations

import numpy as np

from alvimg.sim.parameters import PARAMETER_BY_NAME, StudySettings, parameter_values
from alvimg.sim.schedule import RESULT_FIELDS
from alvimg.sim.simulate import REASONS, RunResults


def rank_sum_p(a, b) -> float:
    """Two-sided Wilcoxon rank-sum (Mann-Whitney U) p-value; NaN if a sample is empty.

    Two samples that hold one and the same value throughout are not different (p = 1).
    """
    from scipy.stats import mannwhitneyu

    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    if np.ptp(np.concatenate([a, b])) == 0:
        return 1.0
    return float(mannwhitneyu(a, b, alternative="two-sided").pvalue)


def _median(x) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if len(x) else float("nan")


def cell_stats(res: RunResults, default: RunResults, alpha: float) -> dict:
    """Per-cell statistics of one world's runs, with rank-sum tests against the default.

    Success is tested as 0/1 outcomes; iterations and excess distance over the successful
    runs only (sec. 4: "From the successful runs the difference ... will be compared").
    """
    ok, ok0 = res.success, default.success
    out = {
        "n_runs": len(res),
        "success_rate": float(ok.mean()),
        "median_iterations": _median(res.iterations[ok]),
        "median_excess_m": _median(res.excess_m[ok]),
        "mean_hv_m": float(np.nanmean(res.mean_hv_m))
        if np.isfinite(res.mean_hv_m).any()
        else float("nan"),
        "sd_hv_m": float(np.nanstd(res.mean_hv_m, ddof=1))
        if np.isfinite(res.mean_hv_m).sum() > 1
        else float("nan"),
        "median_hv_m": _median(res.mean_hv_m),
        "p_success": rank_sum_p(ok, ok0),
        "p_iterations": rank_sum_p(res.iterations[ok], default.iterations[ok0]),
        "p_excess": rank_sum_p(res.excess_m[ok], default.excess_m[ok0]),
    }
    for reason_code, reason in enumerate(REASONS[1:], start=1):
        out[f"fail_{reason}"] = int((res.reason == reason_code).sum())
    for name in ("success", "iterations", "excess"):
        p = out[f"p_{name}"]
        out[f"significant_{name}"] = bool(np.isfinite(p) and p < alpha)
    return out


def world_slice(res: RunResults, study: StudySettings, world: int) -> RunResults:
    i = study.worlds.index(world)
    sl = slice(i * study.runs, (i + 1) * study.runs)
    return RunResults(**{name: getattr(res, name)[sl] for name in RESULT_FIELDS})


def summarize(study: StudySettings, cells: dict, results: dict) -> list[dict]:
    """One summary row per (parameter, value, world), in Table 2 order."""
    rows = []
    for name in study.parameters:
        p = PARAMETER_BY_NAME[name]
        default = results[cells[(name, getattr(study.base, p.field))].key]
        for value in parameter_values(study, name):
            res = results[cells[(name, value)].key]
            for w in study.worlds:
                mine = world_slice(res, study, w)
                base = world_slice(default, study, w)
                rows.append(
                    {
                        "parameter": name,
                        "value": value,
                        "world": w,
                        "is_default": value == getattr(study.base, p.field),
                        "second_experiment": value in p.italic,
                        **cell_stats(mine, base, study.alpha),
                    }
                )
    return rows


class Lookup:
    """Fast access to summary rows by (parameter, value, world)."""

    def __init__(self, summary: list[dict]):
        self.rows = {(r["parameter"], _key(r["value"]), r["world"]): r for r in summary}
        self.worlds = sorted({r["world"] for r in summary})

    def has(self, parameter: str, value) -> bool:
        return all((parameter, _key(value), w) in self.rows for w in self.worlds)

    def get(self, parameter: str, value, world: int, stat: str = "success_rate"):
        return self.rows[(parameter, _key(value), world)][stat]

    def rates(self, parameter: str, value, worlds=None) -> list[float]:
        return [100 * self.get(parameter, value, w) for w in (worlds or self.worlds)]

    def values(self, parameter: str) -> list:
        return list(dict.fromkeys(v for (p, v, _) in self.rows if p == parameter))


def _key(value) -> float:
    return round(float(value), 9)
