"""R2D2 multiscale extraction: ours vs the official naver/r2d2 code, side by side in one run.

    .venv/bin/python bench/bench_r2d2.py --official /tmp/r2d2_official [--image IMG] [--repeat 2]

Each implementation runs in its own subprocess (so that peak RSS, ``ru_maxrss``, is its own), on
the same image, weights (../shared/data/r2d2/r2d2_WASF_N16.pt), 5000 keypoints, default multiscale
settings, the same torch thread count. The official code is never copied into this repository:
check it out outside the tree (``fetch github:naver/r2d2``, ``git clone`` to /tmp/r2d2_official); the
official child process finds it on its PYTHONPATH.
Its data loader imports two torchvision transforms; torchvision is not installed beside our torch,
so the child process injects a tiny stand-in ``torchvision.transforms`` module (below).
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np
from icdc_ros.utils import cpu_model

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
WEIGHTS = DATA / "r2d2" / "r2d2_WASF_N16.pt"


def fake_torchvision() -> None:
    """Stand in for ``torchvision.transforms`` (Compose, ToTensor, Normalize, Lambda) for the official loader."""
    import torch

    tv, tvt = types.ModuleType("torchvision"), types.ModuleType("torchvision.transforms")

    class Compose:
        def __init__(self, transforms):
            self.transforms = transforms

        def __call__(self, x):
            for t in self.transforms:
                x = t(x)
            return x

    class ToTensor:  # PIL RGB uint8 HxWx3 -> float 3xHxW in [0, 1]
        def __call__(self, pic):
            return torch.from_numpy(np.array(pic, dtype=np.uint8)).permute(2, 0, 1).contiguous().float().div(255)

    class Normalize:
        def __init__(self, mean, std):
            self.mean, self.std = mean, std

        def __call__(self, t):
            m = torch.tensor(self.mean, dtype=t.dtype).view(-1, 1, 1)
            s = torch.tensor(self.std, dtype=t.dtype).view(-1, 1, 1)
            return (t - m) / s

    class Lambda:
        def __init__(self, f):
            self.f = f

        def __call__(self, x):
            return self.f(x)

    tvt.Compose, tvt.ToTensor, tvt.Normalize, tvt.Lambda = Compose, ToTensor, Normalize, Lambda
    tv.transforms = tvt
    sys.modules["torchvision"], sys.modules["torchvision.transforms"] = tv, tvt


def child_official(args) -> dict:
    fake_torchvision()  # the checkout comes in through PYTHONPATH (run_child)
    import torch
    from PIL import Image

    import extract as official  # naver/r2d2 extract.py
    from tools.dataloader import norm_RGB

    net = official.load_network(str(WEIGHTS))
    detector = official.NonMaxSuppression(rel_thr=0.7, rep_thr=0.7)
    times, cpu = [], []
    for _ in range(args.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        img = Image.open(args.image).convert("RGB")
        x = norm_RGB(img)[None]
        xys, desc, scores = official.extract_multiscale(net, x, detector)
        xys, desc, scores = xys.cpu().numpy(), desc.cpu().numpy(), scores.cpu().numpy()
        idx = scores.argsort()[-args.top_k:]
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    np.savez(args.save, keypoints=xys[idx], descriptors=desc[idx], scores=scores[idx], imsize=img.size)
    return dict(times_s=times, cpu_s=cpu, threads=torch.get_num_threads())


def child_ours(args) -> dict:
    import torch

    from icdc_ros.evaluation.timing import r2d2_breakdown as breakdown
    from icdc_ros.features.extract import read_image
    from icdc_ros.features.r2d2 import R2D2Extractor

    ex = R2D2Extractor(WEIGHTS, max_keypoints=args.top_k, device="cpu")
    times, cpu = [], []
    for _ in range(args.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        res = ex.extract(read_image(args.image))
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    np.savez(args.save, **res)
    return dict(times_s=times, cpu_s=cpu, threads=torch.get_num_threads(), breakdown_s=breakdown(ex, read_image(args.image)))


def run_child(which: str, args, save: Path) -> dict:
    cmd = [sys.executable, __file__, "--child", which, "--image", str(args.image), "--official", str(args.official),
           "--repeat", str(args.repeat), "--top-k", str(args.top_k), "--save", str(save)]
    t0 = time.perf_counter()
    path = [str(args.official), str(REPO)] if which == "official" else [str(REPO)]  # extract.py, tools/ of naver/r2d2
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=REPO,
                         env=dict(os.environ, PYTHONPATH=os.pathsep.join(path)))
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["process_wall_s"] = time.perf_counter() - t0
    return res


def compare(ours_npz: Path, official_npz: Path) -> dict:
    from scipy.spatial import cKDTree

    from icdc_ros.features.r2d2 import official_to_ours

    o, g = np.load(ours_npz), np.load(official_npz)
    gk = official_to_ours(g["keypoints"], *g["imsize"])
    dist, idx = cKDTree(o["keypoints"]).query(gk[:, :2])
    ok = dist <= 0.5
    gd = g["descriptors"][ok].astype(np.float32)
    cos = (o["descriptors"].T[idx[ok]] * gd).sum(1) / np.linalg.norm(gd, axis=1)
    return dict(n_ours=int(len(o["scores"])), n_official=int(len(g["scores"])), within_0p5px=float(ok.mean()),
                descriptor_cos_min=float(cos.min()), descriptor_cos_mean=float(cos.mean()))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--official", type=Path, default=Path("/tmp/r2d2_official"), help="naver/r2d2 checkout")
    p.add_argument("--image", type=Path, default=None, help="default: 4Seasons spring frame 01 (800x400)")
    p.add_argument("--repeat", type=int, default=2, help="extractions per process (first includes warm-up)")
    p.add_argument("--rounds", type=int, default=2, help="official/ours process pairs, interleaved")
    p.add_argument("--top-k", type=int, default=5000)
    p.add_argument("--child", choices=["official", "ours"], help=argparse.SUPPRESS)
    p.add_argument("--save", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.image is None:
        args.image = Path(sorted(glob.glob(str(DATA / "fourseasons_sample/seasons/spring/01_*.png")))[0])
    if args.child:
        res = (child_official if args.child == "official" else child_ours)(args)
        res["maxrss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps(res))
        return 0
    if not (args.official / "extract.py").is_file():
        sys.exit(f"no naver/r2d2 checkout at {args.official} (see this file's docstring)")
    cpu = cpu_model()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:  # interleaved, so that other load hits both alike
        runs = [(run_child("official", args, Path(tmp) / "official.npz"), run_child("ours", args, Path(tmp) / "ours.npz"))
                for _ in range(args.rounds)]
        agree = compare(Path(tmp) / "ours.npz", Path(tmp) / "official.npz")
    official, ours = [r[0] for r in runs], [r[1] for r in runs]

    def best(rs, key):
        return min(t for r in rs for t in r[key])
    report = dict(machine=f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}", image=args.image.name,
                  loadavg_before=load_before, loadavg_after=os.getloadavg(),
                  official=dict(best_wall_s=best(official, "times_s"), best_cpu_s=best(official, "cpu_s"),
                                maxrss_mb=max(r["maxrss_mb"] for r in official), runs=official),
                  ours=dict(best_wall_s=best(ours, "times_s"), best_cpu_s=best(ours, "cpu_s"),
                            maxrss_mb=max(r["maxrss_mb"] for r in ours), runs=ours),
                  agreement=agree)
    report["speed_ratio_wall"] = report["ours"]["best_wall_s"] / report["official"]["best_wall_s"]
    report["speed_ratio_cpu"] = report["ours"]["best_cpu_s"] / report["official"]["best_cpu_s"]
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
