"""Metrics and aggregation of the benchmarks (docs/design.md §6).

Relative pose: the error of one image pair is max(rotation, translation-direction angle) in degrees,
a failed estimate counts as ``FAILED_DEG`` = 180°. Per trajectory pair (reference R, query Q) the
median; a Table III cell (reference R) = mean over query trajectories Q ≠ R of those medians; ALL =
mean over reference trajectories; AUC at 5/10/20° (SuperGlue's definition) per trajectory pair,
averaged over trajectory pairs.
"""
from __future__ import annotations

from collections import defaultdict
from typing import Iterable, Mapping, Sequence

import numpy as np

FAILED_DEG = 180.0
AUC_THRESHOLDS_DEG = (5.0, 10.0, 20.0)


def pose_auc(errors: Iterable[float], thresholds: Sequence[float] = AUC_THRESHOLDS_DEG) -> list[float]:
    """SuperGlue's AUC: area under the recall-vs-error curve up to each threshold, divided by it."""
    e = np.sort(np.asarray(list(errors), np.float64))
    if e.size == 0:
        return [float("nan")] * len(thresholds)
    recall = (np.arange(len(e)) + 1) / len(e)
    e, recall = np.r_[0.0, e], np.r_[0.0, recall]
    out = []
    for t in thresholds:
        last = np.searchsorted(e, t)
        r = np.r_[recall[:last], recall[last - 1]]
        x = np.r_[e[:last], t]
        out.append(float(np.trapezoid(r, x=x) / t))
    return out


def aggregate_relative(errors: Mapping[tuple[str, str], Sequence[float]],
                       thresholds: Sequence[float] = AUC_THRESHOLDS_DEG) -> dict:
    """``errors[(ref, query)]`` = per-image-pair errors (deg, failures as 180). Trajectory pairs with
    no image pair are skipped (the caller reports them). Returns per-pair rows and both tables."""
    rows = []
    for (ref, query), errs in sorted(errors.items()):
        if len(errs) == 0:
            continue
        rows.append({"reference": ref, "query": query, "intra": ref == query, "pairs": len(errs),
                     "median_deg": float(np.median(errs)),
                     "auc": dict(zip([f"{t:g}" for t in thresholds], pose_auc(errs, thresholds))),
                     "failed": int(np.sum(np.asarray(errs) >= FAILED_DEG))})
    summary = {}
    for kind, sel in (("intra", True), ("cross", False)):
        r = [x for x in rows if x["intra"] == sel]
        summary[kind] = {"trajectory_pairs": len(r),
                         "median_deg": float(np.mean([x["median_deg"] for x in r])) if r else float("nan"),
                         "auc": {k: float(np.mean([x["auc"][k] for x in r])) if r else float("nan")
                                 for k in (f"{t:g}" for t in thresholds)}}
    cells: dict[str, dict] = {}
    by_ref: dict[str, list[float]] = defaultdict(list)
    intra_ref: dict[str, float] = {}
    for x in rows:
        if x["intra"]:
            intra_ref[x["reference"]] = x["median_deg"]
        else:
            by_ref[x["reference"]].append(x["median_deg"])
    for ref in sorted(set(by_ref) | set(intra_ref)):
        cells[ref] = {"cross": float(np.mean(by_ref[ref])) if by_ref.get(ref) else float("nan"),
                      "intra": intra_ref.get(ref, float("nan"))}
    cross_cells = [c["cross"] for c in cells.values() if np.isfinite(c["cross"])]
    intra_cells = [c["intra"] for c in cells.values() if np.isfinite(c["intra"])]
    table3 = {"cells": cells, "ALL": {"cross": float(np.mean(cross_cells)) if cross_cells else float("nan"),
                                      "intra": float(np.mean(intra_cells)) if intra_cells else float("nan")}}
    return {"trajectory_pairs": rows, "table2": summary, "table3": table3}


def _f(x: float) -> str:
    return "–" if not np.isfinite(x) else f"{x:.2f}"


