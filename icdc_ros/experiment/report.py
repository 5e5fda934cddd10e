"""The report's numbers and text: per-run benchmark summaries, mean ± spread over seeds, the paper's gap
reduction, the method tables (shared with the main job) and report.json / report.md."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from icdc_ros.experiment.config import FAMILY_DEFAULT
from icdc_ros.utils import atomic_write_text


def summarize_relative(res: dict) -> dict:
    """results.json of the relative benchmark → {intra, cross: {auc5, auc10, auc20 (%), median_deg, pairs}}."""
    out = {}
    for kind in ("intra", "cross"):
        t = res["table2"][kind]
        out[kind] = {f"auc{k}": 100 * float(v) for k, v in t["auc"].items()}
        out[kind]["median_deg"] = float(t["median_deg"])
        out[kind]["pairs"] = int(sum(p["pairs"] for p in res["trajectory_pairs"] if p["intra"] == (kind == "intra")))
    return out


def summarize_absolute(res: dict) -> dict:
    """results.json of the absolute benchmark → {intra, cross: {threshold: % localized}} (Table IV)."""
    t4 = res["failed_not_localized"]["table4"]
    keys = res["failed_not_localized"]["thresholds"]
    return {kind: {k: float(t4[kind][k]) for k in keys} for kind in ("intra", "cross")}


def mean_spread(values: list[dict]) -> dict:
    """Per-seed summaries → the same nested dict with ``{"mean", "std", "n"}`` leaves (std over seeds, ddof 0)."""
    first = values[0]
    if isinstance(first, dict):
        return {k: mean_spread([v[k] for v in values]) for k in first}
    xs = np.asarray(values, np.float64)
    return {"mean": float(np.mean(xs)), "std": float(np.std(xs)), "n": int(len(xs))}


def gap_reduction(default: dict, trained: dict, min_gap: float = 5.0) -> tuple[float | None, str]:
    """The paper's gap reduction at AUC@20° in percent, from mean summaries; None + reason when the
    default's intra − cross gap is under ``min_gap`` points."""
    intra_d = default["relative"]["intra"]["auc20"]["mean"]
    cross_d = default["relative"]["cross"]["auc20"]["mean"]
    cross_t = trained["relative"]["cross"]["auc20"]["mean"]
    gap = intra_d - cross_d
    if gap < min_gap:
        return None, f"the default's intra − cross gap is {gap:.1f} AUC@20 points (< {min_gap:g})"
    return float(100 * (cross_t - cross_d) / gap), ""


def assign_gap_reductions(per_method: dict[str, dict]) -> None:
    """Set ``gap_reduction_auc20`` and ``gap_reduction_reason`` of every benchmarked method (mean-leaf
    summaries with their ``family``), each against its family's default (``FAMILY_DEFAULT``)."""
    for method, r in per_method.items():
        if "relative" not in r:
            continue
        ref = FAMILY_DEFAULT[r["family"]]
        if method == ref:
            r["gap_reduction_auc20"], r["gap_reduction_reason"] = None, "the family's reference"
        elif "relative" not in per_method.get(ref, {}):
            r["gap_reduction_auc20"], r["gap_reduction_reason"] = None, f"{ref} was not run"
        else:
            r["gap_reduction_auc20"], r["gap_reduction_reason"] = gap_reduction(per_method[ref], r)


def _pm(leaf, fmt: str = "{:.1f}") -> str:
    """A number, or a ``{"mean", "std", "n"}`` leaf as mean ± std (mean alone for one run)."""
    if not isinstance(leaf, dict):
        return fmt.format(leaf)
    if leaf["n"] > 1:
        return (fmt + " ± " + fmt).format(leaf["mean"], leaf["std"])
    return fmt.format(leaf["mean"])


def methods_tables(methods: dict[str, dict], heading: str = "##") -> list[str]:
    """Markdown lines of Table II (relative AUC / median, intra vs cross, gap reduction) and Table IV
    (absolute) for per-method summaries, plain numbers or mean-leaf ones (the experiment's and the main job's)."""
    lines = [f"{heading} Relative pose (Table II layout): AUC @ 5 / 10 / 20° in %, median error °", "",
             "| method | intra AUC | intra median | cross AUC | cross median | gap reduction @20° |",
             "|---|---|---|---|---|---|"]
    for m, r in methods.items():
        if "unavailable" in r:
            lines.append(f"| {m} | — | — | — | — | unavailable: {r['unavailable']} |")
            continue
        rel = r["relative"]
        auc = lambda k: " / ".join(_pm(rel[k][f"auc{t}"]) for t in (5, 10, 20))  # noqa: E731
        gr = r.get("gap_reduction_auc20")
        lines.append(f"| {m} | {auc('intra')} | {_pm(rel['intra']['median_deg'])} | {auc('cross')} | "
                     f"{_pm(rel['cross']['median_deg'])} | {'—' if gr is None else f'{gr:.0f} %'}"
                     f"{'' if gr is not None else ' (' + r.get('gap_reduction_reason', '') + ')'} |")
    lines += ["", f"{heading} Absolute pose (Table IV layout): % localized within 0.25 m, 2° / 0.5 m, 5° / 5 m, 10°", "",
              "| method | intra | cross |", "|---|---|---|"]
    for m, r in methods.items():
        if "absolute" in r:
            lines.append(f"| {m} | " + " | ".join(" / ".join(_pm(v) for v in r["absolute"][k].values())
                                                 for k in ("intra", "cross")) + " |")
    return lines


def report_markdown(report: dict) -> str:
    lines = [f"# icdc experiment — train on {', '.join(report['train_places'])}, test on {report['test_place']}", "",
             f"Run {report['started_utc']} on {report['machine']}, {report['stages_s']:.0f} s of stages "
             f"(this invocation {report['elapsed_s']:.0f} s); "
             f"{report['config']['seeds']} seed(s), mean ± std over seeds; benchmark poses: {report['bench_poses']}.", ""]
    lines += methods_tables(report["methods"])
    pairs = next((r["relative"]["cross"]["pairs"]["mean"] for r in report["methods"].values() if "relative" in r), 0)
    lines += ["", f"Cross-domain pairs per run: {pairs:.0f}. Figures: `cdf.png` (cross solid, intra dashed), "
              "`correspondences.png` (an iCDC training pair).", "",
              "## Training data", "", "| dataset | pairs | intra | cross |", "|---|---|---|---|"]
    for k, d in report["datasets"].items():
        lines.append(f"| {k} | {d['pairs']} | {d['intra']} | {d['cross']} |")
    lines += ["", "## Time", "", " · ".join(f"{k} {v:.0f}" for k, v in report["timings_s"].items()), ""]
    return "\n".join(lines)


def write_report(run_dir: Path, report: dict) -> None:
    """The experiment's report.json and report.md."""
    write_report_files(run_dir, report, report_markdown(report))


def write_report_files(run_dir: Path, report: dict, markdown: str) -> None:
    """``run_dir/report.json`` (``report``, numpy scalars as floats) and ``run_dir/report.md`` (``markdown``)."""
    atomic_write_text(Path(run_dir) / "report.json", json.dumps(report, indent=1, default=float) + "\n")
    atomic_write_text(Path(run_dir) / "report.md", markdown)
