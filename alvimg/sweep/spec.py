"""The sweep spec (a TOML file) and the cells it expands to.

A spec names the axes of a study; a cell is one combination of them::

    seed = 2007                        # keys every random disturbance
    combine = "one_at_a_time"          # or "grid": how the perturbation axes combine
    methods = ["alv", "alv_matched", "hiss"]
    alignments = ["compass", "features"]
    chunk_pairs = 0                    # pairs per matching task (0 = sized from the workers)

    [[datasets]]                       # one table per dataset (paths: relative to the spec)
    path = "../datasets/office_grid"
    # name = "office_grid"             # label in tables and figures
    # homes_from = "../datasets/x"     # home snapshots from another condition (same ids)
    # poses = "given"                  # or a poses.csv

    [[features]]                       # optional: one table per feature setting (an axis)
    name = "evaluate"                  # label; other keys are FeatureSettings fields
    first_octave = 0

    [perturbations]                    # each a list of values (see alvimg.sweep.perturb)
    occlusion = [0, 0.5, 0.9]
    fake = [0, 50, 500]

    [matching]   # optional MatchSettings fields (one value each, not axes)
    [alignment]  # optional AlignSettings fields (not guided, guided_below: see below)
    [score]      # optional ScoreSettings fields
    [compare]
    point_world = "../results/simulate/summary.csv"   # overlay of `simulate --paper`

``one_at_a_time`` varies each perturbation axis alone with the others undisturbed (the
paper's protocol; the undisturbed cell is shared), ``grid`` takes every combination.
Datasets, feature settings, alignments and methods always combine in full.

Cells verify their matches without evaluate's compass-guided passes (``SWEEP_ALIGNMENT``:
``guided`` off, ``guided_below`` 0): the compass is one of the quantities a sweep disturbs
(``compass_error_deg``), and a rotation it does not see (``max_rotation_deg``) must stay
visible to features alignment. A spec that turns them on is an error; an undisturbed cell
equals ``alvimg evaluate`` with the same alignment settings.
"""

from __future__ import annotations

import itertools
import sys
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from alvimg.align import ALIGN_MODES
from alvimg.errors import AlvimgError
from alvimg.evaluate import EVALUATE_ALIGNMENT, EVALUATE_FEATURES
from alvimg.features import FEATURES_VERSION, FeatureSettings
from alvimg.geometry.settings import AlignSettings
from alvimg.homing import METHODS
from alvimg.pairs.matching import MatchSettings
from alvimg.scoring import ScoreSettings
from alvimg.sweep.perturb import PERTURBATION_AXES, Perturbation
from alvimg.utils import settings_hash

# evaluate's alignment without its compass-guided passes (see the module's docstring).
SWEEP_ALIGNMENT = replace(EVALUATE_ALIGNMENT, guided=False, guided_below=0)

CELL_VERSION = 1  # bump when a cell's results change (e.g. a homing method's code): cells redone
TOP_KEYS = (
    "seed",
    "combine",
    "methods",
    "alignments",
    "chunk_pairs",
    "datasets",
    "features",
    "perturbations",
    "matching",
    "alignment",
    "score",
    "compare",
)
DATASET_KEYS = ("path", "name", "homes_from", "poses")
COMBINE = ("one_at_a_time", "grid")


@dataclass(frozen=True)
class DatasetAxis:
    """One dataset of the spec: current views from ``path``, homes from ``homes_from``."""

    path: str  # dataset folder (absolute)
    name: str  # label
    homes_from: str = ""  # dataset folder of the home snapshots ("" = the same dataset)
    poses: str = "given"  # given (captures.csv) or a poses.csv path


@dataclass(frozen=True)
class FeatureAxis:
    name: str  # label
    settings: FeatureSettings  # SIFT settings


@dataclass(frozen=True)
class SweepSpec:
    """A validated spec: every axis non-empty and every value checked."""

    source: str  # the spec file
    datasets: tuple[DatasetAxis, ...]
    features: tuple[FeatureAxis, ...]
    methods: tuple[str, ...]
    alignments: tuple[str, ...]
    perturbations: dict  # axis -> tuple of values
    combine: str = "one_at_a_time"
    seed: int = 0
    chunk_pairs: int = 0  # pairs per matching task; 0 = sized from the workers
    matching: MatchSettings = field(default_factory=MatchSettings)
    alignment: AlignSettings = field(default_factory=lambda: SWEEP_ALIGNMENT)
    score: ScoreSettings = field(default_factory=ScoreSettings)
    point_world: str = ""  # summary.csv of `alvimg simulate --paper` ("" = none)


@dataclass(frozen=True)
class Cell:
    """One combination of the axes."""

    key: str  # settings hash: the cell's file name under OUT/cells/
    dataset: int  # index into spec.datasets
    features: int  # index into spec.features
    perturbation: Perturbation
    varied: str  # the perturbation axis this cell belongs to ("default" = none disturbed)
    align: str
    method: str

    @property
    def group(self) -> tuple:
        """Cells of one group share features, disturbed views and matches (one task)."""
        return (self.dataset, self.features, self.perturbation.keypoint_part)


