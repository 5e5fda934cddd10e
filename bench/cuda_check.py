#!/usr/bin/env python3
"""The prepared CUDA check (issue 9): the GPU paths of NeRF, R2D2, correspondences and DDP in ~3 minutes.

    .venv/bin/python bench/cuda_check.py [--out DIR] [--gpus N]

Each check runs the same library code as the CPU path on ``cuda`` and compares with the CPU result
where the result is deterministic:
1. NeRF: ``icdc train-nerf`` on a tiny synthetic place for 0.2 min per block on the GPU, then a depth
   render on cuda (it/s and rays/s reported);
2. R2D2: official-weights extraction of one image on cuda vs cpu (keypoints within 0.5 px, descriptor
   cosine) — needs the official weights ($ICDC_R2D2_WEIGHTS or ../shared/data/r2d2/);
3. dense correspondences (loop + depth tests) on cuda vs cpu tensors (same valid mask, flow within 1e-3 px);
4. DDP: ``torchrun --nproc_per_node N -m icdc_ros train-extractor`` with nccl for 3 steps; the ranks'
   weights must be identical.
Writes DIR/cuda_check.json (and prints it); exit status 1 when a check fails.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def icdc(*args: str, env: dict | None = None, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "icdc_ros", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})})


def check_nerf(work: Path) -> dict:
    from icdc_ros.data import bagio
    from icdc_ros.nerf.render import load_renderer
    from icdc_ros.sfm.frames import load_trajectory

    synth = work / "synth"
    assert icdc("synth", "--preset", "test", "--seed", "0", "--out", str(synth)).returncode == 0
    bags = sorted(str(p.parent) for p in (synth / "bags").rglob("metadata.yaml"))
    r = icdc("refine-map", "--bags", *bags, "--out", str(work / "map"))
    assert r.returncode == 0, r.stderr[-2000:]
    t0 = time.time()
    r = icdc("train-nerf", "--bags", *bags, "--map", str(work / "map"), "--out", str(work / "nerf"), "--minutes", "0.2")
    assert r.returncode == 0, r.stderr[-2000:]
    train_s = time.time() - t0
    traj = bagio.bag_trajectory(Path(bags[0]))
    rend = load_renderer(work / "nerf", traj)
    dev = {str(next(m.field.parameters()).device) for m in rend.models.values()}
    tr = load_trajectory(Path(bags[0]), "cam0", images=False)
    t0 = time.time()
    depth = rend.render_depth(tr.T_w_c[0], tr.camera, tr.names[0])
    render_s = time.time() - t0
    return {"ok": dev == {"cuda:0"} and bool((depth == depth).any()), "devices": sorted(dev), "train_s": train_s,
            "render_rays_per_s": depth.size / render_s, "valid_fraction": float((depth == depth).mean())}


def check_r2d2() -> dict:
    import numpy as np

    from icdc_ros.features.registry import R2D2_DEFAULT_WEIGHTS
    from icdc_ros.features.r2d2 import R2D2Extractor

    if not R2D2_DEFAULT_WEIGHTS.is_file():
        return {"ok": None, "skipped": f"no official weights at {R2D2_DEFAULT_WEIGHTS}"}
    rng = np.random.default_rng(0)
    img = (rng.random((384, 512)) * 255).astype(np.uint8)
    import cv2

    img = cv2.GaussianBlur(img, (0, 0), 2.0)
    out = {}
    for dev in ("cpu", "cuda"):
        ex = R2D2Extractor(R2D2_DEFAULT_WEIGHTS, max_keypoints=2000, device=dev)
        ex.extract(img)
        t0 = time.time()
        out[dev] = ex.extract(img)
        out[dev + "_s"] = time.time() - t0
    a, b = out["cpu"], out["cuda"]
    d = np.linalg.norm(a["keypoints"][:, None] - b["keypoints"][None], axis=-1)
    near = d.min(1) <= 0.5
    j = d.argmin(1)
    cos = np.sum(a["descriptors"][:, near] * b["descriptors"][:, j[near]], 0)
    return {"ok": bool(near.mean() > 0.98 and np.median(cos) > 0.999), "keypoints_within_0.5px": float(near.mean()),
            "median_descriptor_cosine": float(np.median(cos)), "cpu_s": out["cpu_s"], "cuda_s": out["cuda_s"]}


def check_dense() -> dict:
    import numpy as np
    import torch

    from icdc_ros.correspondence.dense import dense_correspondences
    from icdc_ros.evaluation.correspondence_quality import street_depth, street_poses
    from icdc_ros.geometry.camera import PinholeCamera

    cam = PinholeCamera(400, 200, 250.0, 250.0, 199.5, 99.5)
    Ti, Tj = street_poses([0.0, 2.0])
    di, dj = street_depth(cam, Ti), street_depth(cam, Tj)
    res = {}
    for dev in ("cpu", "cuda"):
        t0 = time.time()
        res[dev] = dense_correspondences(torch.as_tensor(di, dtype=torch.float32, device=dev),
                                         torch.as_tensor(dj, dtype=torch.float32, device=dev), cam.K, cam.K, Ti, Tj)
        res[dev + "_s"] = time.time() - t0
    a, b = res["cpu"], res["cuda"]
    fa, fb = a.aflow, b.aflow
    same = np.isnan(fa) == np.isnan(fb)
    ok = bool(same.mean() > 0.999 and np.nanmax(np.abs(fa - fb)) < 1e-3)
    return {"ok": ok, "same_valid_mask": float(same.mean()), "cpu_s": res["cpu_s"], "cuda_s": res["cuda_s"]}


def check_ddp(work: Path, gpus: int) -> dict:
    from icdc_ros.features.registry import R2D2_DEFAULT_WEIGHTS

    synth = work / "synth"
    bags = sorted(str(p.parent) for p in (synth / "bags").rglob("metadata.yaml"))
    r = icdc("correspondences", "--bags", *bags, "--source", "truth", "--out", str(work / "data"))
    assert r.returncode == 0, r.stderr[-2000:]
    init = ["--init", str(R2D2_DEFAULT_WEIGHTS)] if R2D2_DEFAULT_WEIGHTS.is_file() else ["--init", "none"]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(gpus), "-m", "icdc_ros",
           "train-extractor", "--data", str(work / "data"), "--out", str(work / "ckpt"), "--steps", "3",
           "--device", "cuda", *init]
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    shas = sorted({line.split("sha256")[-1].strip() for line in r.stderr.splitlines() if "weights sha256" in line})
    return {"ok": r.returncode == 0 and len(shas) == 1, "returncode": r.returncode, "weights_sha256": shas,
            "tail": r.stderr[-1500:] if r.returncode else ""}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "cuda_check")
    ap.add_argument("--gpus", type=int, default=0, help="DDP processes (default: every visible GPU)")
    args = ap.parse_args()
    import torch

    if not torch.cuda.is_available():
        print(json.dumps({"ok": False, "reason": "torch.cuda.is_available() is False"}))
        return 1
    report = {"device": torch.cuda.get_device_name(0), "torch": torch.__version__}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for name, fn in (("nerf", lambda: check_nerf(work)), ("r2d2", check_r2d2), ("dense", check_dense),
                         ("ddp_nccl", lambda: check_ddp(work, args.gpus or torch.cuda.device_count()))):
            t0 = time.time()
            try:
                report[name] = fn()
            except Exception as exc:  # report every check, whatever failed
                report[name] = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            report[name]["wall_s"] = round(time.time() - t0, 1)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "cuda_check.json").write_text(json.dumps(report, indent=1, default=float))
    print(json.dumps(report, indent=1, default=float))
    return 0 if all(v.get("ok") in (True, None) for v in report.values() if isinstance(v, dict)) else 1


if __name__ == "__main__":
    sys.exit(main())
