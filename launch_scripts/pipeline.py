#!/usr/bin/env python3
"""The online graph of the main job: the paper's pipeline as ROS 2 nodes in ONE process, ONE executor.

    bag_player (training places, refined poses) → depth_renderer (NeRF blocks) →
    correspondence_generator (dataset + /correspondences/pairs) → extractor_trainer (R2D2 from the
    official weights, /extractor/checkpoint) ;  query_player_<k> (the test place's query trajectory,
    remapped to /query) → localizer (follows the checkpoints).

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python launch_scripts/pipeline.py \\
        --train-bags bags/P1/* bags/P2/* --nerf bags/nerf/P1 bags/nerf/P2 \\
        --poses .cache/sample_maps/P1/joint/poses.txt .cache/sample_maps/P2/joint/poses.txt \\
        --query-bag bags/P3/P3_snow --map-bags bags/P3/P3_sunny \\
        --out runs/online   # --r2d2-weights PATH, else $ICDC_R2D2_WEIGHTS, the user cache or a download

The graph's timeline and outputs: ``icdc_ros.pipeline`` (configuration, state machine, metrics,
reports) and ``icdc_ros.nodes.online_graph`` (the nodes in one executor). Writes ``OUT/online.json``
and prints a summary; exit status 0 when the graph finished, 1 when it timed out, 2 on bad input.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import asdict
from pathlib import Path

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from icdc_ros.data import bagio  # noqa: E402
from icdc_ros.features.weights import WEIGHTS_HELP, resolve_r2d2_weights  # noqa: E402
from icdc_ros.pipeline import OnlineConfig, nerf_map  # noqa: E402
from icdc_ros.utils import InputError  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    from icdc_ros.utils import setup_logging

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train-bags", nargs="+", type=Path, required=True, help="bags of the training places")
    ap.add_argument("--nerf", nargs="+", type=Path, required=True, help="NERF_DIRs (each holding <traj>/blocks.json)")
    ap.add_argument("--poses", nargs="+", type=Path, required=True, help="refined poses.txt files of the training places")
    ap.add_argument("--query-bag", type=Path, required=True, help="query trajectory of the test place")
    ap.add_argument("--map-bags", nargs="+", type=Path, required=True, help="the test place's reference trajectory bag(s)")
    ap.add_argument("--r2d2-weights", type=Path, default=None, help=WEIGHTS_HELP)
    ap.add_argument("--out", type=Path, required=True, help="output directory (refused if it exists, unless --overwrite)")
    ap.add_argument("--overwrite", action="store_true")
    d = OnlineConfig()
    for f, v in asdict(d).items():
        if isinstance(v, bool):
            ap.add_argument(f"--{f.replace('_', '-')}", action=argparse.BooleanOptionalAction, default=v,
                            help=f"default {v!r}")
        elif isinstance(v, dict):
            ap.add_argument(f"--{f.replace('_', '-')}", type=json.loads, default=v, help=f"JSON (default {json.dumps(v)})")
        else:
            ap.add_argument(f"--{f.replace('_', '-')}", type=type(v), default=v, help=f"default {v!r}")
    args = ap.parse_args(argv)
    setup_logging()
    cfg = OnlineConfig(**{f: getattr(args, f) for f in asdict(d)})
    from icdc_ros.nodes.online_graph import run_online_graph

    try:
        weights = resolve_r2d2_weights(args.r2d2_weights)
        trajs = [bagio.bag_trajectory(b) for b in args.train_bags]
        res = run_online_graph(args.train_bags, args.query_bag, args.map_bags, nerf_map(args.nerf, trajs), args.poses,
                               args.out, weights, cfg, overwrite=args.overwrite)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    L = res["localization"]["per_network"]
    print(json.dumps({"total_s": res["total_s"], "end": res["end_reason"], "pairs": res["correspondences"]["pairs"],
                      "steps": res["training"]["steps"], "localization": L}, indent=1))
    return 0 if res["finished"] else 1


if __name__ == "__main__":
    sys.exit(main())
