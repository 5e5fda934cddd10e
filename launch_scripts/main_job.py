#!/usr/bin/env python3
"""The main job (`make demo`): the paper's pipeline on the sample bags (or any bags), in one process,
reported under ``runs/<name>/`` (linked as ``runs/latest``).

1. Every bag is summarised offline (frames, distance, GNSS-anchor share, domains, pose error vs truth);
   places are split as the paper: train on every place but one, test on the last (``--test-place``).
2. Refined maps of the training places (``icdc refine-map``; their poses.txt is what ``bag_player``
   publishes as ``camera/pose``) and the NeRF blocks of every training trajectory: loaded from
   ``--nerf`` (default ``<bags>/nerf``, the committed sample's blocks, provenance-checked against the
   bags), trained here with ``--nerf-minutes`` per block when missing.
3. The online graph (``launch_scripts/pipeline.py``), one process, one executor: ``bag_player`` →
   ``depth_renderer`` → ``correspondence_generator`` → ``extractor_trainer`` (R2D2 fine-tuned from the
   official weights on the iCDC correspondences), while ``localizer`` localizes a query trajectory of the
   test place and follows the trainer's checkpoints.
4. The relative and absolute benchmark of ``r2d2_default`` and the freshly trained ``r2d2_icdc`` on the
   test place (``icdc_ros.experiment.evaluate_method``, the experiment's code path).
5. ``report.md`` / ``report.json`` / figures; the full method table of ``icdc experiment`` is shown from
   its cached results (``--experiment-report``), labelled with their date and command, never as this run's.

Without the official R2D2 weights (``--r2d2-weights``, ``$ICDC_R2D2_WEIGHTS`` or ../shared/data/r2d2/) every
R2D2 method is marked unavailable with the reason (the fine-tuning starts from them), and the report holds the
bag summaries and the cached experiment table only.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
# The main job owns the machine: every core for torch (the NeRF code defaults to one thread, right only when
# other jobs share the cores). Measured on the idle 2-core machine, 2 threads vs 1: NeRF render 0.5 vs 0.9 s
# per 50×25 frame, R2D2 extraction 0.7 vs 1.4 s per 200×100 frame, a training step 3.6 vs 6.6 s (4 × 128²).
os.environ.setdefault("ICDC_TORCH_THREADS", str(os.cpu_count() or 1))

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from icdc_ros.data import bagio  # noqa: E402
from icdc_ros.data.player import find_bags  # noqa: E402
from icdc_ros.data.summary import plot_overview, summaries_to_json, summarize_bag  # noqa: E402
from icdc_ros.experiment import (Experiment, ExperimentConfig, assign_gap_reductions, mean_spread,  # noqa: E402
                                 methods_tables, plot_dataset_pair, plot_methods_cdf)
from icdc_ros.utils import InputError, atomic_write_text, cpu_model, logger, setup_logging  # noqa: E402

EXPERIMENT_REPORT = REPO / "bench" / "experiment" / "report.json"


def git_commit() -> str:
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                              timeout=10).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def machine() -> str:
    return f"{cpu_model()}, {os.cpu_count()} cores"


def _f(x, fmt="{:.1f}") -> str:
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


def write_report(run_dir: Path, report: dict) -> None:
    L = [f"# icdc_ros main job — {report['name']}", "",
         f"Run {report['started_utc']} on {report['machine']}, commit `{report['commit']}`, "
         f"{report['elapsed_s']:.0f} s end to end ({', '.join(f'{k} {v:.0f} s' for k, v in report['timings_s'].items())}).",
         "", "## What ran", "",
         f"Train on {', '.join(report['train_places'])}, test on {report['test_place']} (its trajectories unseen in "
         "training). In one process and one executor: `bag_player` (refined poses) → `depth_renderer` (NeRF blocks) → "
         "`correspondence_generator` (α = 2 px, β = 15 cm) → `extractor_trainer` (R2D2 from the official weights), "
         f"while `localizer` localized `{report.get('query', '—')}` and followed the trainer's checkpoints; then the "
         "relative and absolute benchmarks of `r2d2_default` and the freshly trained `r2d2_icdc` on the test place.", ""]
    on = (report.get("online") or {}).get("summary")
    if on:
        L += ["## Online graph", ""] + online_lines(on) + [""]
    L += ["## This run", ""] + methods_tables(report["methods"], "###")
    L += ["", "![CDF](cdf.png)", "", "Cross-domain pairs solid, intra-domain dashed.", ""]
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
    atomic_write_text(run_dir / "report.md", "\n".join(L) + "\n")
    atomic_write_text(run_dir / "report.json", json.dumps(report, indent=1, default=float) + "\n")


def cached_experiment(path: Path) -> tuple[dict | None, str]:
    if not path.is_file():
        return None, f"no cached experiment results at {path}: run `icdc experiment --bags bags --out <dir>`"
    rep = json.loads(path.read_text())
    c = rep["config"]
    cmd = (f"icdc experiment --bags {' '.join(sorted({str(Path(b).parent.parent) for bs in rep['places'].values() for b in bs}))}"
           f" --seeds {c['seeds']} --r2d2-steps {c['r2d2_steps']} --silk-steps {c['silk_steps']}")
    return {"path": str(path.relative_to(REPO) if path.is_relative_to(REPO) else path), "command": cmd,
            "started_utc": rep["started_utc"], "machine": rep["machine"], "seeds": c["seeds"],
            "methods": rep["methods"], "test_place": rep["test_place"]}, ""


def main(argv: list[str] | None = None) -> int:
    from launch_scripts.pipeline import OnlineConfig, run_online_graph

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bags", type=Path, default=REPO / "bags", help="bag directory (searched recursively)")
    ap.add_argument("--runs", type=Path, default=REPO / "runs", help="where run directories go")
    ap.add_argument("--name", default=None, help="run name (default main_<UTC time>)")
    ap.add_argument("--test-place", default=None, help="held-out place (default: the last one)")
    ap.add_argument("--query", default=None, help="query trajectory of the test place for the localizer "
                                                  "(default: its second trajectory)")
    ap.add_argument("--r2d2-weights", type=Path, default=None, help="official r2d2_WASF_N16.pt")
    ap.add_argument("--nerf", type=Path, default=None, help="NeRF root ROOT/<place>/<traj>/ (default <bags>/nerf)")
    ap.add_argument("--nerf-minutes", type=float, default=0.5, help="per block, for blocks missing under --nerf")
    ap.add_argument("--nerf-config", default="", help="JSON NerfConfig overrides for blocks trained here")
    ap.add_argument("--online-config", default="", help="JSON OnlineConfig overrides, e.g. '{\"train_steps\": 100}'")
    ap.add_argument("--max-keypoints", type=int, default=1024)
    ap.add_argument("--r2d2-options", default='{"min_size": 64}', help="JSON R2D2 pyramid options")
    ap.add_argument("--experiment-report", type=Path, default=EXPERIMENT_REPORT,
                    help="cached `icdc experiment` report.json shown as the full method table")
    args = ap.parse_args(argv)
    setup_logging()
    t0 = time.time()
    started = datetime.now(timezone.utc)
    name = args.name or f"main_{started.strftime('%Y%m%d_%H%M%S')}"
    bags, errors = find_bags([args.bags])
    for e in errors:
        logger.error("%s", e)
    if not bags:
        logger.error("no bags under %s (regenerate the sample with `make sample`)", args.bags)
        return 2
    run_dir = args.runs / name
    if run_dir.exists():
        logger.error("run directory %s exists: choose another --name (reports are never overwritten)", run_dir)
        return 2
    try:
        r2d2_options = json.loads(args.r2d2_options)
        online_over = json.loads(args.online_config) if args.online_config else {}
        nerf_config = json.loads(args.nerf_config) if args.nerf_config else {}
        cfg = ExperimentConfig(methods=("r2d2_default", "r2d2_icdc"), seeds=1, test_place=args.test_place,
                               r2d2_weights=str(args.r2d2_weights) if args.r2d2_weights else None,
                               nerf_root=str(args.nerf) if args.nerf else None, nerf_minutes=args.nerf_minutes,
                               nerf_config=nerf_config, max_keypoints=args.max_keypoints, r2d2_options=r2d2_options)
        run_dir.mkdir(parents=True)
        exp = Experiment(bags, run_dir, cfg, args.bags if args.bags.is_dir() else None)
        ocfg = OnlineConfig(**{"max_keypoints": args.max_keypoints, "r2d2_options": r2d2_options,
                               "torch_threads": int(os.environ["ICDC_TORCH_THREADS"]), **online_over})
    except (InputError, TypeError, json.JSONDecodeError) as exc:
        logger.error("%s", exc)
        return 2
    logger.info("main job %s: %d bags, train on %s, test on %s", name, len(bags), exp.train_places, exp.test_place)
    summaries, arrays = zip(*(summarize_bag(b) for b in bags))
    plot_overview(list(summaries), list(arrays), run_dir / "overview.png")
    report = {"name": name, "started_utc": started.isoformat(timespec="seconds"), "commit": git_commit(),
              "machine": machine(), "train_places": exp.train_places, "test_place": exp.test_place,
              "bags": summaries_to_json(list(summaries)), "timings_s": {}}
    timings = report["timings_s"]

    def stage(key, fn, *a, **k):
        s = time.time()
        out = fn(*a, **k)
        timings[key] = timings.get(key, 0.0) + time.time() - s
        return out

    test_bags = exp.places[exp.test_place]
    query = args.query or bagio.bag_trajectory(test_bags[min(1, len(test_bags) - 1)])
    query_bag = next((b for b in test_bags if bagio.bag_trajectory(b) == query), None)
    if query_bag is None:
        logger.error("--query %s is not a trajectory of the test place %s", query, exp.test_place)
        return 2
    report["query"] = query
    train_bags = [b for p in exp.train_places for b in exp.places[p]]
    methods: dict[str, dict] = {m: {"unavailable": why} for m, why in exp.unavailable.items() if m.startswith("r2d2")}
    ok = True
    if "r2d2_default" in methods:
        logger.warning("%s", methods["r2d2_default"]["unavailable"])
    else:
        poses = [stage("maps_s", exp.map_dir, p) / "joint" / "poses.txt" for p in exp.train_places]
        nerf_dir_for = {}
        for p in exp.train_places:
            nd = stage("nerf_s", exp.nerf_dir, p)
            nerf_dir_for.update({bagio.bag_trajectory(b): nd for b in exp.places[p]})
        map_bags = [b for b in test_bags if b != query_bag]
        try:
            online = stage("online_graph_s", run_online_graph, train_bags, query_bag, map_bags, nerf_dir_for, poses,
                           run_dir / "online", exp.weights, ocfg)
        except Exception as exc:  # the report says why instead of dying without one
            logger.exception("online graph failed")
            online, ok = {"error": f"{type(exc).__name__}: {exc}"}, False
        report["online"] = {"summary": {k: v for k, v in online.items() if k not in ("config", "inputs")},
                            "config": online.get("config"), "inputs": online.get("inputs")}
        ckpt = online.get("checkpoint")
        poses_for_bench = "truth" if exp.bench_poses == "truth" else str(exp.map_dir(exp.test_place) / "joint")
        from icdc_ros.experiment import evaluate_method

        for m, w in (("r2d2_default", exp.weights), ("r2d2_icdc", ckpt)):
            if w is None:
                methods[m] = {"unavailable": "the online graph wrote no checkpoint (see online.summary)"}
                ok = False
                continue
            run = stage("benchmark_s", evaluate_method, m, "r2d2", w, test_bags, poses_for_bench,
                        run_dir / "bench" / m / "seed0", 0, args.max_keypoints, r2d2_options)
            methods[m] = {**mean_spread([run]), "family": "r2d2", "weights": str(w)}
        assign_gap_reductions(methods)
        plot_methods_cdf({m: run_dir / "bench" / m / "seed0" / "relative" / "results.json" for m in methods
                          if "relative" in methods[m]}, run_dir / "cdf.png", f"relative pose on {exp.test_place}")
        if (run_dir / "online" / "correspondences").is_dir():
            plot_dataset_pair(run_dir / "online" / "correspondences", run_dir / "correspondences.png")
    # the report's methods as plain numbers (report.json: relative.intra/cross auc5/10/20, median_deg; absolute)
    report["methods"] = {m: _plain(r) for m, r in methods.items()}
    report["experiment"], missing = cached_experiment(args.experiment_report)
    if missing:
        report["experiment_missing"] = missing
    report["elapsed_s"] = time.time() - t0
    write_report(run_dir, report)
    latest = args.runs / "latest"
    tmp_link = args.runs / f".latest-{os.getpid()}"
    tmp_link.symlink_to(name)
    os.replace(tmp_link, latest)
    logger.info("report: %s (%.0f s)", run_dir / "report.md", report["elapsed_s"])
    return 0 if ok else 1


def _plain(r: dict) -> dict:
    """Collapse single-run ``{"mean", "std", "n"}`` leaves to their value."""
    if isinstance(r, dict):
        if set(r) == {"mean", "std", "n"}:
            return r["mean"]
        return {k: _plain(v) for k, v in r.items()}
    return r


if __name__ == "__main__":
    sys.exit(main())
