"""Block-NeRF benchmark: the occupancy-grid + importance sampler vs the naive configuration of DESIGN §9
(one pass of 64 samples uniform in disparity, no occupancy grid; same field, rays and time budget), on the
committed sample bag P1_sunny, block_000, held-out frames (every 5th), true depth ≤ 20 / ≤ 40 m.

The map is the TEST stand-in (icdc_ros.nerf.testmap: 300 pixels per frame from the truth depth with 1 %
noise, as DESIGN §9's probe) until `icdc refine-map` lands. Writes bench/RESULTS_nerf.md and
bench/nerf_depth.png.  Run: .venv/bin/python bench/bench_nerf.py [--minutes 1 3] [--naive-minutes 3]
"""
from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import torch

from icdc_ros.nerf.config import NerfConfig
from icdc_ros.nerf.evaluate import evaluate
from icdc_ros.nerf.testmap import write_truth_map
from icdc_ros.nerf.train import train
from icdc_ros.utils import cpu_model, setup_logging

REPO = Path(__file__).resolve().parents[1]
EVAL_FRAMES = 2  # held-out frames of block_000 rendered at 200×100 (rendering is slow on the shared CPU)
BAG = REPO / "bags" / "P1" / "P1_sunny"



def one(work: Path, name: str, cfg: NerfConfig, minutes: float) -> dict:
    out = work / name
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.time()
    man = train([BAG], work / "map", out / "nerf", cfg, minutes, holdout_every=5, shard=(0, 2))[0]
    wall = time.time() - t0
    t1 = time.time()
    rep = evaluate(out / "nerf", BAG, out / "eval", max_frames=EVAL_FRAMES)
    s = rep["summary"].get("block_000")
    n_px = sum(1 for r in rep["per_frame"] if r["block"] == "block_000") * 200 * 100
    render_s = (time.time() - t1)
    row = {"name": name, "sampler": cfg.sampler, "minutes": minutes, "status": man["status"],
           "reason": man.get("reason", ""), "steps": man.get("steps"), "it_per_s": man.get("it_per_s"),
           "keypoint_error_m": man.get("keypoint_error_m"), "train_wall_s": wall,
           "rays_per_s_eval_incl_io": n_px / max(render_s, 1e-9), "summary": s,
           "weights_bytes": (out / "nerf" / "P1_sunny" / "block_000.pt").stat().st_size
           if man["status"] == "trained" else 0}
    if (out / "eval" / "depth.png").is_file():
        shutil.copy(out / "eval" / "depth.png", REPO / "bench" / f"nerf_depth_{name}.png")
    print(json.dumps({k: v for k, v in row.items() if k != "summary"}), flush=True)
    return row


def fmt(row: dict) -> list[str]:
    s = row["summary"]
    if not s:
        return [f"| {row['name']} | {row['minutes']} | {row['status']} | – | – | – | – | – | – | – |"]
    out = []
    for key in ("crossing", "expected"):
        a, b = s[f"{key}_le20m"], s[f"{key}_le40m"]
        out.append(f"| {row['name']} | {row['minutes']} | {key} | {row['steps']} | {row['it_per_s']:.2f} | "
                   f"{a['median_abs_m']:.3f} | {100 * a['within_15cm']:.1f} % | {100 * a['coverage']:.1f} % | "
                   f"{100 * b['median_rel']:.2f} % | {100 * b['within_15cm']:.1f} % | {s['psnr']:.2f} | "
                   f"{row['rays_per_s_eval_incl_io']:.0f} |")
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--minutes", type=float, nargs="+", default=[1.0, 3.0])
    p.add_argument("--naive-minutes", type=float, default=3.0)
    p.add_argument("--work", type=Path, default=REPO / ".cache" / "bench_nerf")
    a = p.parse_args()
    setup_logging()
    a.work.mkdir(parents=True, exist_ok=True)
    if not (a.work / "map" / "joint").is_dir():
        write_truth_map([BAG], a.work / "map")
    rows = [one(a.work, f"occupancy_{m:g}min", NerfConfig(keypoint_error_threshold_m=1e3), m) for m in a.minutes]
    rows.append(one(a.work, f"naive_{a.naive_minutes:g}min", NerfConfig(sampler="naive", keypoint_error_threshold_m=1e3), a.naive_minutes))
    (a.work / "results.json").write_text(json.dumps(rows, indent=1))
    import os

    lines = ["# Block NeRF benchmark (bench/bench_nerf.py)", "",
             f"Command: `.venv/bin/python bench/bench_nerf.py --minutes {' '.join(f'{m:g}' for m in a.minutes)} "
             f"--naive-minutes {a.naive_minutes:g}`  ",
             f"Machine: {cpu_model()}, {os.cpu_count()} cores shared with other engineers' jobs (load average "
             f"{os.getloadavg()[0]:.1f} at the end), torch {torch.__version__}, 1 intra-op thread "
             "(ICDC_TORCH_THREADS=1; 2 threads were 4-10x slower under that load).  ",
             "Data: committed sample bag P1_sunny (200×100 mono8), block_000 (22 training frames), held-out every 5th "
             "frame (the first EVAL_FRAMES of block_000 are evaluated), truth-derived TEST map (300 px/frame, 1 % depth noise).  ",
             "Field: 12 levels × 2^13 × 2 hash grid, MLP 64, 512 + 128 keypoint rays/step; fp16 weights file "
             f"{rows[0]['weights_bytes'] / 1e3:.0f} kB per block.", "",
             "| run | minutes | depth | steps | it/s | ≤20 m median abs (m) | ≤20 m within 15 cm | ≤20 m coverage | "
             "≤40 m median rel | ≤40 m within 15 cm | PSNR | rendered rays/s (eval, incl. IO) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines += fmt(r)
    lines += ["", "Targets (≤ 20 m): median abs ≤ 0.10 m, ≥ 80 % within 15 cm, coverage ≥ 95 %; ≤ 40 m: median rel ≤ 2 %.",
              "Figures: bench/nerf_depth_<run>.png (image, rendered depth, true depth, |error|)."]
    (REPO / "bench" / "RESULTS_nerf.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
