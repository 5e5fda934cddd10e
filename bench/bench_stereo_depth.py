"""How good is dense stereo depth as NeRF supervision? ``icdc_ros.nerf.stereo.sgbm_depth`` (what ``icdc
train-nerf`` samples on stereo bags) on the rectified cam0/cam1 pairs of a synthetic stereo recording, against
its ground-truth depth — beside the accuracy of the SIFT map's points (``bench/RESULTS_correspondences.md``).

    .venv/bin/icdc synth --preset sample_stereo --seed 0 --out .cache/sample_stereo      # the sample's P1, stereo
    .venv/bin/python bench/bench_stereo_depth.py --recordings .cache/sample_stereo/recordings [--traj P1/P1_dusk]

Depth z = f · B / d for disparities d ≥ ``--min-disparity`` px (``sgbm_depth``'s default, filtered matcher);
valid share, median relative error and the share more than 20 % off, per truth range. Per domain, plain
against filtered: ``bench/bench_stereo_quality.py``.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from icdc_ros.data.fourseasons import read_calibration
from icdc_ros.nerf.stereo import sgbm_depth


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recordings", type=Path, required=True, help="recordings/ of icdc synth (stereo preset)")
    ap.add_argument("--traj", default="P1/P1_sunny", help="PLACE/TRAJ under recordings/")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--min-disparity", type=float, default=3.0, help="disparity floor in px (NerfConfig's default)")
    args = ap.parse_args()
    calib = read_calibration(args.recordings / "calibration")
    fx, baseline = calib.cam0.fx, calib.baseline_m
    rec = args.recordings / args.traj
    names = sorted((rec / "undistorted_images" / "cam0").glob("*.png"))[: args.frames]
    if not names or not (rec / "undistorted_images" / "cam1").is_dir():
        raise SystemExit(f"{rec}: no stereo images (generate with --preset sample_stereo or default)")
    zs, ts = [], []
    for p in names:
        left = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        right = cv2.imread(str(rec / "undistorted_images" / "cam1" / p.name), cv2.IMREAD_GRAYSCALE)
        zs.append(sgbm_depth(left, right, fx, baseline, args.min_disparity).ravel())
        ts.append(np.load(rec / "ground_truth" / "depth" / "cam0" / f"{p.stem}.npy").ravel())
    z, t = np.concatenate(zs), np.concatenate(ts)
    h, w = left.shape
    print(f"SGBM on {len(names)} frames of {args.traj} ({w}×{h}, f = {fx:.1f} px, baseline {baseline:.2f} m, "
          f"disparity ≥ {args.min_disparity:g} px)\n")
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
