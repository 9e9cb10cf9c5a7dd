"""The ``alvimg poses`` stage: run COLMAP, align, check, write; and read its outputs back."""

from __future__ import annotations

import math
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from alvimg.conventions import angular_error
from alvimg.dataset import CAPTURES_CSV, Dataset, load_dataset
from alvimg.errors import AlvimgError
from alvimg.poses.colmap import (
    ColmapRun,
    Workspace,
    check_images,
    dataset_digest,
    file_digest,
    image_stats,
    import_pycolmap,
    needs_resampling,
    run_native,
    run_rig,
)
from alvimg.poses.frames import headings_from_rotations, poses_from_colmap
from alvimg.poses.pairs import choose_matching, neighbour_pairs, sequential_pairs
from alvimg.poses.parallax import pair_parallax_deg
from alvimg.poses.plot import plot_poses
from alvimg.poses.result import PosesResult, write_poses_csv
from alvimg.poses.settings import FORMAT_VERSION, PoseSettings
from alvimg.poses.similarity import (
    Alignment,
    align_to_dataset,
    assess_reconstruction,
    coinciding_pairs,
)
from alvimg.poses.uncertainty import METHOD, pair_bearing_sd_deg, write_bearing_sd_csv
from alvimg.truth import BEARING_SD_CSV, POSES_CSV, position_sd_m, true_headings_deg
from alvimg.utils import (
    atomic_write_json,
    logger,
    read_json_state,
    settings_hash,
)


@dataclass
class _Plan:
    """How COLMAP is run on this dataset: the matching chosen, its pairs, the work folder."""

    matching: str  # exhaustive, neighbours or sequential ("auto" resolved)
    pairs: list[tuple[int, int]] | None  # capture index pairs; None: exhaustive
    ws: Workspace
    out: Path  # the output folder


@dataclass
class _ModelChoice:
    """The model used (the one registering most captures) and what the others hold."""

    rec: object  # pycolmap.Reconstruction
    sizes: dict[int, int]  # registered captures per model
    best: int  # index of the model used
    others: list[dict]  # per other model: index, registered count, ids


def _largest_model(recs: dict, index_of_name: dict, dataset: Dataset) -> _ModelChoice:
    """The model with most registered captures, every model's size, and the others' captures."""
    sizes = {k: r.num_reg_images() for k, r in recs.items()}
    best = max(sizes, key=lambda k: (sizes[k], -k))
    others = [
        {
            "model": k,
            "registered": sizes[k],
            "ids": [
                dataset.ids[i]
                for i in sorted(
                    index_of_name[im.name] for im in recs[k].images.values() if im.has_pose
                )
            ],
        }
        for k in sorted(recs)
        if k != best
    ]
    if others:
        logger.warning(
            "COLMAP split the dataset into %d models; using the largest (%d of %d captures), "
            "the others hold %s",
            len(recs),
            sizes[best],
            len(dataset),
            "; ".join(f"{len(o['ids'])}: {', '.join(o['ids'][:6])}" for o in others),
        )
    return _ModelChoice(recs[best], sizes, best, others)


def _registered_poses(rec, index_of_name: dict):
    """Capture indices (sorted), COLMAP ``cam_from_world`` (R (N,3,3), t (N,3)), mean
    reprojection errors (pixels) and observation counts of a model's registered images."""
    rows = []
    for im in rec.images.values():
        if im.has_pose:
            pose = im.cam_from_world()
            rows.append(
                (
                    index_of_name[im.name],
                    pose.rotation.matrix(),
                    np.asarray(pose.translation).ravel(),
                    *image_stats(rec, im),
                )
            )
    rows.sort(key=lambda r: r[0])
    if not rows:
        return np.zeros(0, int), np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0)
    idx, rot, t, err, obs = zip(*rows, strict=True)
    return np.array(idx), np.array(rot), np.array(t), np.array(err), np.array(obs)


