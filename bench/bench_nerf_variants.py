"""NeRF depth per training variant: one trajectory's blocks trained with each named ``NerfConfig`` override on top
of the sample recipe (``config/nerf_sample.json``), a fixed step budget, and their held-out depth against the
truth — what moves the committed blocks' depth error (bench/RESULTS_sample.md, "What the depth error is made of").

    OMP_NUM_THREADS=1 ICDC_TORCH_THREADS=1 .venv/bin/python bench/bench_nerf_variants.py \
        --bag bags/P2/P2_night --map .cache/sample_maps/P2 --steps 800 --out .cache/nerf_variants \
        [--variants base planarity ...] [--write bench/sample/nerf_variants.md]

The map is the one ``make sample-nerf`` refines (``icdc refine-map``); every variant trains the same blocks from
the same map and bag (held-out every 10th frame) and is scored by ``icdc eval-depth`` at the map's poses. Run
two processes with disjoint ``--variants`` to use both cores; ``--write`` then tabulates every result found
under ``--out``. Besides: the map's own points against the truth (their depth error is what the keypoint
supervision feeds the NeRF).
"""
from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path

import numpy as np

from icdc_ros.data import bagio
from icdc_ros.evaluation.nerf_depth import evaluate, truth_depths
from icdc_ros.geometry.poses import camera_depths
from icdc_ros.nerf.config import NerfConfig, threads_from_env
from icdc_ros.nerf.inputs import find_model, read_map_observations
from icdc_ros.nerf.train import train
from icdc_ros.sfm.frames import load_trajectory
from icdc_ros.utils import atomic_write_text, cpu_model

REPO = Path(__file__).resolve().parents[1]

# name → (overrides on top of config/nerf_sample.json, what it tests)
VARIANTS: dict[str, tuple[dict, str]] = {
    "base": ({}, "the committed recipe"),
    "depth_x5": ({"depth_weight": 1.0, "depth_l1_weight": 1.0}, "5× the weight of every depth term"),
    "stereo_x4": ({"stereo_points_per_frame": 2000, "stereo_rays_per_step": 256},
                  "4× the SGBM points per frame, 2× the stereo rays per step"),
    "hash_2^15": ({"hash_log2_size": 15}, "4× the hash table per level (≈ 1.7 MB per block: over the bags' budget)"),
    "distortion": ({"distortion_weight": 0.01}, "mip-NeRF 360 distortion loss 0.01"),
    "tight_sigma": ({"stereo_disparity_sigma_px": 0.1, "depth_sigma_rel": 0.005, "depth_sigma_abs_m": 0.02},
                    "tighter depth priors (stereo 0.1 px, map 0.5 % + 2 cm)"),
    "planarity_0.1": ({"planarity_weight": 0.1}, "planarity prior 0.1 (stride 4 px)"),
    "planarity_1": ({"planarity_weight": 1.0}, "planarity prior 1.0 (stride 4 px)"),
    "stereo_le10m": ({"stereo_min_disparity_px": 7.5}, "SGBM depth only within ≈ 10 m (disparity ≥ 7.5 px)"),
    "planarity_5": ({"planarity_weight": 5.0}, "planarity prior 5.0 (stride 4 px)"),
    "planarity_20": ({"planarity_weight": 20.0}, "planarity prior 20 (stride 4 px)"),
    "planarity_1_s8": ({"planarity_weight": 1.0, "planarity_stride_px": 8}, "planarity prior 1.0, stride 8 px"),
    "no_map": ({"depth_rays_per_step": 0, "keypoint_error_threshold_m": 5.0},
               "no map-point depth rays (stereo depth alone)"),
    "no_map_planarity_1": ({"depth_rays_per_step": 0, "planarity_weight": 1.0, "keypoint_error_threshold_m": 5.0},
                           "no map-point rays + planarity prior 1.0"),
    "no_2view": ({"stereo_consistency_px": 0.0},
                 "filtered SGBM without the two-view check (more night pixels supervised, more of them off)"),
    "no_2view_planarity_5": ({"stereo_consistency_px": 0.0, "planarity_weight": 5.0},
                             "no two-view check + planarity prior 5.0"),
}


def map_point_quality(map_dir: Path, bag: Path) -> dict:
    """The map's points observed in the bag's cam0 frames against the true depth at their pixel (≤ 20 m)."""
    obs = read_map_observations(find_model(map_dir))
    truth = truth_depths(bag)
    tr = load_trajectory(bag, "cam0", images=False)
    err = []
    for n in tr.names:
        if n not in obs:
            continue
        uv, X, T = obs[n]
        D = truth[bagio.parse_frame_identity(n)[2]]
        z = camera_depths(T, X)
        ui = np.round(uv).astype(int)
        ok = (ui[:, 0] >= 0) & (ui[:, 1] >= 0) & (ui[:, 0] < D.shape[1]) & (ui[:, 1] < D.shape[0])
        d = D[ui[ok, 1], ui[ok, 0]]
        keep = np.isfinite(d) & (d <= 20)
        err.append(np.abs(z[ok][keep] - d[keep]))
    e = np.concatenate(err) if err else np.zeros(0)
    return {"points": int(len(e)), "median_abs_m": float(np.median(e)) if len(e) else float("nan"),
            "within_15cm": float((e < 0.15).mean()) if len(e) else float("nan"),
            "over_1m": float((e > 1.0).mean()) if len(e) else float("nan")}


