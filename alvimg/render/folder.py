"""The dataset folder a render writes: resume, --overwrite, the images, labels and tables.

:func:`render_dataset` plans the captures (:mod:`alvimg.render.capture`), prepares the folder
(an earlier render with the same settings is resumed; with ``overwrite`` only the files an
earlier render recorded writing are removed), renders what is missing, and writes the labels,
``captures.csv`` and ``dataset.json``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from alvimg.conventions import Projection
from alvimg.dataset import DatasetMeta, load_dataset, write_dataset
from alvimg.errors import AlvimgError
from alvimg.parallel import parallel_map
from alvimg.render.capture import (
    CaptureJob,
    CaptureSettings,
    SceneSettings,
    image_name,
    plan_render,
    render_job,
)
from alvimg.render.conditions import ConditionSettings
from alvimg.render.office import OfficeSettings
from alvimg.render.raycast import RenderSettings
from alvimg.render.walls import WallsSettings
from alvimg.utils import (
    atomic_write_json,
    atomic_write_text,
    logger,
    read_json_state,
    settings_hash,
)

STATE_FILE = "render.json"  # the settings (and their hash) and the files of a render


def render_dataset(
    out_dir: str | Path,
    scene: SceneSettings,
    capture: CaptureSettings | None = None,
    render: RenderSettings | None = None,
    workers: int | None = None,
    name: str = "",
    description: str = "",
    conditions: ConditionSettings | None = None,
    overwrite: bool = False,
) -> Path:
    """Render a dataset folder of ``scene`` and return its path.

    Parameters
    ----------
    out_dir : path
        The dataset folder to write (created if missing). Images of an earlier run with the same
        settings are kept and not rendered again. A non-empty folder that is not such a run is
        refused unless ``overwrite``; then the files an earlier render recorded writing (in
        its ``render.json``) are removed first, so none is left behind, and nothing else: a
        user's own files (photos listed in their own ``captures.csv``) are never deleted.
    scene : OfficeSettings, WallsSettings or MeshSettings
    capture : CaptureSettings
        Layout, headings, compass noise, image format, depth maps, seed.
    render : RenderSettings
        Width, projection, supersampling, shading, camera noise and blur.
    workers : int, optional
        Worker processes (default: one per core, at most 8); 1 renders in this process.
    conditions : ConditionSettings, optional
        Camera, light and scene conditions (:mod:`alvimg.render.conditions`); None or the
        defaults render plainly.
    overwrite : bool
        Replace a folder that holds something else than a render with these settings.
    """
    capture = capture or CaptureSettings()
    render = render or RenderSettings()
    if conditions is not None and conditions.is_default:
        conditions = None
    root = Path(out_dir)
    scene_obj, captures = plan_render(scene, capture, render, conditions)
    state = {
        "scene": _settings_json(scene),
        "render": _settings_json(render),
        "capture": _settings_json(capture),
    }
    if conditions is not None:
        state["conditions"] = _settings_json(conditions)
    key = settings_hash(state)
    resume = _prepare_folder(root, key, overwrite)
    # The files this render writes, recorded before it writes any: the only ones a later
    # --overwrite may remove (an interrupted render's partial files included).
    files = _output_files(capture, captures, scene_obj, conditions)
    atomic_write_json(root / STATE_FILE, {"hash": key, **state, "files": files})
    _render_captures(root, scene, capture, render, conditions, captures, resume, workers)
    labels = _write_labels(root, scene_obj, capture, conditions, captures)
    _write_table(root, scene_obj, capture, render, captures, labels, state, key, name, description)
    return root


def _output_files(capture, captures, scene_obj, conditions) -> list[str]:
    """Every file (relative to the dataset folder) that a render with these settings writes."""
    files = [image_name(capture, c.id) for c in captures]
    if capture.depth:
        files += [f"depth/{c.id}.npy" for c in captures]
    if scene_obj.features is not None:
        files += [f"labels/{c.id}.csv" for c in captures] + ["labels/features.csv"]
    if conditions is not None:
        files.append("labels/conditions.json")
    return [*files, "captures.csv", "dataset.json"]


def _render_captures(root, scene, capture, render, conditions, captures, resume, workers):
    """Render the captures whose image is not there yet (all of them unless ``resume``)."""
    todo = [
        (k, c)
        for k, c in enumerate(captures)
        if not (resume and (root / image_name(capture, c.id)).exists())
    ]
    logger.info("rendering %d of %d captures into %s", len(todo), len(captures), root)
    jobs = [(CaptureJob(scene, render, capture, str(root), k, conditions), c) for k, c in todo]
    parallel_map(render_job, jobs, workers=workers, desc="render")


def _write_labels(root, scene_obj, capture, conditions, captures) -> dict:
    """The scene-wide truth files (features, conditions) and dataset.json's ``labels``."""
    labels = {}
    if scene_obj.features is not None:
        feats = "\n".join(
            f"{k},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}" for k, p in enumerate(scene_obj.features)
        )
        atomic_write_text(root / "labels" / "features.csv", "feature,x,y,z\n" + feats + "\n")
        labels = {
            "features": "labels/features.csv",
            "per_capture": "labels/{id}.csv",
            "per_capture_columns": "feature, u, v (pixels, centres at +0.5), lon_deg, lat_deg "
            "(camera frame), bearing_deg (world compass), distance_m, "
            "in_fov, visible (in view and not occluded)",
        }
    if conditions is not None:
        truth = {
            "settings": _settings_json(conditions),
            "captures": {c.id: dataclasses.asdict(c.conditions) for c in captures},
        }
        atomic_write_json(root / "labels" / "conditions.json", truth)
        labels["conditions"] = "labels/conditions.json"
        labels["conditions_fields"] = (
            "per capture: exposure_ev (stops, global + jitter), gamma, white_balance "
            "(R, G, B gains), moves (object -> dx, dy metres, yaw degrees counter-clockwise "
            "about its pivot), door_deg (opening), passers_by ([x, y, yaw_deg, look] each)"
        )
    if capture.depth:
        labels["depth"] = "depth/{id}.npy"
        labels["depth_units"] = (
            "float32 (H, W) metres along each pixel's ray: the nearest hit "
            "among its supersamples; inf where nothing is hit"
        )
    return labels


