"""The report's numbers and text: per-run benchmark summaries, mean ± spread over seeds, the paper's gap
reduction with its seed-by-seed values and significance, the method tables (shared with the main job) and
report.json / report.md.

Shapes (AUCs and recalls in percent): a run (one method, one seed) is ``{"relative": summarize_relative,
"absolute": summarize_absolute (truth retrieval), "absolute_global": summarize_absolute (global retrieval)}``;
a method is the mean-leaf aggregate of its runs (``mean_spread``) beside ``seeds`` (the runs themselves),
so per-trajectory-pair rows and recalls live in the seeds only."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from icdc_ros.experiment.config import FAMILY_DEFAULT
from icdc_ros.utils import atomic_write_text, display_paths

COUNT_KEYS = ("keypoints_mean", "matches_mean", "inliers_mean")
INTRA_GROUP = "intra (same trajectory)"


# --- per-run summaries ---------------------------------------------------------------------------
def _auc_percent(auc: dict) -> dict[str, float]:
    """results.json's ``auc`` (fractions keyed "5", "10", "20") → ``{"auc5": %, ...}``."""
    return {f"auc{k}": 100 * float(v) for k, v in auc.items()}


def _mean_or_none(xs: Iterable) -> float | None:
    xs = [float(x) for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def pair_counts(pairs: list[dict]) -> dict[str, float | None]:
    """Mean keypoints per image (each image once, by its name, when the pairs name them), and mean mutual
    matches and estimator inliers per pair; None where the benchmark did not record the count."""
    per_image: dict = {}
    for i, p in enumerate(pairs):
        for side in ("0", "1"):
            if p.get(f"keypoints{side}") is not None:
                per_image[p.get(f"name{side}", (i, side))] = p[f"keypoints{side}"]
    return {"keypoints_mean": _mean_or_none(per_image.values()),
            "matches_mean": _mean_or_none(p.get("matches") for p in pairs),
            "inliers_mean": _mean_or_none(p.get("inliers") for p in pairs)}


def summarize_relative(res: dict) -> dict:
    """results.json of the relative benchmark → ``{intra, cross: {auc5, auc10, auc20 (%), median_deg, pairs},
    per_trajectory_pair: [{reference, query, intra, pairs, median_deg, auc5, auc10, auc20}], keypoints_mean,
    matches_mean, inliers_mean}`` (the counts: ``pair_counts``)."""
    out: dict = {}
    for kind in ("intra", "cross"):
        t = res["table2"][kind]
        out[kind] = _auc_percent(t["auc"])
        out[kind]["median_deg"] = float(t["median_deg"])
        out[kind]["pairs"] = int(sum(p["pairs"] for p in res["trajectory_pairs"] if p["intra"] == (kind == "intra")))
    out["per_trajectory_pair"] = [{"reference": p["reference"], "query": p["query"], "intra": bool(p["intra"]),
                                   "pairs": int(p["pairs"]), "median_deg": float(p["median_deg"]),
                                   **_auc_percent(p["auc"])} for p in res["trajectory_pairs"]]
    out.update(pair_counts(res.get("pairs", [])))
    return out


def summarize_absolute(res: dict) -> dict:
    """results.json of the absolute benchmark → ``{intra, cross: {threshold: % localized}}`` (Table IV); for a
    global-retrieval run also ``recall_at``: per trajectory pair ``{reference, query, intra, "1", "5", "10"}``,
    the % of queries with a covisible map image among the top k retrieved (None: no query)."""
    t4 = res["failed_not_localized"]["table4"]
    keys = res["failed_not_localized"]["thresholds"]
    out: dict = {kind: {k: float(t4[kind][k]) for k in keys} for kind in ("intra", "cross")}
    if res.get("config", {}).get("retrieval") == "global":
        out["recall_at"] = [
            {"reference": r["reference"], "query": r["query"], "intra": r["reference"] == r["query"],
             **{k.removeprefix("recall@"): (None if v is None or not math.isfinite(v) else 100 * float(v))
                for k, v in r.items() if k.startswith("recall@")}}
            for r in res.get("retrieval_recall", [])]
    return out


# --- over seeds -----------------------------------------------------------------------------------
def _leaf(xs: list[float]) -> dict:
    a = np.asarray(xs, np.float64)
    return {"mean": float(np.mean(a)), "std": float(np.std(a)), "n": int(len(a))}


def _spread(values: list):
    present = [v for v in values if v is not None]  # a seed without the key (an older run) is left out
    if not present:
        return None
    if isinstance(present[0], dict):
        return {k: _spread([v.get(k) for v in present]) for k, x in present[0].items()
                if not isinstance(x, list) and k not in COUNT_KEYS}
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return _leaf(present)
    return present[0] if all(v == present[0] for v in present) else present  # labels (e.g. a keypoint rule)


def run_count(run: dict, key: str) -> float | None:
    """A count of ``COUNT_KEYS`` of one run: at the run's top level or in its relative summary."""
    v = run.get(key)
    return v if v is not None else (run.get("relative") or {}).get(key)


def mean_spread(values: list[dict]) -> dict:
    """Per-seed summaries → the same nested dict with ``{"mean", "std", "n"}`` leaves (std over seeds, ddof 0).
    Lists (per-trajectory-pair rows, recalls) stay per seed and are left out; ``COUNT_KEYS`` become plain
    numbers at the top level, the means over seeds (only when some seed has them)."""
    out = _spread(values)
    for k in COUNT_KEYS:
        xs = [run_count(v, k) for v in values]
        if any(x is not None for x in xs):
            out[k] = _mean_or_none(xs)
    return out


# --- gap reduction ---------------------------------------------------------------------------------
def _gap_value(intra_d: float, cross_d: float, cross_t: float, min_gap: float) -> tuple[float | None, str]:
    gap = intra_d - cross_d
    if gap < min_gap:
        return None, f"the default's intra − cross gap is {gap:.1f} AUC@20 points (< {min_gap:g})"
    return float(100 * (cross_t - cross_d) / gap), ""


def _mean(leaf) -> float:
    return float(leaf["mean"] if isinstance(leaf, dict) else leaf)


def gap_reduction(default: dict, trained: dict, min_gap: float = 5.0) -> tuple[float | None, str]:
    """The paper's gap reduction at AUC@20° in percent, from mean summaries; None + reason when the
    default's intra − cross gap is under ``min_gap`` points."""
    return _gap_value(_mean(default["relative"]["intra"]["auc20"]), _mean(default["relative"]["cross"]["auc20"]),
                      _mean(trained["relative"]["cross"]["auc20"]), min_gap)


def seed_values(r: dict, kind: str, metric: str = "auc20") -> list[float]:
    """One method's relative ``kind`` ``metric`` per seed (its ``seeds``; the aggregate as one seed without)."""
    if r.get("seeds"):
        return [float(s["relative"][kind][metric]) for s in r["seeds"]]
    return [_mean(r["relative"][kind][metric])]


def pooled_std(a: list[float], b: list[float]) -> float | None:
    """The pooled standard deviation of two samples (each with ddof 1); None below two degrees of freedom."""
    dof = len(a) + len(b) - 2
    if dof < 1:
        return None
    ss = sum(float(np.var(x, ddof=1)) * (len(x) - 1) for x in (a, b) if len(x) > 1)
    return math.sqrt(ss / dof)


def assign_gap_reductions(per_method: dict[str, dict], min_gap: float = 5.0) -> None:
    """For every benchmarked method (mean-leaf summaries with their ``family``, and ``seeds`` when there are
    several) against its family's default (``FAMILY_DEFAULT``), set:

    - ``gap_reduction_auc20`` / ``gap_reduction_reason``: the paper's formula on the means over seeds;
    - ``gap_reduction_auc20_seeds``: the formula seed by seed, seed i against the default's seed i when the
      default has at least as many seeds, else against the default's means (None for a seed whose default
      gap is under ``min_gap``); ``gap_reduction_auc20_std``: their std (ddof 0, as ``mean_spread``);
    - ``cross_auc20_difference`` (method − default, means over seeds), ``pooled_std_auc20`` (the two methods'
      cross AUC@20 over seeds, ``pooled_std``) and ``significant``: True only when the difference's magnitude
      exceeds twice the pooled std (None when there are too few seeds to pool: nothing was tested).

    The family's reference and methods whose reference did not run get None values and a reason."""
    for method, r in per_method.items():
        if "relative" not in r:
            continue
        ref = FAMILY_DEFAULT[r["family"]]
        r.update(gap_reduction_auc20_seeds=[], gap_reduction_auc20_std=None, cross_auc20_difference=None,
                 pooled_std_auc20=None, significant=None)
        if method == ref:
            r["gap_reduction_auc20"], r["gap_reduction_reason"] = None, "the family's reference"
            continue
        d = per_method.get(ref, {})
        if "relative" not in d:
            r["gap_reduction_auc20"], r["gap_reduction_reason"] = None, f"{ref} was not run"
            continue
        r["gap_reduction_auc20"], r["gap_reduction_reason"] = gap_reduction(d, r, min_gap)
        intra_d, cross_d, cross_t = seed_values(d, "intra"), seed_values(d, "cross"), seed_values(r, "cross")
        same_seed = len(intra_d) >= len(cross_t)
        seeds = [_gap_value(intra_d[i] if same_seed else float(np.mean(intra_d)),
                            cross_d[i] if same_seed else float(np.mean(cross_d)), c, min_gap)[0]
                 for i, c in enumerate(cross_t)]
        known = [v for v in seeds if v is not None]
        diff = float(np.mean(cross_t) - np.mean(cross_d))
        pooled = pooled_std(cross_t, cross_d)
        r.update(gap_reduction_auc20_seeds=seeds, gap_reduction_auc20_std=float(np.std(known)) if known else None,
                 cross_auc20_difference=diff, pooled_std_auc20=pooled,
                 significant=None if pooled is None else bool(abs(diff) > 2 * pooled))


# --- grouping per trajectory and domain ------------------------------------------------------------
def domain_of(trajectory: str) -> str:
    """The domain of a trajectory named ``<place>_<domain>`` (the name itself without a place prefix)."""
    return trajectory.split("_", 1)[1] if "_" in trajectory else trajectory


def domain_pair(reference: str, query: str) -> str:
    """The unordered domain pair of a trajectory pair ("night↔sunny"), or ``INTRA_GROUP`` when R = Q."""
    if reference == query:
        return INTRA_GROUP
    return "↔".join(sorted((domain_of(reference), domain_of(query))))


def group_means(rows: list[dict], key: Callable[[dict], str | None], value: str) -> dict[str, float]:
    """Mean of ``value`` over the rows of each group ``key(row)`` (rows keyed None are left out)."""
    groups: dict[str, list[float]] = {}
    for x in rows:
        g = key(x)
        if g is not None:
            groups.setdefault(g, []).append(float(x[value]))
    return {g: float(np.mean(v)) for g, v in groups.items()}


def seed_runs(r: dict) -> list[dict]:
    """A method's per-seed runs that carry per-trajectory-pair rows (``seeds``; the method itself without)."""
    runs = r.get("seeds") or [r]
    return [s for s in runs if (s.get("relative") or {}).get("per_trajectory_pair")]


def _over_seeds(runs: list[dict], per_run: Callable[[list[dict]], dict[str, float]]) -> dict[str, dict]:
    """``per_run(rows)`` of every seed → group → mean-leaf over the seeds that have the group."""
    vals: dict[str, list[float]] = {}
    for s in runs:
        for g, v in per_run(s["relative"]["per_trajectory_pair"]).items():
            vals.setdefault(g, []).append(v)
    return {g: _leaf(v) for g, v in vals.items()}


def table3_cells(rows: list[dict]) -> dict[str, float]:
    """Table III of one run: ``"<R> cross"`` = mean over queries Q ≠ R of the pair medians, ``"<R> intra"`` the
    R = Q median, and ``"ALL cross"`` / ``"ALL intra"`` the means over reference trajectories."""
    cells = {}
    for kind, sel in (("cross", False), ("intra", True)):
        by_ref = group_means([x for x in rows if x["intra"] == sel], lambda x: x["reference"], "median_deg")
        cells.update({f"{ref} {kind}": v for ref, v in by_ref.items()})
        if by_ref:
            cells[f"ALL {kind}"] = float(np.mean(list(by_ref.values())))
    return cells


def domain_cells(rows: list[dict]) -> dict[str, float]:
    """Per domain pair of one run: ``"<pair> median"`` (mean of the pair medians) and ``"<pair> auc20"``."""
    key = lambda x: domain_pair(x["reference"], x["query"])  # noqa: E731
    return ({f"{g} median": v for g, v in group_means(rows, key, "median_deg").items()}
            | {f"{g} auc20": v for g, v in group_means(rows, key, "auc20").items()})


# --- markdown ----------------------------------------------------------------------------------------
def _pm(leaf, fmt: str = "{:.1f}") -> str:
    """A number, or a ``{"mean", "std", "n"}`` leaf as mean ± std (mean alone for one run); a dash for None."""
    if leaf is None:
        return "—"
    if not isinstance(leaf, dict):
        return fmt.format(leaf)
    if leaf["n"] > 1:
        return (fmt + " ± " + fmt).format(leaf["mean"], leaf["std"])
    return fmt.format(leaf["mean"])


def _table(head: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows]


def _gap_text(r: dict) -> str:
    """Gap reduction at AUC@20 as mean ± std over seeds, each seed's value, significance mark (*)."""
    gr = r.get("gap_reduction_auc20")
    if gr is None:
        return f"— ({r.get('gap_reduction_reason', '')})"
    seeds = [v for v in r.get("gap_reduction_auc20_seeds") or [] if v is not None]
    std = r.get("gap_reduction_auc20_std")
    text = f"{gr:.0f}" + (f" ± {std:.0f}" if std is not None and len(seeds) > 1 else "") + " %"
    return text + (" *" if r.get("significant") else "")


def _ran(methods: dict[str, dict]) -> dict[str, dict]:
    return {m: r for m, r in methods.items() if "unavailable" not in r and "relative" in r}


def relative_table(methods: dict[str, dict], heading: str) -> list[str]:
    cols = ["method"] + [f"{k} {c}" for k in ("intra", "cross")
                         for c in ("AUC@5", "AUC@10", "AUC@20", "median °")] + ["gap reduction @20°"]
    rows = []
    for m, r in methods.items():
        if "unavailable" in r or "relative" not in r:
            rows.append([m] + ["—"] * 8 + [f"unavailable: {r.get('unavailable', 'not benchmarked')}"])
            continue
        rel = r["relative"]
        rows.append([m] + [_pm(rel[k][c]) for k in ("intra", "cross") for c in ("auc5", "auc10", "auc20", "median_deg")]
                    + [_gap_text(r)])
    return [f"{heading} Relative pose (Table II layout): AUC in %, median error in ° (mean over trajectory pairs)", ""] \
        + _table(cols, rows) + ["", "`*`: significant (|Δ cross AUC@20| to the default > 2 × the seeds' pooled std)."]


def table3(ran: dict[str, dict], heading: str) -> list[str]:
    """Table III layout: per reference trajectory, the mean over query trajectories of the pair medians."""
    refs = sorted({x["reference"] for r in ran.values() for s in seed_runs(r) for x in s["relative"]["per_trajectory_pair"]})
    if not refs:
        return []
    per = {m: _over_seeds(seed_runs(r), table3_cells) for m, r in ran.items() if seed_runs(r)}
    rows = [[f"{m} ({kind})"] + [_pm(per[m].get(f"{ref} {kind}")) for ref in refs + ["ALL"]]
            for m in per for kind in ("cross", "intra")]
    return [f"{heading} Relative pose per reference trajectory (Table III layout): median error °, mean over query "
            "trajectories (cross: Q ≠ R; intra: Q = R); mean ± std over seeds", ""] + _table(["method"] + refs + ["ALL"], rows)


def domain_table(ran: dict[str, dict], heading: str) -> list[str]:
    """Rows = domain pairs (each trajectory named ``<place>_<domain>``), per method median ° / AUC@20 %."""
    groups = sorted({domain_pair(x["reference"], x["query"]) for r in ran.values() for s in seed_runs(r)
                     for x in s["relative"]["per_trajectory_pair"]}, key=lambda g: (g == INTRA_GROUP, g))
    if not groups:
        return []
    per = {m: _over_seeds(seed_runs(r), domain_cells) for m, r in ran.items() if seed_runs(r)}
    rows = [[g] + [f"{_pm(per[m].get(f'{g} median'))} / {_pm(per[m].get(f'{g} auc20'))}" for m in per] for g in groups]
    return [f"{heading} Relative pose per domain pair: median error ° / AUC@20 % (mean over the trajectory pairs of "
            "the domain pair, both directions; mean ± std over seeds); figure `cdf_domains.png`", ""] \
        + _table(["domain pair"] + list(per), rows)


def absolute_tables(ran: dict[str, dict], heading: str) -> list[str]:
    head = "% localized within 0.25 m, 2° / 0.5 m, 5° / 5 m, 10°"
    out = []
    for key, label in (("absolute_global", "global retrieval (headline)"), ("absolute", "truth retrieval (oracle)")):
        rows = [[m] + [" / ".join(_pm(v) for v in r[key][k].values()) for k in ("intra", "cross")]
                for m, r in ran.items() if r.get(key)]
        if rows:
            out += [f"{heading} Absolute pose (Table IV layout), {label}: {head}", ""] \
                + _table(["method", "intra", "cross"], rows) + [""]
    return out


def recall_table(ran: dict[str, dict], heading: str) -> list[str]:
    """Global retrieval's recall@1/5/10 per trajectory pair (seed 0); one column when every method agrees."""
    per = {}
    for m, r in ran.items():
        s = (r.get("seeds") or [r])[0]
        rows = (s.get("absolute_global") or {}).get("recall_at")
        if rows:
            per[m] = {(x["reference"], x["query"]): " / ".join(_pm(x.get(k), "{:.0f}") for k in ("1", "5", "10"))
                      for x in rows}
    if not per:
        return []
    pairs = sorted({p for v in per.values() for p in v})
    same = all(v == next(iter(per.values())) for v in per.values())
    cols = ["every method"] if same else list(per)
    rows = [[f"{a} → {b}"] + [per[m].get((a, b), "—") for m in (list(per)[:1] if same else per)] for a, b in pairs]
    return [f"{heading} Global retrieval recall @1 / @5 / @10 in % (a covisible map image among the top k; seed 0)",
            ""] + _table(["reference → query"] + cols, rows) + [""]


def counts_table(ran: dict[str, dict], heading: str) -> list[str]:
    rows = [[m, _pm(r.get("keypoints_mean"), "{:.0f}"), _pm(r.get("matches_mean"), "{:.0f}"),
             _pm(r.get("inliers_mean"), "{:.0f}"), str(r.get("keypoint_rule", "—"))] for m, r in ran.items()]
    return [f"{heading} Keypoints, matches and inliers (relative benchmark, means over images / pairs and seeds)", ""] \
        + _table(["method", "keypoints / image", "mutual matches / pair", "inliers / pair", "keypoint rule"], rows) + [""]


def training_table(methods: dict[str, dict], heading: str) -> list[str]:
    keys = ("steps", "batch", "crop", "lr", "pairs_seen")
    rows = [[m] + [_pm(t.get(k), "{:g}") for k in keys] for m, r in methods.items() if (t := r.get("training"))]
    return ([f"{heading} Training", ""] + _table(["method", *keys], rows) + [""]) if rows else []


def gap_table(ran: dict[str, dict], heading: str) -> list[str]:
    """Per trained method: gap reduction at AUC@20 mean ± std, each seed's value, and its significance."""
    rows = []
    for m, r in ran.items():
        if r.get("gap_reduction_auc20") is None and r.get("gap_reduction_reason") == "the family's reference":
            continue
        if "gap_reduction_auc20" not in r:
            continue
        seeds = ", ".join("—" if v is None else f"{v:.0f}" for v in r.get("gap_reduction_auc20_seeds") or [])
        sig = r.get("significant")
        rows.append([m, _gap_text(r).removesuffix(" *"), seeds or "—", _pm(r.get("cross_auc20_difference")),
                     _pm(None if r.get("pooled_std_auc20") is None else 2 * r["pooled_std_auc20"]),
                     "—" if sig is None else ("yes" if sig else "no")])
    if not rows:
        return []
    return [f"{heading} Gap reduction at AUC@20 per trained method (against its family's default)", ""] \
        + _table(["method", "mean ± std over seeds", "per seed %", "Δ cross AUC@20", "2 × pooled std", "significant"],
                 rows) + [""]


def methods_tables(methods: dict[str, dict], heading: str = "##") -> list[str]:
    """Markdown lines of the method tables for per-method summaries, plain numbers or mean-leaf ones (the
    experiment's and the main job's): Table II (relative, with the gap reduction), Table III (per reference
    trajectory), per domain pair, Table IV (global and truth retrieval), retrieval recall, keypoints / matches /
    inliers, training, gap reduction per seed. Tables whose numbers a report lacks are left out."""
    ran = _ran(methods)
    lines = relative_table(methods, heading) + [""]
    lines += gap_table(ran, heading)
    for part in (table3(ran, heading), domain_table(ran, heading)):
        lines += part + ([""] if part else [])
    lines += absolute_tables(ran, heading) + recall_table(ran, heading) + counts_table(ran, heading)
    lines += training_table(methods, heading)
    return lines[:-1] if lines and lines[-1] == "" else lines


def report_markdown(report: dict) -> str:
    lines = [f"# icdc experiment — train on {', '.join(report['train_places'])}, test on {report['test_place']}", "",
             f"Run {report['started_utc']} on {report['machine']}, {report['stages_s']:.0f} s of stages "
             f"(this invocation {report['elapsed_s']:.0f} s); "
             f"{report['config']['seeds']} seed(s), mean ± std over seeds; benchmark poses: {report['bench_poses']}.", ""]
    if not report.get("complete", True):
        lines += ["**Incomplete run** (the report of the stages finished so far; `--resume` completes it): "
                  + "; ".join([f"{m} over {k}" for m, k in report.get("partial", {}).items()]
                              + [f"{m} pending" for m in report.get("pending", [])]) + ".", ""]
    lines += methods_tables(report["methods"])
    pairs = next((_mean(r["relative"]["cross"]["pairs"]) for r in _ran(report["methods"]).values()), 0)
    lines += ["", f"Cross-domain pairs per run: {pairs:.0f}.", "",
              "![CDF](cdf.png)", "", "`cdf.png`: relative-pose error CDF per method (seed 0), cross solid, intra dashed.",
              "", "![CDF per domain pair](cdf_domains.png)", "",
              "`cdf_domains.png`: the same per domain pair, one line per method (seed 0).", "",
              "`correspondences.png`: an iCDC training pair.", "",
              "## Training data", "", "| dataset | pairs | intra | cross |", "|---|---|---|---|"]
    for k, d in report["datasets"].items():
        lines.append(f"| {k} | {d['pairs']} | {d['intra']} | {d['cross']} |")
    lines += ["", "## Time", "", " · ".join(f"{k} {v:.0f}" for k, v in report["timings_s"].items()), ""]
    return "\n".join(lines)


def write_report(run_dir: Path, report: dict) -> None:
    """The experiment's report.json and report.md (paths as :func:`~icdc_ros.utils.display_path` shows them)."""
    report = display_paths(report, run_dir)
    write_report_files(run_dir, report, report_markdown(report))


def write_report_files(run_dir: Path, report: dict, markdown: str) -> None:
    """``run_dir/report.json`` (``report``, numpy scalars as floats) and ``run_dir/report.md`` (``markdown``).
    Callers pass ``report`` through :func:`~icdc_ros.utils.display_paths` first, so that the markdown built from
    it holds no absolute paths either (``write_report``, ``pipeline.main_report.write_report``)."""
    atomic_write_text(Path(run_dir) / "report.json", json.dumps(report, indent=1, default=float) + "\n")
    atomic_write_text(Path(run_dir) / "report.md", markdown)
