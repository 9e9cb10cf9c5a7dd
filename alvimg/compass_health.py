"""Compass health: which captures' compass is off, by how much, and how sure that is.

From the rotation average over the pair graph (:mod:`alvimg.pairs.rotation_average`), each
capture's compass offset is its compass heading minus the heading that the pair rotations
give it (anchored to the compass's robust circular mean). How sure: every edge of the
capture that fits the graph (residual within :data:`EDGE_INLIER_DEG`) implies an offset on
its own (the compass minus the partner's heading and the pair's rotation); their spread
(1.4826 x the median absolute deviation) and number are reported. A capture is *off* when
its offset is more than :data:`OFF_DEG` and at least one pair says so.

Where the rotation average read the column as a bearing of travel (a GPS image direction
computed from the track: :mod:`alvimg.pairs.rotation_average`), the offsets are those of
that reading (the column minus the images' direction of travel), and the summary says so,
with the camera's median angle to its travel and both readings' spreads. Where it read the
column as a compass but the images put the camera's travel consistently askew (at least
:data:`ASKEW_DEG` off its front, robust spread under :data:`ASKEW_SPREAD_DEG`, over
:data:`~alvimg.pairs.rotation_average.TRAVEL_MIN` captures or more), the summary says how
far: a column that is really a bearing of travel then turns every world bearing by that
much, and ``heading_source`` ``travel`` in dataset.json would read it so.
"""

from __future__ import annotations

import numpy as np

from alvimg.conventions import wrap_pi
from alvimg.pairs.rotation_average import TRAVEL_MIN, circular_median, robust_spread

OFF_DEG = 10.0  # a compass this far from the pair graph's heading is reported as off
EDGE_INLIER_DEG = 5.0  # edges further from the graph's solution do not vouch for an offset
LISTED = 8  # captures named in the summary line
ASKEW_DEG = 10.0  # a camera whose travel is this far off its front, every capture alike, ...
ASKEW_SPREAD_DEG = 10.0  # ... (robust spread under this) is named in the summary


def compass_health(ids, heading_rad, graph, used=None) -> dict:
    """The health summary (metrics.json ``compass_health``).

    Parameters
    ----------
    ids : capture ids (N,)
    heading_rad : ndarray (N,), the compass (NaN where none)
    graph : :class:`~alvimg.pairs.rotation_average.YawAverage` (its edges:
        ``heading_j - heading_i``, rad)
    used : capture indices to report (default: every capture)

    Returns
    -------
    dict
        ``captures``: id -> ``heading_deg`` (the graph's world heading, [0, 360)),
        ``offset_deg`` (compass minus graph heading), ``spread_deg`` (None under 2 pairs),
        ``n_pairs``, ``off`` (bool), for every capture with a compass and an anchored
        heading; ``n_unchecked`` (of them, those without a pair that vouches for their
        offset: a compass that no pair checks), ``n_off``, ``off`` (the ids, worst first),
        ``off_threshold_deg``,
        ``n_edges``, ``n_edges_outlier`` (residual over ``EDGE_INLIER_DEG``),
        ``anchor_se_deg`` and ``anchor_n`` (median over captures), ``reading``
        (``compass``, or ``travel`` where any capture's column was read as a bearing of
        travel, its offsets then those of that reading), ``travel_deg`` (the circular median
        direction of travel in the camera frame over the captures whose travel the images
        give, degrees; None under TRAVEL_MIN of them), ``travel_spread_deg`` (its robust
        spread), ``spread_compass_deg`` and
        ``spread_travel_deg`` (the two readings' robust spreads, median over captures; None
        where not tested), ``summary`` (one line).
    """
    # What the column says of each camera's heading (the column itself, read as a compass).
    heading = np.asarray(heading_rad, dtype=float) - graph.column_offset_rad
    theta = graph.heading_rad
    i, j, delta = graph.i, graph.j, graph.delta_rad
    good = np.abs(graph.residual_rad) <= np.deg2rad(EDGE_INLIER_DEG)
    # Edge (i, j) implies heading_i = theta_j - delta and heading_j = theta_i + delta.
    node = np.concatenate([i[good], j[good]])
    implied = np.concatenate([theta[j[good]] - delta[good], theta[i[good]] + delta[good]])
    implied_offset = wrap_pi(heading[node] - implied)
    captures = {}
    known = np.isfinite(heading) & np.isfinite(theta)
    if used is not None:
        known &= np.isin(np.arange(len(heading)), used)
    for k in np.flatnonzero(known):
        offset = float(wrap_pi(heading[k] - theta[k]))
        mine = implied_offset[node == k]
        n = len(mine)
        spread = 1.4826 * float(np.median(np.abs(wrap_pi(mine - offset)))) if n > 1 else np.nan
        captures[ids[k]] = {
            "heading_deg": round(float(np.rad2deg(theta[k]) % 360.0), 3),
            "offset_deg": round(float(np.rad2deg(offset)), 3),
            "spread_deg": round(float(np.rad2deg(spread)), 3) if n > 1 else None,
            "n_pairs": n,
            "off": bool(n >= 1 and abs(np.rad2deg(offset)) > OFF_DEG),
        }
    off = sorted(
        (c for c, v in captures.items() if v["off"]), key=lambda c: -abs(captures[c]["offset_deg"])
    )
    anchored = known & np.isfinite(graph.anchor_se_rad)
    out = {
        "off_threshold_deg": OFF_DEG,
        "n_captures": len(captures),
        "n_unchecked": sum(1 for v in captures.values() if not v["n_pairs"]),
        "n_off": len(off),
        "off": off,
        "n_edges": int(len(i)),
        "n_edges_outlier": int((~good).sum()),
        "anchor_se_deg": float(np.rad2deg(np.median(graph.anchor_se_rad[anchored])))
        if anchored.any()
        else None,
        "anchor_n": int(np.median(graph.anchor_n[anchored])) if anchored.any() else 0,
        "captures": captures,
    }
    travel = graph.read_as_travel & known
    out["reading"] = "travel" if travel.any() else "compass"
    moving = graph.travel_rad[known & np.isfinite(graph.travel_rad)]
    enough = len(moving) >= TRAVEL_MIN
    out["travel_deg"] = round(float(np.rad2deg(circular_median(moving))), 3) if enough else None
    out["travel_spread_deg"] = (
        round(float(np.rad2deg(robust_spread(moving))), 3) if enough else None
    )
    for key, row in (("spread_compass_deg", 0), ("spread_travel_deg", 1)):
        v = graph.spread_rad[row][known & np.isfinite(graph.spread_rad[row])]
        out[key] = round(float(np.rad2deg(np.median(v))), 3) if len(v) else None
    out["summary"] = health_line(out)
    return out


