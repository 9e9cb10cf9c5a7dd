"""Every homing method on every benchmark grid: one table, written to ``docs/methods.md``.

Usage::

    python tools/bench_methods.py [--work DIR] [--out docs/methods.md] [--skip-hall]
        [--dataset NAME=PATH ...] [--only PREFIX] [--rerun features,compass]

For each dataset (``office_grid``; a 9 x 3 hall rendered here on first use, see ``HALL``; the
conditions sets under ``datasets/office_conditions/*`` when they exist) it runs
``alvimg evaluate`` three times: the feature methods with ``--align features``, the default
methods with ``--align compass``, and the holistic methods (their own run: slow). Orientation-invariant methods (``hiss``,
``min_warping``, ``warping_1d``) use no alignment; they are scored in each current view's
true heading (the dataset's ``heading_true``), so their rows are the "true headings" rows.
Each run's ``metrics.json`` under ``--work`` is reused when it scored the same methods;
``--rerun features,compass`` scores those runs again (e.g. after a change to a feature
method) and keeps the holistic runs' results (valid while the holistic methods' code and the
images are unchanged; their run takes about 0.3 s per pair).

It prints one table (method x dataset: AAE, median, AAE below 2 m, median below 2 m, CA, RR,
coverage, seconds per pair) and the timing of one 288-column min-warping pair on one core
next to a baseline measured in the same run (one SIFT extraction of a 1024 x 512 panorama,
the cost every feature method pays per image); the machine is shared, so compare ratios.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core for the per-pair timing
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from alvimg.homing import DEFAULT_METHODS, METHOD_INFO  # noqa: E402

# The hall: a long thin furnished office, 9 x 3 captures 0.6 m apart (the layout of the issue's
# "unseen long hall"), rendered like office_grid (1024 wide, supersampled, noise, 2 deg compass).
HALL_RENDER = (
    "office --room 10 5 2.7 --furniture-density 0.85 --nx 9 --ny 3 --spacing 0.6 --width 1024 "
    "--supersample 2 --noise 1.5 --quality 90 --compass-noise 2 --seed 1"
)


def render_hall(path: Path) -> Path:
    """Render the hall with ``alvimg render HALL_RENDER`` into ``path`` (once)."""
    import subprocess

    if not (path / "captures.csv").is_file():
        cmd = [sys.executable, "-m", "alvimg", "render", *HALL_RENDER.split()[:1], str(path)]
        subprocess.run(cmd + HALL_RENDER.split()[1:], check=True, cwd=ROOT)
    return path


def evaluate(
    ds_path: Path, work: Path, name: str, align: str, methods, tag: str, rerun: bool = False
) -> dict:
    """metrics.json of one evaluate run (reused when it is already in ``work``, unless
    ``rerun``)."""
    from alvimg.evaluate import EvaluateSettings, run_evaluate

    out = work / name / tag
    done = out / "metrics.json"
    settings = EvaluateSettings(
        align=align, method=methods[0], methods=tuple(methods), figures=False
    )
    if done.is_file() and not rerun:
        m = json.loads(done.read_text())
        if list(m["methods"]) == list(settings.methods):
            return m
    t = time.perf_counter()
    result = run_evaluate(ds_path, settings, out_dir=out, cache_dir=work / name / "cache")
    print(f"  {name} align={align}: {time.perf_counter() - t:.0f} s", flush=True)
    return result.metrics


def time_min_warping_pair(ds_path: Path) -> tuple[float, float]:
    """Seconds for one 288-column min-warping pair (strips ready), and for one SIFT image."""
    import cv2

    from alvimg.dataset import load_dataset
    from alvimg.homing.warping import WarpingSettings, min_warp, panorama_strip, warp_view
    from alvimg.loading import read_image

    cv2.setNumThreads(1)
    ds = load_dataset(ds_path)
    s = WarpingSettings()
    imgs = [read_image(ds.image_path(i)) for i in (0, 1)]
    planes = [  # as the method stores them per capture (with the sub-column refinement)
        warp_view(panorama_strip(im, ds.projection, s, oversample=s.oversample), s, s.oversample)
        for im in imgs
    ]
    min_warp(planes[0], planes[1], s)  # warm the model tables and the compiled kernel
    t_mw = []
    for _ in range(5):
        t = time.perf_counter()
        min_warp(planes[0], planes[1], s)
        t_mw.append(time.perf_counter() - t)
    return float(np.median(t_mw)), time_sift(imgs[0])


def time_sift(image, repeat: int = 3) -> float:
    """Median seconds of one SIFT extraction of ``image`` on one core (the baseline)."""
    import cv2

    cv2.setNumThreads(1)
    sift = cv2.SIFT_create()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        sift.detectAndCompute(image, None)
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def table(rows) -> str:
    head = (
        "| dataset | align | method | AAE (deg) | median (deg) | AAE < 2 m | median < 2 m "
        "| AAE >= 2 m | CA | RR | coverage | s / pair |\n|---|---|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['dataset']} | {r['align']} | {r['method']} | {r['aae']:.2f} | {r['median']:.2f} "
            f"| {r['aae_near']:.2f} | {r['median_near']:.2f} | {r['aae_far']:.2f} "
            f"| {r['ca']:.3f} | {r['rr']:.3f} | {r['coverage']:.3f} | {r['s_per_pair']:.4f} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/alvimg_bench_methods"))
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "methods.md")
    ap.add_argument("--skip-hall", action="store_true")
    ap.add_argument("--hall", type=Path, default=None, help="hall folder [default: WORK/hall_grid]")
    ap.add_argument("--dataset", action="append", default=[], help="NAME=PATH, repeatable")
    ap.add_argument("--only", default="", help="score only the datasets whose name starts so")
    ap.add_argument(
        "--rerun",
        default="",
        help="comma-separated runs to score again even when cached: features, compass, holistic",
    )
    args = ap.parse_args()
    rerun = {t for t in args.rerun.split(",") if t}
    unknown = rerun - {"features", "compass", "holistic"}
    if unknown:
        ap.error(f"--rerun: unknown run(s) {', '.join(sorted(unknown))}")

    datasets = {"office_grid": ROOT / "datasets" / "office_grid"}
    if not args.skip_hall:
        datasets["hall_grid"] = render_hall(args.hall or args.work / "hall_grid")
    conditions = ROOT / "datasets" / "office_conditions"
    missing_conditions = not conditions.is_dir()
    if not missing_conditions:
        for sub in sorted(p for p in conditions.iterdir() if (p / "captures.csv").is_file()):
            datasets[f"conditions/{sub.name}"] = sub
    for item in args.dataset:
        name, _, path = item.partition("=")
        datasets[name] = Path(path)

    t_pair, t_sift = time_min_warping_pair(datasets["office_grid"])
    datasets = {k: v for k, v in datasets.items() if k.startswith(args.only)}
    print(
        f"one 288-column min-warping pair, one core: {t_pair:.3f} s; one SIFT extraction of a "
        f"panorama (baseline, same run): {t_sift:.3f} s; ratio {t_pair / t_sift:.2f}"
    )
    rows, written = [], []
    for name, path in datasets.items():
        feature_methods = [k for k, v in METHOD_INFO.items() if not v.images]
        holistic = [k for k, v in METHOD_INFO.items() if v.images]
        for align, methods, tag in (
            ("features", feature_methods, "features"),
            ("compass", list(DEFAULT_METHODS), "compass"),
            ("features", holistic, "holistic"),  # slow: its own run, cached on its own
        ):
            m = evaluate(path, args.work, name, align, methods, tag, tag in rerun)
            stamp = (args.work / name / tag / "metrics.json").stat().st_mtime
            written.append(f"{name} {tag} {time.strftime('%Y-%m-%d %H:%M', time.gmtime(stamp))}")
            timings = m.get("timings_s", {})
            for method, mm in m["methods"].items():
                needs_alignment = METHOD_INFO[method].alignment
                if align == "compass" and not needs_alignment:
                    continue  # orientation-invariant: the same as the features row
                rows.append(
                    {
                        "dataset": name,
                        "align": align if needs_alignment else "(own)",
                        "method": method,
                        "aae": mm["aae_deg"],
                        "median": mm["median_deg"],
                        "aae_near": mm["aae_below_2m_deg"],
                        "median_near": mm["median_below_2m_deg"],
                        "aae_far": mm["aae_by_distance_deg"].get(">=2", float("nan")),
                        "ca": mm.get("ca", float("nan")),
                        "rr": mm.get("rr", float("nan")),
                        "coverage": mm.get("coverage", 1.0),
                        "s_per_pair": timings.get(f"method_{method}", float("nan"))
                        / max(mm["n_pairs"], 1),
                        "compass": mm.get("compass_error_median_deg"),
                        "compass_2deg": mm.get("compass_frac_within_2deg"),
                    }
                )
    text = table(rows)
    print(text)
    ratios = []
    for name in datasets:
        best = [r for r in rows if r["dataset"] == name and r["method"] == "epipolar"]
        mw = [r for r in rows if r["dataset"] == name and r["method"] == "min_warping"]
        if best and mw:
            b = min(best, key=lambda r: r["aae"])
            ratios.append(
                f"- {name}: `epipolar` ({b['align']}) AAE {b['aae']:.2f} deg, `min_warping` "
                f"{mw[0]['aae']:.2f} deg: min-warping / epipolar = {mw[0]['aae'] / b['aae']:.2f}"
                f" ({'at least' if mw[0]['aae'] >= 2 * b['aae'] else 'less than'} 2x)"
            )
    print("\n".join(ratios))
    compass = [
        f"- {r['dataset']}: `{r['method']}` own compass, median error {r['compass']:.2f} deg, "
        f"{100 * r['compass_2deg']:.1f}% of pairs within 2 deg"
        for r in rows
        if r["compass"] is not None
    ]
    doc = DOC.format(
        table=text,
        ratios="\n".join(ratios),
        compass="\n".join(compass),
        t_pair=t_pair,
        t_sift=t_sift,
        ratio=t_pair / t_sift,
        conditions=(
            "datasets/office_conditions is not in this tree yet, so no conditions rows."
            if missing_conditions
            else "Each condition under datasets/office_conditions is scored on its own (homes and "
            "current views from the same condition; cross-condition scoring against "
            "office_grid's homes is not part of this benchmark)."
        ),
        written="; ".join(written),
        hall_head=HALL_RENDER.split()[0],
        hall_tail=" ".join(HALL_RENDER.split()[1:]),
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(doc)
    print(f"wrote {args.out}")


DOC = """# Homing methods compared

