"""SGBM depth quality per visual domain: plain and filtered ``icdc_ros.nerf.stereo.sgbm_depth`` (what ``icdc
train-nerf`` samples on stereo bags) against the ground-truth depth of a small generated stereo place with one
trajectory per domain (sunny, snow, dusk, night) at the sample's likely size and severity.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_stereo_quality.py [--width 320 --height 160 --frames 20
        --severity 0.5] [--write bench/RESULTS_stereo.md]

Per domain and matcher: the share of cam0 pixels with SGBM depth (≥ the 3 px disparity floor), and at true
depth ≤ 10 m and ≤ 20 m the coverage (share of the pixels in range with SGBM depth), the median |z_sgbm −
z_true|, the share within 15 cm and the share more than 1 m off; "+ 2-view" rows keep only the pixels the
previous or next frame's stereo depth confirms (``NerfConfig.stereo_consistency_px``; here on truth poses).
The place is generated into a temporary directory (recordings only, no bags).
"""
from __future__ import annotations

import argparse
import datetime
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from icdc_ros.data.fourseasons import read_calibration, read_ground_truth
from icdc_ros.data.synth import generate
from icdc_ros.data.synth.domains import PRESETS, PlaceSpec, TrajectorySpec
from icdc_ros.nerf.stereo import seen_by_neighbours, sgbm_depth
from icdc_ros.utils import atomic_write_text, cpu_model, display_paths

DOMAINS = ("sunny", "snow", "dusk", "night")


def stereo_place(out: Path, width: int, height: int, frames: int, severity: float,
                 domains: tuple[str, ...] = DOMAINS, seed: int = 0) -> Path:
    """Generate one straight stereo place ``Q`` with a trajectory per domain (recordings only); returns
    its recordings/ directory."""
    preset = replace(PRESETS["sample_stereo"], width=width, height=height, frames=frames, severity=severity,
                     places=(PlaceSpec("Q", "straight", tuple(TrajectorySpec(d) for d in domains)),))
    generate(out, preset, seed=seed, bags=False)
    return out / "recordings"


def load_pairs(recordings: Path, traj: str) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(cam0 image, cam1 image, true cam0 depth) per frame of ``recordings/<place>/<traj>``."""
    rec = recordings / traj
    names = sorted((rec / "undistorted_images" / "cam0").glob("*.png"))
    return [(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE),
             cv2.imread(str(rec / "undistorted_images" / "cam1" / p.name), cv2.IMREAD_GRAYSCALE),
             np.load(rec / "ground_truth" / "depth" / "cam0" / f"{p.stem}.npy")) for p in names]


def depth_quality(z: np.ndarray, truth: np.ndarray) -> dict:
    """Quality of stereo depth ``z`` (NaN invalid) against ``truth`` (NaN sky), both any shape."""
    z, t = z.ravel(), truth.ravel()
    q = {"valid": float(np.isfinite(z).mean())}
    for hi in (10, 20):
        m = np.isfinite(t) & (t <= hi)
        v = m & np.isfinite(z)
        e = np.abs(z[v] - t[v])
        q[hi] = {"coverage": float(v.sum() / max(m.sum(), 1)), "median": float(np.median(e)) if len(e) else np.nan,
                 "within15": float((e <= 0.15).mean()) if len(e) else 0.0,
                 "over1m": float((e > 1.0).mean()) if len(e) else 0.0}
    return q


def measure(recordings: Path, place: str = "Q", domains: tuple[str, ...] = DOMAINS,
            consistency_px: tuple[float, ...] = (0.5,)) -> list[tuple[str, str, dict]]:
    """(domain, matcher, quality) for the plain and the filtered matcher on every trajectory, each also
    with the two-view check of ``stereo_consistency_px`` = each of ``consistency_px`` (on truth poses;
    training uses the map's)."""
    calib = read_calibration(recordings / "calibration")
    cam, B = calib.cam0, calib.baseline_m
    rows = []
    for dom in domains:
        rec = recordings / place / f"{place}_{dom}"
        pairs = load_pairs(recordings, f"{place}/{place}_{dom}")
        stamps = np.array(sorted(int(p.stem) for p in (rec / "undistorted_images" / "cam0").glob("*.png")))
        T = list(read_ground_truth(rec, stamps).T_w_c)
        t = np.stack([p[2] for p in pairs])
        for name, filtered in (("plain", False), ("filtered", True)):
            z = [sgbm_depth(a, b, cam.fx, B, filtered=filtered) for a, b, _ in pairs]
            rows.append((dom, name, depth_quality(np.stack(z), t)))
            for tol in consistency_px:
                seen = [np.where(seen_by_neighbours(z, T, k, cam, cam.fx * B, tol), z[k], np.nan)
                        for k in range(len(z))]
                rows.append((dom, f"{name} + 2-view {tol:g} px", depth_quality(np.stack(seen), t)))
    return rows


def table(rows: list[tuple[str, str, dict]]) -> str:
    head = ("| domain | SGBM | pixels with depth | ≤ 10 m: coverage | median error | within 15 cm | > 1 m off "
            "| ≤ 20 m: coverage | median error | within 15 cm | > 1 m off |\n|---|---|" + "---:|" * 9 + "\n")
    body = ""
    for dom, name, q in rows:
        cells = [f"{100 * q['valid']:.1f} %"]
        for hi in (10, 20):
            r = q[hi]
            cells += [f"{100 * r['coverage']:.1f} %", f"{r['median']:.3f} m", f"{100 * r['within15']:.1f} %",
                      f"{100 * r['over1m']:.1f} %"]
        body += f"| {dom} | {name} | " + " | ".join(cells) + " |\n"
    return head + body


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=160)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--severity", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--consistency", type=float, nargs="*", default=[0.5],
                    help="stereo_consistency_px values of the two-view rows (none: no such rows)")
    ap.add_argument("--write", type=Path, help="write the table with command, machine and date here (markdown)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory(prefix="stereo_quality_") as tmp:
        rec = stereo_place(Path(tmp) / "place", args.width, args.height, args.frames, args.severity, seed=args.seed)
        calib = read_calibration(rec / "calibration")
        rows = measure(rec, consistency_px=tuple(args.consistency))
    text = (f"SGBM depth against the truth, one straight place, {args.frames} frames per domain at "
            f"{args.width}×{args.height} (f = {calib.cam0.fx:.1f} px, baseline {calib.baseline_m:.2f} m), "
            f"severity {args.severity:g}, seed {args.seed}; disparity floor 3 px.\n\n" + table(rows))
    print(text)
    if args.write:
        cmd = "OMP_NUM_THREADS=1 .venv/bin/python " + " ".join(["bench/bench_stereo_quality.py"] + display_paths(sys.argv[1:]))
        atomic_write_text(args.write, f"## SGBM depth per domain\n\n`{cmd}`  \nmachine: {cpu_model()}, date: "
                                      f"{datetime.date.today().isoformat()}\n\n{text}")


if __name__ == "__main__":
    main()