def health_line(health: dict) -> str:
    """The summary's one line: the captures whose compass is off, and the world anchor."""
    caps = health["captures"]

    def one(c: str) -> str:
        v = caps[c]
        spread = "" if v["spread_deg"] is None else f"±{v['spread_deg']:.1f}°, "
        return (
            f"{c} {v['offset_deg']:+.1f}° ({spread}{v['n_pairs']} pair{'s' * (v['n_pairs'] > 1)})"
        )

    named = ", ".join(one(c) for c in health["off"][:LISTED])
    named += " ..." if health["n_off"] > LISTED else ""
    if not health["n_edges"]:
        return (
            "compass health: not checked (no pair that the images decide); world headings "
            "from the compass"
        )
    se = health["anchor_se_deg"]
    checked = health["n_captures"] - health["n_unchecked"]
    of = f"{checked} checked" + (
        f" ({health['n_unchecked']} with no pair that the images verified)"
        if health["n_unchecked"]
        else ""
    )
    anchor = (
        f"world heading from {health['n_edges']} pair rotations, anchored to "
        f"{health['anchor_n']} compasses"
        + (f" (±{se:.1f}°)" if se is not None and np.isfinite(se) else "")
    )
    travel = health.get("travel_deg")
    if health.get("reading") == "travel":
        anchor += (
            " read as bearings of travel (a heading computed from the track: spread "
            f"{health['spread_travel_deg']:.1f}° so, {health['spread_compass_deg']:.1f}° as a "
            "compass"
            + ("" if travel is None else f"; the images put travel at {travel:+.1f}° of the front")
            + ")"
        )
    elif (
        travel is not None
        and abs(travel) >= ASKEW_DEG
        and health["travel_spread_deg"] < ASKEW_SPREAD_DEG
    ):
        anchor += (
            f"; the images put the camera's travel at {travel:+.1f}° of its front: if the "
            "column is a bearing of travel (a GPS image direction from the track), every "
            "world bearing is that far off (heading_source travel in dataset.json reads it so)"
        )
    if not health["n_off"]:
        return (
            f"compass health: no compass off by more than {health['off_threshold_deg']:g}° "
            f"of {of}; {anchor}"
        )
    return (
        f"compass health: {health['n_off']} of {of} off by more than "
        f"{health['off_threshold_deg']:g}°: {named}; {anchor}"
    )
