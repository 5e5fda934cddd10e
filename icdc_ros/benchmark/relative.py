"""``icdc benchmark relative``: the relative-pose benchmark on trajectory bags (paper §IV-A).

    icdc benchmark relative --bags B... --poses MAP_DIR/joint|truth --extractor NAME [--weights W] --out RUN_DIR

For every ordered trajectory pair (reference R, query Q), intra (R = Q) and cross, the image pairs
of ``geometry.pairs.benchmark_pairs`` (reference frames every 10 m, query frames every 2 m within
8 m and 45°). Each pair: extract (``--extractor``), mutual-NN match, robust essential matrix
(``--estimator``, poselib by default, chosen by bench/bench_estimators.py), error = max(rotation,
translation-direction angle) against the poses of ``--poses`` (a map's poses.txt, or the bags'
``ground_truth/pose`` with ``truth``); a failed estimate counts as 180°. Aggregation: docs/design.md §6
(``benchmark.metrics``). Writes RUN_DIR/results.json, tables.md, cdf.png.
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from icdc_ros.benchmark.metrics import FAILED_DEG, aggregate_relative, tables_markdown
from icdc_ros.benchmark.plots import plot_error_cdf
from icdc_ros.data.poses_io import read_poses_txt
from icdc_ros.features.matching import match_numpy
from icdc_ros.features.registry import DEFAULT_EXTRACTOR, Extractor, REGISTRY, make_extractor
from icdc_ros.geometry.pairs import benchmark_pairs
from icdc_ros.geometry.poses import relative_pose, rotation_error_deg, translation_direction_error_deg
from icdc_ros.sfm.frames import Trajectory, load_trajectory
from icdc_ros.sfm.two_view import ESTIMATORS, estimate_relative_pose
from icdc_ros.utils import InputError, atomic_path, atomic_write_text, check_output_path, display_paths, logger


def _with_poses(t: Trajectory, poses: dict[str, np.ndarray] | None) -> Trajectory | None:
    """Trajectory restricted to the frames that have a benchmark pose (truth or the map's)."""
    if poses is None:
        if t.T_gt is None:
            raise InputError(f"--poses truth: bag {t.bag} has no ground_truth/pose")
        t.T_w_c = t.T_gt
        return t
    keep = np.array([n in poses for n in t.names])
    if not keep.any():
        return None
    t = t.subset(keep)
    t.T_w_c = np.stack([poses[n] for n in t.names])
    return t


def load_benchmark_trajectories(bags: list[Path], poses: str, max_frames: int = 0) -> tuple[list[Trajectory], list[dict]]:
    """The bags' trajectories with their benchmark poses: ``poses`` is ``truth`` (ground_truth/pose) or a
    map directory / poses.txt (frames without a pose there are dropped). Shared by the relative and the
    absolute benchmark; returns (trajectories, skipped bags with reasons). ``max_frames`` > 0: only each
    trajectory's first that many frames with a benchmark pose (a shorter stretch of the place; 0: all)."""
    if max_frames < 0:
        raise InputError(f"--max-frames must be ≥ 0 (0: every frame), got {max_frames}")
    pose_map = None
    if poses != "truth":
        p = Path(poses)
        f = p / "poses.txt" if p.is_dir() else p
        if not f.is_file():
            raise InputError(f"--poses {poses}: no poses.txt (an empty or incomplete map directory?)")
        pose_map = read_poses_txt(f)
        if not pose_map:
            raise InputError(f"--poses {f} holds no pose")
    trajs, skipped = [], []
    for b in tqdm(bags, desc="read bags", unit="bag", leave=False):
        t = _with_poses(load_trajectory(b), pose_map)
        if t is not None and max_frames and len(t) > max_frames:
            t = t.subset(np.arange(max_frames))
        (trajs.append(t) if t is not None else skipped.append({"bag": str(b), "reason": "no frame in --poses"}))
    return trajs, skipped


def evaluate_pair(fa: dict, fb: dict, Ka: np.ndarray, Kb: np.ndarray, T_gt: np.ndarray, estimator: str,
                  threshold_px: float, seed: int, ratio: float | None, sizes=None) -> dict:
    """One image pair → dict(keypoints0/1, matches, inliers, R, t, rotation/translation/max error deg, reason)."""
    counts = {"keypoints0": int(len(fa["keypoints"])), "keypoints1": int(len(fb["keypoints"]))}
    if len(fa["keypoints"]) == 0 or len(fb["keypoints"]) == 0:
        return {**counts, "matches": 0, "inliers": 0, "error_deg": FAILED_DEG, "rotation_error_deg": FAILED_DEG,
                "translation_error_deg": FAILED_DEG, "ok": False, "reason": "an image has no features"}
    m0, _ = match_numpy(fa["descriptors"], fb["descriptors"], ratio=ratio)
    idx = np.flatnonzero(m0 >= 0)
    res = estimate_relative_pose(fa["keypoints"][idx], fb["keypoints"][m0[idx]], Ka, Kb, estimator,
                                 threshold_px, seed, sizes)
    out = {**counts, "matches": int(len(idx)), "inliers": res.num_inliers, "ok": res.ok, "reason": res.reason}
    if res.ok:
        er = float(rotation_error_deg(res.R, T_gt[:3, :3]))
        if np.linalg.norm(T_gt[:3, 3]) < 1e-6:
            et, out["reason"] = FAILED_DEG, "no baseline in the ground truth"
        else:
            et = float(translation_direction_error_deg(res.t, T_gt[:3, 3]))
        out.update(R=res.R.tolist(), t=res.t.tolist(), rotation_error_deg=er, translation_error_deg=et,
                   error_deg=max(er, et))
    else:
        out.update(rotation_error_deg=FAILED_DEG, translation_error_deg=FAILED_DEG, error_deg=FAILED_DEG)
    return out


def main(bags: list[Path], poses: str, out: Path, extractor: str = DEFAULT_EXTRACTOR, weights: str | None = None,
         max_keypoints: int = 2048, estimator: str = "poselib", threshold_px: float = 1.0, ratio: float | None = None,
         seed: int = 0, ref_spacing_m: float = 10.0, query_spacing_m: float = 2.0, max_distance_m: float = 8.0,
         max_angle_deg: float = 45.0, overwrite: bool = False, extractor_options: dict | str | None = None,
         ex: Extractor | None = None, workers: int = 0, max_frames: int = 0) -> dict:
    out = Path(out)
    check_output_path(out, overwrite, "benchmark")
    if estimator not in ESTIMATORS:
        raise InputError(f"unknown --estimator {estimator!r}; known: {', '.join(ESTIMATORS)}")
    trajs, skipped = load_benchmark_trajectories(bags, poses, max_frames)
    ex = ex or make_extractor(extractor, weights, max_keypoints, extractor_options)
    by_name = {n: (t, i) for t in trajs for i, n in enumerate(t.names)}
    errors: dict[tuple[str, str], list[float]] = {}
    jobs, empty = [], []
    rng = np.random.default_rng(seed)
    for ref, query in itertools.product(trajs, trajs):
        pairs = benchmark_pairs(ref.frameset(), query.frameset(), ref_spacing_m, query_spacing_m,
                                max_distance_m, max_angle_deg)
        errors[(ref.traj, query.traj)] = []
        if not pairs:
            empty.append({"reference": ref.traj, "query": query.traj, "reason": "no keyframes in range"})
        jobs += [(ref.traj, query.traj, a, b, int(rng.integers(2**31))) for a, b in pairs]
    # every image of a pair once, torch on all its threads first; then the estimator threads
    cache: dict[str, dict] = {}
    for name in tqdm(dict.fromkeys(n for job in jobs for n in job[2:4]), desc="extract", unit="img", leave=False):
        t, i = by_name[name]
        cache[name] = ex.extract(t.images[i])

    def run(job: tuple) -> dict:
        ref, query, a, b, pair_seed = job
        (ta, ia), (tb, ib) = by_name[a], by_name[b]
        T_gt = relative_pose(ta.T_w_c[ia], tb.T_w_c[ib])  # reference camera → query camera
        r = evaluate_pair(cache[a], cache[b], ta.camera.K, tb.camera.K, T_gt, estimator, threshold_px, pair_seed,
                          ratio, ((ta.camera.width, ta.camera.height), (tb.camera.width, tb.camera.height)))
        return {"reference": ref, "query": query, "name0": a, "name1": b, **r}

    # poselib and the matcher's BLAS release the GIL: pairs run on ``workers`` threads,
    # each with the seed it had in the serial order, so the results do not depend on the thread count
    with ThreadPoolExecutor(max(1, workers or (os.cpu_count() or 1))) as pool:
        per_pair = list(tqdm(pool.map(run, jobs), total=len(jobs), desc="pairs", unit="pair", leave=False))
    for r in per_pair:
        errors[(r["reference"], r["query"])].append(r["error_deg"])
    agg = aggregate_relative(errors)
    method = f"{extractor}+MNN+{estimator}"
    results = {"method": method, "config": {"bags": [str(b) for b in bags], "poses": str(poses), "extractor": extractor,
                                            "weights": weights, "extractor_options": extractor_options,
                                            "max_keypoints": max_keypoints, "estimator": estimator,
                                            "threshold_px": threshold_px, "ratio": ratio, "seed": seed,
                                            "ref_spacing_m": ref_spacing_m, "query_spacing_m": query_spacing_m,
                                            "max_distance_m": max_distance_m, "max_angle_deg": max_angle_deg},
               **agg, "empty_trajectory_pairs": empty, "skipped_bags": skipped, "pairs": per_pair}
    with atomic_path(out, "benchmark") as tmp:
        tmp.mkdir()
        atomic_write_text(tmp / "results.json", json.dumps(display_paths(results, out), indent=1) + "\n")
        atomic_write_text(tmp / "tables.md", tables_markdown(agg, method))
        plot_error_cdf(errors, tmp / "cdf.png")
    logger.info("relative benchmark: %d pairs; intra median %.2f°, cross median %.2f°", len(per_pair),
                agg["table2"]["intra"]["median_deg"], agg["table2"]["cross"]["median_deg"])
    return results


def add_input_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments every trajectory benchmark takes (relative and absolute)."""
    p.add_argument("--bags", nargs="+", type=Path, required=True, help="trajectory bags (one place)")
    p.add_argument("--poses", required=True, help="MAP_DIR/joint (its poses.txt) or 'truth' (ground_truth/pose)")
    p.add_argument("--extractor", default=DEFAULT_EXTRACTOR, choices=sorted(REGISTRY))
    p.add_argument("--weights", default=None)
    p.add_argument("--extractor-options", default="",
                   help='JSON extractor options, e.g. \'{"min_size": 96}\' for the R2D2 pyramid on small images')
    p.add_argument("--max-frames", type=int, default=0, metavar="N",
                   help="only each trajectory's first N frames (a shorter stretch of the place; 0: all)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_input_arguments(p)
    p.add_argument("--max-keypoints", type=int, default=2048)
    p.add_argument("--estimator", default="poselib", choices=ESTIMATORS, help="robust essential-matrix estimator")
    p.add_argument("--threshold-px", type=float, default=1.0, help="epipolar inlier threshold (px)")
    p.add_argument("--ratio", type=float, default=None, help="ratio test for the matcher (default off)")
    p.add_argument("--seed", type=int, default=0, help="seed of the robust estimator")
    p.add_argument("--workers", type=int, default=0, help="threads estimating pairs (0: one per core)")
    p.add_argument("--out", type=Path, required=True, help="run directory")
    p.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    main(args.bags, args.poses, args.out, args.extractor, args.weights, args.max_keypoints, args.estimator,
         args.threshold_px, args.ratio, args.seed, overwrite=args.overwrite,
         extractor_options=args.extractor_options, workers=args.workers, max_frames=args.max_frames)
    return 0
