"""Extractor-training benchmark (issue 8): steps/s and the held-out loss after M minutes, on this CPU.

    .venv/bin/python bench/bench_train.py [--parts speed,grid,heldout] [--minutes 5] [--out bench/RESULTS_train.md]

* speed:   training steps/s for batch 4 of 192×192 crops, R2D2 (official architecture, from the official
           weights) and SiLK (full width, scratch), fp32 and bf16 autocast (one warm-up step, then timed ones).
* grid:    the CPU-default candidates (crop, batch, frozen layers, widths) in fp32, s/step.
* heldout: ``icdc train-extractor``'s library loop with the CPU defaults for ``--minutes`` per extractor:
           the held-out loss of the initial weights (the reference) and after training.

Data: homography pairs (each image with itself; the augmentation's random homography is the
supervision) of the real 4Seasons season frames and Sacre Coeur photos in ../shared/data, written to a
temporary docs/design.md §5 dataset (nothing copied into the repo); random textures when absent.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from icdc_ros.correspondence.dataset import write_frame, write_pair
from icdc_ros.features.dataset import CorrespondenceDataset, identity_matches
from icdc_ros.features.train import DEVICE_DEFAULTS, TrainConfig, Trainer, native_bf16
from icdc_ros.utils import cpu_model, display_paths

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def make_dataset(root: Path, max_side: int = 400) -> Path:
    images = sorted((SHARED / "fourseasons_sample" / "seasons").glob("*/*.png")) + \
        sorted((SHARED / "sacre_coeur" / "mapping").glob("*.jpg"))
    rng = np.random.default_rng(0)
    arrays = []
    for p in images:
        im = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
        s = max_side / max(im.shape[:2])
        arrays.append(cv2.resize(im, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else im)
    if not arrays:  # a user's clone without ../shared/data
        arrays = [(cv2.GaussianBlur(rng.random((300, 400, 3)), (0, 0), 2) * 255).astype(np.uint8) for _ in range(20)]
    for k, im in enumerate(arrays):
        frame = f"img{k:02d}/cam0/{k}"
        write_frame(root, frame, im, np.eye(3), np.eye(4))
        write_pair(root, frame, frame, identity_matches(*im.shape[:2], step=4), intra=True, source="homography")
    return root


def time_steps(cfg: TrainConfig, data: Path, n: int) -> float:
    """Seconds per step (median of ``n`` timed steps after one warm-up)."""
    tmp = Path(tempfile.mkdtemp())
    try:
        tr = Trainer(cfg, tmp / "ckpt", CorrespondenceDataset([data]))
        tr.train_step(tr.sample_batch(0))
        times = []
        for s in range(n):
            pairs = tr.sample_batch(s + 1)
            t = time.perf_counter()
            tr.train_step(pairs)
            times.append(time.perf_counter() - t)
        return float(np.median(times))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--parts", default="speed,grid,heldout")
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--threads", type=int, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--extractors", default="r2d2,silk")
    ap.add_argument("--precisions", default="fp32,bf16", help="bf16 is measured on 1 × 96² and extrapolated")
    ap.add_argument("--out", default=str(Path(__file__).with_name("RESULTS_train.md")))
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    extractors = args.extractors.split(",")
    parts = args.parts.split(",")
    cpu = cpu_model()
    lines = ["# Extractor training on this CPU (issue 8)", "",
             f"Command: `.venv/bin/python bench/bench_train.py {' '.join(display_paths(sys.argv[1:]))}`",
             f"Machine: {cpu}, {torch.get_num_threads()} threads, torch {torch.__version__}, native bf16: "
             f"{native_bf16(torch.device('cpu'))}. Shared with other engineers' jobs: timings are noisy.", ""]
    root = Path(tempfile.mkdtemp()) / "data"
    data = make_dataset(root)
    n_pairs = len(CorrespondenceDataset([data]))
    lines.append(f"Data: {n_pairs} homography pairs of real 4Seasons / Sacre Coeur images (longest side 400 px).\n")

    def report(line: str) -> None:
        print(line, flush=True)
        lines.append(line)

    if "speed" in parts:
        report("## Steps/s, batch 4 of 192×192 crops\n\nfp32 measured at batch 4 × 192²; bf16 autocast is over 10× slower "
               "on this CPU (no native bf16), so its ratio to fp32 is measured on batch 1 × 96² side by side and the "
               "192² figure extrapolated from it.\n\n| extractor | precision | s/step (4 × 192²) | steps/s | "
               "s/step (1 × 96²) |\n|---|---|---|---|---|")
        for ext in extractors:
            width = dict(silk_width=1.0) if ext == "silk" else {}  # full width for both
            small = {prec: time_steps(TrainConfig(extractor=ext, batch=1, crop=96, precision=prec, device="cpu", **width),
                                      data, 1) for prec in args.precisions.split(",")}
            full = time_steps(TrainConfig(extractor=ext, batch=4, crop=192, precision="fp32", device="cpu", **width), data, 1)
            report(f"| {ext} | fp32 | {full:.1f} | {1 / full:.4f} | {small['fp32']:.2f} |")
            if "bf16" in small:
                est = full * small["bf16"] / small["fp32"]
                report(f"| {ext} | bf16 | ≈{est:.0f} (extrapolated) | ≈{1 / est:.4f} | {small['bf16']:.2f} |")
        report("")
    if "grid" in parts:
        report("## CPU-default candidates (fp32, s/step)\n\n| extractor | crop | batch | option | s/step | px/s |\n"
               "|---|---|---|---|---|---|")
        grid = [("r2d2", 128, 2, {}), ("r2d2", 96, 2, {}), ("r2d2", 128, 2, {"freeze_layers": 4}),
                ("silk", 128, 2, {"silk_width": 1.0}), ("silk", 128, 2, {"silk_width": 0.5})]
        for ext, crop, batch, opt in grid:
            cfg = TrainConfig(extractor=ext, batch=batch, crop=crop, precision="fp32", device="cpu", **opt)
            s = time_steps(cfg, data, 2)
            report(f"| {ext} | {crop} | {batch} | {opt or '-'} | {s:.2f} | {2 * batch * crop * crop / s:,.0f} |")
        report("")
    if "heldout" in parts:
        d = DEVICE_DEFAULTS["cpu"]
        report(f"## Held-out loss after {args.minutes} min (CPU defaults: batch {d['batch']}, crop {d['crop']}, "
               f"SiLK width {d['silk_width']}, fp32)\n\n"
               "| extractor | init | steps | held-out loss, initial weights | after training |\n|---|---|---|---|---|")
        for ext in extractors:
            tmp = Path(tempfile.mkdtemp())
            cfg = TrainConfig(extractor=ext, minutes=args.minutes, steps=10 ** 6, precision="fp32", device="cpu",
                              val_every=10 ** 6, checkpoint_every=10 ** 6, held_out_fraction=0.2)
            res = Trainer(cfg, tmp / "ckpt", CorrespondenceDataset([data])).fit()
            init = "official weights" if ext == "r2d2" else "scratch"
            report(f"| {ext} | {init} | {res['step']} | {res['initial_val']:.4f} | {res['final_val']:.4f} |")
            shutil.rmtree(tmp, ignore_errors=True)
        report("")
    shutil.rmtree(root.parent, ignore_errors=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
