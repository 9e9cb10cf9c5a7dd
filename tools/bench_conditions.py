"""Homing under rendered conditions: every method x alignment, each condition alone and
cross-condition against office_grid, and a wide-baseline low-texture render.

Usage::

    python tools/bench_conditions.py [--conditions datasets/office_conditions]
        [--grid datasets/office_grid] [--methods default] [--work DIR]
        [--workers N] [--out docs/conditions.md]

Cases (rows of the table):

- ``office_grid``: the plain grid;
- ``<condition>``: each folder of ``--conditions`` (e.g. night, moved, two_lens) alone;
- ``<condition> x grid``: current views from the condition, homes from office_grid
  (``evaluate --homes-from``), the standard day/night protocol of panoramic databases;
- ``wide``, ``wide_sparse``, ``wide_empty``: 16 random captures, each 0.6-3 m from its
  nearest earlier one (a chain across the room: pairs up to 7.3 m apart), in the furnished
  office, with few furniture, and unfurnished (low texture); ``wide_room``: 16 captures in
  the furnished office with every pair 0.6-3 m apart (room scale, the issue's range);
  rendered into ``--work`` once (:data:`WIDE`);
- ``street_walk``: a forward walk down a rendered street (8 captures 1-3 m apart along 14 m,
  heading along the line +- 3 deg, facades 10-30 m away, the operator below the camera):
  forward motion past distant structure (issue 20), rendered into ``--work`` once;
- ``office_grid, disturbed compass`` and ``render 5x4, disturbed compass``: office_grid and
  a 5 x 4 render at 512 px (``alvimg render office --nx 5 --ny 4 --width 512 --seed 7``)
  whose ``heading`` column has 3 deg noise plus 25-40 deg more on 30% of the captures
  (:func:`alvimg.render.compass.disturb_compass`; the truth in ``heading_true``), under the
  default alignment (both) and the strict compass only (:data:`DISTURBED`).

For each case and alignment (both, compass, features) every method's AAE over answered pairs,
median, coverage (fraction answered), AAE with abstentions as 90 deg, and RR, in one table
written to ``--out`` with a figure (``docs/figures/conditions.png``) and printed. The issue's
targets for ``alv_matched`` (AAE <= 7 deg compass, <= 8 deg features, coverage >= 0.95) are
marked pass/miss, and so are they for ``alv_layout`` (the headline: the matched ALV with its
landmark layout's bias undone) and ``alv_balanced`` (the matched ALV balanced in azimuth);
``cov. <= 3 m`` is the coverage over the pairs at most 3 m apart. All runs share one stage cache under ``--work`` (a rerun is quick).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TARGETS = {"both": 7.0, "compass": 7.0, "features": 8.0}  # alv_matched AAE targets (issue 9)
ALIGNS = ("both", "compass", "features")  # every case but the disturbed compasses
MIN_COVERAGE = 0.95
# marked pass / miss (issue 9 names alv_matched; alv_layout is evaluate's headline)
TARGET_METHODS = ("alv_layout", "alv_matched", "alv_balanced")
NEAR_M = 3.0  # the near-coverage column: pairs at most this far apart (the 0.6-3 m)


WIDE = {  # wide-baseline renders: 16 random captures, 0.6-3 m apart (room scale), 1024 px
    "wide": {},  # the furnished office
    "wide_sparse": {"furniture_density": 0.15},  # few furniture: large plain walls
    "wide_empty": {"furniture": "none"},  # the unfurnished office: plain paint only
    "wide_room": {},  # the furnished office, every pair 0.6-3 m apart (WIDE_CAPTURE)
}
# Capture layouts: each capture within 3 m of an earlier one (a chain: pairs up to 7.3 m
# apart), except wide_room, a cluster whose every pair is 0.6-3 m apart.
WIDE_CAPTURE = {"wide_room": {"max_separation": None, "max_pair_distance": 3.0}}


def render_wide(path: Path, variant: str, workers: int | None) -> Path:
    """One :data:`WIDE` render (the same as ``alvimg render office --layout random
    --n-random 16 --min-separation 0.6 --max-separation 3 --seed 22 [--furniture none]``;
    wide_room: ``--max-pair-distance 3`` instead of ``--max-separation 3``)."""
    from alvimg.render import CaptureSettings, RenderSettings, render_dataset
    from alvimg.render.office import OfficeSettings

    if (path / "captures.csv").is_file():
        return path
    capture = CaptureSettings(
        layout="random",
        n_random=16,
        min_separation=0.6,
        seed=22,
        **{"max_separation": 3.0, **WIDE_CAPTURE.get(variant, {})},
    )
    return render_dataset(
        path,
        OfficeSettings(seed=22, **WIDE[variant]),
        capture,
        RenderSettings(width=1024),
        workers=workers,
    )


def render_forward(path: Path, workers: int | None) -> Path:
    """The street walk (the same as ``alvimg render street --layout line --headings travel
    --nx 8 --spacing 2 --rider --width 1024 --seed 20``)."""
    from alvimg.render import CaptureSettings, RenderSettings, render_dataset
    from alvimg.render.conditions import ConditionSettings
    from alvimg.render.street import StreetSettings

    if (path / "captures.csv").is_file():
        return path
    return render_dataset(
        path,
        StreetSettings(seed=20),
        CaptureSettings(layout="line", headings="travel", nx=8, spacing=2.0, seed=20),
        RenderSettings(width=1024),
        workers=workers,
        conditions=ConditionSettings(rider=True, seed=20),
    )


# The disturbed-compass cases (issue 20): name -> (dataset to disturb, disturbance seed).
DISTURBED = {
    "office_grid, disturbed compass": ("grid", 1),
    "render 5x4, disturbed compass": ("render", 7),
}


def disturbed(args, which: str, seed: int) -> Path:
    """office_grid or the 5 x 4 render (rendered into ``--work`` once), disturbed."""
    from alvimg.render.compass import CompassDisturbance, disturb_compass

    source = args.grid
    if which == "render":
        from alvimg.render import CaptureSettings, RenderSettings, render_dataset
        from alvimg.render.office import OfficeSettings

        source = args.work / "render_5x4"
        if not (source / "captures.csv").is_file():
            render_dataset(
                source,
                OfficeSettings(seed=7),
                CaptureSettings(layout="grid", nx=5, ny=4, seed=7),
                RenderSettings(width=512),
                workers=args.workers,
            )
    out = args.work / f"{which}_disturbed_{seed}"
    if not (out / "captures.csv").is_file():
        disturb_compass(source, out, CompassDisturbance(seed=seed))
    return out


def cases(args) -> list[tuple[str, Path, Path | None, tuple[str, ...]]]:
    """(name, current dataset, homes dataset or None, alignments) for every case."""
    out = [("office_grid", args.grid, None)]
    cond_root = args.conditions
    conditions = (
        sorted(p for p in cond_root.iterdir() if (p / "captures.csv").is_file())
        if cond_root.is_dir()
        else []
    )
    if not conditions:
        print(f"note: no condition datasets under {cond_root}", file=sys.stderr)
    for c in conditions:
        out.append((c.name, c, None))
        out.append((f"{c.name} x grid", c, args.grid))
    for variant in WIDE:
        out.append((variant, render_wide(args.work / variant, variant, args.workers), None))
    out.append(("street_walk", render_forward(args.work / "street_walk", args.workers), None))
    out = [(*case, ALIGNS) for case in out]
    for name, (which, seed) in DISTURBED.items():
        out.append((name, disturbed(args, which, seed), None, ("both", "compass")))
    return out


SETTINGS_NOTE = """Settings chosen on these cases (`alvimg/align.py`, `AlignSettings`; \
`alvimg/homing/alv.py`), with the measurements that chose them:

- `guided_below=100`, `guided_ratio=0.95` (evaluate's defaults since the sixth stop; \
`guided_gain=1.25`): a verified pair with fewer than 100 inliers is also matched at the \
looser ratio and verified under the compass, its yaw searched within 1.5° of the pair's own, \
and the guided estimate replaces it when it agrees on the yaw and has 1.25 x its inliers \
(a pair that fails verification gets the guided pass at the same ratio, the yaw searched \
±15° about the compass, and if that fails one more at 0.9, `guided_retry_ratio`: night x \
grid coverage 0.973 -> 0.982 at the same AAE, the wide chain 0.917 -> 0.925). `alv_matched`, compass / features, off -> on: office_grid 4.77° / \
4.39° -> 4.27° / 3.91°; night x grid 8.77° / 8.49° -> 6.45° / 6.42° (coverage 0.966 -> \
0.982); wide 7.48° / 8.05° -> 6.11° / 6.89° (coverage 0.917 without the retry, 0.925 with \
it, as before); about 0.6 s more CPU on office_grid's 595 pairs. Tried on night x grid and wide, with every yaw searched ±15° about the compass: at 50 \
with ratio 0.9 (the setting the last stop measured) 7.33° / 7.21° and 7.09° / 7.79°; at 100 \
with 0.9 7.27° / 7.17° and 6.65° / 7.37°; at 50 with 0.95 6.74° / 6.73° and 6.63° / 7.43°; \
at 100 with 0.95 6.66° / 6.67° and 5.91° / 6.72° (at 1000 the same as at 100: a pair with \
100 inliers gains nothing); with the weak pair's yaw searched ±3° about its own, 6.52° / \
6.51° and 6.07° / 6.77°. Failed pairs tried at 0.9 first, then 0.95: night x grid coverage \
0.982 but 6.90° / 6.78°, not taken. Not descriptor chance: random correspondences among the \
same 0.95-ratio candidates meet the guided test 5 times a pair (median, every tenth night x \
grid pair; real matches 33), and 4 chance inliers added to each pair's unguided matches make \
`alv_matched` worse (8.8° -> 10.9°). Also measured and not taken: SIFT's upsampled octave \
(`first_octave=-1`) helps night x grid (6.9° / 5.9°, coverage 0.998) but costs office_grid \
(4.8° -> 6.3°) and 2.2 x the CPU; a contrast threshold of 0.008 adds 13% keypoints and helps \
night x grid but not wide. A gain of 1 made HiSS worse on `tests/test_adversarial.py`'s 2 x \
2 grid of 256 px panoramas (8.2° -> 9.6°, mean of 6 RANSAC seeds). `alvimg sweep` verifies \
its cells without the guided passes (the compass is one of the things it disturbs).
- `loose_ratio=1.0`, `loose_chance_factor=3`: a pair that still fails gets a last guided \
pass over every mutual nearest neighbour, accepted at 3 x the chance level of inliers \
(candidates x sin 1°) and at least 12. Random correspondences among the same bearings \
(3 permutations of each of night x grid's 93 failed pairs) reached at most 2.6 x; at 3 x, \
60 of the 93 are answered (`alv_matched` 8.8°). night x grid coverage 0.922 -> 0.966 (measured before the guided passes above were on).
- `alv_balanced` (kappa 8): the matched ALV with each landmark weighted by its inverse \
azimuth density in the home view; on every third pair with the compass, kappa 4, 8 and 16 \
all helped (office_grid 4.6° -> 3.7°, 3.6°, 3.5°; night x grid 7.4° -> 5.5°, 5.3°, 5.5°).
- `alv_layout` (evaluate's headline): `M^-1 (ALV(current) - ALV(home))` over the matched \
landmarks, `M` the mean of `I - u u^T` over both views' matched bearings (floor block): the \
first-order turn that a layout along one axis gives the matched ALV, undone under the ALV's \
equal-distance assumption. Lower AAE than `alv_matched` and `alv_balanced` in every row \
but the street walk under the strict compass (2.7° against `alv_balanced`'s 2.3°), at the \
same coverage; on the real garden walk 12.5° -> 2.7° (`alv_matched` -> `alv_layout`).
- Compass-guided verification is batched over its yaws: 128 -> 14 ms per night x grid pair.

"""


def near_coverage(out_dir: Path, current: Path, homes: Path | None) -> dict[str, float]:
    """Per method, the fraction of pairs at most ``NEAR_M`` apart that it answered.

    Read from the run's pairs.csv; positions from the datasets' captures.csv (home ids of a
    cross-condition run carry the home dataset's name as a prefix).
    """
    import csv

    def positions(root: Path, prefix: str = "") -> dict[str, tuple[float, float]]:
        with open(root / "captures.csv", newline="") as f:
            return {prefix + r["id"]: (float(r["x"]), float(r["y"])) for r in csv.DictReader(f)}

    cur = positions(current)
    home = cur if homes is None else {**positions(homes, homes.name + ":"), **positions(homes)}
    answered: dict[str, list[bool]] = {}
    with open(out_dir / "pairs.csv", newline="") as f:
        for r in csv.DictReader(f):
            h, c = home.get(r["home"]), cur.get(r["current"])
            if h is None or c is None or np.hypot(h[0] - c[0], h[1] - c[1]) > NEAR_M:
                continue
            answered.setdefault(r["method"], []).append(r["answered"] in ("1", "True", "true"))
    return {m: float(np.mean(v)) for m, v in answered.items() if v}


def run(args) -> list[dict]:
    from alvimg.evaluate import EvaluateSettings, run_evaluate

    rows = []
    base = EvaluateSettings(methods=(args.methods,), figures=False)
    for name, current, homes, aligns in cases(args):
        for align in aligns:
            settings = replace(base, align=align, homes_from=None if homes is None else str(homes))
            t = time.perf_counter()
            res = run_evaluate(
                current,
                settings,
                out_dir=res_dir(args, name, align),
                cache_dir=args.work / "cache",
                workers=args.workers,
                overwrite=True,  # its own run folder: another checkout's runs are replaced
            )
            seconds = time.perf_counter() - t
            near = near_coverage(res_dir(args, name, align), current, homes)
            for method, m in res.metrics["methods"].items():
                rows.append(
                    {
                        "case": name,
                        "align": align,
                        "method": method,
                        "aae": m["aae_deg"],
                        "median": m["median_deg"],
                        "coverage": m.get("coverage", float("nan")),
                        "near": near.get(method, float("nan")),
                        "aae90": m.get("aae90_deg", float("nan")),
                        "rr": m.get("rr", float("nan")),
                        "pairs": m["n_pairs"],
                        "not_aligned": res.metrics["align_summary"].get("n_not_aligned", 0),
                        "seconds": seconds,
                    }
                )
            print(f"{name:<18} {align:<9} {seconds:6.1f} s", file=sys.stderr)
    return rows


def res_dir(args, name: str, align: str) -> Path:
    return args.work / "runs" / f"{name.replace(' ', '_')}_{align}"


def verdict(row: dict) -> str:
    if row["method"] not in TARGET_METHODS:
        return ""
    ok = row["aae"] <= TARGETS[row["align"]] and row["coverage"] >= MIN_COVERAGE
    return "pass" if ok else "miss"


def table(rows: list[dict]) -> str:
    head = (
        f"| case | align | method | AAE | median | coverage | cov. ≤ {NEAR_M:g} m | AAE90 | RR "
        "| pairs | target |\n"
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['case']} | {r['align']} | {r['method']} | {r['aae']:.1f}° | "
            f"{r['median']:.1f}° | {r['coverage']:.3f} | {r['near']:.3f} | {r['aae90']:.1f}° | "
            f"{r['rr']:.2f} | "
            f"{r['pairs']} | {verdict(r)} |"
        )
    return "\n".join(lines)


def figure(rows: list[dict], path: Path) -> Path:
    from alvimg.utils import pyplot

    plt = pyplot()
    sel = [r for r in rows if r["method"] in TARGET_METHODS]
    names = list(dict.fromkeys(r["case"] for r in sel))
    series = [(m, a) for m in TARGET_METHODS for a in ALIGNS]
    series = [s for s in series if any(r["method"] == s[0] and r["align"] == s[1] for r in sel)]
    x = np.arange(len(names))
    width = 0.8 / max(len(series), 1)
    fig, ax = plt.subplots(figsize=(max(8.0, 1.3 * len(names)), 4.6))
    colours = {"both": "C2", "compass": "C0", "features": "C1"}
    for k, (method, align) in enumerate(series):
        vals = [
            next(
                (
                    r
                    for r in sel
                    if r["case"] == n and r["align"] == align and r["method"] == method
                ),
                None,
            )
            for n in names
        ]
        aae = [v["aae"] if v else np.nan for v in vals]
        bars = ax.bar(
            x + (k - (len(series) - 1) / 2) * width,
            aae,
            width,
            label=f"{method}, --align {align}",
            color=colours[align],
            alpha=1.0 if method == TARGET_METHODS[0] else 0.45,
            hatch=("", "//", "..")[TARGET_METHODS.index(method) % 3],
        )
        for b, v in zip(bars, vals, strict=True):
            if v is not None and np.isfinite(v["aae"]):
                ax.annotate(
                    f"{v['coverage']:.2f}",
                    (b.get_x() + b.get_width() / 2, min(b.get_height(), 24.0)),
                    ha="center",
                    va="bottom",
                    fontsize=6,
                    rotation=90,
                )
    for align in ("compass", "features"):  # both: the compass's target
        ax.axhline(TARGETS[align], ls="--", lw=1, color=colours[align])
        ax.text(
            -0.45,
            TARGETS[align] + 0.1,
            f"target, {align}: {TARGETS[align]:g}°",
            ha="left",
            va="bottom",
            fontsize=8,
            color=colours[align],
            bbox={"facecolor": "white", "edgecolor": "none", "pad": 1},
        )
    ax.set_ylim(0, 26)
    ax.set_xticks(x, names, rotation=20, ha="right")
    ax.set_ylabel("AAE over answered pairs (deg)")
    ax.set_title("ALV methods under rendered conditions (numbers: coverage; bars cut at 26°)")
    ax.legend(loc="upper center", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--conditions", type=Path, default=ROOT / "datasets" / "office_conditions")
    p.add_argument("--grid", type=Path, default=ROOT / "datasets" / "office_grid")
    p.add_argument(
        "--methods", default="default,alv_balanced", help="methods scored (default, all, a,b)"
    )
    p.add_argument("--work", type=Path, default=Path("/tmp/alvimg_bench_conditions"))
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "conditions.md")
    args = p.parse_args()
    t0 = time.perf_counter()
    rows = run(args)
    text = table(rows)
    fig = figure(rows, args.out.parent / "figures" / "conditions.png")
    from alvimg.utils import atomic_write_text

    atomic_write_text(
        args.out,
        "# Homing under rendered conditions\n\n"
        "Made by `python tools/bench_conditions.py` "
        f"({time.perf_counter() - t0:.0f} s). AAE and median over the pairs a method "
        "answered; coverage = fraction answered; AAE90 counts an abstention as 90°; RR: an "
        "agent that gets no direction stops (a failure). `x grid`: current views from the "
        "condition, homes from office_grid (`alvimg evaluate COND --homes-from "
        "datasets/office_grid`). Target (issue 9) for `alv_matched`: AAE ≤ 7° with the "
        "compass, ≤ 8° with `--align features`, coverage ≥ 0.95 (marked for `alv_matched` "
        "and for `alv_layout`, the headline, and `alv_balanced`, the matched ALV balanced "
        "in azimuth). "
        f"`cov. ≤ {NEAR_M:g} m`: coverage over the pairs at most {NEAR_M:g} m apart.\n\n"
        + SETTINGS_NOTE
        + f"![alv_layout, alv_matched and alv_balanced by case](figures/{fig.name})\n\n"
        + text
        + "\n",
    )
    print(text)
    print(f"wrote {args.out} and {fig}")


if __name__ == "__main__":
    main()