def _fail(source, msg: str):
    raise AlvimgError(f"{source}: {msg}")


def _read_toml(path: Path) -> dict:
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - Python 3.10
        import tomli as tomllib
    if not path.is_file():
        raise AlvimgError(f"{path}: spec file does not exist")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise AlvimgError(f"{path}: not valid TOML ({exc})") from None


def _settings(cls, table, where: str, base=None):
    """A settings dataclass from a TOML table, naming unknown keys and bad values."""
    if not isinstance(table, dict):
        raise AlvimgError(f"{where}: expected a table")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise AlvimgError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}
    try:
        return replace(base, **values) if base is not None else cls(**values)
    except (TypeError, ValueError) as exc:
        raise AlvimgError(f"{where}: {exc}") from None


def _str_list(spec: dict, key: str, source, known) -> tuple[str, ...]:
    values = spec.get(key)
    if not isinstance(values, list) or not values:
        _fail(source, f"{key} must be a non-empty list, e.g. {key} = {list(known)[:2]}")
    bad = [v for v in values if v not in known]
    if bad:
        _fail(source, f"unknown {key} {bad}; known: {sorted(known)}")
    return tuple(dict.fromkeys(values))


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a sweep spec; an :class:`AlvimgError` naming the file and key if bad.

    Dataset folders are checked to exist and load (``captures.csv``), so a bad spec fails
    before any work starts.
    """
    from alvimg.dataset import load_dataset

    path = Path(path)
    raw = _read_toml(path)
    source = str(path)
    unknown = sorted(set(raw) - set(TOP_KEYS))
    if unknown:
        _fail(source, f"unknown key(s) {unknown}; known: {list(TOP_KEYS)}")
    base = path.resolve().parent

    def resolve(p: str) -> str:
        return str((base / p).resolve()) if p else ""

    tables = raw.get("datasets")
    if not isinstance(tables, list) or not tables:
        _fail(source, "[[datasets]]: at least one dataset table with a path is needed")
    datasets = []
    for k, t in enumerate(tables):
        where = f"{source}: datasets[{k}]"
        if not isinstance(t, dict) or "path" not in t:
            raise AlvimgError(f"{where}: needs a path")
        bad = sorted(set(t) - set(DATASET_KEYS))
        if bad:
            raise AlvimgError(f"{where}: unknown key(s) {bad}; known: {list(DATASET_KEYS)}")
        d = DatasetAxis(
            path=resolve(t["path"]),
            name=str(t.get("name") or Path(t["path"]).name),
            homes_from=resolve(t.get("homes_from", "")),
            poses=t.get("poses", "given")
            if t.get("poses", "given") == "given"
            else resolve(t["poses"]),
        )
        try:  # every check a cell makes on its datasets, before any cell runs
            loaded = [load_dataset(f, check_images=True) for f in (d.path, d.homes_from) if f]
            if d.homes_from:
                from alvimg.evaluate import EvaluateSettings
                from alvimg.homes_from import paired_datasets

                paired_datasets(*loaded, EvaluateSettings().same_spot_m)
        except AlvimgError as exc:
            raise AlvimgError(f"{where}: {exc}") from None
        if d.poses != "given" and not Path(d.poses).is_file():
            raise AlvimgError(f"{where}: poses file {d.poses} does not exist")
        datasets.append(d)
    names = [d.name for d in datasets]
    if len(set(names)) != len(names):
        _fail(source, f"dataset names {names} must be unique (set name = ...)")

    feature_tables = raw.get("features", [{}])
    if not isinstance(feature_tables, list) or not feature_tables:
        _fail(source, "[[features]] must be one or more tables (or absent: evaluate's settings)")
    features = []
    for k, t in enumerate(feature_tables):
        t = dict(t)
        name = str(t.pop("name", "default" if len(feature_tables) == 1 else f"features{k}"))
        if t.get("mask"):
            t["mask"] = resolve(str(t["mask"]))
            if not Path(t["mask"]).is_file():
                _fail(source, f"features[{k}]: mask {t['mask']} does not exist")
        settings = _settings(FeatureSettings, t, f"{source}: features[{k}]", EVALUATE_FEATURES)
        features.append(FeatureAxis(name, settings))

    methods = _str_list(raw, "methods", source, METHODS)
    alignments = _str_list(raw, "alignments", source, ALIGN_MODES)
    combine = raw.get("combine", "one_at_a_time")
    if combine not in COMBINE:
        _fail(source, f"combine = {combine!r} must be one of {list(COMBINE)}")
    pert_raw = raw.get("perturbations", {})
    if not isinstance(pert_raw, dict):
        _fail(source, "[perturbations] must be a table of lists")
    unknown = sorted(set(pert_raw) - set(PERTURBATION_AXES))
    if unknown:
        _fail(source, f"unknown perturbation axis {unknown}; known: {list(PERTURBATION_AXES)}")
    perturbations = {}
    for axis, values in pert_raw.items():
        if not isinstance(values, list) or not values:
            _fail(source, f"perturbations.{axis} must be a non-empty list of values")
        for v in values:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                _fail(source, f"perturbations.{axis}: {v!r} is not a number")
            try:
                Perturbation(**{axis: v})
            except AlvimgError as exc:
                _fail(source, f"perturbations.{axis}: {exc}")
        perturbations[axis] = tuple(dict.fromkeys(values))
    seed = raw.get("seed", 0)
    chunk_pairs = raw.get("chunk_pairs", 0)
    for key, value in (("seed", seed), ("chunk_pairs", chunk_pairs)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            _fail(source, f"{key} = {value!r} must be a whole number >= 0")
    compare = raw.get("compare", {})
    if not isinstance(compare, dict) or set(compare) - {"point_world"}:
        _fail(source, "[compare] takes only point_world = PATH")
    return SweepSpec(
        source=str(path.resolve()),
        datasets=tuple(datasets),
        features=tuple(features),
        methods=methods,
        alignments=alignments,
        perturbations=perturbations,
        combine=combine,
        seed=seed,
        chunk_pairs=chunk_pairs,
        matching=_settings(MatchSettings, raw.get("matching", {}), f"{source}: [matching]"),
        alignment=_alignment(raw.get("alignment", {}), f"{source}: [alignment]"),
        score=_settings(ScoreSettings, raw.get("score", {}), f"{source}: [score]"),
        point_world=resolve(compare.get("point_world", "")),
    )


def _alignment(table, where: str) -> AlignSettings:
    """The spec's AlignSettings (over :data:`SWEEP_ALIGNMENT`); guided passes are refused."""
    settings = _settings(AlignSettings, table, where, SWEEP_ALIGNMENT)
    if settings.guided or settings.guided_below:
        raise AlvimgError(
            f"{where}: guided = {str(settings.guided).lower()}, guided_below = "
            f"{settings.guided_below}: sweep cells verify without compass-guided passes (the "
            "compass is what compass_error_deg disturbs); leave both out"
        )
    return settings


