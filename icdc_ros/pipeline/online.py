"""The online graph's run from inputs to outputs, around the node wiring handed in as ``spin``.

Setup (inputs checked, poses merged, the localizer's reference map built), then ``spin`` (the nodes in
one executor, ``icdc_ros.nodes.online_graph.spin_graph``), then the reports; everything is written in a
temporary sibling of ``out_dir`` and renamed into place when the graph ends. This module imports no ROS:
the caller that owns the ROS layer passes ``spin``.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

from icdc_ros.pipeline.config import OnlineConfig, set_torch_threads
from icdc_ros.pipeline.inputs import check_inputs, merge_poses
from icdc_ros.pipeline.metrics import jsonable
from icdc_ros.pipeline.query_map import build_query_map
from icdc_ros.pipeline.report import write_depth_reports, write_localization
from icdc_ros.utils import atomic_path, check_output_path, display_paths, logger

# spin(trajs, query_bag, map_bags, nerf_dir_for, tmp, weights, cfg, deadline) -> the collected result
SpinGraph = Callable[[dict, Path, list, dict, Path, Path, OnlineConfig, float], dict]


def run_online_graph(train_bags: list[Path], query_bag: Path, map_bags: list[Path], nerf_dir_for: dict[str, Path],
                     poses_files: list[Path], out_dir: Path, r2d2_weights: Path, cfg: OnlineConfig,
                     overwrite: bool = False, *, spin: SpinGraph) -> dict:
    """Run the online graph (``icdc_ros.pipeline``) and return a JSON-able dict of per-stage counts and times."""
    t_start = time.monotonic()
    out_dir, r2d2_weights = Path(out_dir), Path(r2d2_weights).resolve()
    train_bags, map_bags = [Path(b) for b in train_bags], [Path(b) for b in map_bags]
    check_output_path(out_dir, overwrite, "pipeline")
    trajs = check_inputs(train_bags, Path(query_bag), map_bags, {k: Path(v) for k, v in nerf_dir_for.items()},
                         poses_files, r2d2_weights, cfg)
    set_torch_threads(cfg)
    with atomic_path(out_dir, "pipeline") as tmp:
        tmp.mkdir()
        (tmp / "localization").mkdir()
        n_poses = merge_poses(poses_files, tmp / "poses_train.txt")
        t0 = time.monotonic()
        map_info = build_query_map(map_bags, r2d2_weights, cfg, tmp / "localization" / "map")
        map_info["build_s"] = time.monotonic() - t0
        logger.info("query map: %d images, %d points in %.1f s", map_info["images"], map_info["points3D"],
                    map_info["build_s"])
        deadline = t_start + cfg.timeout_s
        result = spin(trajs, Path(query_bag), map_bags, nerf_dir_for, tmp, r2d2_weights, cfg, deadline)
        result["localization"]["map"] = {**map_info, "dir": str(out_dir / "localization" / "map")}
        result["setup"] = {"poses_merged": n_poses, "map_build_s": map_info["build_s"]}
        write_depth_reports(trajs, result, tmp, cfg)
        write_localization(Path(query_bag), result, tmp)
        result["dataset"] = str(out_dir / "correspondences")
        ck = tmp / "checkpoints" / "latest.pt"
        result["checkpoint"] = str(out_dir / "checkpoints" / "latest.pt") if ck.is_file() else None
        result["total_s"] = time.monotonic() - t_start
        result["config"] = asdict(cfg)
        result["inputs"] = {"train_bags": list(map(str, train_bags)), "query_bag": str(query_bag),
                            "map_bags": list(map(str, map_bags)), "poses_files": list(map(str, poses_files)),
                            "nerf_dir_for": {k: str(v) for k, v in nerf_dir_for.items()}, "r2d2_weights": str(r2d2_weights)}
        result = json.loads(json.dumps(result, default=jsonable).replace(str(tmp), str(out_dir)))
        # the summary goes in with the rest: a killed process leaves the whole directory or none of it
        (tmp / "online.json").write_text(json.dumps(display_paths(result, out_dir), indent=1) + "\n")
    return result
