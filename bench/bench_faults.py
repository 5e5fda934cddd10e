"""Kill-and-resume benchmark (issue 24): SIGKILL ``icdc train-nerf``, ``train-extractor``, ``refine-map``,
``correspondences``, ``experiment`` and ``launch_scripts/pipeline.py`` (the online graph) at many seeded
random points over their whole run, on inputs larger than the tests' (the online graph: the tests' own,
which need the official R2D2 weights; without them its row says so).

    .venv/bin/python bench/bench_faults.py [--kills 3] [--seed 0] [--out bench/RESULTS_faults.md]

Per verb: one uninterrupted reference run (a subprocess, timed: its duration T bounds the kill points),
then ``--kills`` killed runs: the even ones a seeded random delay after a sign that the verb is at work
on its output (its first checkpoint, its temporary output directory, its first pair), the odd ones
``uniform(0, T)`` after the start (start-up, reading, computing and writing all get hit); each followed
by the check of every path another stage reads (test/test_kill_resume.py's
checks: absent or whole) and by a resume (the training verbs: the same command, ``--resume`` for
train-extractor and experiment) or a re-run (``--overwrite``) that must complete; a training verb's resumed
weights are compared bit for bit with the reference's, a resumed experiment's report.json with the
reference's (clocks and timings aside).
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from icdc_ros.utils import cpu_model, load_weights_only

REPO = Path(__file__).resolve().parents[1]


def _load_test_module(name: str):
    """A module of test/ by file (the kill helper and the output checks live with their tests)."""
    spec = importlib.util.spec_from_file_location(name, REPO / "test" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


kr = _load_test_module("test_kill_resume")

BAGS = [REPO / "bags" / "P1" / "P1_sunny", REPO / "bags" / "P1" / "P1_dusk"]


def icdc(args: list[str], log: Path, timeout_s: float = 300, program: list[str] = kr.ICDC) -> float:
    """Run ``icdc ARGS`` (or ``PROGRAM ARGS``) to completion (a subprocess, one torch thread); returns its
    wall time."""
    t0 = time.monotonic()
    with open(log, "w") as f:
        proc = subprocess.run([*program, *args], stdout=f, stderr=subprocess.STDOUT,
                              env=dict(os.environ, OMP_NUM_THREADS="1", ICDC_TORCH_THREADS="1",
                                       PYTHONPATH=str(REPO)), cwd=REPO, timeout=timeout_s)
    if proc.returncode != 0:
        raise RuntimeError(f"icdc {' '.join(args)} failed (rc {proc.returncode}):\n" + log.read_text()[-2000:])
    return time.monotonic() - t0


def equal_tensors(a: dict, b: dict) -> bool:
    return sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)


def verb_runs(verb: str, work: Path) -> tuple:
    """(command for output OUT, check after a kill, resume/re-run command, compare with the reference or
    None, the sign that the verb is at work on OUT, the kill window after that sign as a fraction of T or
    in seconds)."""
    if verb == "train-nerf":
        config = work / "nerf.json"
        config.write_text(json.dumps({**kr.TINY_NERF, "checkpoint_every_s": 0.5}))
        from icdc_ros.evaluation.truth_map import write_truth_map

        write_truth_map([BAGS[0]], work / "map", per_frame=400)

        def cmd(out):
            return ["train-nerf", "--bags", str(BAGS[0]), "--map", str(work / "map"), "--out", str(out),
                    "--steps", "150", "--config", str(config)]

        def check(out):
            for t in out.iterdir() if out.exists() else []:
                kr.check_nerf_dir(t)

        def same(out, ref):
            blocks = sorted(p.relative_to(ref) for p in ref.glob("*/block_*.pt"))
            if not blocks or sorted(p.relative_to(out) for p in out.glob("*/block_*.pt")) != blocks:
                return False
            return all(equal_tensors(load_weights_only(out / b, "resumed")["field"],
                                     load_weights_only(ref / b, "reference")["field"]) for b in blocks)
        return cmd, check, cmd, same, lambda out: any(out.glob("*/block_*.ckpt.pt")), 0.3
    if verb == "train-extractor":
        from icdc_ros.correspondence.generate import generate_dataset

        generate_dataset(BAGS, "homography", work / "homography")

        def cmd(out):
            return kr.extractor_args(work / "homography", out, steps=30, crop=48)

        def check(out):
            if out.exists():
                kr.check_checkpoints(out)

        def same(out, ref):
            a, b = load_weights_only(out / "latest.pt", "resumed"), load_weights_only(ref / "latest.pt", "reference")
            return a["step"] == b["step"] and equal_tensors(a["state_dict"], b["state_dict"])
        return cmd, check, lambda out: cmd(out) + ["--resume"], same, lambda out: (out / "latest.pt").exists(), 0.3
    if verb == "refine-map":
        def cmd(out):
            return ["refine-map", "--bags", *map(str, BAGS), "--out", str(out)]

        def check(out):
            if out.exists():
                kr.check_map(out)
        def at_work(out):  # writing, or already renamed into place while the process exits
            return kr.writing(out) or out.exists()
        return cmd, check, lambda out: cmd(out) + ["--overwrite"], None, at_work, "0.15 s"
    if verb == "correspondences":
        def cmd(out):
            return ["correspondences", "--bags", *map(str, BAGS), "--source", "truth", "--out", str(out)]

        def check(out):
            if out.exists():
                kr.check_dataset(out)
        return cmd, check, lambda out: cmd(out) + ["--overwrite"], None, kr.writing_pairs, 0.3
    if verb == "experiment":
        subprocess.run([*kr.ICDC, "synth", "--preset", "test_split", "--seed", "0", "--out", str(work / "synth")],
                       check=True, capture_output=True, cwd=REPO)

        def cmd(out):
            return kr.experiment_args(work / "synth" / "bags", out, steps=4)

        def check(out):
            if out.exists():
                kr.check_experiment(out)

        def same(out, ref):
            return kr.comparable_report(out) == kr.comparable_report(ref)

        def at_work(out):  # its first stage output, the training dataset
            return (out / "data" / "homography" / "P1" / "report.json").exists()
        return cmd, check, lambda out: cmd(out) + ["--resume"], same, at_work, 0.5
    if verb == "online-graph":
        return online_graph_runs(work)
    raise ValueError(verb)


def online_graph_runs(work: Path) -> tuple:
    """launch_scripts/pipeline.py (the online graph in one process) on test/test_pipeline.py's inputs: the
    synthetic test preset, a tiny NeRF of both trajectories, their truth-derived poses, 2 R2D2 steps."""
    from icdc_ros.data import bagio
    from icdc_ros.data.player import find_bags
    from icdc_ros.evaluation.truth_map import write_truth_map
    from icdc_ros.features.weights import find_r2d2_weights
    from icdc_ros.nerf.config import NerfConfig
    from icdc_ros.nerf.train import train

    weights = find_r2d2_weights()
    if weights is None:
        raise Skipped("no official R2D2 weights ($ICDC_R2D2_WEIGHTS or the user cache)")
    subprocess.run([*kr.ICDC, "synth", "--preset", "test", "--seed", "0", "--out", str(work / "synth")],
                   check=True, capture_output=True, cwd=REPO)
    bags, _ = find_bags([work / "synth" / "bags"])
    b = {bagio.bag_trajectory(x): x for x in bags}
    model = write_truth_map([b["P1_sunny"], b["P1_snow"]], work / "map", per_frame=100)
    tiny = NerfConfig(hash_levels=4, hash_log2_size=9, hidden=16, grid_resolution=16, rays_per_step=128,
                      depth_rays_per_step=64, n_candidates=16, n_fine=8, max_tries=1, keypoint_error_threshold_m=1e3)
    train([b["P1_sunny"], b["P1_snow"]], work / "map", work / "nerf", tiny, 0.03, steps=150)
    cfg = {"train-steps": 2, "checkpoint-every-steps": 2, "batch": 1, "crop": 64, "query-every": 1, "map-every": 1,
           "ref-spacing-m": 4.0, "min-inliers": 8, "k": 3, "max-keypoints": 256, "timeout-s": 150.0, "idle-s": 5.0}

    def cmd(out):
        return ["--train-bags", str(b["P1_sunny"]), str(b["P1_snow"]), "--nerf", str(work / "nerf"),
                "--poses", str(model / "poses.txt"), "--query-bag", str(b["P1_snow"]), "--map-bags",
                str(b["P1_sunny"]), "--r2d2-weights", str(weights), "--out", str(out),
                *[a for k, v in cfg.items() for a in (f"--{k}", str(v))]]

    def check(out):
        """OUT is absent or whole (its summary included); beside it only a dead writer's temporary."""
        if out.exists():
            json.loads((out / "online.json").read_text())
            for f in out.rglob("*"):
                if f.is_file() and not any(x.startswith(".") for x in f.relative_to(out).parts):
                    kr.check_whole_file(f)
        assert all(p.name.startswith(f".{out.name}.tmp-") for p in out.parent.glob(f".{out.name}.*"))

    def rerun(out):  # the same command; an OUT that was already whole needs --overwrite, as any output
        return cmd(out) + (["--overwrite"] if out.exists() else [])
    return cmd, check, rerun, None, kr.writing, 0.5, PIPELINE


