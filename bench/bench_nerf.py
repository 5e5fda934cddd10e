"""Block-NeRF benchmark: depth quality against training time for each sampler, side by side in one run,
on the committed sample bag P1_sunny, block_000 (200×100), its held-out frames (every 5th), true depth
≤ 20 / ≤ 40 m.

Samplers: ``proposal`` (the default: a small proposal net bounds the field's weights), ``occupancy`` (the
previous default: grid-pruned candidates, the field as its own proposal) and ``naive`` (docs/design.md §7's
configuration: one pass of 64 samples uniform in disparity, no grid); same field, rays, losses and
budget. Each (sampler, minutes) pair is its own training run (the learning rate decays over the budget,
so a shorter run is not a prefix of a longer one). "Time to the same error" compares the default's curve
with the naive sampler's error at the longest budget (log-time interpolation).

The map is the TEST stand-in (icdc_ros.evaluation.truth_map: 300 pixels per frame of the true depth, 1 % noise)
placed at the true poses, so that the NeRF is measured alone; one more run places it at the bag's
GNSS + VIO poses (what a recording's map gives) and renders there. Writes bench/RESULTS_nerf.md,
bench/nerf_quality_vs_time.png and bench/nerf_depth_<run>.png.
Run: .venv/bin/python bench/bench_nerf.py [--minutes 0.25 0.5 1 2 3] [--naive-minutes 1 3]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import time
from pathlib import Path

import torch

from icdc_ros.evaluation.nerf_depth import evaluate
from icdc_ros.evaluation.truth_map import write_truth_map
from icdc_ros.nerf.config import NerfConfig, threads_from_env
from icdc_ros.nerf.train import train
from icdc_ros.utils import cpu_model, setup_logging

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "P1" / "P1_sunny"


def one(work: Path, name: str, sampler: str, minutes: float, poses: str = "truth", picture: bool = False) -> dict:
    out = work / name
    shutil.rmtree(out, ignore_errors=True)
    cfg = NerfConfig(sampler=sampler, keypoint_error_threshold_m=1e3)
    t0 = time.time()
    man = train([BAG], work / f"map_{poses}", out / "nerf", cfg, minutes, holdout_every=5, shard=(0, 2))[0]
    wall = time.time() - t0
    t1 = time.time()
    rep = evaluate(out / "nerf", BAG, out / "eval", poses="map")
    s = rep["summary"].get("block_000")
    n_px = sum(1 for r in rep["per_frame"] if r["block"] == "block_000") * 200 * 100
    row = {"name": name, "sampler": sampler, "poses": poses, "minutes": minutes, "status": man["status"],
           "steps": man.get("steps"), "it_per_s": man.get("it_per_s"), "keypoint_error_m": man.get("keypoint_error_m"),
           "train_wall_s": wall, "rays_per_s_eval_incl_io": n_px / max(time.time() - t1, 1e-9), "summary": s,
           "pose_error": rep["pose_error"],
           "weights_bytes": (out / "nerf" / "P1_sunny" / "block_000.pt").stat().st_size if man["status"] == "trained" else 0}
    if picture and (out / "eval" / "depth.png").is_file():
        shutil.copy(out / "eval" / "depth.png", REPO / "bench" / f"nerf_depth_{name}.png")
    print(json.dumps({k: v for k, v in row.items() if k != "summary"}), flush=True)
    return row


def err(row: dict) -> float:
    return row["summary"]["crossing_le20m"]["median_abs_m"] if row["summary"] else math.inf


def time_to(rows: list[dict], target: float) -> float | None:
    """Minutes the curve needs to reach ``target`` median error (log-time interpolation; None if never)."""
    pts = sorted((r["minutes"], err(r)) for r in rows)
    if pts[0][1] <= target:
        return pts[0][0]          # reached already at the shortest budget (an upper bound on the time)
    for (m0, e0), (m1, e1) in zip(pts, pts[1:]):
        if e1 <= target < e0:
            f = (e0 - target) / (e0 - e1)
            return math.exp(math.log(m0) + f * (math.log(m1) - math.log(m0)))
    return None


def fmt(row: dict) -> list[str]:
    s = row["summary"]
    if not s:
        return [f"| {row['name']} | {row['minutes']:g} | – | {row['status']} | – | – | – | – | – | – | – | – |"]
    out = []
    for key in ("crossing", "expected"):
        a, b = s[f"{key}_le20m"], s[f"{key}_le40m"]
        out.append(f"| {row['name']} | {row['minutes']:g} | {key} | {row['steps']} | {row['it_per_s']:.2f} | "
                   f"{a['median_abs_m']:.3f} | {100 * a['within_15cm']:.1f} % | {100 * a['coverage']:.1f} % | "
                   f"{100 * b['median_rel']:.2f} % | {100 * b['within_15cm']:.1f} % | {s['psnr']:.2f} | "
                   f"{row['rays_per_s_eval_incl_io']:.0f} |")
    return out


def plot(curves: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, rows in curves.items():
        rows = sorted(rows, key=lambda r: r["minutes"])
        m = [r["minutes"] for r in rows]
        ax[0].plot(m, [err(r) for r in rows], "o-", label=name)
        ax[1].plot(m, [100 * r["summary"]["crossing_le20m"]["within_15cm"] for r in rows], "o-", label=name)
    ax[0].axhline(0.10, color="k", ls=":", label="target")
    ax[1].axhline(80, color="k", ls=":", label="target")
    ax[0].set(xscale="log", xlabel="training minutes per block", ylabel="median |error| (m), true depth ≤ 20 m")
    ax[1].set(xscale="log", xlabel="training minutes per block", ylabel="% within 15 cm, ≤ 20 m")
    ticks = sorted({r["minutes"] for rows in curves.values() for r in rows})
    for a in ax:
        a.set_xticks(ticks, [f"{m:g}" for m in ticks])
        a.minorticks_off()
        a.grid(alpha=0.3), a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--minutes", type=float, nargs="+", default=[0.25, 0.5, 1.0, 2.0, 3.0])
    p.add_argument("--naive-minutes", type=float, nargs="+", default=[1.0, 3.0])
    p.add_argument("--occupancy-minutes", type=float, nargs="+", default=[3.0])
    p.add_argument("--work", type=Path, default=REPO / ".cache" / "bench_nerf")
    a = p.parse_args()
    threads_from_env()
    setup_logging()
    a.work.mkdir(parents=True, exist_ok=True)
    for poses in ("truth", "bag"):
        if not (a.work / f"map_{poses}" / "joint").is_dir():
            write_truth_map([BAG], a.work / f"map_{poses}", poses=poses)
    curves: dict[str, list[dict]] = {"proposal": [], "occupancy": [], "naive": []}
    longest = max(a.minutes)
    for sampler, budgets in (("proposal", a.minutes), ("occupancy", a.occupancy_minutes), ("naive", a.naive_minutes)):
        for m in budgets:
            curves[sampler].append(one(a.work, f"{sampler}_{m:g}min", sampler, m, picture=m == max(budgets)))
    bag_row = one(a.work, f"proposal_{longest:g}min_bag_poses", "proposal", longest, poses="bag")
    rows = [r for c in curves.values() for r in c] + [bag_row]
    (a.work / "results.json").write_text(json.dumps(rows, indent=1))
    plot({k: v for k, v in curves.items() if v}, REPO / "bench" / "nerf_quality_vs_time.png")

    ref = max(curves["naive"], key=lambda r: r["minutes"])
    t_same = time_to(curves["proposal"], err(ref))
    at_least = t_same == min(a.minutes)      # reached at the shortest budget: the speed-up is a lower bound
    speed = f"{'≥ ' if at_least else ''}{ref['minutes'] / t_same:.1f}× faster" if t_same else ""
    nthreads = torch.get_num_threads()
    lines = ["# Block NeRF benchmark (bench/bench_nerf.py)", "",
             f"Command: `.venv/bin/python bench/bench_nerf.py --minutes {' '.join(f'{m:g}' for m in a.minutes)} "
             f"--naive-minutes {' '.join(f'{m:g}' for m in a.naive_minutes)} "
             f"--occupancy-minutes {' '.join(f'{m:g}' for m in a.occupancy_minutes)}`  ",
             f"Machine: {cpu_model()}, {os.cpu_count()} cores (load average {os.getloadavg()[0]:.1f} at the end), "
             f"torch {torch.__version__}, {nthreads} intra-op thread(s) (ICDC_TORCH_THREADS), runs one after another.  ",
             "Data: committed sample bag P1_sunny (200×100 mono8), block_000, every 5th frame held out; all of "
             "block_000's held-out frames evaluated. Map: truth-derived TEST stand-in (300 px/frame, 1 % depth noise) "
             "at the true poses (the NeRF alone), except the last row (at the bag's GNSS + VIO poses, rendered there).  ",
             f"Field: {NerfConfig().hash_levels} levels × 2^{NerfConfig().hash_log2_size} × 2 hash grid, MLP "
             f"{NerfConfig().hidden}, {NerfConfig().rays_per_step} + {NerfConfig().depth_rays_per_step} keypoint "
             f"rays/step; fp16 weights {curves['proposal'][0]['weights_bytes'] / 1e3:.0f} kB per block (proposal).", "",
             "| run | minutes | depth | steps | it/s | ≤20 m median abs (m) | ≤20 m within 15 cm | ≤20 m coverage | "
             "≤40 m median rel | ≤40 m within 15 cm | PSNR | rendered rays/s (eval, incl. IO) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines += fmt(r)
    pe = bag_row["pose_error"]
    lines += ["", "Targets (≤ 20 m): median abs ≤ 0.10 m, ≥ 80 % within 15 cm, coverage ≥ 95 %; ≤ 40 m: median rel ≤ 2 %.",
              "",
              f"Time to the naive sampler's {ref['minutes']:g}-minute error ({err(ref):.3f} m, crossing, ≤ 20 m): "
              f"the default (proposal) sampler needs {'at most ' if at_least else ''}{t_same:.2f} min → **{speed}**"
              f"{' (reached already at the shortest budget)' if at_least else ''}." if t_same else
              f"The default sampler does not reach the naive sampler's {ref['minutes']:g}-minute error.",
              "",
              f"Bag-pose row: the held-out frames' render poses are {pe.get('median_position_m', float('nan')):.3f} m / "
              f"{pe.get('median_rotation_deg', float('nan')):.3f}° (median) from the truth.",
              "", "Figures: bench/nerf_quality_vs_time.png; bench/nerf_depth_<sampler>_<longest budget>min.png "
              "(image, rendered depth, true depth, |error|)."]
    (REPO / "bench" / "RESULTS_nerf.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
