"""The main job's stages on a bag directory (the launch script ``launch_scripts/main_job.py`` parses the
command line and hands in the online graph's runner, which needs ROS): bag summaries, the training places'
maps and NeRF blocks (the experiment's stages), the online graph, the relative and absolute benchmarks of
the official and the freshly trained R2D2 on the test place, and the report (``main_report``)."""
from __future__ import annotations

import json
import os
import subprocess
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

from icdc_ros.data import bagio
from icdc_ros.data.player import find_bags
from icdc_ros.data.summary import plot_overview, summaries_to_json, summarize_bag
from icdc_ros.experiment.config import ExperimentConfig
from icdc_ros.experiment.orchestrate import Experiment, evaluate_method, training_of
from icdc_ros.experiment.plots import plot_dataset_pair, plot_run_cdf
from icdc_ros.experiment.report import assign_gap_reductions, mean_spread
from icdc_ros.pipeline.config import OnlineConfig
from icdc_ros.pipeline.main_report import cached_experiment, plain, write_report
from icdc_ros.utils import InputError, cpu_model, logger


@dataclass
class MainJobOptions:
    """The main job's command line (``launch_scripts/main_job.py --help`` says what each one is)."""

    bags: Path
    runs: Path
    experiment_report: Path
    name: str | None = None
    test_place: str | None = None
    query: str | None = None
    r2d2_weights: Path | None = None
    nerf: Path | None = None
    nerf_minutes: float = 0.5
    nerf_config: str = ""                  # JSON NerfConfig overrides
    online_config: str = ""                # JSON OnlineConfig overrides
    max_keypoints: int = 512               # per image (the sample's calibrated k, bench/RESULTS_sample.md)
    keypoint_rule: str = "top-k"           # the benchmarks' rule (features.registry.KEYPOINT_RULES)
    r2d2_options: str = '{"min_size": 64}'  # JSON
    bench_frames: int = 0                  # benchmark each test trajectory's first N frames (0: all)
    view: dict = field(default_factory=dict)  # live-view OnlineConfig keys (view, view_port, view_record)


