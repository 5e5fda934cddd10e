"""Hash-grid encoding speed: ``icdc_ros.nerf.field.HashGrid`` against the plain broadcasting int64 form
it replaced (every corner of every level as one P×L×2×2×2 tensor, dense and hashed indices both
computed, then selected), side by side in one run, forward + backward and forward only, one thread.
Both give the same encoding (checked here; the test suite checks HashGrid against a per-corner spec).
Writes bench/RESULTS_hashgrid.md.  Run: .venv/bin/python bench/bench_hashgrid.py [--points 60000]
"""
from __future__ import annotations

import argparse
import os
import statistics
import timeit
from pathlib import Path

import torch

from icdc_ros.nerf.field import PRIMES, HashGrid
from icdc_ros.utils import cpu_model

REPO = Path(__file__).resolve().parents[1]


def broadcasting_form(g: HashGrid, u: torch.Tensor) -> torch.Tensor:
    """The previous implementation: int64, P×L×2×2×2 broadcasts over small inner dimensions."""
    P = len(u)
    x = u[:, None, :] * g.res[None, :, None]
    x0 = torch.floor(x)
    f = x - x0
    v = x0.long()[..., None] + torch.arange(2)
    r1 = g.res.long()[None, :, None] + 1
    vx, vy, vz = v[:, :, 0], v[:, :, 1], v[:, :, 2]
    dense = vx[..., :, None, None] + (vy * r1)[..., None, :, None] + (vz * r1 * r1)[..., None, None, :]
    h = v * torch.tensor(PRIMES, dtype=torch.int64)[None, None, :, None]
    hashed = torch.bitwise_xor(torch.bitwise_xor(h[:, :, 0][..., :, None, None], h[:, :, 1][..., None, :, None]),
                               h[:, :, 2][..., None, None, :])
    idx = torch.where(g.dense[None, :, None, None, None], dense, hashed) & (g.size - 1)
    idx = idx + (torch.arange(g.levels) * g.size)[None, :, None, None, None]
    wa = torch.stack([1 - f, f], -1)
    w = wa[:, :, 0][..., :, None, None] * wa[:, :, 1][..., None, :, None] * wa[:, :, 2][..., None, None, :]
    emb = g.table.reshape(-1, g.features).index_select(0, idx.reshape(-1)).reshape(P, g.levels, 8, -1)
    return (emb * w.reshape(P, g.levels, 8, 1)).sum(2).reshape(P, -1)


def timed(fn, repeat: int) -> float:
    """Median seconds of ``repeat`` calls after one warm-up call."""
    fn()
    return statistics.median(timeit.repeat(fn, number=1, repeat=repeat))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--points", type=int, default=60000)
    p.add_argument("--repeat", type=int, default=7)
    a = p.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    g = HashGrid(12, 13, 2, 16, 4096)
    with torch.no_grad():
        g.table.normal_()
    u = torch.rand(a.points, 3)
    with torch.no_grad():
        diff = float((g(u) - broadcasting_form(g, u)).abs().max())

    def fwd_bwd(fn):
        return lambda: fn(u).sum().backward()

    rows = []
    for name, fn in (("HashGrid (int32, corner-major)", g), ("broadcasting int64 form", lambda x: broadcasting_form(g, x))):
        t_fb = timed(fwd_bwd(fn), a.repeat)
        with torch.no_grad():
            t_f = timed(lambda: fn(u), a.repeat)
        rows.append((name, t_fb, t_f))
    ref = rows[1]
    lines = ["# Hash-grid encoding benchmark (bench/bench_hashgrid.py)", "",
             f"Command: `.venv/bin/python bench/bench_hashgrid.py --points {a.points} --repeat {a.repeat}` (median)  ",
             f"Machine: {cpu_model()}, {os.cpu_count()} cores (load average {os.getloadavg()[0]:.1f}), torch "
             f"{torch.__version__}, 1 thread; 12 levels × 2^13 × 2 features, {a.points} points.  ",
             f"Max |difference| of the encodings: {diff:.1e}.", "",
             "| implementation | forward + backward (s) | forward, no grad (s) | × reference (fwd + bwd) |", "|---|---|---|---|"]
    for name, t_fb, t_f in rows:
        lines.append(f"| {name} | {t_fb:.3f} | {t_f:.3f} | {t_fb / ref[1]:.2f} |")
    (REPO / "bench" / "RESULTS_hashgrid.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
