"""``icdc experiment --jobs N``: the methods split over worker processes sharing one run directory."""
from __future__ import annotations

import json

import numpy as np
import pytest

from icdc_ros.experiment.jobs import method_cost, partition


def test_partition_balances_and_keeps_every_run_once():
    from icdc_ros.experiment.jobs import split_methods, unit_cost, units_of

    methods = ["r2d2_default", "r2d2_homography", "r2d2_sparse", "r2d2_icdc", "r2d2_oracle"]
    groups = partition(methods, 2, 3)
    runs = sorted((m, s) for g in groups for m, its in g for s in its)
    assert len(groups) == 2 and runs == sorted((m, s) for m in methods for s in range(3))  # every run exactly once
    loads = [sum(unit_cost((m, its), 3) for m, its in g) for g in groups]
    assert max(loads) - min(loads) <= max(unit_cost(u, 3) for u in units_of(methods, 3))
    for g in groups:   # each group keeps the given order, one entry per method, seeds ascending
        assert [m for m, _ in g] == [m for m in methods if m in dict(g)]
        assert all(list(its) == sorted(its) for _, its in g)
    # the official weights' seeds share one extraction: never split; a trained method's seeds may be
    assert [dict(g)["r2d2_default"] for g in groups if "r2d2_default" in dict(g)] == [(0, 1, 2)]
    assert "r2d2_default" not in split_methods(groups)
    assert method_cost("r2d2_icdc", 3) > method_cost("r2d2_oracle", 3) > method_cost("r2d2_default", 3)
    # one trained method, three seeds, two jobs: both workers train it, and its training set is built first
    one = partition(["r2d2_icdc"], 2, 3)
    assert sorted(s for g in one for _, its in g for s in its) == [0, 1, 2] and len(one) == 2
    assert split_methods(one) == ["r2d2_icdc"]
    # more jobs than runs: one run a job, no empty group
    assert sorted(partition(["r2d2_default", "r2d2_icdc"], 8, 1)) == [[("r2d2_default", (0,))], [("r2d2_icdc", (0,))]]
    assert partition(methods, 1, 3) == [[(m, (0, 1, 2)) for m in methods]]


def test_runs_are_parsed_and_checked():
    from icdc_ros.experiment.jobs import parse_runs, runs_arg
    from icdc_ros.utils import InputError

    methods = ["r2d2_default", "r2d2_icdc"]
    assert parse_runs(None, methods, 3) is None
    assert parse_runs(["r2d2_icdc:2,0", "r2d2_default:1"], methods, 3) == {"r2d2_icdc": {0, 2}, "r2d2_default": {1}}
    assert parse_runs(runs_arg([("r2d2_icdc", (1, 2))]), methods, 3) == {"r2d2_icdc": {1, 2}}
    for bad in ("r2d2_icdc", "r2d2_icdc:", "r2d2_icdc:x", "r2d2_oracle:0", "r2d2_icdc:3", "r2d2_icdc:-1"):
        with pytest.raises(InputError, match="--runs"):
            parse_runs([bad], methods, 3)


def test_jobs_below_one_and_bad_runs_are_refused(synth_split_dir, tmp_path):
    from icdc_ros.cli import main

    base = ["experiment", "--bags", str(synth_split_dir / "bags"), "--out", str(tmp_path / "e"), "--methods", "r2d2_default"]
    assert main(base + ["--jobs", "0"]) == 2
    assert main(base + ["--runs", "r2d2_icdc:0"]) == 2                 # not one of --methods
    assert main(base + ["--seeds", "2", "--runs", "r2d2_default:2"]) == 2   # no such seed
    assert main(base + ["--runs", "r2d2_default:0", "--jobs", "2"]) == 2    # a share is one process's
    assert not (tmp_path / "e").exists()   # refused before anything was written


def test_assembling_lists_unfinished_methods_as_pending(synth_split_dir, tmp_path):
    """The --jobs parent computes nothing itself: a method whose benchmarks are missing stays pending."""
    from icdc_ros.data.player import find_bags
    from icdc_ros.experiment import Experiment, ExperimentConfig

    bags, _ = find_bags([synth_split_dir / "bags"])
    exp = Experiment(bags, tmp_path / "run", ExperimentConfig(methods=("silk_homography",), seeds=1))
    from icdc_ros.experiment.orchestrate import finished_seeds

    assert finished_seeds(tmp_path / "run", "silk_homography", 1) == []
    rep = exp.run(only_finished=True)
    assert not rep["complete"] and "pending" in rep["methods"]["silk_homography"]["unavailable"]
    assert rep["pending"] == ["silk_homography"] and "silk_homography pending" in (tmp_path / "run" / "report.md").read_text()
    assert not (tmp_path / "run" / "train").exists()  # nothing was trained


