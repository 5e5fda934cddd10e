"""The ``icdc experiment`` verb's arguments and its run (``add_arguments``/``run``, icdc_ros/cli.py)."""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from icdc_ros.experiment.config import METHODS, ExperimentConfig
from icdc_ros.experiment.jobs import parse_runs, partition, run_workers, split_methods
from icdc_ros.experiment.orchestrate import Experiment, finished_seeds
from icdc_ros.features.registry import KEYPOINT_RULES
from icdc_ros.features.weights import WEIGHTS_HELP
from icdc_ros.utils import InputError, check_output_path, logger, write_output_marker


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = ExperimentConfig()
    p.add_argument("--bags", nargs="+", type=Path, required=True, help="bag folders (every bag below them)")
    p.add_argument("--out", type=Path, required=True, help="run directory")
    p.add_argument("--methods", nargs="+", default=list(d.methods), help=f"of {', '.join(METHODS)} (default: the R2D2 family)")
    p.add_argument("--seeds", type=int, default=d.seeds)
    p.add_argument("--test-place", default=None, help="held-out place (default: the last one)")
    p.add_argument("--r2d2-weights", default=None, help=WEIGHTS_HELP)
    p.add_argument("--nerf", default=None, help="NeRF root ROOT/<place>/<traj>/ (default: <bags>/nerf when present)")
    p.add_argument("--nerf-minutes", type=float, default=d.nerf_minutes)
    p.add_argument("--nerf-config", default="", help="JSON NerfConfig overrides for blocks trained here")
    p.add_argument("--render-scale", type=float, default=d.render_scale)
    p.add_argument("--r2d2-steps", type=int, default=d.r2d2_steps)
    p.add_argument("--silk-steps", type=int, default=d.silk_steps)
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--crop", type=int, default=None)
    p.add_argument("--lr", type=float, default=d.lr, help="fine-tuning learning rate")
    p.add_argument("--sampler", default=d.sampler, choices=("r2d2", "ours"),
                   help="R2D2 training pipeline: naver/r2d2's sampler + augmentation, or our own (docs/training.md)")
    p.add_argument("--poses", default=d.poses, choices=("map", "bag"),
                   help="render depth and reproject correspondences at the refined map's poses or the bags' poses")
    p.add_argument("--max-keypoints", type=int, default=d.max_keypoints, help="keypoints per image, every network")
    p.add_argument("--keypoint-rule", default=d.keypoint_rule, choices=KEYPOINT_RULES,
                   help="top-k: every network its k best local maxima, detection thresholds at 0 (the same count "
                        "for all); thresholds: each network's own detection thresholds, then at most k")
    p.add_argument("--r2d2-options", default=json.dumps(d.r2d2_options), help="JSON R2D2 pyramid options")
    p.add_argument("--bench-poses", default=d.bench_poses, choices=("auto", "truth", "map"))
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    p.add_argument("--jobs", type=int, default=1,
                   help="worker processes sharing the run directory, the runs (method × seed) split between them (on "
                        "a small CPU, N one-thread workers beat one N-thread process; icdc_ros/experiment/jobs.py)")
    p.add_argument("--runs", nargs="+", default=None, metavar="METHOD:SEEDS",
                   help="only these runs of --methods × --seeds, e.g. r2d2_icdc:1,2 (a --jobs worker's share; the "
                        "report covers every finished run of the directory)")
    p.add_argument("--report-only", action="store_true",
                   help="write the report of an existing run directory from its finished stages, computing nothing "
                        "(e.g. while its --jobs workers still run); unfinished methods are listed as pending")
    p.add_argument("--resume", action="store_true", help="continue the run in --out (finished stages are kept)")
    p.add_argument("--overwrite", action="store_true", help="start afresh in an existing --out")


def run(args: argparse.Namespace) -> int:
    import shutil

    from icdc_ros.data.player import find_bags

    bags, errors = find_bags(args.bags)
    if errors or not bags:
        raise InputError("; ".join(errors) or f"no bags in {args.bags}")
    if args.seeds < 1:
        raise InputError("--seeds must be >= 1")
    if args.jobs < 1:
        raise InputError("--jobs must be >= 1")
    runs = parse_runs(args.runs, list(args.methods), args.seeds)
    if runs is not None and (args.jobs > 1 or args.report_only):
        raise InputError("--runs is one process's share of the runs: not with --jobs > 1 or --report-only")
    try:
        r2d2_options = json.loads(args.r2d2_options) if args.r2d2_options else {}
        nerf_config = json.loads(args.nerf_config) if args.nerf_config else {}
    except json.JSONDecodeError as exc:
        raise InputError(f"--r2d2-options / --nerf-config is not JSON: {exc}") from exc
    out = Path(args.out)
    if args.report_only and not (out / "run.json").is_file():
        raise InputError(f"--report-only: {out} is not an experiment run directory (no run.json)")
    if out.exists() and not (args.resume or args.report_only):
        if not args.overwrite:
            raise InputError(f"output {out} exists; pass --resume to continue it or --overwrite to start afresh")
        check_output_path(out, True, "experiment")  # only a run directory we wrote
        shutil.rmtree(out)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    cfg = ExperimentConfig(methods=tuple(args.methods), seeds=args.seeds, test_place=args.test_place,
                           r2d2_weights=args.r2d2_weights, nerf_root=args.nerf, nerf_minutes=args.nerf_minutes,
                           nerf_config=nerf_config,
                           render_scale=args.render_scale, r2d2_steps=args.r2d2_steps, silk_steps=args.silk_steps,
                           batch=args.batch, crop=args.crop, max_keypoints=args.max_keypoints, keypoint_rule=args.keypoint_rule,
                           lr=args.lr, sampler=args.sampler, poses=args.poses,
                           r2d2_options=r2d2_options, bench_poses=args.bench_poses, threads=args.threads,
                           jobs=args.jobs)
    root = Path(args.bags[0]) if len(args.bags) == 1 and Path(args.bags[0]).is_dir() else None
    out.mkdir(parents=True, exist_ok=True)
    write_output_marker(out, "experiment")
    t0 = time.time()
    exp = Experiment(bags, out, cfg, root)
    groups = partition(exp.methods, args.jobs, args.seeds) if exp.methods and not (args.report_only or runs) else []
    failed = False
    if len(groups) > 1:
        exp.shared_stages(split_methods(groups))
        failed = any(run_workers(args, groups, out))
    report = exp.run(only_finished=len(groups) > 1 or args.report_only, t0=t0, share=runs)
    if args.report_only:
        logger.info("experiment → %s/report.md: %s", out, "complete" if report["complete"] else "some methods pending")
        return 0
    logger.info("experiment → %s/report.md (%.0f s)", out, report["elapsed_s"])
    if "r2d2_default" in cfg.methods and "r2d2_default" in exp.unavailable:
        logger.error("r2d2_default could not run: %s", exp.unavailable["r2d2_default"])
        return 1
    if runs is not None:  # a worker's share: done when each of its runs is
        return 0 if all(set(its) <= set(finished_seeds(out, m, args.seeds)) for m, its in runs.items()) else 1
    return 1 if failed or not report["complete"] else 0