def git_commit(repo: Path) -> str:
    """The short commit of ``repo`` (``unknown`` outside a git checkout)."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=repo, capture_output=True, text=True,
                              timeout=10).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def machine() -> str:
    """The CPU model and core count, for the report."""
    return f"{cpu_model()}, {os.cpu_count()} cores"


def run_main_job(opts: MainJobOptions, repo: Path, run_graph: Callable[..., dict]) -> int:
    """The main job (``launch_scripts/main_job.py``); ``run_graph`` is
    ``icdc_ros.nodes.online_graph.run_online_graph``. Returns the exit status: 0 done, 1 a stage failed
    (the report says which), 2 bad input."""
    t0 = time.time()
    started = datetime.now(timezone.utc)
    name = opts.name or f"main_{started.strftime('%Y%m%d_%H%M%S')}"
    bags, errors = find_bags([opts.bags])
    for e in errors:
        logger.error("%s", e)
    if not bags:
        logger.error("no bags under %s (regenerate the sample with `make sample`)", opts.bags)
        return 2
    run_dir = opts.runs / name
    if run_dir.exists():
        logger.error("run directory %s exists: choose another --name (reports are never overwritten)", run_dir)
        return 2
    try:
        r2d2_options = json.loads(opts.r2d2_options)
        online_over = json.loads(opts.online_config) if opts.online_config else {}
        nerf_config = json.loads(opts.nerf_config) if opts.nerf_config else {}
        cfg = ExperimentConfig(methods=("r2d2_default", "r2d2_icdc"), seeds=1, test_place=opts.test_place,
                               r2d2_weights=str(opts.r2d2_weights) if opts.r2d2_weights else None,
                               nerf_root=str(opts.nerf) if opts.nerf else None, nerf_minutes=opts.nerf_minutes,
                               nerf_config=nerf_config, max_keypoints=opts.max_keypoints, r2d2_options=r2d2_options,
                               keypoint_rule=opts.keypoint_rule)
        run_dir.mkdir(parents=True)
        exp = Experiment(bags, run_dir, cfg, opts.bags if opts.bags.is_dir() else None)
        threads = int(os.environ.get("ICDC_TORCH_THREADS", os.cpu_count() or 1))
        ocfg = OnlineConfig(**{"max_keypoints": opts.max_keypoints, "r2d2_options": r2d2_options,
                               "torch_threads": threads, **opts.view, **online_over})
    except (InputError, TypeError, json.JSONDecodeError) as exc:
        logger.error("%s", exc)
        return 2
    logger.info("main job %s: %d bags, train on %s, test on %s", name, len(bags), exp.train_places, exp.test_place)
    summaries, arrays = zip(*(summarize_bag(b) for b in bags))
    plot_overview(list(summaries), list(arrays), run_dir / "overview.png")
    report = {"name": name, "started_utc": started.isoformat(timespec="seconds"), "commit": git_commit(repo),
              "machine": machine(), "train_places": exp.train_places, "test_place": exp.test_place,
              "bags": summaries_to_json(list(summaries)), "timings_s": {}}
    timings = report["timings_s"]

    def stage(key, fn, *a, **k):
        s = time.time()
        out = fn(*a, **k)
        timings[key] = timings.get(key, 0.0) + time.time() - s
        return out

    test_bags = exp.places[exp.test_place]
    query = opts.query or bagio.bag_trajectory(test_bags[min(1, len(test_bags) - 1)])
    query_bag = next((b for b in test_bags if bagio.bag_trajectory(b) == query), None)
    if query_bag is None:
        logger.error("--query %s is not a trajectory of the test place %s", query, exp.test_place)
        return 2
    report["query"] = query
    report["bench_frames"] = opts.bench_frames
    train_bags = [b for p in exp.train_places for b in exp.places[p]]
    methods: dict[str, dict] = {m: {"unavailable": why} for m, why in exp.unavailable.items() if m.startswith("r2d2")}
    ok = True
    if "r2d2_default" in methods:  # nothing can run without the official network; the report says why
        logger.error("%s", methods["r2d2_default"]["unavailable"])
        ok = False
    else:
        poses = [stage("maps_s", exp.map_dir, p) / "joint" / "poses.txt" for p in exp.train_places]
        nerf_dir_for = {}
        for p in exp.train_places:
            nd = stage("nerf_s", exp.nerf_dir, p)
            nerf_dir_for.update({bagio.bag_trajectory(b): nd for b in exp.places[p]})
        map_bags = [b for b in test_bags if b != query_bag]
        try:
            online = stage("online_graph_s", run_graph, train_bags, query_bag, map_bags, nerf_dir_for, poses,
                           run_dir / "online", exp.weights, ocfg)
        except Exception as exc:  # the report says why instead of dying without one
            logger.exception("online graph failed")
            online, ok = {"error": f"{type(exc).__name__}: {exc}"}, False
        report["online"] = {"summary": {k: v for k, v in online.items() if k not in ("config", "inputs")},
                            "config": online.get("config"), "inputs": online.get("inputs")}
        ckpt = online.get("checkpoint")
        poses_for_bench = "truth" if exp.bench_poses == "truth" else str(exp.map_dir(exp.test_place) / "joint")
        for m, w in (("r2d2_default", exp.weights), ("r2d2_icdc", ckpt)):
            if w is None:
                methods[m] = {"unavailable": "the online graph wrote no checkpoint (see online.summary)"}
                ok = False
                continue
            run = stage("benchmark_s", evaluate_method, m, "r2d2", w, test_bags, poses_for_bench,
                        run_dir / "bench" / m / "seed0", 0, opts.max_keypoints, r2d2_options,
                        keypoint_rule=opts.keypoint_rule, max_frames=opts.bench_frames)
            methods[m] = {**mean_spread([run]), "seeds": [run], "family": "r2d2", "weights": str(w)}
            if m == "r2d2_icdc":
                methods[m]["training"] = training_of(Path(w))
        assign_gap_reductions(methods)
        plot_run_cdf(run_dir, [m for m in methods if "relative" in methods[m]], f"relative pose on {exp.test_place}")
        if (run_dir / "online" / "correspondences").is_dir():
            plot_dataset_pair(run_dir / "online" / "correspondences", run_dir / "correspondences.png")
    # the report's methods as plain numbers (report.json: relative.intra/cross auc5/10/20, median_deg; absolute)
    report["methods"] = {m: plain(r) for m, r in methods.items()}
    report["experiment"], missing = cached_experiment(opts.experiment_report, repo)
    if missing:
        report["experiment_missing"] = missing
    report["elapsed_s"] = time.time() - t0
    write_report(run_dir, report)
    latest = opts.runs / "latest"
    tmp_link = opts.runs / f".latest-{os.getpid()}"
    tmp_link.symlink_to(name)
    os.replace(tmp_link, latest)
    logger.info("report: %s (%.0f s)", run_dir / "report.md", report["elapsed_s"])
    return 0 if ok else 1
