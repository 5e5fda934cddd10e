"""Relative-pose estimators on the relative benchmark's own data: poselib vs pycolmap vs OpenCV USAC.

Same SIFT + mutual-NN matches for every estimator (benchmark pairs of synthetic bags, truth poses),
error = max(rotation, translation direction), failures 180°; also end-to-end pairs/s
(extract + match + estimate). Usage:

    .venv/bin/python bench/bench_estimators.py BAG... [--seeds 0 1 2] [--ratio 0.9]
"""
from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

import numpy as np

from icdc_ros.benchmark.metrics import pose_auc
from icdc_ros.benchmark.relative import evaluate_pair
from icdc_ros.features.registry import build_extractor
from icdc_ros.geometry.pairs import benchmark_pairs
from icdc_ros.geometry.poses import relative_pose
from icdc_ros.sfm.frames import load_trajectory
from icdc_ros.sfm.two_view import ESTIMATORS
from icdc_ros.utils import cpu_model


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("bags", nargs="+", type=Path)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--ratio", type=float, default=0.9)
    a = ap.parse_args()
    trajs = [load_trajectory(b) for b in a.bags]
    for t in trajs:
        t.T_w_c = t.T_gt
    ex = build_extractor("sift", max_keypoints=2048)
    by = {n: (t, i) for t in trajs for i, n in enumerate(t.names)}
    pairs = [p for r, q in itertools.product(trajs, trajs) for p in benchmark_pairs(r.frameset(), q.frameset())]
    t0 = time.perf_counter()
    feats = {n: ex.extract(by[n][0].images[by[n][1]]) for n in {x for p in pairs for x in p}}
    t_ex = time.perf_counter() - t0
    w, h = trajs[0].camera.width, trajs[0].camera.height
    print(f"machine: {cpu_model()}, {len(__import__('os').sched_getaffinity(0))} cores; {len(pairs)} pairs at {w}x{h}, "
          f"SIFT 2048 + MNN ratio {a.ratio}; extraction {t_ex / len(feats) * 1000:.0f} ms/image\n")
    print("| estimator | seed | median ° | p90 ° | AUC@5/10/20 % | failed | ms/pair (match+estimate) |")
    print("|---|---|---|---|---|---|---|")
    for est in ESTIMATORS:
        for seed in a.seeds:
            errs, t1 = [], time.perf_counter()
            for k, (x, y) in enumerate(pairs):
                (tx, ix), (ty, iy) = by[x], by[y]
                r = evaluate_pair(feats[x], feats[y], tx.camera.K, ty.camera.K, relative_pose(tx.T_w_c[ix], ty.T_w_c[iy]),
                                  est, 1.0, seed * 100003 + k, a.ratio, ((w, h), (w, h)))
                errs.append(r["error_deg"])
            dt = (time.perf_counter() - t1) / len(pairs) * 1000
            auc = pose_auc(errs)
            print(f"| {est} | {seed} | {np.median(errs):.2f} | {np.percentile(errs, 90):.2f} | "
                  f"{'/'.join(f'{100 * v:.1f}' for v in auc)} | {sum(e >= 180 for e in errs)} | {dt:.1f} |")
    print(f"\nend to end (extract 2 images + match + poselib) ≈ {1000 / (2 * t_ex / len(feats) * 1000 + dt):.1f} pairs/s "
          "(last estimator's timing)")


if __name__ == "__main__":
    main()
