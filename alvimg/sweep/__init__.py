"""``alvimg sweep``: a parameter study on images (the paper's Table 2 and any other), on Dask.

A spec (TOML, :mod:`alvimg.sweep.spec`) names datasets, feature settings, alignments, homing
methods and disturbances of the extracted keypoints (:mod:`alvimg.sweep.perturb`); every
combination is a cell. :func:`run_sweep` computes the cells that are not on disk yet
(:mod:`alvimg.sweep.runner`, serial or on a ``dask.distributed`` cluster, with the work of
each cell in :mod:`alvimg.sweep.cells`) and writes ``results.csv``, ``results.parquet`` (if
pyarrow is installed), one figure per disturbance axis and ``report.md``
(:mod:`alvimg.sweep.report`).
"""

from __future__ import annotations

from pathlib import Path

from alvimg.sweep.perturb import PERTURBATION_AXES, Perturbation
from alvimg.sweep.spec import SweepSpec, load_spec


def run_sweep(spec: SweepSpec, out_dir, backend=None, on_start=None, figures: bool = True):
    """Compute the missing cells of ``spec`` and write the table, figures and report.

    Returns ``(SweepRun, paths)`` with the written files.
    """
    from alvimg.sweep.report import write_outputs
    from alvimg.sweep.runner import run_cells

    run = run_cells(spec, out_dir, backend=backend, on_start=on_start)
    return run, write_outputs(spec, run, Path(out_dir), figures=figures)


__all__ = ["PERTURBATION_AXES", "Perturbation", "SweepSpec", "load_spec", "run_sweep"]
