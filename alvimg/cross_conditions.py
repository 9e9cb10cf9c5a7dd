"""Every condition's homes against every condition's current views: one ``run_evaluate``
per cell (``evaluate --homes-from A B ...``) and the table of their AAE and coverage."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alvimg.dataset import Dataset
from alvimg.evaluate import EvaluateSettings, default_out_dir, run_evaluate
from alvimg.scoring import coverage_of
from alvimg.store import cache_root
from alvimg.utils import atomic_write_json, atomic_write_text


@dataclass
class CrossTable:
    """:func:`run_cross_conditions`' table: rows are the homes' dataset, columns the currents'."""

    out_dir: Path
    names: list[str]  # the datasets, in the order given
    method: str  # the method the cells score
    aae_deg: np.ndarray  # (K, K) AAE of ``method``, homes from row k, current views from column j
    coverage: np.ndarray  # (K, K) fraction of pairs answered
    runs: dict[str, str]  # "homes/currents" -> that run's output folder

    def text(self) -> str:
        """The table as markdown (AAE, coverage in brackets)."""
        head = "| homes \\ current | " + " | ".join(self.names) + " |"
        lines = [f"{self.method} AAE (coverage), homes from the row's dataset:", "", head]
        lines.append("|---" * (len(self.names) + 1) + "|")
        for k, name in enumerate(self.names):
            cells = [
                f"{self.aae_deg[k, j]:.1f}° ({self.coverage[k, j]:.2f})"
                for j in range(len(self.names))
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        return "\n".join(lines)


def run_cross_conditions(
    sources,
    settings: EvaluateSettings = EvaluateSettings(),
    out_dir: str | Path | None = None,
    cache_dir: str | Path | None = None,
    workers: int | None = None,
    overwrite: bool = False,
) -> CrossTable:
    """Every dataset's homes against every dataset's current views (the diagonal: one dataset).

    Each run goes to ``<out>/<homes>__<current>/`` with the usual files; ``conditions.md``
    and ``conditions.json`` hold the table. All runs share one stage cache, so each image's
    features are extracted once.
    """
    from dataclasses import replace

    from alvimg.loading import open_source

    datasets = [s if isinstance(s, Dataset) else open_source(s) for s in sources]
    names: list[str] = []
    for d in datasets:
        name = d.name
        while name in names:
            name += "+"
        names.append(name)
    out_dir = Path(out_dir) if out_dir is not None else default_out_dir("conditions")
    cache_dir = cache_root(cache_dir)
    k = len(datasets)
    aae, cov = np.full((k, k), np.nan), np.full((k, k), np.nan)
    runs = {}
    for r in range(k):
        for c in range(k):
            homes = None if r == c else str(datasets[r].root)
            res = run_evaluate(
                datasets[c],
                replace(settings, homes_from=homes),
                out_dir=out_dir / f"{names[r]}__{names[c]}",
                cache_dir=cache_dir,
                workers=workers,
                overwrite=overwrite,
            )
            m = res.metrics["methods"][settings.method]
            aae[r, c], cov[r, c] = m["aae_deg"], coverage_of(m)
            runs[f"{names[r]}/{names[c]}"] = str(res.out_dir)
    table = CrossTable(out_dir, names, settings.method, aae, cov, runs)
    atomic_write_text(
        out_dir / "conditions.md", "# Cross-condition homing\n\n" + table.text() + "\n"
    )
    atomic_write_json(
        out_dir / "conditions.json",
        {
            "method": settings.method,
            "align": settings.align,
            "names": names,
            "aae_deg": aae.tolist(),
            "coverage": cov.tolist(),
            "runs": runs,
        },
    )
    return table
