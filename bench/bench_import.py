"""Import throughput (frames/s) of ``icdc import-4seasons`` on a synthetic 800×400 stereo recording,
side by side with the I/O floor measured in the same run: reading and PNG-decoding the same images
with cv2 (what any importer must at least do).

    .venv/bin/python bench/bench_import.py [--frames 300] [--repeats 3] [--out bench/RESULTS_import.md]

The recording (random-texture 8-bit images, GNSS anchors every 4th frame, VIO for every frame) is
generated under /tmp and removed afterwards. A stereo frame = one cam0 + one cam1 image.
"""
from __future__ import annotations

import argparse
import logging
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from icdc_ros.data.importer import import_recording
from icdc_ros.geometry.poses import make_pose, pose_to_tq
from icdc_ros.utils import cpu_model, display_paths, logger

W, H = 800, 400


def texture(rng: np.random.Generator) -> np.ndarray:
    """Street-ish texture: blurred noise at three scales plus fine grain (PNG ~ the real 150 KB)."""
    img = np.zeros((H * 2, W * 2), np.float32)
    for sigma, amp in ((40, 90), (8, 50), (2, 25)):
        img += amp * cv2.GaussianBlur(rng.standard_normal(img.shape).astype(np.float32), (0, 0), sigma) * sigma / 2
    img += rng.normal(0, 4, img.shape)
    return np.clip(img + 110, 0, 255).astype(np.uint8)


def make_recording(root: Path, n: int, seed: int = 0) -> tuple[Path, Path]:
    rng = np.random.default_rng(seed)
    rec, calib = root / "recording_2021-01-01_00-00-00", root / "calibration"
    calib.mkdir(parents=True)
    (calib / "undistorted_calib_0.txt").write_text(f"Pinhole 500.0 500.0 399.5 199.5 0 0 0 0\n{W} {H}\ncrop\n{W} {H}\n")
    (calib / "undistorted_calib_stereo.txt").write_text("1 0 0 -0.3\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    base = texture(rng)
    stamps = 1_600_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 33_333_333
    times, gnss, vio = [], ["# timestamp_ns, tran_x, tran_y, tran_z, quat_x, quat_y, quat_z, quat_w, scale, fusion_quality, v3"], []
    for cam in ("cam0", "cam1"):
        (rec / "undistorted_images" / cam).mkdir(parents=True)
    for i, s in enumerate(stamps):
        for c, cam in enumerate(("cam0", "cam1")):
            dx, dy = (3 * i + 17 * c) % W, (i // 7) % H
            cv2.imwrite(str(rec / "undistorted_images" / cam / f"{s}.png"), base[dy:dy + H, dx:dx + W])
        t, q = pose_to_tq(make_pose(np.eye(3), [0.0, 0.0, 0.5 * i]))
        times.append(f"{s} {s / 1e9:.10f} 5.0")
        if i % 4 == 0:
            gnss.append(",".join([str(s), *(f"{v:.6f}" for v in [*t, *q]), "1.0", "2"]))
        vio.append(f"{s / 1e9:.9f} " + " ".join(f"{v:.9f}" for v in [*(1.02 * t), *q]))
    for name, lines in (("times.txt", times), ("GNSSPoses.txt", gnss), ("result.txt", vio)):
        (rec / name).write_text("\n".join(lines) + "\n")
    return rec, calib


def io_floor(rec: Path) -> float:
    t0 = time.perf_counter()
    for cam in ("cam0", "cam1"):
        for p in sorted((rec / "undistorted_images" / cam).glob("*.png")):
            assert cv2.imread(str(p), cv2.IMREAD_UNCHANGED) is not None
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("RESULTS_import.md"))
    args = ap.parse_args()
    logger.setLevel(logging.WARNING)
    root = Path(tempfile.mkdtemp(prefix="icdc_bench_import_", dir="/tmp"))
    try:
        rec, calib = make_recording(root, args.frames)
        png_mb = sum(p.stat().st_size for p in rec.rglob("*.png")) / 1e6
        floor, imp = [], []
        for _ in range(args.repeats):  # interleaved, same warm page cache for both
            floor.append(io_floor(rec))
            t0 = time.perf_counter()
            bag = import_recording(rec, calib, root / "bag", overwrite=True)
            imp.append(time.perf_counter() - t0)
        bag_mb = sum(p.stat().st_size for p in bag.iterdir()) / 1e6
    finally:
        shutil.rmtree(root, ignore_errors=True)
    n = args.frames
    f_floor, f_imp = statistics.median(floor), statistics.median(imp)
    cpu = cpu_model()
    rows = [
        ("read + PNG-decode (cv2, 1 thread), the I/O floor", f_floor, n / f_floor),
        ("`import_recording` (2 decode threads, serialise, zstd MCAP write)", f_imp, n / f_imp),
    ]
    table = "\n".join(f"| {name} | {t:.2f} | {fps:.1f} | {2 * n * W * H / 1e6 / t:.1f} |" for name, t, fps in rows)
    text = f"""# Import throughput (`bench/bench_import.py`)

Command: `{' '.join(['.venv/bin/python', 'bench/bench_import.py'] + display_paths(sys.argv[1:]))}`
Machine: {cpu}, {len(__import__('os').sched_getaffinity(0))} cores, Python {platform.python_version()}, OpenCV {cv2.__version__}.
Input: synthetic stereo recording, {n} frames × 2 cameras, {W}×{H} mono8 PNG ({png_mb:.0f} MB of PNG),
GNSS anchors every 4th frame, VIO for every frame; bag written: {bag_mb:.0f} MB (zstd chunks).
Median of {args.repeats} interleaved runs; a frame = one stereo pair; MB/s of raw pixels.

| step | seconds | frames/s | raw MB/s |
|---|---|---|---|
{table}

Import / floor: {f_floor / f_imp:.2f} of the floor's rate (the importer also serialises and compresses).
"""
    print(text)
    args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
