#!/usr/bin/env python3
"""The main job (`make demo`): the paper's pipeline on the sample bags (or any bags), in one process,
reported under ``runs/<name>/`` (linked as ``runs/latest``).

1. Every bag is summarised offline (frames, distance, GNSS-anchor share, domains, pose error vs truth);
   places are split as the paper: train on every place but one, test on the last (``--test-place``).
2. Refined maps of the training places (``icdc refine-map``; their poses.txt is what ``bag_player``
   publishes as ``camera/pose``) and the NeRF blocks of every training trajectory: loaded from
   ``--nerf`` (default ``<bags>/nerf``, the committed sample's blocks, provenance-checked against the
   bags), trained here with ``--nerf-minutes`` per block when missing.
3. The online graph (``icdc_ros.pipeline``, as ``launch_scripts/pipeline.py`` runs it), one process, one
   executor: ``bag_player`` → ``depth_renderer`` → ``correspondence_generator`` → ``extractor_trainer``
   (R2D2 fine-tuned from the official weights on the iCDC correspondences), while ``localizer`` localizes a
   query trajectory of the test place and follows the trainer's checkpoints.
4. The relative and absolute benchmark of ``r2d2_default`` and the freshly trained ``r2d2_icdc`` on the
   test place (``icdc_ros.experiment.evaluate_method``, the experiment's code path), on each test trajectory's
   first ``--bench-frames`` frames (default 16 of the sample's 40, for the 15-minute budget; 0: all).
5. ``report.md`` / ``report.json`` / figures; the full method table of ``icdc experiment`` is shown from
   its cached results (``--experiment-report``), labelled with their date and command, never as this run's.

The official R2D2 weights come from ``--r2d2-weights``, ``$ICDC_R2D2_WEIGHTS``, the user cache or a first-use
download (``icdc_ros.features.weights``), resolved before any stage; without them the job writes a report that
says why and exits 1.

The stages are ``icdc_ros.pipeline.main_job``; this script parses the command line and hands in the
online graph's node wiring (``icdc_ros.nodes.online_graph``).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
# The main job owns the machine: every core for torch (the NeRF code defaults to one thread, right only when
# other jobs share the cores). Measured on the idle 2-core machine, 2 threads vs 1: NeRF render 0.5 vs 0.9 s
# per 50×25 frame, R2D2 extraction 0.7 vs 1.4 s per 200×100 frame, a training step 3.6 vs 6.6 s (4 × 128²).
os.environ.setdefault("ICDC_TORCH_THREADS", str(os.cpu_count() or 1))

from icdc_ros.pipeline.main_job import MainJobOptions, run_main_job  # noqa: E402
from icdc_ros.utils import setup_logging  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
EXPERIMENT_REPORT = REPO / "bench" / "experiment" / "report.json"


def run_graph(*args, **kwargs) -> dict:
    """The online graph with its nodes (imported when the graph runs, so that ``--help`` needs no ROS)."""
    from icdc_ros.nodes.online_graph import run_online_graph

    return run_online_graph(*args, **kwargs)


def main(argv: list[str] | None = None) -> int:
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
    ap.add_argument("--max-keypoints", type=int, default=512, help="keypoints per image (the sample's calibrated k)")
    ap.add_argument("--keypoint-rule", default="top-k", choices=("top-k", "thresholds"),
                    help="top-k: every network the same count (detection thresholds at 0); thresholds: each "
                         "network's own detection thresholds")
    ap.add_argument("--r2d2-options", default='{"min_size": 64}', help="JSON R2D2 pyramid options")
    ap.add_argument("--bench-frames", type=int, default=16, metavar="N",
                    help="benchmark each test trajectory's first N frames (the 15-minute budget of make demo on a "
                         "2-core CPU; the report says so); 0: every frame, as icdc experiment does")
    ap.add_argument("--experiment-report", type=Path, default=EXPERIMENT_REPORT,
                    help="cached `icdc experiment` report.json shown as the full method table")
    ap.add_argument("--view", action="store_true", help="serve the Foxglove live view on ws://127.0.0.1:PORT "
                                                        "while the online graph runs (docs/live_view.md)")
    ap.add_argument("--view-port", type=int, default=8765, help="the live view's port")
    ap.add_argument("--record", type=Path, default=None, help="record the live view's channels to this MCAP file")
    args = ap.parse_args(argv)
    setup_logging()
    view = {"view": True, "view_port": args.view_port} if args.view else {}
    if args.record:
        view["view_record"] = str(args.record)
    opts = {k: v for k, v in vars(args).items() if k not in ("view", "view_port", "record")}
    return run_main_job(MainJobOptions(**opts, view=view), REPO, run_graph)


if __name__ == "__main__":
    sys.exit(main())
