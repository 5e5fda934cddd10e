"""Benchmark of the synthetic scene generator (issue 2: one place, 3 trajectories × 100 frames at
400×200 in under a minute on 2 cores) and the domain contact sheet ``bench/synth_domains.png``.

Run: .venv/bin/python bench/bench_synth.py [--frames 100] [--sheet-only]
Writes bench/RESULTS_synth.md and bench/synth_domains.png.
"""
from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from icdc_ros.data.synth import DOMAINS, PRESETS, Renderer, build_place, camera_of, generate, plan_trajectory
from icdc_ros.utils import cpu_model

HERE = Path(__file__).resolve().parent


def contact_sheet(out_png: Path, place_idx: int = 2, frame: int = 12, seed: int = 0) -> None:
    """One frame per domain of one place, all at the pose of the first trajectory's frame, + depth."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    pre = PRESETS["default"]
    spec = pre.places[place_idx]
    place = build_place(spec.name, spec.layout, pre.length_m * 1.2 + 10, np.random.SeedSequence([seed, place_idx, 0]))
    cam = camera_of(pre)
    tr = plan_trajectory(pre, place, place_idx, 0, DOMAINS[spec.trajectories[0].domain], (), seed)
    T = tr.drive.T_w_c[frame]
    names = list(DOMAINS)
    fig, axes = plt.subplots(4, 2, figsize=(12, 8.6))
    depth = None
    for ax, name in zip(axes.flat, names):
        extras = ("barrier", "van") if name in ("snow", "night") else ()
        img, d, _ = Renderer(place, DOMAINS[name], extras).render(T, cam, np.random.default_rng(0))
        depth = d if depth is None else depth
        ax.imshow(img, cmap="gray", vmin=0, vmax=255)
        ax.set_title(f"{spec.name} {name}" + (f" (+{', '.join(extras)})" if extras else ""), fontsize=9)
    im = axes.flat[len(names)].imshow(depth, cmap="turbo", vmin=0, vmax=60)
    axes.flat[len(names)].set_title("ground-truth z-depth [m] (sunny; NaN sky = white)", fontsize=9)
    fig.colorbar(im, ax=axes.flat[len(names)], fraction=0.025)
    # a second place's frame
    for ax in axes.flat:
        ax.axis("off")
    spec1 = pre.places[0]
    place1 = build_place(spec1.name, spec1.layout, pre.length_m * 1.2 + 10, np.random.SeedSequence([seed, 0, 0]))
    tr1 = plan_trajectory(pre, place1, 0, 0, DOMAINS["sunny"], (), seed)
    img, _, _ = Renderer(place1, DOMAINS["autumn"], ()).render(tr1.drive.T_w_c[40], cam, np.random.default_rng(0))
    axes.flat[-1].imshow(img, cmap="gray", vmin=0, vmax=255)
    axes.flat[-1].set_title(f"{spec1.name} ({spec1.layout}) autumn", fontsize=9)
    fig.tight_layout()
    fig.savefig(out_png, dpi=80)
    plt.close(fig)


def brute_force_depth(r: Renderer, T_w_c: np.ndarray, cam) -> np.ndarray:
    """Reference: every pixel ray against every primitive (no screen-space candidates)."""
    R = torch.as_tensor(T_w_c[:3, :3], dtype=torch.float32)
    o = torch.as_tensor(T_w_c[:3, 3], dtype=torch.float32)
    ys, xs = torch.meshgrid(torch.arange(cam.height, dtype=torch.float32), torch.arange(cam.width, dtype=torch.float32),
                            indexing="ij")
    d = torch.stack([(xs - cam.cx) / cam.fx, (ys - cam.cy) / cam.fy, torch.ones_like(xs)], -1).reshape(-1, 3) @ R.T
    P = len(r.kind)
    t = torch.full((len(d),), float("inf"))
    for i in range(0, len(d), 2048):
        dd = d[i:i + 2048]
        tt = r._pair_t(o.expand(len(dd) * P, 3), dd.repeat_interleave(P, 0), torch.arange(P).repeat(len(dd)))
        t[i:i + 2048] = tt.reshape(len(dd), P).amin(1)
    tg = torch.where(d[:, 2] < -1e-9, -o[2] / d[:, 2].clamp(max=-1e-9), torch.full_like(t, float("inf")))
    t = torch.minimum(t, torch.where(tg < 400.0, tg, torch.full_like(t, float("inf"))))
    return torch.where(torch.isfinite(t), t, torch.full_like(t, float("nan"))).reshape(cam.height, cam.width).numpy()


def bench(frames: int) -> str:
    torch.set_num_threads(2)
    pre = replace(PRESETS["default"], frames=frames)
    spec = pre.places[0]
    cam = camera_of(pre)
    lines = []
    t0 = time.perf_counter()
    place = build_place(spec.name, spec.layout, pre.length_m * 1.2 + 10, np.random.SeedSequence([0, 0, 0]))
    t_build = time.perf_counter() - t0
    lines.append(f"| build place {spec.name} ({spec.layout}, {len(place.prims)} primitives, textures) | {t_build:.1f} s |")
    total_render = 0.0
    refs = []
    for tidx, ts in enumerate(spec.trajectories):
        from icdc_ros.data.synth import DOMAINS as D
        tr = plan_trajectory(pre, place, 0, tidx, D[ts.domain], ts.extras, 0)
        r = Renderer(place, D[ts.domain], ts.extras)
        t0 = time.perf_counter()
        for i in range(frames):
            img, depth, _ = r.render(tr.drive.T_w_c[i], cam, np.random.default_rng(i))
        dt = time.perf_counter() - t0
        total_render += dt
        lines.append(f"| render {tr.name}: {frames} frames cam0 {pre.width}×{pre.height} | {dt:.1f} s "
                     f"({1000 * dt / frames:.0f} ms/frame) |")
        refs.append((r, tr.drive.T_w_c[frames // 2]))
    lines.append(f"| **render 3 trajectories × {frames} frames (cam0)** | **{total_render:.1f} s** |")
    # reference: brute force (every ray × every primitive), same depth expected
    t0 = time.perf_counter()
    agree = []
    for r, T in refs:
        ref = brute_force_depth(r, T, cam)
        got = r.render(T, cam, np.random.default_rng(0))[1]
        agree.append(np.array_equal(np.isnan(ref), np.isnan(got)) and np.nanmax(np.abs(ref - got)) < 1e-4)
    dt_ref = (time.perf_counter() - t0) / len(refs)
    per_frame = total_render / (3 * frames)
    lines.append(f"| reference: brute-force ray casting (rays × all {len(refs[0][0].kind)} primitives), per frame | "
                 f"{dt_ref:.2f} s ({dt_ref / per_frame:.0f}× slower; depth identical: {all(agree)}) |")
    # end to end: the generator writing the 4Seasons layout (PNG, depth .npy, poses), no bags
    for stereo in (False, True):
        tmp = Path(tempfile.mkdtemp())
        p1 = replace(pre, places=(spec,), stereo=stereo)
        t0 = time.perf_counter()
        generate(tmp / "out", p1, seed=0, bags=False)
        dt = time.perf_counter() - t0
        shutil.rmtree(tmp)
        lines.append(f"| `generate` one place, 3 × {frames} frames, {'stereo cam0+cam1' if stereo else 'cam0 only'}, "
                     f"files written (no bags) | {dt:.1f} s |")
    return "\n".join(lines)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--sheet-only", action="store_true")
    ap.add_argument("--frames", type=int, default=100)
    a = ap.parse_args()
    contact_sheet(HERE / "synth_domains.png")
    if a.sheet_only:
        sys.exit(0)
    load0 = os.getloadavg()[0]
    table = bench(a.frames)
    cpu = cpu_model()
    md = (f"# Synthetic scene generator — benchmark\n\nCommand: `.venv/bin/python bench/bench_synth.py --frames {a.frames}`\n"
          f"Machine: {cpu}, {os.cpu_count()} cores, torch {torch.__version__} CPU ({torch.get_num_threads()} threads), "
          f"Python {platform.python_version()}; load average at start {load0:.1f} (other jobs share the cores).\n\n"
          f"Target (issue 2): one place with 3 trajectories × 100 frames at 400×200 in under a minute on 2 cores.\n\n"
          f"| step | time |\n|---|---|\n{table}\n")
    (HERE / "RESULTS_synth.md").write_text(md)
    print(md)