def supervision_fit(nerf_dir: Path, bag: Path, map_dir: Path) -> dict:
    """At the SGBM points a trajectory's first block was supervised with (its training frames, its config, its
    seed): |stereo − truth|, |NeRF − stereo| and |NeRF − truth| (medians, metres) per true-depth range — whether
    the NeRF departs from its stereo supervision, and whether that supervision is the truth."""
    import torch

    from icdc_ros.nerf.inputs import load_frames
    from icdc_ros.nerf.normalize import camera_rays
    from icdc_ros.nerf.render import load_renderer
    from icdc_ros.nerf.sampler import render_batched
    from icdc_ros.nerf.stereo import stereo_depth_points

    traj = bagio.bag_trajectory(bag)
    r = load_renderer(nerf_dir, traj)
    if not r.models:
        return {}
    m = r.models[min(r.models)]
    fr = load_frames(bag, read_map_observations(find_model(map_dir)))
    truth = truth_depths(bag)
    names = set(m.manifest["frames"])
    idx = [i for i in range(len(fr)) if fr.names[i] in names]
    cols = {"stereo_truth": [], "nerf_stereo": [], "nerf_truth": [], "truth": []}
    for i, uv, z, _ in stereo_depth_points(fr, idx, m.cfg, m.cfg.seed + m.block.index):
        D = truth[int(fr.stamps_ns[i])]
        ui = np.round(uv).astype(int)
        d = D[ui[:, 1], ui[:, 0]]
        o, dd = camera_rays(fr.T_w_c[i], fr.cameras[i], uv, m.tf)
        p = render_batched(m.field, m.grid, m.cfg, torch.tensor(o, dtype=torch.float32),
                           torch.tensor(dd, dtype=torch.float32))["depth"].numpy()
        cols["stereo_truth"].append(np.abs(z - d)), cols["nerf_stereo"].append(np.abs(p - z))
        cols["nerf_truth"].append(np.abs(p - d)), cols["truth"].append(d)
    c = {k: np.concatenate(v) for k, v in cols.items()}
    out = {"block": m.block.name}
    for lo, hi in ((0, 5), (5, 10), (10, 20)):
        k = np.isfinite(c["truth"]) & (c["truth"] > lo) & (c["truth"] <= hi)
        out[f"{lo}-{hi}"] = {"points": int(k.sum()), **{key: float(np.nanmedian(c[key][k])) if k.any() else float("nan")
                                                        for key in ("stereo_truth", "nerf_stereo", "nerf_truth")}}
    return out


def run_variant(name: str, bag: Path, map_dir: Path, steps: int, out: Path) -> dict:
    base = json.loads((REPO / "config" / "nerf_sample.json").read_text())
    over, _ = VARIANTS[name]
    cfg = NerfConfig.from_dict({**base, **over})
    vdir = out / name
    t0 = time.perf_counter()
    mans = train([bag], map_dir, vdir / "nerf", cfg, 60.0, holdout_every=10, overwrite=True, steps=steps)
    t_train = time.perf_counter() - t0
    abandoned = [m["name"] for m in mans if m["status"] != "trained"]
    res = {"variant": name, "overrides": over, "steps": steps, "train_s": t_train, "abandoned": abandoned,
           "keypoint_error_m": [m.get("keypoint_error_m") for m in mans]}
    if len(abandoned) < len(mans):
        rep = evaluate(vdir / "nerf", bag, vdir / "eval")
        s = rep["summary"]["all"]
        res.update(le20_median_m=s["crossing_le20m"]["median_abs_m"], le10_within_15cm=s["crossing_le10m"]["within_15cm"],
                   le20_coverage=s["crossing_le20m"]["coverage"], le40_median_rel=s["crossing_le40m"]["median_rel"],
                   psnr=s["psnr"], supervision_fit=supervision_fit(vdir / "nerf", bag, map_dir))
    atomic_write_text(vdir / "result.json", json.dumps(res, indent=1))
    return res


