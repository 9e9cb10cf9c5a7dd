"""What ``alvimg evaluate`` says about a run in words: :func:`align_summary` (metrics.json's
``align_summary``) and :func:`summary_text` (the one-screen summary the CLI prints from
metrics.json)."""

from __future__ import annotations

import numpy as np

__all__ = ["align_summary", "summary_text"]


def align_summary(mode, alignment, tolerance_deg: float = 15.0) -> dict:
    """metrics.json's ``align_summary``: how the pairs of :class:`~alvimg.align.PairAlignment`
    ``alignment`` were aligned under ``mode`` (``both``: ``n_over_compass`` counts the pairs
    whose own rotation was kept more than ``tolerance_deg`` from the compass)."""
    status, model, n_inliers = alignment.status, alignment.model, alignment.n_inliers
    out = {
        "mode": mode,
        "n_pairs": int(len(status)),
        "n_aligned": int(alignment.aligned.sum()),
        "n_not_aligned": int((~alignment.aligned).sum()),
    }
    if mode == "features":
        out.update(
            {
                "n_rotation_model": int(np.sum(model == "rotation")),
                "n_essential_model": int(np.sum(model == "essential")),
                "n_guided_model": int(np.sum(model == "guided")),
                "n_fallback_visual": int(np.sum(status == "fallback:visual")),
                "median_inliers": float(np.median(n_inliers)) if len(n_inliers) else 0.0,
            }
        )
    elif mode == "both":
        out.update(
            {
                f"n_{name}": int(np.sum(status == name))
                for name in ("features", "guided", "graph", "not_aligned")
            }
        )
        # Pairs whose own rotation was kept where it disagrees with the compass.
        dis = np.abs(np.nan_to_num(alignment.compass_disagreement_rad))
        kept = (status == "features") & (dis > np.deg2rad(tolerance_deg))
        out["n_over_compass"] = int(kept.sum())
    elif mode == "visual":
        out["median_confidence"] = (
            float(np.median(alignment.confidence)) if len(status) else float("nan")
        )
    return out


def summary_text(metrics: dict) -> str:
    """The one-screen summary the CLI prints."""
    lines = [
        f"{metrics['dataset']['name']}: {metrics['dataset']['n_used']} captures, "
        f"{len(metrics['homes'])} home(s)"
        + (f" from {metrics['homes_from']['root']}" if metrics.get("homes_from") else "")
        + f", align={metrics['align']}, poses={metrics['poses']}",
        f"{'method':<13}{'AAE':>8}{'median':>9}{'<45':>7}{'<90':>7}{'RR':>7}{'CA':>7}"
        f"{'cover':>7}{'pairs':>7}",
    ]
    for name, m in metrics["methods"].items():
        star = "*" if name == metrics["method"] else " "
        rr, ca = m.get("rr", float("nan")), m.get("ca", float("nan"))
        lines.append(
            f"{star}{name:<12}{m['aae_deg']:>7.1f}°{m['median_deg']:>8.1f}°"
            f"{m['frac_under_45']:>7.2f}{m['frac_under_90']:>7.2f}{rr:>7.2f}{ca:>7.2f}"
            f"{m.get('coverage', 1.0):>7.2f}{m['n_pairs']:>7d}"
        )
    selection = metrics.get("pair_selection")
    if selection and selection["description"] != "every pair":
        lines.append(
            f"AAE over the {selection['n_pairs']} selected pairs ({selection['description']}), "
            f"not every pair"
        )
    a = metrics["align_summary"]
    if a["mode"] == "features":
        lines.append(
            f"features alignment: {a['n_rotation_model']} rotation, {a['n_essential_model']} "
            f"essential, {a['n_guided_model']} compass-guided, {a['n_fallback_visual']} fell "
            f"back to a confident visual compass, {a['n_not_aligned']} not aligned; median "
            f"inliers {a['median_inliers']:.0f}"
        )
    elif a["mode"] == "both":
        lines.append(
            f"both alignment: {a['n_features']} pairs by their images ({a['n_over_compass']} "
            f"of them against the compass), {a['n_guided']} compass-guided, {a['n_graph']} "
            f"from the pair graph's headings, {a['n_not_aligned']} not aligned"
        )
    elif a.get("n_not_aligned"):
        lines.append(f"{a['mode']} alignment: {a['n_not_aligned']} of {a['n_pairs']} not aligned")
    if metrics.get("compass_health"):
        lines.append(metrics["compass_health"]["summary"])
    if metrics.get("n_same_spot"):
        lines.append(
            f"{metrics['n_same_spot']} pair(s) at the same spot (no true bearing) left out"
        )
    t = metrics.get("timings_s", {})
    lines.append("time: " + ", ".join(f"{k} {v:.2f}s" for k, v in t.items()))
    if metrics["warnings"]:
        lines.append(f"{len(metrics['warnings'])} warning(s); see metrics.json")
    return "\n".join(lines)