@pytest.mark.timeout(600)
def test_two_jobs_end_to_end(synth_split_dir, r2d2_weights, tmp_path):
    """Two workers on one run directory, the trained method's two seeds one in each: both ran and trained (their
    own logs and stage times), the parent built the shared training set first, the parent's report is complete
    and every number is its worker's benchmark file."""
    from icdc_ros.cli import main

    out = tmp_path / "exp"
    methods = ["r2d2_default", "r2d2_homography"]
    argv = ["experiment", "--bags", str(synth_split_dir / "bags"), "--out", str(out), "--methods", *methods,
            "--seeds", "2", "--r2d2-steps", "1", "--r2d2-weights", str(r2d2_weights),
            "--r2d2-options", '{"min_size": 32}', "--max-keypoints", "256", "--jobs", "2", "--threads", "1"]
    assert main(argv) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["complete"] and rep["config"]["jobs"] == 2
    for k in (0, 1):
        assert "experiment:" in (out / "logs" / f"job{k}.log").read_text()
    timings = [json.loads(f.read_text()) for f in (out / "timings").glob("*.json")]  # one file per process
    assert len(timings) >= 3 and sum("train_s" in t for t in timings) == 2  # both workers trained a homography seed
    assert sum("correspondences_s" in t for t in timings) == 1  # its training set was built once (by the parent)
    assert set(rep["timings_s"]) >= {"train_s", "benchmark_s", "correspondences_s"}
    for m in methods:
        per_seed = [100 * json.loads((out / "bench" / m / f"seed{s}" / "relative" / "results.json").read_text())
                    ["table2"]["cross"]["auc"]["20"] for s in (0, 1)]
        got = rep["methods"][m]["relative"]["cross"]["auc20"]["mean"]
        assert got == pytest.approx(np.mean(per_seed)) and np.isfinite(got)
    assert (out / "train" / "r2d2_homography" / "seed0" / "done.json").is_file()
    assert rep["methods"]["r2d2_homography"]["training"]["steps"] == 1
    # --report-only rewrites the report from the finished stages, computing nothing
    mtime = (out / "bench" / "r2d2_homography" / "seed0" / "relative" / "results.json").stat().st_mtime
    assert main(argv + ["--report-only"]) == 0
    again = json.loads((out / "report.json").read_text())
    assert again["timings_s"]["benchmark_s"] == pytest.approx(rep["timings_s"]["benchmark_s"])  # reading ≠ benchmarking
    assert again["complete"] and again["methods"]["r2d2_homography"]["relative"] == \
        rep["methods"]["r2d2_homography"]["relative"]
    assert (out / "bench" / "r2d2_homography" / "seed0" / "relative" / "results.json").stat().st_mtime == mtime
    assert main(argv[:argv.index("--out") + 1] + [str(tmp_path / "nothing")] + argv[argv.index("--out") + 2:]
                + ["--report-only"]) == 2
    # a run in progress: a method is reported over its finished seeds, and the report says it is incomplete
    (out / "bench" / "r2d2_homography" / "seed1" / "absolute_global" / "results.json").unlink()
    assert main(argv + ["--report-only"]) == 0
    part = json.loads((out / "report.json").read_text())
    assert not part["complete"] and part["partial"] == {"r2d2_homography": "1 of 2 seeds (0)"}
    h = part["methods"]["r2d2_homography"]
    assert len(h["seeds"]) == 1 and h["seeds_done"] == "1 of 2 seeds (0)"
    assert h["relative"]["cross"]["auc20"]["mean"] == pytest.approx(rep["methods"]["r2d2_homography"]["seeds"][0]
                                                                   ["relative"]["cross"]["auc20"])
    assert "Incomplete run" in (out / "report.md").read_text() and len(part["methods"]["r2d2_default"]["seeds"]) == 2


def test_worker_argv_carries_every_setting():
    """A worker parses to the parent's settings (the run's protocol), with its own methods, one job and
    --resume: a setting lost on the way would split one run directory between two protocols."""
    import argparse

    from icdc_ros.experiment.cli import add_arguments
    from icdc_ros.experiment.jobs import worker_argv

    p = argparse.ArgumentParser()
    add_arguments(p)
    parent = p.parse_args(["--bags", "a", "b", "--out", "run", "--methods", "r2d2_default", "r2d2_icdc", "--seeds", "2",
                           "--test-place", "P9", "--r2d2-weights", "w.pt", "--nerf", "n", "--nerf-minutes", "0.5",
                           "--nerf-config", '{"x": 1}', "--render-scale", "0.125", "--r2d2-steps", "7",
                           "--silk-steps", "8", "--batch", "3", "--crop", "96", "--lr", "0.001", "--sampler", "ours",
                           "--poses", "bag", "--max-keypoints", "300", "--keypoint-rule", "thresholds",
                           "--r2d2-options", '{"min_size": 32}', "--bench-poses", "map", "--jobs", "2"])
    argv = worker_argv(parent, [("r2d2_icdc", (0, 1))], 1)
    assert argv[1:4] == ["-m", "icdc_ros", "experiment"]
    worker = p.parse_args(argv[4:])
    own = {"methods", "runs", "jobs", "threads", "resume"}
    assert {k: v for k, v in vars(worker).items() if k not in own} == \
        {k: v for k, v in vars(parent).items() if k not in own}
    assert worker.methods == ["r2d2_icdc"] and worker.runs == ["r2d2_icdc:0,1"]
    assert worker.jobs == 1 and worker.threads == 1 and worker.resume