def table(out: Path, bag: Path, steps: int, mp: dict, cmd: str) -> str:
    rows = []
    written = []
    for name, (over, what) in VARIANTS.items():
        p = out / name / "result.json"
        if not p.is_file():
            continue
        r = json.loads(p.read_text())
        written.append(datetime.datetime.fromtimestamp(p.stat().st_mtime, datetime.timezone.utc))
        if r.get("source"):   # trained and scored by the CLI verbs with the same config, before this script
            name += " †"
        if "le20_median_m" in r:
            if r["abandoned"]:   # the restart check gave up on a block: the others' frames only
                what += f" — **{', '.join(r['abandoned'])} abandoned** (keypoint depth error ≥ threshold)"
            rows.append(f"| {name} | {what} | {r['le20_median_m']:.3f} m | {100 * r['le10_within_15cm']:.1f} % | "
                        f"{100 * r['le20_coverage']:.1f} % | {100 * r['le40_median_rel']:.2f} % | {r['psnr']:.1f} | "
                        f"{r['train_s']:.0f} s |")
        else:
            rows.append(f"| {name} | {what} | abandoned ({', '.join(r['abandoned'])}) | | | | | {r['train_s']:.0f} s |")
    fits = []
    for name in VARIANTS:
        p = out / name / "result.json"
        f = json.loads(p.read_text()).get("supervision_fit") if p.is_file() else None
        if f:
            fits.append(f"| {name} | " + " | ".join(
                f"{f[k]['stereo_truth']:.3f} / {f[k]['nerf_stereo']:.3f} / {f[k]['nerf_truth']:.3f} ({f[k]['points']})"
                for k in ("0-5", "5-10", "10-20")) + " |")
    traj = bagio.bag_trajectory(bag)
    return "\n".join([
        f"# NeRF depth per training variant: {traj}, {steps} steps per block", "",
        f"Command: `{cmd}`  ",
        f"Machine: {cpu_model()}; written {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC"
        + (f", the results measured {min(written):%Y-%m-%d %H:%M} – {max(written):%Y-%m-%d %H:%M} UTC (their "
           "result.json files)." if written else "."), "",
        "Every variant: `config/nerf_sample.json` plus its overrides, the same blocks, map and held-out frames (every "
        "10th); depth = the 0.5 crossing at the map's poses against the truth (`icdc eval-depth`).", "",
        f"The map's points in {traj}'s cam0 frames against the truth at their pixel (≤ 20 m): {mp['points']} points, "
        f"median {mp['median_abs_m']:.3f} m, within 15 cm {100 * mp['within_15cm']:.1f} %, more than 1 m off "
        f"{100 * mp['over_1m']:.1f} % — supervised with σ = 1 % · z + 3 cm.", "",
        "| variant | what it changes | ≤ 20 m median abs | ≤ 10 m within 15 cm | ≤ 20 m coverage | ≤ 40 m median rel | "
        "PSNR | training |", "|---|---|---:|---:|---:|---:|---:|---:|", *rows, "",
        *(["† trained and scored by `icdc train-nerf --steps N --holdout-every 10 --config CFG` and `icdc eval-depth` "
           "with the same config before this script ran them (the library calls it makes)", ""]
          if any("†" in row for row in rows) else []),
        "At the SGBM points the first block was supervised with (medians, metres; true depth range): |stereo − truth| "
        "/ |NeRF − stereo| / |NeRF − truth|", "",
        "| variant | 0–5 m | 5–10 m | 10–20 m |", "|---|---|---|---|", *fits, ""])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bag", type=Path, default=REPO / "bags" / "P2" / "P2_night")
    ap.add_argument("--map", type=Path, default=REPO / ".cache" / "sample_maps" / "P2")
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--out", type=Path, default=REPO / ".cache" / "nerf_variants")
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS),
                    help="variants to train (none: only --write the table of the results under --out)")
    ap.add_argument("--write", type=Path, default=None, help="write the table of every result under --out here")
    args = ap.parse_args(argv)
    threads_from_env()
    for v in args.variants:
        r = run_variant(v, args.bag, args.map, args.steps, args.out / bagio.bag_trajectory(args.bag))
        print(json.dumps(r), flush=True)
    if args.write:
        tdir = args.out / bagio.bag_trajectory(args.bag)
        for v in VARIANTS:   # results written before the fit was measured, or by an older copy of this script
            p = tdir / v / "result.json"
            r = json.loads(p.read_text()) if p.is_file() else {}
            if "le20_median_m" in r and "supervision_fit" not in r:
                r["supervision_fit"] = supervision_fit(tdir / v / "nerf", args.bag, args.map)
                atomic_write_text(p, json.dumps(r, indent=1))
        mp = map_point_quality(args.map, args.bag)
        cmd = "OMP_NUM_THREADS=1 ICDC_TORCH_THREADS=1 .venv/bin/python bench/bench_nerf_variants.py " + " ".join(
            sys.argv[1:] if argv is None else argv)
        atomic_write_text(args.write, table(args.out / bagio.bag_trajectory(args.bag), args.bag, args.steps, mp, cmd))
    return 0


if __name__ == "__main__":
    sys.exit(main())
