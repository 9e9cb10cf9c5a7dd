"""Several datasets in one frame: ``alvimg poses A B ...`` reconstructs them jointly.

The datasets become one dataset folder inside the output folder (``out/joint``: a link to each
dataset and a merged ``captures.csv`` whose ids are ``<dataset name>:<id>``, so that ids that
coincide between datasets stay different captures; positions that agree are what puts two
captures at one spot). :func:`run_poses` reconstructs it, and each dataset gets its own
``out/<dataset name>/poses.csv`` with its own ids, every one in the joint frame.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from alvimg.dataset import DATASET_JSON, Dataset, DatasetMeta, load_dataset, write_dataset
from alvimg.errors import AlvimgError
from alvimg.poses.result import PosesResult, write_poses_csv
from alvimg.poses.settings import PoseSettings
from alvimg.poses.stage import cached_poses, check_quality, run_poses, with_body_mask
from alvimg.poses.uncertainty import write_bearing_sd_csv
from alvimg.truth import (
    BEARING_SD_CSV,
    POSES_CSV,
    Poses,
    poses_for_dataset,
    read_bearing_sd_csv,
    read_poses_table,
)
from alvimg.utils import logger, read_json_state

JOINT_FOLDER = "joint"


def _names(datasets: list[Dataset]) -> list[str]:
    """One folder-safe name per dataset: its folder's, numbered when two share one."""
    names: list[str] = []
    for ds in datasets:
        base = "".join(c if c.isalnum() or c in "-_." else "_" for c in ds.root.name) or "data"
        name, k = base, 2
        while name in names:
            name, k = f"{base}_{k}", k + 1
        names.append(name)
    return names


def joint_out_dir(datasets: list[Dataset]) -> Path:
    """``<A>+<B>..._poses`` in the current directory (relative, like :func:`default_out_dir`)."""
    return Path("+".join(_names(datasets)) + "_poses")


def joint_dataset(datasets: list[Dataset], out: Path) -> Dataset:
    """The datasets as one dataset folder ``out/joint`` (links and a merged capture table).

    Raises
    ------
    AlvimgError
        Fewer than two datasets, projections that differ, or ``out`` inside a dataset.
    """
    if len(datasets) < 2:
        raise AlvimgError("a joint reconstruction needs at least two datasets")
    first = datasets[0]
    for ds in datasets:
        if ds.projection.to_json() != first.projection.to_json():
            raise AlvimgError(
                f"{ds.root / DATASET_JSON}: projection {ds.projection.to_json()} differs from "
                f"{first.root}'s {first.projection.to_json()}; a joint reconstruction needs one"
            )
        if Path(out).resolve().is_relative_to(ds.root.resolve()):
            raise AlvimgError(f"{out}: the output folder must not lie inside the dataset {ds.root}")
    root = Path(out) / JOINT_FOLDER
    root.mkdir(parents=True, exist_ok=True)
    names = _names(datasets)
    rows = []
    for name, ds in zip(names, datasets, strict=True):
        link = root / name
        target = ds.root.resolve()
        if link.is_symlink() and Path(os.readlink(link)) != target:
            link.unlink()
        if not link.is_symlink():
            os.symlink(target, link, target_is_directory=True)
        for row in ds.rows():
            row.update(id=f"{name}:{row['id']}", image=f"{name}/{row['image']}", dataset=name)
            rows.append(row)
    meta = DatasetMeta(
        projection=first.projection,
        name="+".join(names),
        description="joint reconstruction of " + ", ".join(str(ds.root) for ds in datasets),
        heading_source=first.meta.heading_source,
        home=f"{names[0]}:{first.meta.home}" if first.meta.home else "",
    )
    # The table is written for the record (and the result's cache key); the images lie in the
    # datasets themselves, reached through the links (which load_dataset would refuse).
    write_dataset(root, rows, meta)
    cat = np.concatenate
    extras = dict.fromkeys(k for ds in datasets for k in ds.extra)
    return Dataset(
        root=root,
        ids=[r["id"] for r in rows],
        images=[r["image"] for r in rows],
        x=cat([ds.x for ds in datasets]),
        y=cat([ds.y for ds in datasets]),
        z=cat([ds.z for ds in datasets]),
        heading_deg=cat([ds.heading_deg for ds in datasets]),
        t=cat([ds.t for ds in datasets]),
        extra={
            **{k: [v for ds in datasets for v in ds.extra.get(k, [""] * len(ds))] for k in extras},
            "dataset": [name for name, ds in zip(names, datasets, strict=True) for _ in ds.ids],
        },
        meta=meta,
    )


