"""What ``evaluate`` prints: the one-screen summary of a run's ``metrics.json``, its time line,
and the alignment counts it reports."""

from __future__ import annotations

import numpy as np

from alvimg.pairs.both import GRAPH_GUIDED
from alvimg.utils import number_text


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
                "n_graph_guided_model": int(np.sum(model == GRAPH_GUIDED)),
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
        chained = model == GRAPH_GUIDED
        out["n_graph_guided_model"] = int(chained.sum())
        # Without a heading column ``both`` aligns by the images alone, where the graph-guided
        # pairs are among those ``features`` counts, not among the compass-guided ones.
        out["n_features_graph_guided"] = int(np.sum(chained & (status == "features")))
        # Pairs whose own rotation was kept where it disagrees with the compass.
        dis = np.abs(np.nan_to_num(alignment.compass_disagreement_rad))
        kept = (status == "features") & (dis > np.deg2rad(tolerance_deg))
        out["n_over_compass"] = int(kept.sum())
    elif mode == "visual":
        out["median_confidence"] = (
            float(np.median(alignment.confidence)) if len(status) else float("nan")
        )
    return out


# The stages the summary's time line names (every stage's seconds are in metrics.json), and
# those it names only when they took a while (COLMAP's poses, a visual compass's images).
TIME_LINE_STAGES = ("poses", "features", "match", "align", "methods", "report", "total")
TIME_LINE_IF_SLOW = {"poses": 0.5, "align": 0.5}


def time_line(timings_s: dict) -> str:
    """``time: features 1.2 s, match 2.0 s, ...``: the main stages in one line under 100
    columns (tenths of a second below 10 s), the methods' times summed (each is in
    metrics.json's ``timings_s``)."""
    t = {k: v for k, v in timings_s.items() if not k.startswith("method_")}
    methods = [v for k, v in timings_s.items() if k.startswith("method_")]
    if methods:
        t["methods"] = sum(methods)
    shown = [k for k in TIME_LINE_STAGES if k in t and t[k] >= TIME_LINE_IF_SLOW.get(k, 0.0)]
    return "time: " + ", ".join(f"{k} {t[k]:.{1 if t[k] < 10 else 0}f} s" for k in shown)


def align_line(a: dict) -> str | None:
    """The summary's line on how the pairs were aligned, from metrics.json's
    ``align_summary`` ``a`` (None where there is nothing to say)."""
    if a["mode"] == "features":
        return (
            f"features alignment: {a['n_rotation_model']} rotation, {a['n_essential_model']} "
            f"essential, {a['n_guided_model']} compass-guided, "
            f"{a['n_graph_guided_model']} graph-guided, {a['n_fallback_visual']} fell "
            f"back to a confident visual compass, {a['n_not_aligned']} not aligned; median "
            f"inliers {a['median_inliers']:.0f}"
        )
    if a["mode"] == "both":
        by_images = a.get("n_features_graph_guided", 0)
        n_chained = a["n_graph_guided_model"] - by_images
        return (
            f"both alignment: {a['n_features']} pairs by their images ({a['n_over_compass']} "
            f"of them against the compass"
            + (f", {by_images} under the pair graph's rotation" if by_images else "")
            + f"), {a['n_guided']} compass-guided"
            + (f" ({n_chained} of them under the pair graph's rotation)" if n_chained else "")
            + f", {a['n_graph']} from the pair graph's headings, {a['n_not_aligned']} not aligned"
        )
    if a.get("n_not_aligned"):
        return f"{a['mode']} alignment: {a['n_not_aligned']} of {a['n_pairs']} not aligned"
    return None


def summary_text(metrics: dict) -> str:
    """The one-screen summary the CLI prints."""
    lines = [
        f"{metrics['dataset']['name']}: {metrics['dataset']['n_used']} captures, "
        f"{len(metrics['homes'])} home(s)"
        + (f" from {metrics['homes_from']['root']}" if metrics.get("homes_from") else "")
        + f", align={metrics['align']}, poses={metrics['poses']}",
        f"scored with the homes' headings from {metrics['scoring_headings']}",
        f"{'method':<13}{'AAE':>8}{'AAE90':>8}{'median':>9}{'<45':>7}{'<90':>7}{'RR':>7}"
        f"{'CA':>7}{'cover':>7}{'pairs':>7}",
    ]
    for name, m in metrics["methods"].items():
        star = "*" if name == metrics["method"] else " "
        cells = (
            f"{number_text(m['aae_deg'], '.1f', '°'):>8}"
            f"{number_text(m.get('aae90_deg', m['aae_deg']), '.1f', '°'):>8}"
            f"{number_text(m['median_deg'], '.1f', '°'):>9}"
            + "".join(
                f"{number_text(m.get(k), '.2f'):>7}"
                for k in ("frac_under_45", "frac_under_90", "rr", "ca")
            )
        )
        lines.append(f"{star}{name:<12}{cells}{m.get('coverage', 1.0):>7.2f}{m['n_pairs']:>7d}")
    selection = metrics.get("pair_selection")
    if selection and selection["description"] != "every pair":
        lines.append(
            f"AAE over the {selection['n_pairs']} selected pairs ({selection['description']}), "
            f"not every pair"
        )
    line = align_line(metrics["align_summary"])
    if line:
        lines.append(line)
    if metrics.get("compass_health"):
        lines.append(metrics["compass_health"]["summary"])
    if (metrics.get("body_mask") or {}).get("found"):
        lines.append(
            f"camera-riding content masked: {100 * metrics['body_mask']['fraction']:.1f}% of "
            "the frame (body_mask.png)"
        )
    truth = metrics.get("truth") or {}
    if truth.get("bearing_sd_deg_median") is not None:
        lines.append(
            f"truth: bearing sd median {truth['bearing_sd_deg_median']:.2f}°, 90% "
            f"{truth['bearing_sd_deg_p90']:.2f}° ({truth['bearing_sd']}, "
            f"{truth['n_pairs_with_sd']} pairs)"
        )
    if truth.get("recovered_from_images"):
        flagged = ", ".join(truth["self_consistency_only"]) or "none scored"
        lines.append(
            "truth recovered from these same images (alvimg poses): geometric methods score "
            f"self-consistency only, not accuracy: {flagged}"
        )
    if metrics.get("n_same_spot"):
        lines.append(
            f"{metrics['n_same_spot']} pair(s) at the same spot (no true bearing) left out"
        )
    lines.append(time_line(metrics.get("timings_s", {})))
    if metrics["warnings"]:
        lines.append(f"{len(metrics['warnings'])} warning(s); see metrics.json")
    return "\n".join(lines)