def tables_markdown(agg: dict, method: str) -> str:
    """Tables in the paper's layout: Table II (median error and AUC, intra vs cross) and Table III
    (median error per reference trajectory, mean over query trajectories, and ALL)."""
    t2 = agg["table2"]
    ks = list(t2["cross"]["auc"])
    lines = ["## Table II — relative pose (median error ° ↓ / AUC % ↑, averaged over trajectory pairs)", "",
             "| method | intra median | " + " | ".join(f"intra AUC@{k}" for k in ks) + " | cross median | "
             + " | ".join(f"cross AUC@{k}" for k in ks) + " |",
             "|---" * (2 + 2 * len(ks)) + "|---|",
             f"| {method} | {_f(t2['intra']['median_deg'])} | "
             + " | ".join(_f(100 * t2['intra']['auc'][k]) for k in ks) + f" | {_f(t2['cross']['median_deg'])} | "
             + " | ".join(_f(100 * t2['cross']['auc'][k]) for k in ks) + " |", ""]
    refs = list(agg["table3"]["cells"])
    lines += ["## Table III — median relative-pose error (°) per reference trajectory "
              "(mean over query trajectories)", "",
              "| method | " + " | ".join(refs) + " | ALL |", "|---" * (len(refs) + 2) + "|"]
    for kind in ("cross", "intra"):
        lines.append(f"| {method} ({kind}) | " + " | ".join(_f(agg['table3']['cells'][r][kind]) for r in refs)
                     + f" | {_f(agg['table3']['ALL'][kind])} |")
    return "\n".join(lines) + "\n"


# --- absolute pose (paper §IV-B, Tables IV–V) ----------------------------------------------------
ABSOLUTE_THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))  # (metres, degrees)


def _key(t: tuple[float, float]) -> str:
    return f"{t[0]:g}m_{t[1]:g}deg"


def localized_within(position_m: Sequence[float], rotation_deg: Sequence[float],
                     thresholds=ABSOLUTE_THRESHOLDS) -> dict[str, float]:
    """Percent of queries within each (m, deg) threshold; a failed query has inf errors (not localized)."""
    p, r = np.asarray(position_m, np.float64), np.asarray(rotation_deg, np.float64)
    if p.size == 0:
        return {_key(t): float("nan") for t in thresholds}
    return {_key(t): float(100 * np.mean((p <= t[0]) & (r <= t[1]))) for t in thresholds}


def aggregate_absolute(errors: Mapping[tuple[str, str], tuple[Sequence[float], Sequence[float]]],
                       thresholds=ABSOLUTE_THRESHOLDS) -> dict:
    """``errors[(ref, query)] = (position errors m, rotation errors deg)`` per query (inf = failed).
    Per trajectory pair the percentages; Table IV = mean over trajectory pairs (intra, cross); Table V
    cell (reference R) = mean over query trajectories Q ≠ R (cross) and the R = Q pair (intra); ALL =
    mean over reference trajectories — the relative benchmark's aggregation (docs/design.md §6)."""
    keys = [_key(t) for t in thresholds]
    rows = [{"reference": ref, "query": q, "intra": ref == q, "queries": len(p), **localized_within(p, r, thresholds)}
            for (ref, q), (p, r) in sorted(errors.items()) if len(p)]

    def mean(xs):
        xs = [x for x in xs if np.isfinite(x)]
        return float(np.mean(xs)) if xs else float("nan")

    table4 = {kind: {"trajectory_pairs": sum(x["intra"] == sel for x in rows),
                     **{k: mean([x[k] for x in rows if x["intra"] == sel]) for k in keys}}
              for kind, sel in (("intra", True), ("cross", False))}
    cells = {}
    for ref in sorted({x["reference"] for x in rows}):
        cells[ref] = {kind: {k: mean([x[k] for x in rows if x["reference"] == ref and x["intra"] == sel]) for k in keys}
                      for kind, sel in (("intra", True), ("cross", False))}
    table5 = {"cells": cells, "ALL": {kind: {k: mean([c[kind][k] for c in cells.values()]) for k in keys}
                                      for kind in ("intra", "cross")}}
    return {"thresholds": keys, "trajectory_pairs": rows, "table4": table4, "table5": table5}


def absolute_tables_markdown(agg: dict, method: str, title: str = "") -> str:
    """Tables IV (intra vs cross, % within each threshold) and V (per reference trajectory, ALL)."""
    ks = agg["thresholds"]
    head = " / ".join(k.replace("m_", " m, ").replace("deg", "°") for k in ks)
    t4 = agg["table4"]
    lines = [f"## Table IV — absolute pose{title}: % localized within ({head})", "",
             "| method | intra | cross |", "|---|---|---|",
             f"| {method} | " + " | ".join(" / ".join(_f(t4[kind][k]) for k in ks) for kind in ("intra", "cross")) + " |", ""]
    refs = list(agg["table5"]["cells"])
    lines += [f"## Table V — absolute pose{title} per reference trajectory: % within ({head})", "",
              "| method | " + " | ".join(refs) + " | ALL |", "|---" * (len(refs) + 2) + "|"]
    for kind in ("cross", "intra"):
        cells = [agg["table5"]["cells"][r][kind] for r in refs] + [agg["table5"]["ALL"][kind]]
        lines.append(f"| {method} ({kind}) | " + " | ".join(" / ".join(_f(c[k]) for k in ks) for c in cells) + " |")
    return "\n".join(lines) + "\n"
