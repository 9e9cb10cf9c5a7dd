"""The ``alvimg poses`` stage: run COLMAP, align, check, write; and read its outputs back."""

from __future__ import annotations

import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from alvimg.conventions import angular_error
from alvimg.dataset import CAPTURES_CSV, Dataset, captures_csv_text, load_dataset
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
from alvimg.poses.plot import plot_poses
from alvimg.poses.settings import FORMAT_VERSION, PoseSettings
from alvimg.poses.similarity import Alignment, align_to_dataset, assess_reconstruction
from alvimg.truth import POSES_COLUMNS, POSES_CSV, true_headings_deg
from alvimg.utils import (
    atomic_write_json,
    atomic_write_text,
    logger,
    read_json_state,
    settings_hash,
)


@dataclass
class PosesResult:
    """Recovered poses of every capture, in the dataset frame, and where they were written.

    Attributes
    ----------
    ids : list of str
        Capture ids, in ``captures.csv`` order.
    xyz : ndarray of shape (N, 3)
        Camera centres, dataset frame (metres, or units of the capture spacing when the scale is
        unknown); NaN where not registered.
    heading_rad : ndarray of shape (N,)
        Compass heading of each camera's forward direction, clockwise from +y; NaN where not
        registered.
    registered : ndarray of bool, shape (N,)
    reproj_error_px : ndarray of shape (N,)
        Mean reprojection error of each registered capture's observations, panorama pixels.
    observations : ndarray of int, shape (N,)
        Number of the capture's keypoints with a 3-D point.
    world_from_cam : ndarray of shape (N, 3, 3)
        Camera-to-world rotations (alvimg camera frame x right, y forward, z up); NaN where not
        registered.
    out : Path
        The output folder; ``poses_csv``, ``model_dir``, ``plot`` and ``report`` lie in it.
    report : dict
        The contents of ``report.json``.
    """

    ids: list[str]
    xyz: np.ndarray
    heading_rad: np.ndarray
    registered: np.ndarray
    reproj_error_px: np.ndarray
    observations: np.ndarray
    world_from_cam: np.ndarray
    out: Path
    report: dict = field(default_factory=dict)

    @property
    def poses_csv(self) -> Path:
        return self.out / POSES_CSV

    @property
    def model_dir(self) -> Path:
        return self.out / "sparse"

    @property
    def plot(self) -> Path:
        return self.out / "poses.png"


@dataclass
class _Plan:
    """How COLMAP is run on this dataset: the matching chosen, its pairs, the work folder."""

    matching: str  # exhaustive, neighbours or sequential ("auto" resolved)
    pairs: list[tuple[int, int]] | None  # capture index pairs; None: exhaustive
    ws: Workspace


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
    if not isinstance(dataset, Dataset):
        dataset = load_dataset(dataset)
    out = Path(out) if out is not None else default_out_dir(dataset)
    if out.resolve().is_relative_to(dataset.root.resolve()):
        raise AlvimgError(
            f"{out}: the output folder must not lie inside the dataset {dataset.root}"
        )
    n = len(dataset)
    if n < 3:
        raise AlvimgError(
            f"{dataset.root / CAPTURES_CSV}: {n} capture(s); COLMAP and the alignment need at "
            f"least 3"
        )
    pycolmap = import_pycolmap()
    pycolmap.set_random_seed(settings.seed)
    t_start = time.perf_counter()
    size, digests = check_images(dataset)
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
    plan = _Plan(matching, pairs, ws)
    logger.info(
        "poses: %d captures, route %s, %s matching%s, %s mapping; work in %s",
        n,
        settings.route,
        matching,
        "" if pairs is None else f" ({len(pairs)} pairs)",
        settings.mapper,
        ws.dir,
    )
    runner = run_native if settings.route == "native" else run_rig
    run = runner(pycolmap, dataset, ws, settings, size, pairs)
    if not run.models:
        raise AlvimgError(
            f"{dataset.root}: COLMAP built no model from {n} panoramas (median "
            f"{int(np.median(run.keypoints))} keypoints each); features and matches are kept "
            f"in {ws.database}. {_hints(settings, matching)}"
        )
    choice = _largest_model(run.models, run.index_of_name, dataset)
    rec, index_of_name = choice.rec, run.index_of_name
    reg_idx, r_cw, t_cw, reproj, obs = _registered_poses(rec, index_of_name)
    if len(reg_idx) < 3:
        raise AlvimgError(
            f"{dataset.root}: COLMAP registered only {len(reg_idx)} of {n} panoramas; features "
            f"and matches are kept in {ws.database}. {_hints(settings, matching)}"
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
        out=out,
    )
    result.xyz[reg_idx] = centres
    result.heading_rad[reg_idx] = headings_from_rotations(w_from_c)
    result.registered[reg_idx] = True
    result.reproj_error_px[reg_idx] = reproj
    result.observations[reg_idx] = obs
    result.world_from_cam[reg_idx] = w_from_c

    # The COLMAP model in the dataset frame, under the dataset's image names.
    rec.transform(
        pycolmap.Sim3d(
            alignment.scale,
            pycolmap.Rotation3d(alignment.rotation),
            alignment.translation.reshape(3, 1),
        )
    )
    if settings.route == "rig":  # flat symlink names back to the dataset's relative paths
        for im in rec.images.values():
            im.name = dataset.images[index_of_name[im.name]]
    _write_model(rec, out / "sparse")

    wall_s = time.perf_counter() - t_start
    report = _report(dataset, settings, plan, run, choice, result, alignment, wall_s)
    result.report = report
    _write_poses_csv(result)
    atomic_write_json(out / "report.json", report)
    plot_poses(result, dataset, out / "poses.png")
    # Written last: its key and digests say that the outputs above are finished and whole.
    atomic_write_json(out / "settings.json", _settings_record(dataset, settings, out))
    if check:
        check_quality(report, settings, out)
    return result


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
_VERIFIED_OUTPUTS = (POSES_CSV, "report.json")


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
        "quality": assess_reconstruction(
            dataset.ids, result.xyz[:, :2], reg, dataset.positions_xy, settings
        ),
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


def _write_poses_csv(result: PosesResult) -> Path:
    rows = []
    for i, cid in enumerate(result.ids):
        ok = bool(result.registered[i])
        rows.append(
            {
                "id": cid,
                "x": result.xyz[i, 0],
                "y": result.xyz[i, 1],
                "z": result.xyz[i, 2],
                "heading": math.degrees(result.heading_rad[i]) if ok else None,
                "registered": int(ok),
                "reproj_error": result.reproj_error_px[i] if ok else None,
                "observations": int(result.observations[i]) if ok else None,
            }
        )
    return atomic_write_text(result.poses_csv, captures_csv_text(rows, list(POSES_COLUMNS)))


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