def check_quality(
    report: dict,
    settings: PoseSettings,
    out: Path,
    anyway: str = "rerun with --allow-partial to use them anyway",
) -> None:
    """Refuse a reconstruction whose report says it failed a check, unless ``allow_partial``.

    ``anyway`` ends the message: how the caller's user can still use the result.

    Raises
    ------
    AlvimgError
        One line naming every failed check; the outputs stay in ``out`` for inspection.
    """
    quality = report.get("quality") or {"ok": True}
    if quality["ok"]:
        return
    what = "; ".join(quality["problems"])
    if settings.allow_partial:
        logger.warning("poses: %s (used anyway: --allow-partial)", what)
        return
    raise AlvimgError(
        f"{Path(out) / 'report.json'}: the reconstruction failed its checks: {what}. The "
        f"outputs are kept for inspection; {anyway}"
    )


def default_out_dir(dataset: Dataset) -> Path:
    """``<dataset name>_poses`` in the current directory (never inside the dataset); relative,
    so that the paths the command prints are the short ones the README shows."""
    return Path(f"{dataset.name}_poses")


def run_poses(
    dataset: Dataset | str | Path,
    out: str | Path | None = None,
    settings: PoseSettings | None = None,
    check: bool = True,
) -> PosesResult:
    """Recover every capture's pose with COLMAP and write them in the dataset frame.

    Parameters
    ----------
    dataset : Dataset or path
        The dataset folder (read only; nothing is written into it).
    out : path, optional
        Output and cache folder (default :func:`default_out_dir`). Features, matches and models
        are kept under ``out/work`` so that a rerun (also after a failure) redoes nothing.
    settings : PoseSettings, optional
    check : bool
        Refuse (after writing every output) a reconstruction that fails its checks
        (:func:`check_quality`), unless ``settings.allow_partial``.

    Returns
    -------
    PosesResult

    Raises
    ------
    AlvimgError
        Too few captures, unreadable, identical or textureless images, or no model at all; the
        message says what to try. Finished work stays in ``out/work``.
    """
    settings = settings or PoseSettings()
    dataset, out = _open(dataset, out)
    pycolmap = import_pycolmap()
    pycolmap.set_random_seed(settings.seed)
    t_start = time.perf_counter()
    size, digests, uniform = check_images(dataset)
    plan = _plan(dataset, out, settings, size, digests)
    run = _reconstruct(pycolmap, dataset, plan, settings, size, uniform)
    choice = _largest_model(run.models, run.index_of_name, dataset)
    result, alignment = _in_dataset_frame(dataset, settings, plan, choice.rec, run.index_of_name)
    quality = _assess(pycolmap, dataset, settings, plan, run, result)
    # The covariance of the model as the mapper left it (before it is moved and renamed).
    sd_deg = pair_bearing_sd_deg(pycolmap, choice.rec, run.index_of_name, alignment.rotation)
    _write_model_in_dataset_frame(pycolmap, choice.rec, alignment, dataset, run, settings, out)
    report = _report(
        dataset, settings, plan, run, choice, result, alignment, time.perf_counter() - t_start
    )
    report["quality"] = quality
    report["truth_uncertainty"] = _uncertainty_summary(sd_deg)
    write_bearing_sd_csv(out / BEARING_SD_CSV, dataset.ids, sd_deg)
    _write_outputs(result, report, dataset, settings, out)
    if check:
        check_quality(report, settings, out)
    return result


def _open(dataset: Dataset | str | Path, out: str | Path | None) -> tuple[Dataset, Path]:
    """The dataset and the output folder, checked: never inside the dataset, 3+ captures."""
    if not isinstance(dataset, Dataset):
        dataset = load_dataset(dataset)
    out = Path(out) if out is not None else default_out_dir(dataset)
    if out.resolve().is_relative_to(dataset.root.resolve()):
        raise AlvimgError(
            f"{out}: the output folder must not lie inside the dataset {dataset.root}"
        )
    if len(dataset) < 3:
        raise AlvimgError(
            f"{dataset.root / CAPTURES_CSV}: {len(dataset)} capture(s); COLMAP and the "
            f"alignment need at least 3"
        )
    return dataset, out


