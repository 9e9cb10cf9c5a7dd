"""Benchmark the renderer: rays per second and seconds per panorama.

Usage::

    python tools/bench_render.py [--mesh ../shared/scenes/small_house.glb] [--small 2000]

For the furnished office and (when present) small_house.glb it prints, measured in this run:
rays/s of our embree path (embreex with barycentrics), of trimesh's embree RayMeshIntersector,
and of trimesh's default pure-numpy intersector on a small batch of the same rays, with the
ratios; then the seconds for one whole 1024 x 512 panorama (cast + texture + shade), without
and with 2 x 2 supersampling. For the paper's walls (planes only) it also times an analytic
numpy ray-quad intersection against embree, to show whether an analytic path would pay.

``--conditions`` (on by default) times, in the same run, the office panorama (1024 x 512,
2 x 2 supersampling) plain and under conditions: lamps with hard shadows at night and by day
(daylight through the windows), the two-lens camera, and moved objects with passers-by, each
with its ratio to the plain render (the target for lamps with shadows: <= 3 s on two cores).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from alvimg.conventions import Projection, rotate_bearings_yaw
from alvimg.render import (
    MeshSettings,
    OfficeSettings,
    Raycaster,
    RenderSettings,
    WallsSettings,
    build_scene,
)
from alvimg.render.conditions import (
    CaptureConditions,
    ConditionSettings,
    camera_pipeline,
    render_capture,
    scene_for_capture,
)
from alvimg.render.raycast import camera_effects, render_panorama

DEFAULT_MESH = Path(__file__).resolve().parents[2] / "shared" / "scenes" / "small_house.glb"


def _best(fn, repeats: int, clock=time.perf_counter) -> float:
    times = []
    for _ in range(repeats):
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return min(times)


def bench(name: str, settings, position: np.ndarray, small: int, repeats: int) -> None:
    import trimesh

    t0 = time.perf_counter()
    scene = build_scene(settings)
    caster = Raycaster(scene)
    t_build = time.perf_counter() - t0
    rays = rotate_bearings_yaw(Projection().pixel_grid_bearings(1024, 512).reshape(-1, 3), 0.4)
    rays = rays.astype(np.float32)
    origins = np.broadcast_to(position.astype(np.float32), rays.shape)
    n = len(rays)

    t_ours = _best(lambda: caster.cast(origins, rays), repeats)
    mesh = trimesh.Trimesh(scene.vertices, scene.faces, process=False)
    tm_embree = trimesh.ray.ray_pyembree.RayMeshIntersector(mesh)
    t_tm_embree = _best(lambda: tm_embree.intersects_first(origins, rays), repeats)
    try:  # trimesh's default intersector needs rtree, which alvimg does not depend on
        import rtree  # noqa: F401

        tm_default = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
        pick = np.random.default_rng(0).choice(n, small, replace=False)
        t_tm_default = _best(lambda: tm_default.intersects_first(origins[pick], rays[pick]), 1)
        r_tmd = small / t_tm_default
    except ImportError:
        r_tmd = None

    r_ours, r_tme = n / t_ours, n / t_tm_embree
    print(
        f"\n{name}: {len(scene.faces)} triangles, {len(scene.materials)} materials, "
        f"scene build {t_build:.2f} s"
    )
    print(f"  ours (embreex + barycentrics)   {r_ours / 1e6:8.3f} M rays/s  ({n} rays)")
    print(
        f"  trimesh RayMeshIntersector/embree {r_tme / 1e6:6.3f} M rays/s  "
        f"(ours / it = {r_ours / r_tme:.2f})"
    )
    if r_tmd is None:
        print("  trimesh default (ray_triangle)  skipped: it needs `pip install rtree`")
    else:
        print(
            f"  trimesh default (ray_triangle)  {r_tmd / 1e6:8.5f} M rays/s  ({small} rays; "
            f"ours / it = {r_ours / r_tmd:.0f}x)"
        )
    for ss in (1, 2):
        rs = RenderSettings(width=1024, supersample=ss)
        render_panorama(caster, position, 0.4, rs)  # warm the ray-grid cache
        t = _best(lambda rs=rs: render_panorama(caster, position, 0.4, rs), repeats)
        print(
            f"  1024x512 panorama, supersample {ss}: {t:.2f} s "
            f"({ss * ss * n / t / 1e6:.2f} M rays/s end to end)"
        )


def analytic_quads(scene, origin: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Nearest hit distance of rays against the scene's quads (builder order: 2 triangles each)."""
    tri = scene.triangles[::2]
    best = np.full(len(rays), np.inf)
    for p0, p1, p2 in tri:
        eu, ev = p1 - p0, p2 - p1
        n = np.cross(eu, ev)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((p0 - origin) @ n) / (rays @ n)
        rel = origin + rays * t[:, None] - p0
        a, b = rel @ eu / (eu @ eu), rel @ ev / (ev @ ev)
        ok = (t > 0) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1) & (t < best)
        best[ok] = t[ok]
    return best


