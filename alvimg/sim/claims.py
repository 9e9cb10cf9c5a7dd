"""The paper's quantitative claims as a table, each judged against a study's summary.

Each :class:`Claim` names the section, the claim and the paper's figure, the cells it reads, and
a small judge that returns our figure and a verdict. Percentages are per world (1/2/3/4 where
four are given). A percentage is "reproduced" within 15 points (the binomial sd of 20 runs at
50% is 11 points); "partly" when the direction or part of the claim holds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from alvimg.sim.parameters import WORLDS, value_label
from alvimg.sim.stats import Lookup

Judged = tuple[str, str]  # (our figure, verdict)


@dataclass(frozen=True)
class Claim:
    """One claim of the paper and how a summary is judged against it."""

    section: str  # section of the paper
    claim: str | Callable[[Lookup], str]  # the claim (a function when it names the data)
    paper: str  # the paper's figure
    needs: tuple[tuple[str, float], ...]  # (parameter, value) cells it reads, in every world
    judge: Callable[[Lookup], Judged | None]  # our figure and verdict; None: cannot be judged


def _pct(rates) -> str:
    return "/".join(f"{r:.0f}" for r in rates) + "%"


def _verdict(ok: bool, partly: bool = False) -> str:
    return "reproduced" if ok else ("partly" if partly else "not reproduced")


def _close(ours, paper, tol=15.0) -> bool:
    return all(abs(a - b) <= tol for a, b in zip(ours, paper, strict=True))


def _significant_drops(look: Lookup, name: str, values, worlds) -> list[tuple]:
    """(value, world) cells whose success drops significantly below the default (value 0)."""
    return [
        (v, w)
        for v in values
        for w in worlds
        if look.get(name, v, w, "significant_success")
        and look.get(name, v, w) < look.get(name, 0, w)
    ]


def _noise_small(look: Lookup) -> Judged:
    r = look.rates("noise", 0.001)
    return _pct(r), _verdict(_close(r, [100, 100, 100, 60]), partly=min(r[:3]) >= 85)


def _noise_large(look: Lookup) -> Judged:
    r = look.rates("noise", 0.5) + look.rates("noise", 1.0)
    return f"sd 0.5: {_pct(r[:4])}; sd 1: {_pct(r[4:])}", _verdict(max(r) <= 10)


def _removed_up_to_500(look: Lookup) -> Judged:
    upto = [v for v in look.values("removed") if 0 < v <= 500]
    sig = _significant_drops(look, "removed", upto, (1, 2, 3))
    at = " (at " + ", ".join(f"{v:g}" for v in sorted({v for v, _ in sig})) + ")" if sig else ""
    return (
        f"{len(sig)} of {3 * len(upto)} cells drop significantly{at}"
        f"; 500 removed: {_pct(look.rates('removed', 500, [1, 2, 3]))}",
        _verdict(not sig, partly=len(sig) <= 3),
    )


def _removed_500_world_4(look: Lookup) -> Judged:
    r = look.rates("removed", 500, [4])
    return _pct(r), _verdict(_close(r, [50]))


def _removed_half_mean(look: Lookup) -> Judged:
    mean = np.mean(look.rates("removed", 500))
    return f"{mean:.0f}%", "calibrated" if abs(mean - 85) <= 10 else "not reproduced"


def _removed_share(value: int, paper: list[float]) -> Callable[[Lookup], Judged]:
    def judge(look: Lookup) -> Judged:
        r = look.rates("removed", value)
        return (
            _pct(r) + f" (mean {np.mean(r):.0f}% vs {np.mean(paper):.0f}%)",
            _verdict(_close(r, paper), partly=abs(np.mean(r) - np.mean(paper)) <= 10),
        )

    return judge


def _fakes(look: Lookup) -> list:
    return [v for v in look.values("fake") if v > 0]


def _fake_no_drop(look: Lookup) -> Judged:
    fakes = _fakes(look)
    drops = _significant_drops(look, "fake", fakes, WORLDS)
    big = max(fakes)
    return (
        f"{len(drops)} of {len(fakes) * 4} cells drop significantly; {big:g} fakes: "
        + _pct(look.rates("fake", big)),
        _verdict(not drops, partly=len(drops) <= 4),
    )


def _features_full_success(look: Lookup) -> Judged:
    ns = look.values("features")
    first = []
    for w in WORLDS:
        full = [n for n in ns if all(look.get("features", m, w) == 1.0 for m in ns if m >= n)]
        first.append(min(full) if full else None)
    paper = [100, 500, 500, 1000]
    return (
        "from " + "/".join("never" if f is None else f"{f:g}" for f in first),
        _verdict(
            first == paper,
            partly=all(f is not None and f <= p for f, p in zip(first, paper, strict=True)),
        ),
    )


def _features_20(look: Lookup) -> Judged:
    r = look.rates("features", 20)
    return _pct(r), _verdict(_close([r[0], r[3]], [80, 50]), partly=r[0] > r[3])


def _features_many(look: Lookup) -> Judged:
    r = [min(look.rates("features", n)) for n in look.values("features") if n >= 1000]
    return f"lowest {min(r):.0f}%", _verdict(min(r) == 100)


def _walls_5_10(look: Lookup) -> Judged:
    r = look.rates("wall_length", 5) + look.rates("wall_length", 10)
    return f"5 m: {_pct(r[:4])}; 10 m: {_pct(r[4:])}", _verdict(min(r) == 100)


def _walls_30(look: Lookup) -> Judged:
    r = look.rates("wall_length", 30)
    return f"{_pct(r)} (mean {np.mean(r):.0f}%)", _verdict(abs(np.mean(r) - 60) <= 15)


def _hv(look: Lookup, length: float, stat: str = "mean_hv_m") -> list[float]:
    return [look.get("wall_length", length, w, stat) for w in WORLDS]


def _hv_5(look: Lookup) -> Judged:
    hv5, sd5 = _hv(look, 5), _hv(look, 5, "sd_hv_m")
    return (
        ", ".join(f"w{w} {m:.3f} (sd {s:.3f})" for w, m, s in zip(WORLDS, hv5, sd5, strict=True)),
        _verdict(
            all(0.5 <= m / 0.025 <= 2 for m in hv5), partly=any(0.5 <= m / 0.025 <= 2 for m in hv5)
        ),
    )


def _hv_50(look: Lookup) -> Judged:
    hv5, hv50 = _hv(look, 5), _hv(look, 50)
    return (
        ", ".join(f"w{w} {m:.1e}" for w, m in zip(WORLDS, hv50, strict=True)),
        _verdict(
            all(m < 1e-5 for m in hv50), partly=all(a < b for a, b in zip(hv50, hv5, strict=True))
        ),
    )


def _walls_iterations(look: Lookup) -> Judged:
    it5, it50 = _hv(look, 5, "median_iterations"), _hv(look, 50, "median_iterations")
    grows = [b > a for a, b in zip(it5, it50, strict=True) if np.isfinite(b)]
    return (
        "median 5 m -> 50 m: "
        + ", ".join(f"{a:.0f}->{b:.0f}" for a, b in zip(it5, it50, strict=True)),
        _verdict(all(grows) and len(grows) == 4, partly=any(grows)),
    )


def _more_iterations(name: str) -> Callable[[Lookup], Judged | None]:
    """Median iterations rise from the default (noise, removals) or the most features to the
    largest disturbance (or fewest features) at which every world still has successful runs."""

    def judge(look: Lookup) -> Judged | None:
        vals = look.values(name)
        if len(vals) < 2:
            return None
        start = max(vals) if name == "features" else min(vals)

        def its(v, w):
            return look.get(name, v, w, "median_iterations")

        ends = [v for v in vals if v != start and all(np.isfinite(its(v, w)) for w in WORLDS)]
        if not ends or not np.isfinite(its(start, 1)):
            return None
        end = min(ends) if name == "features" else max(ends)
        before = [its(start, w) for w in WORLDS]
        after = [its(end, w) for w in WORLDS]
        up = [b > a for a, b in zip(before, after, strict=True)]
        return (
            f"median iterations at {value_label(name, start)} -> {value_label(name, end)}: "
            + ", ".join(f"{a:.0f}->{b:.0f}" for a, b in zip(before, after, strict=True)),
            _verdict(all(up), partly=any(up)),
        )

    return judge


def _rotation(look: Lookup) -> Judged:
    r = [np.mean(look.rates("rotation", v)) for v in look.values("rotation") if v > 0]
    return (
        f"mean success {r[0]:.0f}% at pi/10, {r[2]:.0f}% at 3pi/10, {r[-1]:.0f}% at pi",
        _verdict(max(r[2:]) <= 20, partly=r[-1] < 50),
    )


def _world_order(look: Lookup) -> Judged:
    mean_by_world = [
        np.mean([r["success_rate"] for r in look.rows.values() if r["world"] == w]) * 100
        for w in WORLDS
    ]
    best, worst = 1 + int(np.argmax(mean_by_world)), 1 + int(np.argmin(mean_by_world))
    return (
        f"best {best}, worst {worst} (mean success over all cells {_pct(mean_by_world)})",
        _verdict(best == 1 and worst == 4, partly=best == 1 or worst == 4),
    )


_NOISE = (("noise", 0.001), ("noise", 0.5), ("noise", 1.0))
_WALLS = (("wall_length", 10), ("wall_length", 30))

CLAIMS = (
    Claim(
        "4.1",
        "noise sd <= 0.001: almost all runs succeed, except world 4 (40% fail)",
        "~100/100/100/60%",
        _NOISE,
        _noise_small,
    ),
    Claim("4.1", "noise sd >= 0.5: all runs fail", "0%", _NOISE, _noise_large),
    Claim(
        "4.2",
        "removing up to 500 of 1000 features: no significant effect in worlds 1-3",
        "no significant drop",
        (("removed", 500),),
        _removed_up_to_500,
    ),
    Claim(
        "4.2",
        "500 removed: world 4 drops to about 50%",
        "50%",
        (("removed", 500),),
        _removed_500_world_4,
    ),
    Claim(
        "5",
        "removing 50% of the features: mean success 85% over the worlds "
        "(the claim the arrival radius is calibrated on)",
        "85%",
        (("removed", 500),),
        _removed_half_mean,
    ),
    *(
        Claim(
            "4.2",
            f"{value / 10:g}% of the features removed",
            _pct(paper),
            (("removed", value),),
            _removed_share(value, paper),
        )
        for value, paper in ((950, [60, 35, 40, 15]), (990, [0, 15, 10, 0]), (995, [0, 0, 0, 0]))
    ),
    Claim(
        "4.2",
        lambda look: f"fake features (1 to {max(_fakes(look)):g}) cause no significant drop",
        "no drop",
        (("fake", 0),),
        _fake_no_drop,
    ),
    Claim(
        "4.3",
        "100% success from 100 features (world 1), 500 (worlds 2, 3), 1000 (world 4)",
        "100/500/500/1000",
        (("features", 20),),
        _features_full_success,
    ),
    Claim(
        "4.3",
        "20 features: success from 80% (world 1) down to 50% (world 4)",
        "80 ... 50%",
        (("features", 20),),
        _features_20,
    ),
    Claim(
        "5",
        "1000 features and more: always successful",
        "100%",
        (("features", 20),),
        _features_many,
    ),
    Claim(
        "4.4",
        "wall length 5 and 10 m: all runs succeed in all worlds",
        "100%",
        _WALLS,
        _walls_5_10,
    ),
    Claim("4.4", "wall length 30 m: about 60% of the runs succeed", "~60%", _WALLS, _walls_30),
    Claim(
        "4.4",
        "mean homing-vector length in the 5 x 5 m room",
        "0.025 m (sd 0.007)",
        _WALLS,
        _hv_5,
    ),
    Claim(
        "4.4",
        "mean homing-vector length in the 50 x 5 m room",
        "~1e-6 m",
        (*_WALLS, ("wall_length", 50)),
        _hv_50,
    ),
    Claim(
        "4.4",
        "iterations increase with wall length",
        "increase",
        (*_WALLS, ("wall_length", 50)),
        _walls_iterations,
    ),
    Claim("4.1", "more noise: more iterations", "yes", (), _more_iterations("noise")),
    Claim("4.2", "more removed features: more iterations", "yes", (), _more_iterations("removed")),
    Claim("4.3", "fewer features: more iterations", "yes", (), _more_iterations("features")),
    Claim(
        "4.5",
        "random rotation of the panorama breaks homing",
        "fails",
        (("rotation", math.pi),),
        _rotation,
    ),
    Claim("4.6", "world 1 performs best, world 4 worst", "best 1, worst 4", (), _world_order),
)


def evaluate_claims(summary: list[dict]) -> list[dict]:
    """Each claim of :data:`CLAIMS` the summary can judge, with our figure and a verdict.

    Needs all four worlds; a claim whose cells the study did not run is left out.
    """
    look = Lookup(summary)
    if look.worlds != list(WORLDS):
        return []
    claims = []
    for c in CLAIMS:
        if not all(look.has(name, value) for name, value in c.needs):
            continue
        judged = c.judge(look)
        if judged is None:
            continue
        claims.append(
            {
                "section": c.section,
                "claim": c.claim(look) if callable(c.claim) else c.claim,
                "paper": c.paper,
                "ours": judged[0],
                "verdict": judged[1],
            }
        )
    return claims