Written by `python tools/bench_methods.py` (every number below comes from its runs; a run
not named by `--rerun` is read back from its cached `metrics.json`). The runs' results were
written (UTC): {written}.

Methods (`alvimg evaluate --methods all`; the default scores `{default}`):

- `alv`, `alv_matched`: the Average Landmark Vector over every keypoint / over the landmarks
  matched between the views (needs the alignment).
- `hiss`: Homing in Scale Space in Churchill and Vardy's reference form (azimuths, counts times
  unit group means, current frame; needs no alignment). `hiss_3d`: alvimg's earlier form.
- `epipolar`: the translation direction from the verified matches given the rotation
  (RANSAC over pairs of matches, then an iteratively reweighted refit of `t . (h x c) = 0`:
  each match weighted by 1 / its residual's variance under bearing noise proportional to
  its keypoints' SIFT sizes, times a Cauchy factor; the rotation corrected by the same
  weighted Gauss-Newton, on three axes for the essential model's rotation with `--align
  features`, on the yaw for a compass's); abstains on weak evidence.
- `min_warping`: min-warping (Moeller, Krzykawski and Gerstmayr 2010) on 288 x 48 strips of
  the band within 20 deg of the horizon, a 17-plane scale-plane stack (magnifications 0.5-2)
  of NSAD column distances, coarse-to-fine (alpha, psi) search, the current strip re-sampled
  at the sub-column rotation and searched again, a 2-D quadratic fit; own compass.
- `warping_1d`: Franz et al.'s (1998) 1-D warping of the horizon, own compass.

Rows with align `(own)` are orientation-invariant methods, scored in each current view's true
heading (they use no alignment). AAE: mean angular error per home, then over homes, over the
pairs a method answered; coverage: the fraction answered. "< 2 m": the answered pairs less
than 2 m apart. CA: catchment area, RR: return ratio (agents that
get no direction stop). s / pair: the method's own time in evaluate (features and matching,
shared by the feature methods, excluded), on a shared two-core machine.

{table}

Own compasses against the true headings:

{compass}

The best alvimg method against min-warping (AAE; the target is at least 2x):

{ratios}

One 288-column min-warping pair on one core: {t_pair:.3f} s (one SIFT extraction of a 1024 x 512
panorama in the same run: {t_sift:.3f} s, ratio {ratio:.2f}).

The hall (a long thin office, 9 x 3 captures 0.6 m apart), rendered by the script on first
use: `alvimg render {hall_head} DIR {hall_tail}`.

{conditions}

## Epipolar: where its precision came from

Measured with `tools/measure_epipolar.py DATASET --align features` (not by this script; it
scores `homing_epipolar` on one evaluate run's pairs under each variant, cumulative). AAE in
degrees over all ordered pairs, coverage in brackets:

| variant | office_grid | hall | night | moved | two_lens |
|---|---|---|---|---|---|
| the previous stop: unweighted algebraic refit | 0.200 (0.998) | 0.204 (0.997) | 0.213 (1.000) | 0.246 (1.000) | 0.336 (1.000) |
| + Sampson weights (1 / the residual's first-order variance), equal noise | 0.147 (1.000) | 0.145 (0.999) | 0.168 (1.000) | 0.206 (1.000) | 0.267 (1.000) |
| + bearing noise proportional to each keypoint's SIFT size | 0.123 (1.000) | 0.130 (0.997) | 0.140 (1.000) | 0.183 (1.000) | 0.265 (1.000) |
| + Cauchy loss (scale 1.5 robust sd) on the normalised residuals (the default) | 0.100 (0.998) | 0.103 (0.997) | 0.109 (1.000) | 0.150 (1.000) | 0.230 (0.998) |

The yaw Gauss-Newton changes nothing with `--align features` (the essential model gives a
full rotation, corrected on three axes as before, now with the weights). With `--align
compass` on office_grid (`--align compass`, same tool) the method's own error, scored with
the home view's true heading, goes 0.317 -> 0.391 (weights) -> 0.436 (Cauchy) -> 0.116 deg
(the yaw Gauss-Newton after the yaw search): weights that trust bearings near the epipole
need the rotation right. The plain compass AAE (1.71 -> 1.75 deg) cannot show it: it is
floored by the home view's own compass error (mean 1.76 deg over office_grid's captures),
which enters every world bearing. With `--align truth`: 0.147 -> 0.079 deg. Not helping
(office_grid / two_lens, features, measured while tuning, so +-0.001): a 0.5 deg inlier
threshold instead of 1 without the Cauchy loss (0.154 / 0.275 against 0.123 / 0.265), 0.75
deg with it (0.109 / 0.239 against 0.100 / 0.230), a keypoint-size floor of 3-4 px and an
epipole floor of 0.5-5 deg instead of 2 (within 0.002), Cauchy scales 1.0-2.5 (within
0.006 of 1.5's),
Gauss-Newton weights fixed at the first fit's (0.125 / 0.259). Ten Gauss-Newton steps
instead of five give 0.097 / 0.229 at more cost. two_lens keeps the largest gap to its
true-rotation figure (0.17 deg): after the correction the essential model's yaw is still
0.16 deg off (median; office_grid 0.03), which a single-centre model of a camera whose two
lenses sit 3 cm apart cannot remove.

## Min-warping: where its error came from

Measured with `tools/measure_warping.py` (not by this script; it runs `min_warp` on
office_grid's pairs and splits the error into the direction of movement `alpha` and the
rotation `psi`; "rotated": the views as captured, each at its own heading, so the method's
own compass must find the turn; "true": every strip first re-sampled in the world frame
from `heading_true`). Median / mean homing error in degrees.

| change (cumulative unless marked) | pairs | median | mean |
|---|---|---|---|
| the previous stop: +-45 deg band, 9 scale planes (ratio 1.19 between planes) | every 8th < 2 m, rotated | 0.52 | 0.76 |
| band +-20 deg (the walls and furniture; floor and ceiling are planes, not columns at one distance) | same | 0.35 | 0.56 |
| 17 planes (ratio 1.09), magnifications 0.5-2 | same | 0.26 | 0.36 |
| current strip re-sampled at the sub-column rotation, 2-D quadratic fit (the default) | same | 0.27 | 0.37 |
| (marked) strip low-pass 1 column instead of 0.5 | same | 0.29 | 0.40 |
| (marked) alpha in 1/3-column steps in the refinement | every 4th < 0.75 m | 0.54 (0.60 without) | 0.72 (0.62 without) |

The re-sampling does not move the homing direction measurably; it makes the compass finer
(median 0.09 -> 0.075 deg on the same pairs; 0.11 -> 0.085 deg on a rendered 9.84-column
turn). Not helping either (+-45 deg band, true frame, every 8th pair): 96 or 144 distance
ratios per column instead of 48 (median 0.46 / 0.50 against 0.44), 32 or 64 strip rows
instead of 48 (+-20 deg: 0.35 / 0.32 against 0.27), separable parabolas instead of the 2-D
fit (within 0.04).

The default on every pair of office_grid (`python tools/measure_warping.py`, then with
`--min-dist 2 --max-dist 99`, then `--frame true`):

| pairs | n | median | mean | p90 | own compass: median, within 2 deg |
|---|---|---|---|---|---|
| < 2 m, rotated views | 784 | 0.253 | 0.332 | 0.70 | 0.085 deg, 100% |
| >= 2 m, rotated views | 406 | 0.231 | 0.292 | 0.58 | 0.186 deg, 99.0% |
| < 2 m, true headings (world-frame strips) | 784 | 0.215 | 0.303 | 0.64 | 0.076 deg, 100% |

By distance (< 2 m, rotated): 0-0.75 m median 0.47 (mean 0.55), 0.75-1.25 m 0.25 (0.28),
1.25-2 m 0.19 (0.23): the short baselines, where landmarks move least, dominate. The
authors' code gave a median of 0.06 deg on office_grid; 55% of its pairs under 2 m (432 of
784) lie along a grid axis or diagonal, directions that fall exactly on a 1.25-deg search
grid that starts at north, so a search without sub-column refinement on world-aligned views
scores those pairs 0 whenever it picks the right cell. That may explain a median so far
below the pairs' AAE (0.2-0.4 deg); it is not checked here.
""".replace("{default}", ", ".join(DEFAULT_METHODS))


if __name__ == "__main__":
    main()