def _plan(dataset: Dataset, out: Path, settings: PoseSettings, size, digests) -> _Plan:
    """The route's preconditions, the matching chosen and its pairs, the work folder."""
    n = len(dataset)
    if settings.route == "rig" and needs_resampling(dataset.projection, *size):
        raise AlvimgError(
            f"{dataset.root}: route 'rig' (COLMAP's panorama example) needs full-sphere 2:1 "
            f"equirectangular panoramas, not {dataset.projection.kind} {size[0]}x{size[1]} with "
            f"vertical_fov_deg={list(dataset.projection.vertical_fov_deg)}; use --route native"
        )
    has_positions = bool(dataset.has_positions.all())
    matching = choose_matching(settings, n, has_positions)
    if matching == "neighbours" and not has_positions:
        raise AlvimgError(
            f"{dataset.root / CAPTURES_CSV}: matching 'neighbours' needs x and y of every capture "
            f"({int((~dataset.has_positions).sum())} missing); use 'sequential' or 'exhaustive'"
        )
    pairs = {
        "exhaustive": None,
        "neighbours": lambda: neighbour_pairs(dataset.positions_xy, settings.neighbours),
        "sequential": lambda: sequential_pairs(n, settings.sequential_overlap),
    }[matching]
    pairs = pairs() if pairs is not None else None
    ws = Workspace(out, settings, matching, list(zip(dataset.images, digests, strict=True)))
    logger.info(
        "poses: %d captures, route %s, %s matching%s, %s mapping; work in %s",
        n,
        settings.route,
        matching,
        "" if pairs is None else f" ({len(pairs)} pairs)",
        settings.mapper,
        ws.dir,
    )
    return _Plan(matching, pairs, ws, out)


def _reconstruct(
    pycolmap, dataset: Dataset, plan: _Plan, settings: PoseSettings, size, uniform: bool
):
    """Features, matches and models (resumed from the work folder); at least one model."""
    runner = run_native if settings.route == "native" else run_rig
    run = runner(pycolmap, dataset, plan.ws, settings, size, plan.pairs, uniform)
    if not run.models:
        raise AlvimgError(
            f"{dataset.root}: COLMAP built no model from {len(dataset)} panoramas (median "
            f"{int(np.median(run.keypoints))} keypoints each); features and matches are kept "
            f"in {plan.ws.database}. {_hints(settings, plan.matching)}"
        )
    return run


def _in_dataset_frame(dataset: Dataset, settings: PoseSettings, plan: _Plan, rec, index_of_name):
    """The model's registered poses moved into the dataset frame: ``(result, alignment)``."""
    n = len(dataset)
    reg_idx, r_cw, t_cw, reproj, obs = _registered_poses(rec, index_of_name)
    if len(reg_idx) < 3:
        raise AlvimgError(
            f"{dataset.root}: COLMAP registered only {len(reg_idx)} of {n} panoramas; features "
            f"and matches are kept in {plan.ws.database}. {_hints(settings, plan.matching)}"
        )
    w_from_c, centres = poses_from_colmap(r_cw, t_cw)
    # Without positions: the first registered capture at the origin, the home's heading as
    # the reference (its compass heading when known).
    home_pos = 0
    if dataset.meta.home in dataset.ids:
        found = np.flatnonzero(reg_idx == dataset.index(dataset.meta.home))
        if len(found):
            home_pos = int(found[0])
        else:
            logger.warning(
                "home %r is not registered; the first registered capture is the heading reference",
                dataset.meta.home,
            )
    alignment = align_to_dataset(
        w_from_c,
        centres,
        known_xy=dataset.positions_xy[reg_idx],
        known_z=dataset.z[reg_idx],
        anchor=0,
        home=home_pos,
        home_heading_rad=math.radians(dataset.heading_deg[reg_idx[home_pos]]),
        spacing_m=settings.spacing_m,
        min_known_positions=settings.min_known_positions,
    )
    w_from_c, centres = alignment.apply(w_from_c, centres)
    result = PosesResult(
        ids=list(dataset.ids),
        xyz=np.full((n, 3), np.nan),
        heading_rad=np.full(n, np.nan),
        registered=np.zeros(n, bool),
        reproj_error_px=np.full(n, np.nan),
        observations=np.zeros(n, int),
        world_from_cam=np.full((n, 3, 3), np.nan),
        out=plan.out,
        same_spot=[""] * n,
    )
    result.xyz[reg_idx] = centres
    result.heading_rad[reg_idx] = headings_from_rotations(w_from_c)
    result.registered[reg_idx] = True
    result.reproj_error_px[reg_idx] = reproj
    result.observations[reg_idx] = obs
    result.world_from_cam[reg_idx] = w_from_c
    return result, alignment


