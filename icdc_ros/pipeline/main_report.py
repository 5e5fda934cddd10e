"""The main job's report: report.md (the online graph's summary, this run's method tables, the cached
experiment's table labelled as such, the bag summaries) and report.json."""
from __future__ import annotations

import json
from pathlib import Path

from icdc_ros.experiment.report import methods_tables, write_report_files
from icdc_ros.utils import display_paths


def _f(x, fmt="{:.1f}") -> str:
    """``x`` formatted, or a dash for a missing number."""
    return "—" if x is None else fmt.format(x)


def online_lines(on: dict) -> list[str]:
    """The online graph's summary (report.json ``online.summary``, full timeline there) in a few lines."""
    if "error" in on:
        return [f"**The online graph failed**: {on['error']}"]
    st, pl, d, c, t = (on.get(k, {}) for k in ("stages", "player", "depth", "correspondences", "training"))
    lines = [f"- {on.get('end_reason', '')} in {on.get('graph_wall_s', 0):.0f} s: "
             + ", ".join(f"{k.removesuffix('_s')} {v:.0f} s" for k, v in st.items() if k != "graph_s"),
             f"- played {pl.get('frames_played')} frames ({pl.get('messages')} messages); rendered {d.get('rendered')} "
             f"depth maps at scale {d.get('render_scale')} ({_f(d.get('latency_ms_median'), '{:.0f}')} ms median)",
             f"- {c.get('pairs')} correspondence pairs ({c.get('intra')} intra, {c.get('cross')} cross), "
             f"{100 * (c.get('mean_valid_ratio') or 0):.1f} % of depth pixels kept by the loop/depth tests",
             f"- {t.get('steps')} training steps ({_f(t.get('s_per_step'), '{:.1f}')} s each), held-out loss "
             f"{_f(t.get('held_out_loss_first'), '{:.4f}')} → {_f(t.get('held_out_loss_last'), '{:.4f}')}"]
    loc = on.get("localization") or {}
    for r in loc.get("per_network", []):
        lines.append(f"- localizer on {loc.get('query_trajectory')} with step {r.get('step')} ({r.get('network')}): "
                     f"{r.get('localized')}/{r.get('queries')} localized, median error "
                     f"{_f(r.get('median_position_error_m'), '{:.2f}')} m / {_f(r.get('median_rotation_error_deg'), '{:.1f}')}°")
    return lines


def report_markdown(run_dir: Path, report: dict) -> str:
    """report.md of a main-job run (the figures that ``run_dir`` holds are linked)."""
    L = [f"# icdc_ros main job — {report['name']}", "",
         f"Run {report['started_utc']} on {report['machine']}, commit `{report['commit']}`, "
         f"{report['elapsed_s']:.0f} s end to end ({', '.join(f'{k} {v:.0f} s' for k, v in report['timings_s'].items())}).",
         "", "## What ran", "",
         f"Train on {', '.join(report['train_places'])}, test on {report['test_place']} (its trajectories unseen in "
         "training). In one process and one executor: `bag_player` (refined poses) → `depth_renderer` (NeRF blocks) → "
         "`correspondence_generator` (α = 2 px, β = 15 cm) → `extractor_trainer` (R2D2 from the official weights), "
         f"while `localizer` localized `{report.get('query', '—')}` and followed the trainer's checkpoints; then the "
         "relative and absolute benchmarks of `r2d2_default` and the freshly trained `r2d2_icdc` on the test place"
         + (f" — on each test trajectory's first {report['bench_frames']} frames (`--bench-frames`, the budget's "
            "subset; `icdc experiment` benchmarks every frame)." if report.get("bench_frames") else "."), ""]
    on = (report.get("online") or {}).get("summary")
    if on:
        L += ["## Online graph", ""] + online_lines(on) + [""]
    L += ["## This run", ""] + methods_tables(report["methods"], "###")
    L += ["", "![CDF](cdf.png)", "", "Cross-domain pairs solid, intra-domain dashed.", ""]
    if (run_dir / "cdf_domains.png").is_file():
        L += ["![CDF per domain pair](cdf_domains.png)", "", "The same per domain pair, one line per method.", ""]
    for png, cap in (("correspondences.png", "an iCDC correspondence pair written by the online graph"),):
        if (run_dir / png).is_file():
            L += [f"![{cap}]({png})", "", cap, ""]
    for png in sorted(p.name for p in run_dir.glob("online/depth_*.png")):
        L += [f"![depth](online/{png})", ""]
    exp = report.get("experiment")
    L += ["## All methods — cached `icdc experiment` results (not this run)", ""]
    if exp:
        L += [f"From `{exp['path']}`: `{exp['command']}` run {exp['started_utc']} on {exp['machine']} "
              f"({exp['seeds']} seed(s), mean ± std).", ""]
        L += methods_tables(exp["methods"], "###")
    else:
        L.append(report.get("experiment_missing", "no cached experiment results"))
    L += ["", "## Trajectories", "", "| bag | trajectory | domain | frames | distance m | GNSS anchors | pose err median m |",
          "|---|---|---|---|---|---|---|"]
    for b in report["bags"]:
        d = b["domain"]
        dom = " / ".join(str(d[k]) for k in ("domain", "season", "daytime", "weather") if k in d) or "—"
        anchors = f"{100 * b['anchor_fraction']:.0f} %" if b["anchor_fraction"] is not None else "—"
        L.append(f"| {Path(b['bag']).name} | {b['trajectory']} | {dom} | {b['frames']} | {b['distance_m']:.1f} | "
                 f"{anchors} | {_f(b['pose_error_median_m'], '{:.2f}')} |")
    L += ["", "![overview](overview.png)", ""]
    return "\n".join(L) + "\n"


def write_report(run_dir: Path, report: dict) -> None:
    """The main job's report.json and report.md (paths as :func:`~icdc_ros.utils.display_path` shows them)."""
    report = display_paths(report, run_dir)
    write_report_files(run_dir, report, report_markdown(run_dir, report))


def cached_experiment(path: Path, repo: Path) -> tuple[dict | None, str]:
    """The cached `icdc experiment` report at ``path`` as the main report shows it, or None and why not."""
    if not path.is_file():
        return None, f"no cached experiment results at {path}: run `icdc experiment --bags bags --out <dir>`"
    rep = json.loads(path.read_text())
    c = rep["config"]
    cmd = (f"icdc experiment --bags {' '.join(sorted({str(Path(b).parent.parent) for bs in rep['places'].values() for b in bs}))}"
           f" --seeds {c['seeds']} --r2d2-steps {c['r2d2_steps']} --silk-steps {c['silk_steps']}")
    return {"path": str(path.relative_to(repo) if path.is_relative_to(repo) else path), "command": cmd,
            "started_utc": rep["started_utc"], "machine": rep["machine"], "seeds": c["seeds"],
            "methods": rep["methods"], "test_place": rep["test_place"]}, ""


def plain(r: dict) -> dict:
    """Collapse single-run ``{"mean", "std", "n"}`` leaves to their value."""
    if isinstance(r, dict):
        if set(r) == {"mean", "std", "n"}:
            return r["mean"]
        return {k: plain(v) for k, v in r.items()}
    return r
