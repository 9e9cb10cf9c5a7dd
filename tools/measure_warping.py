"""Where min-warping's error comes from: its errors on a grid's pairs, split up.

Usage::

    python tools/measure_warping.py [DATASET] [--stride K] [--max-dist 2] [--frame rotated|true]
        [--set NAME=VALUE ...]

For every ordered pair closer than ``--max-dist`` (every K-th of them with ``--stride``) it
runs :func:`alvimg.homing.warping.min_warp` and prints, against the dataset's exact poses
(``x``, ``y``, ``heading_true``):

- the homing direction's error (the direction in the current frame, ``alpha + pi - psi``,
  put into the world by the current view's true heading): median, mean, 90th percentile;
- the error of ``alpha`` alone (direction of movement, home frame) and of ``psi`` (its own
  compass) alone, signed means included (a bias shows there);
- its compass: median error and the fraction of pairs within 2 deg.

``--frame rotated`` (default) uses the views as captured (each at its own heading: the
compass must find the rotation). ``--frame true`` resamples every strip in the world frame
from the true heading first (``heading_rad`` of :func:`panorama_strip`), so the true
rotation is 0: min-warping "with true headings", as its authors ran it. ``--set`` overrides a
:class:`WarpingSettings` field (e.g. ``--set n_nu_fine=96``).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from alvimg.conventions import wrap_pi  # noqa: E402
from alvimg.dataset import load_dataset  # noqa: E402
from alvimg.homing.warping import (  # noqa: E402
    WarpingSettings,
    min_warp,
    panorama_strip,
    warp_view,
)
from alvimg.loading import read_image  # noqa: E402


def _settings(items) -> WarpingSettings:
    fields = {f.name: f.type for f in dataclasses.fields(WarpingSettings)}
    kw = {}
    for item in items:
        name, _, value = item.partition("=")
        if name not in fields:
            raise SystemExit(f"error: --set {name}: not a WarpingSettings field")
        default = getattr(WarpingSettings(), name)
        kw[name] = type(default)(value) if not isinstance(default, bool) else value == "1"
    return WarpingSettings(**kw)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", nargs="?", default=str(ROOT / "datasets" / "office_grid"))
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--offset", type=int, default=0)
    ap.add_argument("--max-dist", type=float, default=2.0)
    ap.add_argument("--min-dist", type=float, default=0.0)
    ap.add_argument("--frame", choices=("rotated", "true"), default="rotated")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--dump", type=Path, default=None, help="per-pair errors as .npz")
    args = ap.parse_args()

    s = _settings(args.set)
    ds = load_dataset(args.dataset)
    heading = np.deg2rad(np.array([float(v) for v in ds.extra["heading_true"]]))
    xy = ds.positions_xy
    n = len(ds)
    pairs = [
        (h, c)
        for h in range(n)
        for c in range(n)
        if h != c and args.min_dist <= np.hypot(*(xy[c] - xy[h])) < args.max_dist
    ]
    pairs = pairs[args.offset :: args.stride]
    need = sorted({i for p in pairs for i in p})
    t = time.perf_counter()
    planes = {}
    for i in need:
        img = read_image(ds.root / ds.images[i], ds.projection)
        hr = heading[i] if args.frame == "true" else None
        strip = panorama_strip(img, ds.projection, s, heading_rad=hr, oversample=s.oversample)
        planes[i] = warp_view(strip, s, s.oversample)
    t_strips = time.perf_counter() - t
    err, e_alpha, e_psi, dist = [], [], [], []
    t = time.perf_counter()
    for h, c in pairs:
        alpha, psi, _, _ = min_warp(planes[h], planes[c], s)
        d = xy[c] - xy[h]
        # Bearings clockwise from +y (north); the movement home -> current seen from home.
        move_world = np.arctan2(d[0], d[1])
        h_ref = 0.0 if args.frame == "true" else heading[h]
        c_ref = 0.0 if args.frame == "true" else heading[c]
        true_alpha = wrap_pi(move_world - h_ref)
        true_psi = wrap_pi(c_ref - h_ref)
        homing_world = alpha + np.pi - psi + c_ref
        err.append(abs(wrap_pi(homing_world - (move_world + np.pi))))
        e_alpha.append(wrap_pi(alpha - true_alpha))
        e_psi.append(wrap_pi(psi - true_psi))
        dist.append(np.hypot(*d))
    t_pairs = time.perf_counter() - t
    err, e_alpha, e_psi = (np.rad2deg(np.asarray(v)) for v in (err, e_alpha, e_psi))
    dist = np.asarray(dist)
    if args.dump:
        np.savez(args.dump, err=err, e_alpha=e_alpha, e_psi=e_psi, dist=dist, pairs=pairs)
    a_psi = np.abs(e_psi)
    print(
        f"{len(pairs)} pairs ({args.min_dist}-{args.max_dist} m, stride {args.stride}), "
        f"frame {args.frame}; strips {t_strips:.1f} s, pairs {t_pairs / len(pairs):.3f} s each"
    )
    print(
        f"  homing error: median {np.median(err):.3f}  mean {err.mean():.3f}  "
        f"p90 {np.percentile(err, 90):.3f} deg"
    )
    print(
        f"  alpha: median |e| {np.median(np.abs(e_alpha)):.3f}  signed mean "
        f"{e_alpha.mean():+.3f} deg;  psi: median |e| {np.median(a_psi):.3f}  signed mean "
        f"{e_psi.mean():+.3f} deg"
    )
    print(
        f"  own compass: median {np.median(a_psi):.3f} deg, "
        f"{100 * np.mean(a_psi <= 2.0):.1f}% within 2 deg"
    )


if __name__ == "__main__":
    main()