def _assess(pycolmap, dataset, settings, plan, run, result: PosesResult) -> dict:
    """The reconstruction's checks (:func:`assess_reconstruction`), with the parallax that the
    images of coinciding captures show (native route: its database holds the panoramas'
    matches); captures at one spot are marked in ``result.same_spot``."""
    xy, reg, given = result.xyz[:, :2], result.registered, dataset.positions_xy
    passes = dataset.extra.get("dataset")  # a joint reconstruction's datasets
    pairs = coinciding_pairs(xy, reg, given, settings, passes)
    parallax = {}
    if pairs and settings.route == "native":
        names = sorted(run.index_of_name, key=run.index_of_name.get)
        parallax = pair_parallax_deg(
            pycolmap, plan.ws.database, names, pairs, result.world_from_cam
        )
    sd = position_sd_m(dataset)
    if settings.position_sd_m is not None:
        sd = np.full(len(dataset), np.nan) if sd is None else sd
        sd = np.where(np.isfinite(sd), sd, settings.position_sd_m)
    quality = assess_reconstruction(dataset.ids, xy, reg, given, settings, parallax, sd, passes)
    for group in quality["same_spot"]:
        for cid in group:
            result.same_spot[dataset.index(cid)] = group[0]
    if quality["same_spot"]:
        logger.info(
            "poses: captures at one spot (no parallax in their images): %s",
            "; ".join(" = ".join(g) for g in quality["same_spot"]),
        )
    return quality


def _uncertainty_summary(sd_deg: dict) -> dict:
    """report.json's ``truth_uncertainty``: how each pair's bearing sd was found, and its size."""
    values = np.array(list(sd_deg.values()), float)
    return {
        "method": METHOD if len(values) else "unavailable (pycolmap gave no covariance)",
        "file": BEARING_SD_CSV,
        "n_pairs": len(values),
        "bearing_sd_deg_median": float(np.median(values)) if len(values) else None,
        "bearing_sd_deg_p90": float(np.percentile(values, 90)) if len(values) else None,
        "bearing_sd_deg_max": float(values.max()) if len(values) else None,
    }


def _write_model_in_dataset_frame(pycolmap, rec, alignment, dataset, run, settings, out: Path):
    """``out/sparse/0``: the COLMAP model in the dataset frame, under the dataset's names."""
    rec.transform(
        pycolmap.Sim3d(
            alignment.scale,
            pycolmap.Rotation3d(alignment.rotation),
            alignment.translation.reshape(3, 1),
        )
    )
    if settings.route == "rig":  # flat symlink names back to the dataset's relative paths
        for im in rec.images.values():
            im.name = dataset.images[run.index_of_name[im.name]]
    _write_model(rec, out / "sparse")


def _write_outputs(result, report, dataset, settings, out: Path) -> None:
    """poses.csv, report.json, poses.png, then settings.json (which vouches for them)."""
    result.report = report
    write_poses_csv(result)
    atomic_write_json(out / "report.json", report)
    plot_poses(result, dataset, out / "poses.png")
    # Written last: its key and digests say that the outputs above are finished and whole.
    atomic_write_json(out / "settings.json", _settings_record(dataset, settings, out))