def _write_table(root, scene_obj, capture, render, captures, labels, state, key, name, desc):
    """captures.csv (exact and compass headings) and dataset.json (provenance, labels)."""
    from alvimg import __version__

    rows = []
    for c in captures:
        row = {
            "id": c.id,
            "image": image_name(capture, c.id),
            "x": c.x,
            "y": c.y,
            "z": c.z,
            "heading": float(np.rad2deg(c.heading_compass_rad)),
            "heading_true": float(np.rad2deg(c.heading_true_rad)),
        }
        row.update(c.extra)
        rows.append(row)
    centre = captures[len(captures) // 2].id if capture.layout == "grid" else captures[0].id
    meta = DatasetMeta(
        projection=render.projection,
        name=name or root.name,
        description=desc
        or f"synthetic {scene_obj.info.get('scene', '')} panoramas "
        "rendered by alvimg with exact poses",
        heading_source="compass",
        home=centre,
        provenance={
            "generator": f"alvimg {__version__} alvimg.render.render_dataset",
            "settings_hash": key,
            **state,
            "heading": f"simulated compass: heading_true + N(0, {capture.compass_noise_deg} deg)",
            "heading_true": "exact heading of the rendering camera",
        },
        labels=labels,
    )
    columns = ["id", "image", "x", "y", "z", "heading", "heading_true"]
    columns += sorted({k for r in rows for k in r} - set(columns))
    write_dataset(root, rows, meta, columns)


def _prepare_folder(root: Path, key: str, overwrite: bool) -> bool:
    """Check ``root`` before rendering into it; True when it is a run with the same settings.

    A missing or empty folder is fine. A folder from a render with other settings, or holding
    anything else, is refused unless ``overwrite``; then only the files that the earlier
    render recorded writing are removed (:func:`_recorded_files`), so a new layout leaves no
    old image behind and a user's own files stay.
    """
    if root.exists() and not root.is_dir():
        raise AlvimgError(f"{root}: exists and is not a folder; choose another output folder")
    if not root.exists() or not any(root.iterdir()):
        return False
    previous = read_json_state(root / STATE_FILE)
    if previous.get("hash") == key:
        return True
    what = "a render with other settings" if previous else "not a render by alvimg (no render.json)"
    if not overwrite:
        raise AlvimgError(
            f"{root}: the folder is not empty and is {what}; choose a new folder, or pass "
            "--overwrite (in Python overwrite=True) to replace its captures.csv and "
            "dataset.json (only files an earlier render recorded writing are removed)"
        )
    logger.info("%s: %s; replacing it (--overwrite)", root, what)
    for path in _recorded_files(root, previous):
        # Never through a symlink, never outside the folder: only what the render wrote.
        if (
            path.is_file()
            and not path.is_symlink()
            and path.parent.resolve().is_relative_to(root.resolve())
        ):
            path.unlink()
    return False


def _recorded_files(root: Path, previous: dict) -> list[Path]:
    """The files an earlier render in ``root`` wrote: its render.json's list; for a render made
    before that list existed, the images its captures.csv names with their labels and depth
    maps. None without a render.json: the folder is not ours."""
    if not previous:
        return []
    if "files" in previous:
        return [root / f for f in previous["files"] if f not in ("captures.csv", "dataset.json")]
    try:
        ds = load_dataset(root, check_images=False)
    except AlvimgError:
        return []
    out = [root / rel for rel in ds.images]
    out += [
        root / sub / f"{cid}.{ext}"
        for cid in ds.ids
        for sub, ext in (("labels", "csv"), ("depth", "npy"))
    ]
    return [*out, root / "labels" / "features.csv", root / "labels" / "conditions.json"]


def _settings_json(settings) -> dict:
    """The settings as JSON, without fields added later that still hold their defaults (so
    the hash, and the provenance, of datasets made before those fields existed stay valid)."""
    out = {"type": type(settings).__name__}
    for f in dataclasses.fields(settings):
        val = getattr(settings, f.name)
        if f.metadata.get("omit_default") and val == f.default:
            continue
        out[f.name] = val.to_json() if isinstance(val, Projection) else val
    return out


def make_test_dataset(
    out_dir: str | Path,
    scene: str = "office",
    nx: int = 3,
    ny: int = 3,
    spacing: float = 0.5,
    width: int = 256,
    seed: int = 0,
    headings: str = "random",
    projection: Projection | None = None,
    compass_noise_deg: float = 2.0,
    overwrite: bool = False,
    origin_xy: tuple[float, float] | None = None,
) -> Path:
    """Render a small grid dataset in seconds, for tests of the other stages.

    ``scene`` is ``"office"`` (the furnished office, seeded by ``seed``) or ``"walls"`` (the
    paper's world 1 with 400 blobs of radius 0.06 m, large enough to be seen at small widths).
    The grid is centred on the scene's home, headings ``"random"`` or ``"fixed"`` (north),
    equirectangular by default, JPEG quality 95, rendered in this process.
    """
    if scene == "office":
        scene_settings: SceneSettings = OfficeSettings(seed=seed)
    elif scene == "walls":
        scene_settings = WallsSettings(n_features=400, feature_radius=0.06, seed=seed)
    else:
        raise AlvimgError(f"scene={scene!r} must be 'office' or 'walls'")
    cs = CaptureSettings(
        layout="grid",
        nx=nx,
        ny=ny,
        spacing=spacing,
        headings=headings,
        compass_noise_deg=compass_noise_deg,
        jpeg_quality=95,
        seed=seed,
        origin_xy=origin_xy,
    )
    rs = RenderSettings(width=width, projection=projection or Projection())
    return render_dataset(out_dir, scene_settings, cs, rs, workers=1, overwrite=overwrite)


__all__ = ["STATE_FILE", "make_test_dataset", "render_dataset"]