def split_poses(datasets: list[Dataset], out: Path) -> list[Path]:
    """``out/<name>/poses.csv`` of each dataset (its own ids) from the joint ``out/poses.csv``."""
    table = read_poses_table(Path(out) / POSES_CSV)
    joint_sd = read_bearing_sd_csv(Path(out) / BEARING_SD_CSV)
    index = {cid: k for k, cid in enumerate(table.ids)}
    paths = []
    for name, ds in zip(_names(datasets), datasets, strict=True):
        rows = [index[f"{name}:{cid}"] for cid in ds.ids]
        part = PosesResult(
            ids=list(ds.ids),
            xyz=table.xyz[rows],
            heading_rad=np.radians(table.heading_deg[rows]),
            registered=table.registered[rows],
            reproj_error_px=table.reproj_error[rows],
            observations=table.observations[rows],
            world_from_cam=np.full((len(rows), 3, 3), float("nan")),
            out=Path(out) / name,
            same_spot=[table.same_spot[k] for k in rows],
        )
        part.out.mkdir(parents=True, exist_ok=True)
        # The pairs within the dataset keep their uncertainty beside its own poses file.
        mine = {f"{name}:{cid}": k for k, cid in enumerate(ds.ids)}
        sd = {
            (mine[a], mine[b]): v
            for (a, b), v in joint_sd.items()
            if a in mine and b in mine and mine[a] < mine[b]
        }
        write_bearing_sd_csv(part.out / BEARING_SD_CSV, list(ds.ids), sd)
        paths.append(write_poses_csv(part))
    return paths


def masked_joint(datasets: list[Dataset], out: Path, settings: PoseSettings, auto_mask=True):
    """The joint dataset in ``out`` (:func:`joint_dataset`), the settings its reconstruction
    runs with, and the camera-riding content found over all its captures (None when
    ``auto_mask`` is off or the route is not native; see
    :func:`alvimg.poses.stage.with_body_mask`): two passes shot with one rig show one body."""
    joint = joint_dataset(datasets, out)
    if not auto_mask or settings.route != "native":
        return joint, settings, None
    settings, body = with_body_mask(joint, settings, out)
    return joint, settings, body


def run_joint_poses(
    datasets: list[Dataset | str | Path],
    out: str | Path | None = None,
    settings: PoseSettings | None = None,
    check: bool = True,
    force: bool = False,
    auto_mask: bool = True,
) -> tuple[PosesResult | None, list[Path]]:
    """Reconstruct several datasets in one frame; one ``poses.csv`` per dataset.

    Parameters
    ----------
    datasets : list of Dataset or path
        Two or more datasets (read only). The first one's home (and its heading, when known)
        fixes the frame when too few positions are given.
    out : path, optional
        Output folder (default :func:`joint_out_dir`): the joint outputs of :func:`run_poses`
        (``poses.csv`` with ids ``<name>:<id>``, ``report.json``, ...) and ``<name>/poses.csv``.
    settings : PoseSettings, optional
    check : bool
        Refuse a reconstruction that fails its checks (:func:`check_quality`).
    force : bool
        Redo the alignment and outputs even when a finished result exists.
    auto_mask : bool
        Mask the camera-riding content found over all the datasets (:func:`masked_joint`).

    Returns
    -------
    (PosesResult or None, list of Path)
        The joint result (None when a finished one was reused) and each dataset's poses file.
    """
    settings = settings or PoseSettings()
    datasets = [d if isinstance(d, Dataset) else load_dataset(d) for d in datasets]
    out = Path(out) if out is not None else joint_out_dir(datasets)
    joint, settings, _ = masked_joint(datasets, out, settings, auto_mask)
    result = None
    if force or cached_poses(joint, out, settings) is None:
        result = run_poses(joint, out, settings, check=False)
    else:
        logger.info("joint poses up to date in %s", out)
    paths = split_poses(datasets, out)
    if check:
        check_quality(read_json_state(out / "report.json"), settings, out)
    return result, paths