def bench_walls(repeats: int) -> None:
    scene = build_scene(WallsSettings())
    caster = Raycaster(scene)
    rays = Projection().pixel_grid_bearings(1024, 512).reshape(-1, 3)
    origin = np.array([0.3, 0.2, 1.0])
    t_embree = _best(lambda: caster.cast(origin[None, :], rays), repeats)
    t_analytic = _best(lambda: analytic_quads(scene, origin, rays), repeats)
    ours = caster.cast(origin[None, :], rays).distance
    ref = analytic_quads(scene, origin, rays)
    both = np.isfinite(ours) & np.isfinite(ref)
    n = len(rays)
    print(
        f"\nwalls (world 1, {len(scene.faces)} triangles): embree {n / t_embree / 1e6:.2f} M rays/s, "
        f"analytic numpy quads {n / t_analytic / 1e6:.2f} M rays/s "
        f"(embree / analytic = {t_analytic / t_embree:.1f}); "
        f"max distance difference {np.abs(ours[both] - ref[both]).max():.1e} m"
    )


def bench_conditions(repeats: int) -> None:
    """Seconds per 1024 x 512 office panorama (ray casting to 8-bit image), plain vs conditions."""
    base = build_scene(OfficeSettings(seed=3))
    rs = RenderSettings(width=1024, supersample=2, noise_sd=1.5)
    pos, heading = np.array([0.0, 0.0, 1.2]), 0.4
    plain_caster = Raycaster(base)
    rng = np.random.default_rng(0)

    def plain():
        camera_effects(render_panorama(plain_caster, pos, heading, rs).rgb, rs, rng)

    moved = CaptureConditions(door_deg=60.0, passers_by=[[1.5, 0.5, 0.0, 0], [-1.2, -1.0, 90.0, 1]])
    cases = {
        "lamps + shadows, night": (ConditionSettings(light="lamps", condition="night"), None),
        "lamps + shadows + daylight": (ConditionSettings(light="lamps"), None),
        "two-lens + jitter + mask": (
            ConditionSettings(
                camera="two-lens", exposure_jitter_ev=0.5, vignetting=0.3, mask_deg=20
            ),
            CaptureConditions(exposure_ev=0.3, gamma=1.05),
        ),
        "door open + 2 passers-by": (ConditionSettings(passers_by=2, move_objects_m=0.5), moved),
    }
    plain()  # warm the ray-grid cache
    print(
        f"\noffice 1024x512 panorama, supersample 2, to an 8-bit image: best of {repeats}, "
        "each case timed alternately with the plain render (the machine is shared and noisy); "
        "wall time, and CPU time of this process"
    )
    for name, (cond, cc) in cases.items():
        cc = cc or CaptureConditions()
        caster = Raycaster(scene_for_capture(base, cond, cc))
        for threads in (1, 2):

            def run(caster=caster, cond=cond, cc=cc, threads=threads):
                pano = render_capture(caster, pos, heading, rs, cond, threads=threads)
                camera_pipeline(pano.rgb, rs, cond, cc, rng)

            run()
            wall = {"plain": [], "case": []}
            cpu = {"plain": [], "case": []}
            for _ in range(repeats):
                for key, fn in (("plain", plain), ("case", run)):
                    t0, c0 = time.perf_counter(), time.process_time()
                    fn()
                    wall[key].append(time.perf_counter() - t0)
                    cpu[key].append(time.process_time() - c0)
            t, tp = min(wall["case"]), min(wall["plain"])
            c, cp = min(cpu["case"]), min(cpu["plain"])
            print(
                f"  {name:26s} {threads} thr {t:5.2f} s wall {c:5.2f} s CPU | plain {tp:5.2f} s "
                f"wall {cp:5.2f} s CPU | ratio wall {t / tp:.2f}, CPU {c / cp:.2f}"
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", default=str(DEFAULT_MESH))
    ap.add_argument(
        "--small", type=int, default=2000, help="rays for trimesh's slow default intersector"
    )
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only-conditions", action="store_true", help="time only plain vs conditions")
    args = ap.parse_args()
    bench_conditions(args.repeats)
    if args.only_conditions:
        return
    bench_walls(args.repeats)
    bench("office", OfficeSettings(seed=3), np.array([0.0, 0.0, 1.2]), args.small, args.repeats)
    if Path(args.mesh).exists():
        bench(
            Path(args.mesh).name,
            MeshSettings(args.mesh, floor_xy=(1, 5, -3, 2)),
            np.array([3.0, -0.5, 1.2]),
            max(50, args.small // 20),
            args.repeats,
        )
    else:
        print(f"\n{args.mesh}: not found, skipped")


if __name__ == "__main__":
    main()