class Skipped(Exception):
    """A verb the machine cannot run (its reason goes in the table)."""


PIPELINE = [sys.executable, str(REPO / "launch_scripts" / "pipeline.py")]


def stale_temporaries(out: Path) -> list[Path]:
    """Hidden temporaries beside ``out`` (atomic_path's) or inside it (atomic writes'), after a resume."""
    inside = [p for p in out.rglob(".*") if p.name != ".icdc_output"] if out.is_dir() else []
    return [*out.parent.glob(f".{out.name}.*"), *inside]


def bench_verb(verb: str, kills: int, seed: int, work: Path) -> dict:
    work.mkdir(parents=True)
    cmd, check, resume, same, at_work, window, *program = verb_runs(verb, work)
    program = program[0] if program else kr.ICDC
    ref = work / "ref"
    duration = icdc(cmd(ref), work / "ref.log", program=program)
    rng = np.random.default_rng([seed, sum(map(ord, verb))])
    row = dict(verb=verb, reference_s=duration, kills=kills, mid_run=0, begun=0, clean=0, completed=0, equal=0,
               stale_temporaries=0)
    for k in range(kills):
        out = work / f"run{k}"
        if k % 2 == 0:  # a kill while the verb works on its output: after the sign, within the window
            started = lambda: at_work(out)  # noqa: E731
            delay = rng.uniform(0, float(window[:-2]) if isinstance(window, str) else window * duration)
        else:  # a kill anywhere in the run, start-up included
            started, delay = (lambda: True), rng.uniform(0, duration)
        running = kr.kill_during(cmd(out), started, float(delay), work / f"kill{k}.log", timeout_s=300,
                                 program=program)
        row["mid_run"] += running
        row["begun"] += out.exists() or any(out.parent.glob(f".{out.name}.tmp-*"))
        try:
            check(out)
            row["clean"] += 1
        except Exception as exc:  # noqa: BLE001  (counted and reported)
            print(f"{verb} kill {k}: output not clean: {exc}", file=sys.stderr)
        try:
            icdc(resume(out), work / f"resume{k}.log", program=program)
            check(out)
            row["stale_temporaries"] += len(stale_temporaries(out))
            row["completed"] += 1
            if same is not None and same(out, ref):
                row["equal"] += 1
        except Exception as exc:  # noqa: BLE001
            print(f"{verb} kill {k}: resume failed: {exc}", file=sys.stderr)
        shutil.rmtree(out, ignore_errors=True)
    if same is None:
        row["equal"] = None
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kills", type=int, default=3, help="kills per verb")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--verbs", default="train-nerf,train-extractor,refine-map,correspondences,experiment,online-graph")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "RESULTS_faults.md")
    args = ap.parse_args()
    t0 = time.monotonic()
    rows, skipped = [], {}
    with tempfile.TemporaryDirectory(prefix="bench_faults_") as tmp:
        for verb in args.verbs.split(","):
            try:
                rows.append(bench_verb(verb, args.kills, args.seed, Path(tmp) / verb))
            except Skipped as exc:
                skipped[verb] = str(exc)
                print(f"{verb}: not run: {exc}", flush=True)
                continue
            print(rows[-1], flush=True)
    lines = ["# Kill and resume (bench/bench_faults.py)", "",
             f"Command: `.venv/bin/python bench/bench_faults.py --kills {args.kills} --seed {args.seed}`; "
             f"{cpu_model()}, one torch thread per process, on a CPU shared with other jobs; "
             f"{datetime.date.today().isoformat()}; {time.monotonic() - t0:.0f} s in all.", "",
             "Kills 0, 2, …: a SIGKILL a seeded random delay after a sign that the verb works on its output "
             "(train-nerf: a block checkpoint exists, then `uniform(0, 0.3 T)`; train-extractor: `latest.pt`, "
             "`uniform(0, 0.3 T)`; refine-map: its temporary output directory, `uniform(0, 0.15 s)`: it writes "
             "for about 0.1 s; correspondences: the first pair listed, `uniform(0, 0.3 T)`; experiment: its first "
             "stage output, the training dataset, `uniform(0, 0.5 T)`; online-graph: `launch_scripts/pipeline.py`'s "
             "temporary output directory, `uniform(0, 0.5 T)`). Kills 1, 3, …: "
             "`uniform(0, T)` after the start of the subprocess. T: the uninterrupted reference run's wall time. "
             "*Mid-run*: the process was still running when the signal went. *Output begun*: the output (or its "
             "temporary sibling) existed at the kill, i.e. the kill hit the verb's work, not its start-up. *Clean*: "
             "afterwards every path another stage reads is absent or whole (test/test_kill_resume.py's checks). "
             "*Completed*: the resume (training verbs: the same command; train-extractor and experiment with "
             "`--resume`) or the re-run (`--overwrite`; online-graph: the same command, `--overwrite` only when "
             "OUT was already whole) finished and its output is whole. *Resumed = uninterrupted*: the weights equal "
             "the reference run's bit for bit (`--steps` budgets); experiment: report.json equals the reference's "
             "but for its clocks and timings. *Stale temporaries*: hidden "
             "temporaries the killed runs left beside the output (`atomic_path`'s `.OUT.tmp-*`) or in it, still "
             "there after the resume or re-run (see docs/reliability.md).", "",
             "| verb | input | T (s) | kills | mid-run | output begun | clean outputs | completed | "
             "resumed = uninterrupted | stale temporaries |", "|---|---|---|---|---|---|---|---|---|---|"]
    inputs = {"train-nerf": "P1_sunny, tiny NeRF, 150 steps, checkpoint every 0.5 s",
              "train-extractor": "homography pairs of P1_sunny + P1_dusk, SiLK ×0.25, crop 48, 30 steps, "
                                 "checkpoint every 2",
              "refine-map": "P1_sunny + P1_dusk (2 × 50 frames)",
              "correspondences": "P1_sunny + P1_dusk, truth source",
              "experiment": "synth test_split, silk_homography, 1 seed, 4 steps, batch 1, crop 64",
              "online-graph": "synth test preset (test/test_pipeline.py's), tiny NeRF, 2 R2D2 steps"}
    for r in rows:
        eq = "n/a (no training state)" if r["equal"] is None else f"{r['equal']}/{r['kills']}"
        lines.append(f"| {r['verb']} | {inputs[r['verb']]} | {r['reference_s']:.1f} | {r['kills']} | "
                     f"{r['mid_run']} | {r['begun']} | {r['clean']}/{r['kills']} | {r['completed']}/{r['kills']} | "
                     f"{eq} | {r['stale_temporaries']} |")
    for verb, why in skipped.items():
        lines.append(f"| {verb} | {inputs.get(verb, '')} | not run: {why} |" + " |" * 7)
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
