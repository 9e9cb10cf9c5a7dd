"""Where epipolar's precision comes from: one dataset's pairs, scored under settings variants.

Usage::

    python tools/measure_epipolar.py [DATASET] [--align features|compass|truth]
        [--cache DIR] [--variant NAME=FIELD=VALUE[,FIELD=VALUE...] ...]

It runs ``alvimg evaluate DATASET --align ALIGN --methods epipolar`` once (features, matches
and alignment cached under ``--cache``), keeps the pairs it scored, and then scores
:func:`alvimg.homing.epipolar.homing_epipolar` on those same pairs under each variant of
:class:`EpipolarSettings` (the default list is the ablation of docs/methods.md: the previous
stop's unweighted fit, then Sampson weights, the keypoint sizes, the Cauchy loss, the yaw
Gauss-Newton). Printed per variant: AAE (deg, per home then over homes, the answered pairs),
median, coverage, and the method's seconds on this machine. With ``--align compass`` it also
prints the AAE with the home's true heading (``own frame``): the compass error of the home
view itself (2 deg sd here) is the floor of the plain figure and no method can remove it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from alvimg.homing.epipolar import EpipolarSettings, homing_epipolar  # noqa: E402

VARIANTS = {
    "unweighted (previous stop)": dict(
        weighting="none", scale_noise=False, robust="none", refine_yaw_gn=False
    ),
    "+ Sampson weights, equal noise": dict(scale_noise=False, robust="none", refine_yaw_gn=False),
    "+ noise from keypoint size": dict(robust="none", refine_yaw_gn=False),
    "+ Cauchy loss": dict(refine_yaw_gn=False),
    "+ yaw Gauss-Newton (default)": dict(),
}


def captured_pairs(dataset: Path, align: str, cache: Path) -> dict:
    """The PairSet and truth of one evaluate run (its method scoring step, intercepted)."""
    import alvimg.evaluate as ev

    got = {}
    original = ev._score_methods

    def keep(settings, ds, poses, sp, pairs, digest, home_heading, n_homes, ctx):
        got.update(poses=poses, sp=sp, pairs=pairs, home_heading=home_heading)
        return original(settings, ds, poses, sp, pairs, digest, home_heading, n_homes, ctx)

    ev._score_methods = keep
    try:
        settings = ev.EvaluateSettings(
            align=align, method="epipolar", methods=("epipolar",), figures=False
        )
        ev.run_evaluate(dataset, settings, out_dir=cache / f"out_{align}", cache_dir=cache)
    finally:
        ev._score_methods = original
    return got


def score(got: dict, res, align: str, true_home: bool = False) -> tuple[float, float, float]:
    """(AAE, median, coverage) of a HomingResult on the captured pairs, as evaluate scores."""
    import alvimg.evaluate as ev
    from alvimg.conventions import angular_error
    from alvimg.homing import world_bearings

    pairs, poses, sp = got["pairs"], got["poses"], got["sp"]
    home_heading = poses.heading_rad[sp.home] if true_home else got["home_heading"]
    if align in ("compass", "truth"):
        cur = home_heading + pairs.delta_rad
    else:
        cur = np.where(
            np.isfinite(poses.heading_rad[sp.current]),
            poses.heading_rad[sp.current],
            home_heading + pairs.delta_rad,
        )
    truth = ev.true_bearings(poses.xy, sp.home, sp.current)
    distance = np.linalg.norm(poses.xy[sp.home] - poses.xy[sp.current], axis=1)
    est, _ = world_bearings(res, home_heading, cur)
    err = np.where(res.answered, angular_error(est, truth), np.nan)
    m = ev.abstention_metrics(err, res.answered, sp.home, distance)
    return m["aae_deg"], m["median_deg"], m["coverage"]


def parse_variant(text: str) -> tuple[str, dict]:
    name, _, fields = text.partition("=")
    out = {}
    for item in filter(None, fields.split(",")):
        key, _, value = item.partition("=")
        kind = type(getattr(EpipolarSettings(), key))
        out[key] = value.lower() == "true" if kind is bool else kind(value)
    return name, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", nargs="?", type=Path, default=ROOT / "datasets" / "office_grid")
    ap.add_argument("--align", default="features", choices=("features", "compass", "truth"))
    ap.add_argument("--cache", type=Path, default=None, help="[default: /tmp/alvimg_epi/NAME]")
    ap.add_argument("--variant", action="append", default=[], help="NAME=FIELD=VALUE,...")
    args = ap.parse_args()
    cache = args.cache or Path("/tmp/alvimg_epi") / args.dataset.name
    variants = dict(parse_variant(v) for v in args.variant) if args.variant else VARIANTS
    for fields in variants.values():
        EpipolarSettings(**fields)  # unknown fields fail before the run
    got = captured_pairs(args.dataset, args.align, cache)
    got["pairs"].panoramas = None
    print(f"{args.dataset} --align {args.align}: {len(got['pairs'])} pairs")
    for name, fields in variants.items():
        t = time.perf_counter()
        res = homing_epipolar(got["pairs"], EpipolarSettings(**fields))
        dt = time.perf_counter() - t
        aae, med, cov = score(got, res, args.align)
        line = f"  {name:34s} AAE {aae:.3f}  median {med:.3f}  coverage {cov:.3f}  {dt:.2f} s"
        if args.align == "compass":
            line += f"  own frame AAE {score(got, res, args.align, true_home=True)[0]:.3f}"
        print(line, flush=True)


if __name__ == "__main__":
    main()
