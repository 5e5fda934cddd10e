"""``icdc experiment --jobs N``: the methods split over N worker processes that share the run directory.

On a small CPU, N one-thread processes do more work per second than one process with N threads (AMD
EPYC, 2 cores: about 1.1× on R2D2 extraction and 1.3× on training, side by side; docs/experiment_protocol.md
"Running it on a small CPU"). Every stage of the
experiment is already a file of its own (``orchestrate.Experiment``), so workers only have to own
disjoint stages:

- a method's stages (its dataset, its trainings, its benchmarks) belong to the one worker it is given;
  every method has its own training source, so no two workers write one dataset;
- the stages several methods share (the refined maps) run here, before the workers start;
- each worker records its stage times in its own ``timings/<pid>.json``; the report sums them.

The workers are ``icdc experiment --resume --jobs 1 --methods <its group>`` on the same run directory,
their logs in ``RUN_DIR/logs/job<k>.log``; when every worker has ended, this process assembles the report
from the cached stages (a method a worker did not finish is listed as pending, and ``--resume`` continues).
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from icdc_ros.experiment.config import METHODS
from icdc_ros.experiment.orchestrate import finished_seeds
from icdc_ros.utils import logger

# Relative cost of a method, for balancing the groups (measured on the sample: a benchmark of one seed
# ≈ a third of a training run; the default's seeds share one feature extraction; iCDC also renders depth)
_COST_TRAINED, _COST_DEFAULT, _COST_RENDER = 3.0, 1.0, 1.0


def method_cost(method: str, seeds: int) -> float:
    m = METHODS[method]
    if m.source is None:
        return _COST_DEFAULT + 0.3 * (seeds - 1)
    return _COST_TRAINED * seeds + (_COST_RENDER if m.source == "icdc" else 0.0)


def partition(methods: list[str], jobs: int, seeds: int) -> list[list[str]]:
    """``methods`` in ≤ ``jobs`` groups of near-equal cost (longest first, each to the lightest group); each
    group keeps the methods in their given order. No group is empty."""
    jobs = max(1, min(jobs, len(methods)))
    groups: list[list[str]] = [[] for _ in range(jobs)]
    load = [0.0] * jobs
    for m in sorted(methods, key=lambda m: -method_cost(m, seeds)):
        k = min(range(jobs), key=lambda i: (load[i], i))
        groups[k].append(m)
        load[k] += method_cost(m, seeds)
    order = {m: i for i, m in enumerate(methods)}
    return [sorted(g, key=order.__getitem__) for g in groups if g]


def worker_argv(args, methods: list[str], threads: int) -> list[str]:
    """The ``icdc experiment`` command line of one worker: every option of the parent's (read off the verb's
    own parser, so none can be forgotten), with its methods, one job, ``--resume`` and ``threads``."""
    import argparse

    from icdc_ros.experiment.cli import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    own = {"methods": methods, "jobs": 1, "threads": threads, "resume": True, "report_only": False, "overwrite": False}
    argv = [sys.executable, "-m", "icdc_ros", "experiment"]
    for action in parser._actions:
        if not action.option_strings or action.dest == "help":
            continue
        value = own.get(action.dest, getattr(args, action.dest))
        if isinstance(action, argparse._StoreTrueAction):
            argv += [action.option_strings[0]] if value else []
        elif value is not None:
            argv += [action.option_strings[0], *map(str, value if isinstance(value, list) else [value])]
    return argv


def units_done(run_dir: Path, methods: list[str], seeds: int) -> int:
    """(method, seed) runs whose benchmarks are all written."""
    return sum(len(finished_seeds(run_dir, m, seeds)) for m in methods)


def run_workers(args, groups: list[list[str]], run_dir: Path, poll_s: float = 10.0) -> list[int]:
    """Start one worker per group, show progress over every (method, seed) run, wait for all; returns
    their exit codes. An interrupt (or any error here) terminates every worker before it propagates."""
    from tqdm import tqdm

    threads = int(args.threads) if args.threads else max(1, (os.cpu_count() or 1) // len(groups))
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), ICDC_TORCH_THREADS=str(threads), PYTHONUNBUFFERED="1")
    procs: list[subprocess.Popen] = []
    files = []
    methods = [m for g in groups for m in g]
    try:
        for k, group in enumerate(groups):
            f = open(logs / f"job{k}.log", "ab")
            files.append(f)
            procs.append(subprocess.Popen(worker_argv(args, group, threads), stdout=f, stderr=subprocess.STDOUT,
                                          env=env, start_new_session=True))
            logger.info("experiment job %d (pid %d, %d thread(s)): %s → %s", k, procs[-1].pid, threads,
                        " ".join(group), logs / f"job{k}.log")
        with tqdm(total=len(methods) * args.seeds, desc="experiment runs", unit="run",
                  initial=units_done(run_dir, methods, args.seeds)) as bar:
            while any(p.poll() is None for p in procs):
                time.sleep(poll_s)
                bar.update(units_done(run_dir, methods, args.seeds) - bar.n)
            bar.update(units_done(run_dir, methods, args.seeds) - bar.n)
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in files:
            f.close()
    codes = [p.returncode for p in procs]
    for k, (group, rc) in enumerate(zip(groups, codes)):
        if rc:
            logger.error("experiment job %d (%s) exited %d: see %s", k, " ".join(group), rc, logs / f"job{k}.log")
    return codes
