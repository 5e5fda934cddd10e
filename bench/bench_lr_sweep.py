#!/usr/bin/env python3
"""The fine-tuning learning rate of the experiment, chosen on the training places only.

    .venv/bin/python bench/bench_lr_sweep.py --data RUN/data/icdc/P1 RUN/data/icdc/P2 \
        [--lrs 1e-4 3e-4 1e-3] [--steps 150] [--sampler r2d2] [--out .cache/lr_sweep] [--results bench/RESULTS_lr_sweep.md]

For each lr: R2D2 fine-tuned from the official weights on the given correspondence datasets (the experiment's
training places; the held-out pairs are the trainer's own fixed split of those places, never the test place)
for the same step budget, seed 0. Recorded per lr: the held-out loss before and after, ‖θ − θ₀‖ / ‖θ₀‖ (how
far the weights moved from the official ones: the paper wants "a large enough learning rate so that the
previous patterns are mostly overwritten"), and the step time. The pick is the lr with the lowest final
held-out loss. With ``--precision-check``, one short fp32 run and one ``--precision auto`` run time a step each
(bf16 only where the CPU has native bf16; otherwise the table says auto = fp32 here).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import torch

from icdc_ros.features.r2d2 import load_r2d2
from icdc_ros.features.train import TrainConfig, choose_precision, native_bf16, train
from icdc_ros.features.weights import resolve_r2d2_weights
from icdc_ros.utils import atomic_write_text, cpu_model, display_paths, load_weights_only, logger, setup_logging

REPO = Path(__file__).resolve().parents[1]


def relative_change(init: dict, final: dict, names: set[str]) -> float:
    """‖θ − θ₀‖ / ‖θ₀‖ over the network's parameters ``names`` (BatchNorm running statistics are buffers, not
    weights: they drift in train mode whatever the lr, so they stay out)."""
    num = den = 0.0
    for k, v0 in init.items():
        if k in names and k in final and torch.is_floating_point(v0):
            num += float(((final[k].float() - v0.float()) ** 2).sum())
            den += float((v0.float() ** 2).sum())
    return (num / den) ** 0.5 if den else float("nan")


def sweep(data: list[Path], lrs: list[float], steps: int, out: Path, sampler: str, weights: Path,
          batch: int | None = None, crop: int | None = None, precision: str = "fp32") -> list[dict]:
    net = load_r2d2(weights, "cpu")
    init, names = net.state_dict(), {n for n, _ in net.named_parameters()}
    rows = []
    for lr in lrs:
        run = out / f"lr_{lr:g}"
        cfg = TrainConfig(extractor="r2d2", init=str(weights), steps=steps, lr=lr, seed=0, sampler=sampler,
                          batch=batch, crop=crop, precision=precision, checkpoint_every=steps, val_every=steps)
        t0 = time.time()
        res = train(cfg, data, run, overwrite=True)
        seconds = time.time() - t0
        final = load_weights_only(run / "latest.pt", "training checkpoint")["state_dict"]
        rows.append({"lr": lr, "steps": res["step"], "batch": res["batch"], "crop": res["crop"],
                     "pairs_seen": res["pairs_seen"], "initial_val": res["initial_val"], "final_val": res["final_val"],
                     "relative_change": relative_change(init, final, names), "seconds": seconds,
                     "step_s": seconds / max(res["step"], 1), "precision": precision})
        logger.info("lr %g: held-out %.4f → %.4f, ‖θ−θ₀‖/‖θ₀‖ %.4f", lr, res["initial_val"], res["final_val"],
                    rows[-1]["relative_change"])
    return rows


def write_results(rows: list[dict], precision_rows: list[dict], path: Path, command: str, data: list[Path]) -> None:
    best = min(rows, key=lambda r: r["final_val"])
    lines = ["# Fine-tuning learning rate (training places only)", "",
             f"Command: `{command}`", f"Machine: {cpu_model()}, torch {torch.__version__}; "
             f"{datetime.now(timezone.utc).strftime('%Y-%m-%d')}.",
             "Data: " + ", ".join(f"`{Path(d).parent.name}/{Path(d).name}`" for d in data) + " (held-out pairs: the "
             "trainer's fixed split of these training places).", "",
             "| lr | steps × batch × crop² | held-out loss before → after | ‖θ − θ₀‖ / ‖θ₀‖ | s / step |",
             "|---|---|---|---|---|"]
    for r in rows:
        mark = " **(picked)**" if r is best else ""
        lines.append(f"| {r['lr']:g}{mark} | {r['steps']} × {r['batch']} × {r['crop']}² | {r['initial_val']:.4f} → "
                     f"{r['final_val']:.4f} | {r['relative_change']:.4f} | {r['step_s']:.2f} |")
    lines += ["", f"Picked: lr {best['lr']:g} (lowest held-out loss after the same budget)."]
    if precision_rows:
        lines += ["", "## Step time by precision", "", "| precision requested → used | s / step |", "|---|---|"]
        lines += [f"| {r['requested']} → {r['used']} | {r['step_s']:.2f} |" for r in precision_rows]
        if not native_bf16(torch.device("cpu")):
            lines += ["", "This CPU has no native bf16 (no avx512_bf16 / amx_bf16 in /proc/cpuinfo): `--precision auto` "
                          "runs fp32 here, so the two rows time the same arithmetic."]
    atomic_write_text(path, "\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", type=Path, required=True, help="correspondence datasets of the training places")
    ap.add_argument("--lrs", nargs="+", type=float, default=[1e-4, 3e-4, 1e-3])
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--crop", type=int, default=None)
    ap.add_argument("--sampler", default="r2d2", choices=("r2d2", "ours"))
    ap.add_argument("--r2d2-weights", default=None)
    ap.add_argument("--out", type=Path, default=REPO / ".cache" / "lr_sweep")
    ap.add_argument("--results", type=Path, default=REPO / "bench" / "RESULTS_lr_sweep.md")
    ap.add_argument("--precision-check", type=int, default=0, metavar="STEPS",
                    help="also time STEPS steps with fp32 and with --precision auto")
    args = ap.parse_args(argv)
    setup_logging()
    weights = resolve_r2d2_weights(args.r2d2_weights)
    rows = sweep(args.data, args.lrs, args.steps, args.out, args.sampler, weights, args.batch, args.crop)
    prec = []
    for requested in (("fp32", "auto") if args.precision_check else ()):
        r = sweep(args.data, [rows[0]["lr"]], args.precision_check, args.out / f"precision_{requested}", args.sampler,
                  weights, args.batch, args.crop, requested)[0]
        prec.append({"requested": requested, "used": choose_precision(requested, torch.device("cpu")),
                     "step_s": r["step_s"]})
    atomic_write_text(args.out / "sweep.json", json.dumps({"rows": rows, "precision": prec}, indent=1) + "\n")
    command = "bench/bench_lr_sweep.py " + " ".join(display_paths(argv if argv is not None else sys.argv[1:]))
    write_results(rows, prec, args.results, command, args.data)
    return 0


if __name__ == "__main__":
    sys.exit(main())