def perturbation_settings(spec: SweepSpec) -> list[tuple[str, Perturbation]]:
    """(varied axis, Perturbation) of every perturbation cell, the undisturbed one first."""
    out = [("default", Perturbation())]
    if spec.combine == "grid":
        axes = list(spec.perturbations)
        for combo in itertools.product(*(spec.perturbations[a] for a in axes)):
            p = Perturbation(**dict(zip(axes, combo, strict=True)))
            changed = [a for a in axes if getattr(p, a) != getattr(Perturbation(), a)]
            out.append(("+".join(changed) or "default", p))
    else:
        for axis, values in spec.perturbations.items():
            for v in values:
                out.append((axis, Perturbation(**{axis: v})))
    seen, unique = set(), []
    for varied, p in out:
        if p == Perturbation():
            varied = "default"
        if p not in seen:
            seen.add(p)
            unique.append((varied, p))
    return unique


def expand_cells(spec: SweepSpec, dataset_keys: list[str]) -> list[Cell]:
    """Every cell of the spec; ``dataset_keys`` are content keys of each dataset entry.

    A cell's key hashes everything its result depends on: the datasets' content, every
    setting, the disturbance, the seed, the alignment and the method.
    """
    cells = []
    for di, fi, (varied, p), align, method in itertools.product(
        range(len(spec.datasets)),
        range(len(spec.features)),
        perturbation_settings(spec),
        spec.alignments,
        spec.methods,
    ):
        d = spec.datasets[di]
        key = settings_hash(
            {
                "version": CELL_VERSION,
                "features_version": FEATURES_VERSION,
                "data": dataset_keys[di],
                "poses": d.poses,
                "features": asdict(spec.features[fi].settings),
                "matching": asdict(spec.matching),
                "alignment": asdict(spec.alignment),
                "score": asdict(spec.score),
                "perturbation": asdict(p),
                "seed": spec.seed,
                "align": align,
                "method": method,
            },
            length=16,
        )
        cells.append(Cell(key, di, fi, p, varied, align, method))
    return cells


def cell_axes(spec: SweepSpec, cell: Cell) -> dict:
    """Every axis value of a cell, as written in results.csv."""
    d = spec.datasets[cell.dataset]
    return {
        "dataset": d.name,
        "homes_from": Path(d.homes_from).name if d.homes_from else "",
        "features": spec.features[cell.features].name,
        "align": cell.align,
        "method": cell.method,
        "varied": cell.varied,
        **asdict(cell.perturbation),
    }