def _hints(settings: PoseSettings, matching: str) -> str:
    hints = []
    if matching != "exhaustive":
        hints.append("--matching exhaustive")
    hints.append("--mapper " + ("global" if settings.mapper == "incremental" else "incremental"))
    if settings.route == "rig":
        hints.append("--route native")
    hints.append(f"a lower --peak-threshold (now {settings.peak_threshold:.4g}) for weak texture")
    return "Try " + ", ".join(hints) + "; check that the panoramas overlap and are upright"


def _write_model(rec, target: Path) -> None:
    tmp = target.with_name(f".{target.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "0").mkdir(parents=True)
    rec.write_binary(str(tmp / "0"))
    shutil.rmtree(target, ignore_errors=True)
    os.replace(tmp, target)


# The outputs a finished run vouches for in settings.json, by content digest.
_VERIFIED_OUTPUTS = (POSES_CSV, "report.json", BEARING_SD_CSV)


def _settings_record(dataset: Dataset, settings: PoseSettings, out: Path) -> dict:
    import pycolmap

    return {
        "key": _result_key(dataset, settings),
        "settings": asdict(settings),
        "dataset": str(dataset.root),
        "pycolmap": pycolmap.__version__,
        "format_version": FORMAT_VERSION,
        "outputs": {name: file_digest(out / name) for name in _VERIFIED_OUTPUTS},
    }


def _result_key(dataset: Dataset, settings: PoseSettings) -> str:
    # The thread count changes how fast, not what is computed: a result made on 1 thread serves
    # a caller asking for all cores; allow_partial decides only whether a result is refused.
    meaning = {
        k: v for k, v in asdict(settings).items() if k not in ("num_threads", "allow_partial")
    }
    return settings_hash({"s": meaning, "d": dataset_digest(dataset), "v": FORMAT_VERSION})


def _report(
    dataset: Dataset,
    settings: PoseSettings,
    plan: _Plan,
    run: ColmapRun,
    choice: _ModelChoice,
    result: PosesResult,
    alignment: Alignment,
    wall_s: float,
) -> dict:
    """The contents of report.json."""
    reg = result.registered
    # The rig route's model names the dataset's images (renamed before writing).
    image_path = dataset.root if settings.route == "rig" else run.image_dir
    report = {
        "dataset": str(dataset.root),
        "route": settings.route,
        "matching": plan.matching,
        "pairs": None if plan.pairs is None else len(plan.pairs),
        "mapper": settings.mapper,
        "captures": len(dataset),
        "registered": int(reg.sum()),
        "unregistered": [dataset.ids[i] for i in np.flatnonzero(~reg)],
        "models": {str(k): v for k, v in choice.sizes.items()},
        "model_used": choice.best,
        "other_models": choice.others,
        "textureless": run.textureless,
        "keypoints_median": int(np.median(run.keypoints)),
        "reproj_error_px_mean": float(np.nanmean(result.reproj_error_px)),
        "alignment": {"scale": alignment.scale, **alignment.info},
        "timing_s": {**run.timing_s, "total_s": wall_s},
        "work_dir": str(plan.ws.dir),
        "model_image_path": str(image_path),
    }
    known = reg & dataset.has_positions
    if known.sum() >= 2:
        d = result.xyz[known, :2] - dataset.positions_xy[known]
        report["given_positions"] = {
            "n": int(known.sum()),
            "rmse_m": float(np.sqrt(np.mean(np.sum(d**2, axis=1)))),
            "max_error_m": float(np.linalg.norm(d, axis=1).max()),
        }
    # Against the true headings where the dataset has them (a rendered dataset's `heading`
    # is a noisy simulated compass), else against the `heading` column.
    given_deg = true_headings_deg(dataset)
    source = "heading_true"
    if given_deg is None:
        given_deg, source = dataset.heading_deg, dataset.meta.heading_source or "heading"
    has_h = reg & np.isfinite(given_deg)
    if has_h.any():
        dh = np.degrees(angular_error(result.heading_rad[has_h], np.radians(given_deg[has_h])))
        report["given_headings"] = {
            "n": int(has_h.sum()),
            "median_diff_deg": float(np.median(dh)),
            "max_diff_deg": float(dh.max()),
            "source": source,
        }
    return report


def cached_poses(dataset: Dataset, out: str | Path, settings: PoseSettings) -> Path | None:
    """The finished ``poses.csv`` in ``out`` if it was made with these settings from this
    ``captures.csv``/``dataset.json`` and it and ``report.json`` are whole (their digests match
    the ones the run recorded), else None: a damaged or truncated output is never trusted."""
    out = Path(out)
    record = read_json_state(out / "settings.json")
    if record.get("key") != _result_key(dataset, settings):
        return None
    digests = record.get("outputs")
    if not isinstance(digests, dict):
        return None
    for name in _VERIFIED_OUTPUTS:
        path = out / name
        if not path.is_file() or digests.get(name) != file_digest(path):
            logger.warning("%s: changed or damaged since it was written; recomputing", path)
            return None
    return out / POSES_CSV


def _poses_dir(dataset: Dataset, cache_dir) -> Path:
    return Path(cache_dir) / "poses" if cache_dir is not None else default_out_dir(dataset)


def find_poses(
    dataset: Dataset | str | Path, cache_dir=None, settings: PoseSettings | None = None
) -> Path | None:
    """The finished ``poses.csv`` that :func:`ensure_poses` would reuse, or None (it would
    run COLMAP): in ``cache_dir/poses/``, else in :func:`default_out_dir`."""
    settings = settings or PoseSettings()
    dataset = dataset if isinstance(dataset, Dataset) else load_dataset(dataset)
    for candidate in dict.fromkeys([_poses_dir(dataset, cache_dir), default_out_dir(dataset)]):
        found = cached_poses(dataset, candidate, settings)
        if found is not None:
            return found
    return None


def ensure_poses(dataset_root, cache_dir=None, settings: PoseSettings | None = None) -> Path:
    """The path of a ``poses.csv`` for a dataset, computed only if not already there.

    Parameters
    ----------
    dataset_root : path
        The dataset folder (never written to).
    cache_dir : path, optional
        A stage cache folder: the poses go to ``cache_dir/poses/``. Without it, to
        :func:`default_out_dir` (where ``alvimg poses`` writes by default).
    settings : PoseSettings, optional

    A finished result made with the same settings from the same ``captures.csv`` and
    ``dataset.json`` is reused, from the cache or from :func:`default_out_dir`; otherwise
    :func:`run_poses` runs, resuming from any features and matches already in the cache.
    """
    settings = settings or PoseSettings()
    dataset = load_dataset(dataset_root)
    found = find_poses(dataset, cache_dir, settings)
    if found is None:
        found = run_poses(dataset, _poses_dir(dataset, cache_dir), settings, check=False).poses_csv
    # The caller (evaluate --poses colmap) has no --allow-partial: it can name the file.
    anyway = f"give the poses file itself ({found}) to use them anyway"
    check_quality(read_json_state(found.parent / "report.json"), settings, found.parent, anyway)
    return found


def with_body_mask(dataset: Dataset, settings: PoseSettings, out: Path):
    """``settings`` with the camera-riding content (:mod:`alvimg.bodymask`: an operator or
    a robot body that stays put in the frame while the scene moves) masked for COLMAP's
    features, combined with ``settings.mask``; and what was found (``out/body_mask.png``).

    A dataset without such content gets its settings back unchanged.
    """
    from dataclasses import replace

    from alvimg.bodymask import apply_body_mask
    from alvimg.features import FeatureSettings
    from alvimg.store import cache_root

    # The search is cached on the images' content in the shared stage cache (out/work holds
    # only COLMAP's runs).
    features, body = apply_body_mask(
        dataset, FeatureSettings(mask=settings.mask), out, cache_root()
    )
    if body is None or not body.found:
        return settings, body
    return replace(settings, mask=features.mask), body
