"""Mutual-NN matcher speed: ``icdc_ros.features.matching.mutual_nn_match`` against the same matcher with
the mutual check as an argmax over the rows (the form it replaced), side by side in one run, on random
unit descriptors (128-D, N × N), with the ratio test as refine-map runs it. Both give the same matches
(checked here; the test suite checks the matcher against a brute-force definition).
Writes bench/RESULTS_matching.md.  Run: .venv/bin/python bench/bench_matching.py [--repeat 20]
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch
import torch.nn.functional as F

from icdc_ros.features.matching import mutual_nn_match
from icdc_ros.utils import cpu_model, median_ms

REPO = Path(__file__).resolve().parents[1]


def argmax_form(d0: torch.Tensor, d1: torch.Tensor, ratio: float) -> torch.Tensor:
    """matches0 of (D, N0), (D, N1) descriptors: nearest neighbours both ways by argmax, ratio test."""
    sim = F.normalize(d0, dim=0).T @ F.normalize(d1, dim=0)
    top, nn0 = sim.topk(2, dim=1)
    nn1 = sim.argmax(dim=0)
    keep = nn1[nn0[:, 0]] == torch.arange(len(nn0))
    dist = (2 - 2 * top).clamp_min(0).sqrt()
    keep &= dist[:, 0] <= ratio * dist[:, 1]
    return torch.where(keep, nn0[:, 0], -1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args()
    g = torch.Generator().manual_seed(0)
    rows = []
    for n in (500, 2000, 4000):
        d0 = F.normalize(torch.randn(128, n, generator=g), dim=0)
        d1 = F.normalize(torch.cat([d0[:, : n // 2] + 0.2 * torch.randn(128, n // 2, generator=g),
                                    torch.randn(128, n - n // 2, generator=g)], 1), dim=0)
        ours = mutual_nn_match(d0, d1, ratio=0.9)[0]
        ref = argmax_form(d0, d1, 0.9)
        assert torch.equal(ours, ref), "the two forms disagree"
        t_ours = median_ms(lambda: mutual_nn_match(d0, d1, ratio=0.9), args.repeat)
        t_ref = median_ms(lambda: argmax_form(d0, d1, 0.9), args.repeat)
        rows.append(f"| {n} × {n} | {t_ours:.1f} | {t_ref:.1f} | {t_ours / t_ref:.2f} | {int((ours >= 0).sum())} |")
    text = "\n".join([
        "# Mutual-NN matcher (bench/bench_matching.py)", "",
        f"Machine: {cpu_model()}, {os.cpu_count()} cores, torch {torch.__version__} ({torch.get_num_threads()} threads), "
        f"load average {os.getloadavg()[0]:.2f} at the end; median of {args.repeat} repeats; 128-D unit descriptors, "
        "ratio test 0.9; identical matches from both forms.", "",
        "| descriptors | `mutual_nn_match` ms (mutual check by column max) | argmax over the rows ms | ratio | matches |",
        "|---|---:|---:|---:|---:|", *rows, ""])
    (REPO / "bench" / "RESULTS_matching.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