def _joint_candidates(roots, cache_dir):
    """The datasets, and the folders where their joint result is sought (the first one is
    where it is computed when none is finished)."""
    datasets = [load_dataset(r) for r in roots]
    default = joint_out_dir(datasets)
    out = Path(cache_dir) / "poses-joint" if cache_dir is not None else default
    return datasets, list(dict.fromkeys([out, default]))


def find_joint_poses(roots, cache_dir=None, settings: PoseSettings | None = None) -> Path | None:
    """The folder of a finished joint reconstruction of ``roots`` that
    :func:`ensure_joint_poses` would reuse, or None (it would run COLMAP)."""
    settings = settings or PoseSettings()
    datasets, candidates = _joint_candidates(roots, cache_dir)
    for candidate in candidates:
        if (candidate / "settings.json").exists():
            joint, masked, _ = masked_joint(datasets, candidate, settings)
            if cached_poses(joint, candidate, masked) is not None:
                return candidate
    return None


def ensure_joint_poses(roots, cache_dir=None, settings: PoseSettings | None = None) -> list[Path]:
    """Each dataset's poses file of a joint reconstruction, computed only if not there yet.

    A finished joint result in :func:`joint_out_dir` (where ``alvimg poses A B`` writes by
    default) is reused; otherwise it runs in ``cache_dir/poses-joint`` (or the default folder).
    """
    settings = settings or PoseSettings()
    datasets, candidates = _joint_candidates(roots, cache_dir)
    out = find_joint_poses(roots, cache_dir, settings) or candidates[0]
    _, paths = run_joint_poses(datasets, out, settings, check=False)
    anyway = f"give the poses files themselves ({', '.join(map(str, paths))}) to use them anyway"
    check_quality(read_json_state(out / "report.json"), settings, out, anyway)
    return paths


def joint_poses(homes: Dataset, current: Dataset, cache_dir) -> Poses:
    """The poses of ``homes`` then ``current`` from their joint reconstruction (one frame), with
    the ids of :func:`alvimg.homes_from.cross_dataset`'s merged dataset (homes prefixed)."""
    paths = ensure_joint_poses([homes.root, current.root], cache_dir)
    parts = [poses_for_dataset(p, d) for p, d in zip(paths, (homes, current), strict=True)]
    # Joint ids (<folder>:<id>) to the merged dataset's.
    prefix = homes.name if homes.name != current.name else "homes"
    folder_h, folder_c = (p.parent.name for p in paths)
    merged_id = {f"{folder_h}:{c}": f"{prefix}:{c}" for c in homes.ids}
    merged_id.update({f"{folder_c}:{c}": c for c in current.ids})
    joint_sd = read_bearing_sd_csv(paths[0].parent.parent / BEARING_SD_CSV)
    sd = {(merged_id[a], merged_id[b]): v for (a, b), v in joint_sd.items() if a in merged_id}
    return Poses(
        np.concatenate([p.xy for p in parts]),
        np.concatenate([p.heading_rad for p in parts]),
        np.concatenate([p.ok for p in parts]),
        " + ".join(str(p) for p in paths),
        np.concatenate([p.spot for p in parts]),
        pair_sd_deg=sd or None,
        recovered_from_images=True,
        length_unit=parts[0].length_unit,
    )
