"""An output folder's earlier run: ``evaluate`` resumes the same run and refuses to replace a
different one without ``--overwrite``."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from alvimg.dataset import Dataset
from alvimg.errors import AlvimgError


def check_earlier_run(out_dir: Path, dataset: Dataset, settings) -> None:
    """Refuse to replace a finished run in ``out_dir`` of another dataset or other settings.

    The same dataset and settings again are a rerun, which resumes (reads the stage cache);
    so are other figure settings (``figures``, ``field_home``: the same numbers).

    Raises
    ------
    AlvimgError
        ``out_dir/metrics.json`` holds a run that differs; names the first differences.
    """
    path = out_dir / "metrics.json"
    try:
        earlier = json.loads(path.read_text())
        before = {"dataset": earlier["dataset"]["root"], **earlier["settings"]}
        if (earlier.get("body_mask") or {}).get("found"):  # the mask it found, not one asked for
            before["features"] = {**before["features"], "mask": earlier["body_mask"]["mask"]}
    except (OSError, ValueError, KeyError, TypeError):  # none, or not one of ours: no run
        return
    now = {"dataset": str(dataset.root), **json.loads(json.dumps(asdict(settings)))}
    for drawing_only in ("figures", "field_home"):  # the numbers are the same
        before.pop(drawing_only, None)
        now.pop(drawing_only, None)
    changed = differences(before, now)
    if changed:
        shown = "; ".join(changed[:3]) + ("; ..." if len(changed) > 3 else "")
        raise AlvimgError(
            f"{out_dir}: holds an earlier evaluate run with other inputs or settings ({shown}); "
            f"pass --overwrite to replace it, or choose another -o/--out"
        )


def differences(before: dict, now: dict, prefix: str = "") -> list[str]:
    """``key: old -> new`` for every (dotted) key whose value differs."""
    out = []
    for key in dict.fromkeys([*before, *now]):
        a, b = before.get(key), now.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a} -> {b}")
    return out
