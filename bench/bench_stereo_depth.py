"""How good would dense stereo depth be as NeRF supervision? OpenCV SGBM on the rectified cam0/cam1 pairs of a
synthetic stereo recording, against its ground-truth depth — beside the accuracy of the SIFT map's points
that supervise the sample's NeRFs today (``bench/RESULTS_correspondences.md``, last section).

    .venv/bin/icdc synth --preset default --seed 0 --out /tmp/synth_default --no-bags      # stereo 400×200
    .venv/bin/python bench/bench_stereo_depth.py --recordings /tmp/synth_default/recordings [--traj P1/P1_sunny]

Depth z = f · B / d for disparities d > 0.5 px (SGBM semi-global, 5×5 blocks, 64 disparities, left-right
check 1 px); valid share, median relative error and the share more than 20 % off, per truth range.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from icdc_ros.data.fourseasons import read_calibration


def sgbm(block: int = 5, disparities: int = 64):
    return cv2.StereoSGBM_create(minDisparity=0, numDisparities=disparities, blockSize=block, P1=8 * block ** 2,
                                 P2=32 * block ** 2, uniquenessRatio=10, speckleWindowSize=50, speckleRange=1,
                                 disp12MaxDiff=1, mode=cv2.STEREO_SGBM_MODE_HH)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recordings", type=Path, required=True, help="recordings/ of icdc synth (stereo preset)")
    ap.add_argument("--traj", default="P1/P1_sunny", help="PLACE/TRAJ under recordings/")
    ap.add_argument("--frames", type=int, default=20)
    args = ap.parse_args()
    calib = read_calibration(args.recordings / "calibration")
    fx, baseline = calib.cam0.fx, calib.baseline_m
    rec = args.recordings / args.traj
    names = sorted((rec / "undistorted_images" / "cam0").glob("*.png"))[: args.frames]
    if not names or not (rec / "undistorted_images" / "cam1").is_dir():
        raise SystemExit(f"{rec}: no stereo images (generate with --preset default)")
    matcher = sgbm()
    zs, ts = [], []
    for p in names:
        left = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        right = cv2.imread(str(rec / "undistorted_images" / "cam1" / p.name), cv2.IMREAD_GRAYSCALE)
        d = matcher.compute(left, right).astype(np.float32) / 16
        zs.append(np.where(d > 0.5, fx * baseline / np.maximum(d, 1e-6), np.nan).ravel())
        ts.append(np.load(rec / "ground_truth" / "depth" / "cam0" / f"{p.stem}.npy").ravel())
    z, t = np.concatenate(zs), np.concatenate(ts)
    h, w = left.shape
    print(f"SGBM on {len(names)} frames of {args.traj} ({w}×{h}, f = {fx:.1f} px, baseline {baseline:.2f} m)\n")
    print("| truth depth | valid | median rel. error | > 20 % off | within 15 cm |")
    print("|---|---:|---:|---:|---:|")
    for lo, hi in ((0, 20), (0, 5), (5, 10), (10, 20)):
        m = np.isfinite(t) & (t > lo) & (t <= hi)
        v = m & np.isfinite(z)
        r = np.abs(z[v] - t[v]) / t[v]
        print(f"| {lo}–{hi} m | {100 * v.sum() / max(m.sum(), 1):.1f} % | {100 * np.median(r):.2f} % | "
              f"{100 * (r > 0.2).mean():.1f} % | {100 * (np.abs(z[v] - t[v]) <= 0.15).mean():.1f} % |")


if __name__ == "__main__":
    main()
