"""The localizer's reference map of the test place, built before the graph starts."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from icdc_ros.pipeline.config import OnlineConfig
from icdc_ros.utils import InputError


def build_query_map(map_bags: list[Path], weights: Path, cfg: OnlineConfig, out: Path) -> dict:
    """The localizer's reference map of the test place, triangulated with the official R2D2 (as the
    absolute benchmark builds its maps); saved at ``out``."""
    from icdc_ros.benchmark.relative import load_benchmark_trajectories
    from icdc_ros.features.registry import make_extractor
    from icdc_ros.localization.reference_map import build_reference_map, network_id, save_map
    from icdc_ros.sfm.refine import MapConfig
    from icdc_ros.sfm.triangulate import build_reconstruction

    trajs, skipped = load_benchmark_trajectories(map_bags, cfg.map_poses)
    if not trajs:
        raise InputError(f"map bags {map_bags}: no frame with a pose ({skipped})")
    ex = make_extractor("r2d2", weights, cfg.max_keypoints, cfg.r2d2_options)
    nid = network_id("r2d2", weights)
    mcfg = MapConfig(extractor="r2d2", ratio=None, min_inliers=8, threshold_px=2.0, max_keypoints=cfg.max_keypoints)
    every = max(cfg.map_every, 1, -(-sum(len(t) for t in trajs) // max(cfg.max_map_images, 1)))
    maps = []
    for t in trajs:
        mt = t.subset(np.arange(0, len(t), every))
        maps.append(build_reference_map(mt, mt.T_w_c, ex, nid, mcfg))
    m, rec = maps[0]
    if len(maps) > 1:  # several map trajectories: one map of all (keypoints/points concatenated)
        from dataclasses import replace

        off, pts, ids = 0, [], []
        for mi, _ in maps:
            pts.append(mi.points)
            ids += [np.where(p >= 0, p + off, -1) for p in mi.point_ids]
            off += len(mi.points)
        cat = lambda attr: [x for mi, _ in maps for x in getattr(mi, attr)]  # noqa: E731
        m = replace(m, names=cat("names"), cameras=cat("cameras"), T_w_c=np.concatenate([mi.T_w_c for mi, _ in maps]),
                    keypoints=cat("keypoints"), descriptors=cat("descriptors"), point_ids=ids,
                    points=np.concatenate(pts), scales=cat("scales"), images=cat("images"))
        tracks: dict[int, list] = {}
        for i, p in enumerate(m.point_ids):
            for k in np.flatnonzero(p >= 0):
                tracks.setdefault(int(p[k]), []).append((i, int(k)))
        cam_ids = [k + 1 for k, (mi, _) in enumerate(maps) for _ in range(len(mi))]
        rec = build_reconstruction(m.names, m.cameras, cam_ids, m.T_w_c, [k.astype(np.float64) for k in m.keypoints],
                                   m.points, [np.array(tracks.get(j, []), np.int64).reshape(-1, 2) for j in range(len(m.points))])
    m.check_usable(f"reference map of {[t.traj for t in trajs]}")
    save_map(out, m, rec, bags=map_bags, report={"map_every": every, "map_poses": cfg.map_poses})
    return {"dir": str(out), "images": len(m), "every": every, "points3D": len(m.points), "observations": m.num_observations,
            "network": nid, "trajectories": [t.traj for t in trajs]}
