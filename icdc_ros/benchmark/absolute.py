"""``icdc benchmark absolute``: the absolute-pose (localization) benchmark on trajectory bags (paper §IV-B).

    icdc benchmark absolute --bags B... --poses MAP_DIR/joint|truth --extractor NAME [--weights W]
                            [--retrieval truth|global] --out RUN_DIR

For every reference trajectory R a reference map (``localization.reference_map``): R's frames with a
benchmark pose (``--poses``: a map's poses.txt, or the bags' ``ground_truth/pose`` with ``truth``),
every ``--map-every``-th frame, triangulated with those poses held fixed and the extractor under test
(the paper: hloc, one reference map per trajectory from the ground-truth poses). Queries: the frames of
each trajectory Q held out of Q's own map (every ``--query-every``-th of them), the same set against
every reference map (intra: R = Q; cross: R ≠ Q). Each query: extract, retrieve ``--k`` map images (``truth``: nearest by the query's
benchmark pose; ``global``: the global descriptor, ``--global-descriptor``), 2D–3D matches, PnP +
RANSAC + refinement (``localization.pose``). Error = (camera-centre distance m, rotation angle deg)
against the query's benchmark pose.

Counting: a failed query (fewer than ``--min-inliers`` inliers, no features, outside the map) is not
localized (infinite error). hloc instead writes the pose of the top-1 retrieved map image for a failed
query; that count is reported too (``hloc_way``) so that figures compare with the paper's.
Writes RUN_DIR/results.json, tables.md (Tables IV–V layout, both counts), results_hloc/<R>.txt (hloc
results format per reference map, both ways), retrieval recall per trajectory pair.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from icdc_ros.benchmark.metrics import absolute_tables_markdown, aggregate_absolute
from icdc_ros.benchmark.relative import add_input_arguments, load_benchmark_trajectories
from icdc_ros.features.registry import DEFAULT_EXTRACTOR, Extractor, make_extractor
from icdc_ros.localization.localize import RETRIEVALS, Localizer, write_hloc_results
from icdc_ros.localization.pose import PoseConfig
from icdc_ros.localization.reference_map import build_reference_map, network_id
from icdc_ros.localization.retrieval import GlobalRetrieval, retrieval_recall
from icdc_ros.sfm.refine import MapConfig
from icdc_ros.sfm.report import pose_errors
from icdc_ros.utils import InputError, atomic_path, atomic_write_text, check_output_path, display_paths, logger


def main(bags: list[Path], poses: str, out: Path, extractor: str = DEFAULT_EXTRACTOR, weights: str | None = None,
         retrieval: str = "truth", global_descriptor: str = "thumbnail", k: int = 10, max_keypoints: int = 2048,
         map_every: int = 2, query_every: int = 1, cfg: PoseConfig | None = None, overwrite: bool = False,
         extractor_options: dict | str | None = None,
         ex: Extractor | None = None, reference_maps: dict | None = None, max_frames: int = 0) -> dict:
    """``reference_maps``: a dict shared by calls that differ only in ``retrieval`` (the experiment runs both
    retrievals with one network): each reference trajectory's map is triangulated once and reused."""
    out = Path(out)
    check_output_path(out, overwrite, "benchmark")
    if retrieval not in RETRIEVALS:
        raise InputError(f"--retrieval must be one of {RETRIEVALS}, not {retrieval!r}")
    cfg = cfg or PoseConfig()
    trajs, skipped = load_benchmark_trajectories(bags, poses, max_frames)
    if len({t.traj for t in trajs}) != len(trajs):
        raise InputError("two bags hold the same trajectory: " + ", ".join(t.traj for t in trajs))
    if not trajs:
        raise InputError("no trajectory with benchmark poses")
    ex = ex or make_extractor(extractor, weights, max_keypoints, extractor_options)
    nid = network_id(extractor, weights)
    map_cfg = MapConfig(extractor=extractor, weights=weights, max_keypoints=max_keypoints)
    in_map = {t.traj: np.arange(0, len(t), max(1, map_every)) for t in trajs}
    queries = {t.traj: [i for i in range(len(t)) if i not in set(in_map[t.traj].tolist())][::max(1, query_every)]
               for t in trajs}  # the same held-out frames of Q for every reference map

    errors, hloc_errors, per_query, maps, recalls = {}, {}, [], {}, []
    for ref in trajs:
        mt = ref.subset(in_map[ref.traj])
        if reference_maps is not None and ref.traj in reference_maps:
            m = reference_maps[ref.traj]
        else:
            m, _ = build_reference_map(mt, mt.T_w_c, ex, nid, map_cfg)
            if reference_maps is not None:
                reference_maps[ref.traj] = m
        maps[ref.traj] = {"images": len(m), "points3D": len(m.points), "observations": m.num_observations}
        if m.num_observations == 0:
            logger.warning("reference map %s is empty: every query counts as not localized", ref.traj)
            loc = None
        else:
            loc = Localizer(m, ex, nid, cfg, k, GlobalRetrieval(m.images, global_descriptor) if retrieval == "global" else None)
        ours_hloc, hloc_way = {}, {}
        for q in trajs:
            idx = queries[q.traj]
            dp, dr, hp, hr, retrieved = [], [], [], [], []
            for i in tqdm(idx, desc=f"{ref.traj}←{q.traj}", unit="query", leave=False):
                if loc is None:
                    dp.append(np.inf), dr.append(np.inf), hp.append(np.inf), hr.append(np.inf), retrieved.append(np.zeros(0, int))
                    continue
                key = q.names[i]
                res = loc.localize(q.images[i], q.camera, q.T_w_c[i] if retrieval == "truth" else None)
                retrieved.append(np.asarray(res.retrieved, int))
                if res.ok:
                    p, r = (float(x[0]) for x in pose_errors(res.T_w_c[None], q.T_w_c[i][None]))
                    ours_hloc[key] = hloc_way[key] = res.T_w_c
                    hp.append(p), hr.append(r)
                else:
                    p = r = np.inf
                    if res.retrieved:  # hloc's fallback: the top-1 retrieved image's pose
                        T1 = m.T_w_c[res.retrieved[0]]
                        hloc_way[key] = T1
                        a, b = (float(x[0]) for x in pose_errors(T1[None], q.T_w_c[i][None]))
                        hp.append(a), hr.append(b)
                    else:
                        hp.append(np.inf), hr.append(np.inf)
                dp.append(p), dr.append(r)
                per_query.append({"reference": ref.traj, "query": key, "ok": res.ok, "reason": res.reason,
                                  "inliers": res.num_inliers, "matches": res.num_matches,
                                  "position_error_m": p, "rotation_error_deg": r,
                                  "latency_ms": {s: 1e3 * v for s, v in res.timings_s.items()}})
            errors[(ref.traj, q.traj)] = (dp, dr)
            hloc_errors[(ref.traj, q.traj)] = (hp, hr)
            if idx and loc is not None:
                recalls.append({"reference": ref.traj, "query": q.traj,
                                **retrieval_recall(retrieved, m.T_w_c, q.T_w_c[idx])})
        maps[ref.traj]["results"] = (ours_hloc, hloc_way)
    agg, agg_hloc = aggregate_absolute(errors), aggregate_absolute(hloc_errors)
    method = f"{extractor}+MNN+PnP ({retrieval} retrieval)"
    results = {"method": method,
               "config": {"bags": [str(b) for b in bags], "poses": str(poses), "extractor": extractor, "weights": weights,
                          "network": nid, "retrieval": retrieval, "global_descriptor": global_descriptor, "k": k,
                          "max_keypoints": max_keypoints, "map_every": map_every, "query_every": query_every,
                          "min_inliers": cfg.min_inliers, "max_error_px": cfg.max_error_px, "seed": cfg.seed},
               "failed_not_localized": agg, "hloc_way": agg_hloc, "retrieval_recall": recalls,
               "maps": {r: {k_: v for k_, v in d.items() if k_ != "results"} for r, d in maps.items()},
               "skipped_bags": skipped, "queries": per_query}
    with atomic_path(out, "benchmark") as tmp:
        tmp.mkdir()
        atomic_write_text(tmp / "results.json", json.dumps(display_paths(results, out), indent=1, default=float) + "\n")
        atomic_write_text(tmp / "tables.md", absolute_tables_markdown(agg, method, " (failed = not localized)") + "\n"
                          + absolute_tables_markdown(agg_hloc, method, " (hloc way: failed = top-1 retrieved pose)"))
        for ref, d in maps.items():
            ours, hl = d["results"]
            write_hloc_results(tmp / "results_hloc" / f"{ref}.txt", ours)
            write_hloc_results(tmp / "results_hloc" / f"{ref}_with_fallback.txt", hl)
    logger.info("absolute benchmark (%s): %d queries; intra %s, cross %s (%% within thresholds)", retrieval,
                len(per_query), agg["table4"]["intra"], agg["table4"]["cross"])
    return results


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_input_arguments(p)
    p.add_argument("--retrieval", default="truth", choices=RETRIEVALS,
                   help="truth: k nearest map images by the query's pose; global: the global descriptor")
    p.add_argument("--global-descriptor", default="thumbnail", help="thumbnail (default) | torchscript:PATH (NetVLAD)")
    p.add_argument("--k", type=int, default=10, help="map images retrieved per query")
    p.add_argument("--max-keypoints", type=int, default=2048)
    p.add_argument("--map-every", type=int, default=2, help="every N-th frame of a trajectory goes into its map")
    p.add_argument("--query-every", type=int, default=1, help="every N-th held-out frame of a trajectory is a query")
    p.add_argument("--min-inliers", type=int, default=PoseConfig.min_inliers, help="below: not localized")
    p.add_argument("--max-error-px", type=float, default=PoseConfig.max_error_px, help="RANSAC threshold (px)")
    p.add_argument("--seed", type=int, default=0, help="RANSAC seed")
    p.add_argument("--out", type=Path, required=True, help="run directory")
    p.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    main(args.bags, args.poses, args.out, args.extractor, args.weights, args.retrieval, args.global_descriptor,
         args.k, args.max_keypoints, args.map_every, args.query_every,
         PoseConfig(min_inliers=args.min_inliers, max_error_px=args.max_error_px, seed=args.seed), args.overwrite,
         args.extractor_options, max_frames=args.max_frames)
    return 0
