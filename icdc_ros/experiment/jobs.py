"""``icdc experiment --jobs N``: the runs (method × seed) split over N worker processes that share the run directory.

On a small CPU, N one-thread processes do more work per second than one process with N threads (AMD
EPYC, 2 cores: about 1.1× on R2D2 extraction and 1.3× on training, side by side; docs/experiment_protocol.md
"Running it on a small CPU"). Every stage of the
experiment is already a file of its own (``orchestrate.Experiment``), so workers only have to own
disjoint stages:

- the unit of work is one trained run (a method's seed: its training and its benchmarks); the official
  weights' seeds are one unit (they share one feature extraction). So one method's seeds can go to several
  workers (``--methods r2d2_icdc --seeds 3 --jobs 2``);
- the stages several units share run here, before the workers start: the refined maps, and the training
  set (with its rendered depth) of every method whose seeds more than one worker runs;
- each worker records its stage times in its own ``timings/<pid>.json``; the report sums them.

The workers are ``icdc experiment --resume --jobs 1 --methods <its methods> --runs <method:seeds>…`` on the
same run directory, their logs in ``RUN_DIR/logs/job<k>.log``; when every worker has ended, this process
assembles the report from the cached stages (a run a worker did not finish is listed as pending, and
``--resume`` continues).
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

from icdc_ros.experiment.config import METHODS
from icdc_ros.experiment.orchestrate import finished_seeds
from icdc_ros.utils import InputError, logger

# Relative cost of a unit, for balancing the groups (measured on the sample: a benchmark of one seed
# ≈ a third of a training run; the default's seeds share one feature extraction; iCDC also renders depth)
_COST_TRAINED, _COST_DEFAULT, _COST_RENDER = 3.0, 1.0, 1.0

Unit = tuple[str, tuple[int, ...]]   # a method and the seeds of it one worker runs


def units_of(methods: list[str], seeds: int) -> list[Unit]:
    """The work in units: each trained method's seeds one by one, the official weights' seeds as one."""
    units: list[Unit] = []
    for m in methods:
        if METHODS[m].source is None:
            units.append((m, tuple(range(seeds))))
        else:
            units += [(m, (s,)) for s in range(seeds)]
    return units


def unit_cost(unit: Unit, seeds: int) -> float:
    method, its = unit
    m = METHODS[method]
    if m.source is None:
        return _COST_DEFAULT + 0.3 * (seeds - 1)
    return _COST_TRAINED * len(its) + (_COST_RENDER if m.source == "icdc" and 0 in its else 0.0)


def method_cost(method: str, seeds: int) -> float:
    """All of a method's units together."""
    return sum(unit_cost(u, seeds) for u in units_of([method], seeds))


def partition(methods: list[str], jobs: int, seeds: int) -> list[list[Unit]]:
    """The runs of ``methods`` × ``seeds`` in ≤ ``jobs`` groups of near-equal cost (longest unit first, each to
    the lightest group); a group lists its methods in their given order, each with its seeds ascending. No
    group is empty; every run is in exactly one group."""
    units = units_of(methods, seeds)
    jobs = max(1, min(jobs, len(units)))
    groups: list[dict[str, list[int]]] = [{} for _ in range(jobs)]
    load = [0.0] * jobs
    for u in sorted(units, key=lambda u: -unit_cost(u, seeds)):   # stable: ties keep the given order
        k = min(range(jobs), key=lambda i: (load[i], i))
        groups[k].setdefault(u[0], []).extend(u[1])
        load[k] += unit_cost(u, seeds)
    return [[(m, tuple(sorted(g[m]))) for m in methods if m in g] for g in groups if g]


def split_methods(groups: list[list[Unit]]) -> list[str]:
    """The methods whose seeds more than one group runs (their training set is built before the workers)."""
    owners = Counter(m for g in groups for m, _ in g)
    return [m for m, n in owners.items() if n > 1]


def runs_arg(group: list[Unit]) -> list[str]:
    """A group as ``--runs`` values: ``METHOD:SEED,SEED``."""
    return [f"{m}:{','.join(map(str, its))}" for m, its in group]


def parse_runs(values: list[str] | None, methods: list[str], seeds: int) -> dict[str, set[int]] | None:
    """``--runs METHOD:SEED[,SEED…]`` → {method: seeds}; None without it. Each method must be one of ``methods``
    and each seed below ``seeds``."""
    if not values:
        return None
    out: dict[str, set[int]] = {}
    for v in values:
        method, sep, its = v.partition(":")
        try:
            chosen = {int(s) for s in its.split(",")} if sep and its else set()
        except ValueError:
            chosen = set()
        if method not in methods or not chosen:
            raise InputError(f"--runs {v!r}: expected METHOD:SEED[,SEED…] with METHOD one of --methods {methods}")
        if max(chosen) >= seeds or min(chosen) < 0:
            raise InputError(f"--runs {v!r}: seeds must lie in 0..{seeds - 1} (--seeds {seeds})")
        out.setdefault(method, set()).update(chosen)
    return out


def worker_argv(args, group: list[Unit], threads: int) -> list[str]:
    """The ``icdc experiment`` command line of one worker: every option of the parent's (read off the verb's
    own parser, so none can be forgotten), with its methods and runs (``--runs``), one job, ``--resume`` and
    ``threads``."""
    import argparse

    from icdc_ros.experiment.cli import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    own = {"methods": [m for m, _ in group], "runs": runs_arg(group), "jobs": 1, "threads": threads, "resume": True,
           "report_only": False, "overwrite": False}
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


def run_workers(args, groups: list[list[Unit]], run_dir: Path, poll_s: float = 10.0) -> list[int]:
    """Start one worker per group, show progress over every (method, seed) run, wait for all; returns
    their exit codes. An interrupt (or any error here) terminates every worker before it propagates."""
    from tqdm import tqdm

    threads = int(args.threads) if args.threads else max(1, (os.cpu_count() or 1) // len(groups))
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), ICDC_TORCH_THREADS=str(threads), PYTHONUNBUFFERED="1")
    procs: list[subprocess.Popen] = []
    files = []
    methods = list(dict.fromkeys(m for g in groups for m, _ in g))
    try:
        for k, group in enumerate(groups):
            f = open(logs / f"job{k}.log", "ab")
            files.append(f)
            procs.append(subprocess.Popen(worker_argv(args, group, threads), stdout=f, stderr=subprocess.STDOUT,
                                          env=env, start_new_session=True))
            logger.info("experiment job %d (pid %d, %d thread(s)): %s → %s", k, procs[-1].pid, threads,
                        " ".join(runs_arg(group)), logs / f"job{k}.log")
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
            logger.error("experiment job %d (%s) exited %d: see %s", k, " ".join(runs_arg(group)), rc,
                         logs / f"job{k}.log")
    return codes
