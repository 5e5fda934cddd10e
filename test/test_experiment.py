"""``icdc experiment``: the paper's split, every stage cached, numbers that follow from the per-run results."""
from __future__ import annotations

import json

import numpy as np
import pytest

from icdc_ros.experiment import METHODS, gap_reduction, mean_spread, places_of


# blocks trained for seconds are far from the paper's 1 m keypoint-error check: accept them (plumbing test)
NERF_TINY = json.dumps({"keypoint_error_threshold_m": 100.0, "max_tries": 1})


def _summary(intra20: float, cross20: float) -> dict:
    leaf = lambda v: {"mean": v, "std": 0.0, "n": 1}  # noqa: E731
    return {"relative": {"intra": {"auc20": leaf(intra20)}, "cross": {"auc20": leaf(cross20)}}}


def test_gap_reduction_is_the_papers_formula():
    value, why = gap_reduction(_summary(50.0, 10.0), _summary(40.0, 25.0))
    assert value == pytest.approx(100 * (25 - 10) / (50 - 10)) and why == ""
    # a trained model below the default gives a negative reduction (not clipped)
    assert gap_reduction(_summary(50.0, 10.0), _summary(50.0, 6.0))[0] == pytest.approx(-10.0)
    value, why = gap_reduction(_summary(12.0, 9.0), _summary(12.0, 11.0))
    assert value is None and "3.0" in why


def test_mean_spread_over_seeds():
    runs = [{"a": {"x": 1.0}}, {"a": {"x": 3.0}}]
    assert mean_spread(runs) == {"a": {"x": {"mean": 2.0, "std": 1.0, "n": 2}}}


def test_places_and_split(synth_split_dir):
    from icdc_ros.data.player import find_bags

    bags, _ = find_bags([synth_split_dir / "bags"])
    places = places_of(bags)
    assert list(places) == ["P1", "P2"] and all(len(v) == 2 for v in places.values())


def test_unknown_method_and_single_place_refused(synth_split_dir, synth_test_dir, tmp_path):
    from icdc_ros.cli import main

    assert main(["experiment", "--bags", str(synth_split_dir / "bags"), "--out", str(tmp_path / "a"),
                 "--methods", "superglue"]) == 2
    assert main(["experiment", "--bags", str(synth_test_dir / "bags"), "--out", str(tmp_path / "b")]) == 2
    assert not (tmp_path / "a").exists() or not (tmp_path / "a" / "report.json").exists()


def test_resume_refuses_another_protocol(synth_split_dir, tmp_path):
    """Every stage's cache is its output file: a run resumed under other settings would mix two protocols."""
    from dataclasses import replace

    from icdc_ros.data.player import find_bags
    from icdc_ros.experiment import ExperimentConfig
    from icdc_ros.experiment.orchestrate import Experiment
    from icdc_ros.utils import InputError

    bags, _ = find_bags([synth_split_dir / "bags"])
    cfg = ExperimentConfig(methods=("silk_homography",), seeds=1)
    first = Experiment(bags, tmp_path / "run", cfg)
    assert json.loads((tmp_path / "run" / "run.json").read_text())["protocol"] == first.protocol()
    Experiment(bags, tmp_path / "run", cfg)  # the same settings resume
    for other in (replace(cfg, keypoint_rule="thresholds"), replace(cfg, poses="bag"), replace(cfg, max_keypoints=64)):
        with pytest.raises(InputError, match="another protocol"):
            Experiment(bags, tmp_path / "run", other)
    (tmp_path / "old").mkdir()  # a run made before the protocol was recorded
    (tmp_path / "old" / "run.json").write_text(json.dumps({"started_utc": "2026-12-13T20:16:12+00:00"}))
    with pytest.raises(InputError, match="another protocol"):
        Experiment(bags, tmp_path / "old", cfg)


def test_experiment_without_weights_exits_1_with_a_report(synth_split_dir, tmp_path, monkeypatch):
    """No official weights and no network (conftest points the download at a missing file): the experiment
    stops with exit 1 and a report that says why r2d2_default could not run (once it crashed on it)."""
    from icdc_ros.cli import main

    monkeypatch.delenv("ICDC_R2D2_WEIGHTS", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    out = tmp_path / "run"
    assert main(["experiment", "--bags", str(synth_split_dir / "bags"), "--out", str(out), "--methods", "r2d2_default",
                 "--seeds", "1"]) == 1
    rep = json.loads((out / "report.json").read_text())
    assert "r2d2_default" in rep["methods"] and "unavailable" in rep["methods"]["r2d2_default"]
    assert rep["complete"] and "elapsed_s" in rep


@pytest.mark.timeout(600)
def test_experiment_end_to_end(synth_split_dir, r2d2_weights, tmp_path, one_torch_thread):
    """Tiny run of three methods with two seeds: every number of report.json is traceable to the
    per-run benchmark files, the gap reduction follows the paper's formula, --resume reuses the runs."""
    from icdc_ros.cli import main

    out = tmp_path / "exp"
    methods = ["r2d2_default", "r2d2_icdc", "silk_homography"]
    argv = ["experiment", "--bags", str(synth_split_dir / "bags"), "--out", str(out), "--methods", *methods,
            "--seeds", "2", "--r2d2-steps", "1", "--silk-steps", "1", "--nerf-minutes", "0.05",
            "--nerf-config", NERF_TINY,
            "--r2d2-weights", str(r2d2_weights), "--r2d2-options", '{"min_size": 32}',
            "--max-keypoints", "256", "--render-scale", "0.5"]
    assert main(argv) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["train_places"] == ["P1"] and rep["test_place"] == "P2" and rep["bench_poses"] == "truth"
    assert "unavailable" in rep["methods"]["superpoint"]
    for m in methods:
        r = rep["methods"][m]
        assert len(r["seeds"]) == 2
        for kind in ("intra", "cross"):
            per_seed = []
            for s in range(2):
                res = json.loads((out / "bench" / m / f"seed{s}" / "relative" / "results.json").read_text())
                per_seed.append(100 * res["table2"][kind]["auc"]["20"])
            assert r["relative"][kind]["auc20"]["mean"] == pytest.approx(np.mean(per_seed))
            assert 0.0 <= r["relative"][kind]["auc20"]["mean"] <= 100.0
            assert set(r["absolute"][kind]) == {"0.25m_2deg", "0.5m_5deg", "5m_10deg"}
    # trained methods start from a checkpoint that exists and differs from run to run in its seed
    assert (out / "train" / "r2d2_icdc" / "seed0" / "latest.pt").is_file()
    assert (out / "train" / "r2d2_icdc" / "seed1" / "latest.pt").is_file()
    d, t = rep["methods"]["r2d2_default"], rep["methods"]["r2d2_icdc"]
    gap = d["relative"]["intra"]["auc20"]["mean"] - d["relative"]["cross"]["auc20"]["mean"]
    if gap >= 5:
        expect = 100 * (t["relative"]["cross"]["auc20"]["mean"] - d["relative"]["cross"]["auc20"]["mean"]) / gap
        assert t["gap_reduction_auc20"] == pytest.approx(expect)
    else:
        assert t["gap_reduction_auc20"] is None and t["gap_reduction_reason"]
    assert d["gap_reduction_auc20"] is None
    assert rep["datasets"]["icdc/P1"]["pairs"] > 0 and rep["datasets"]["homography/P1"]["cross"] == 0
    assert set(rep["timings_s"]) >= {"nerf_s", "render_s", "train_s", "benchmark_s"}
    assert (out / "cdf.png").stat().st_size > 10_000
    md = (out / "report.md").read_text()
    assert all(m in md for m in methods) and "SuperPoint" in md
    # --resume: every stage is cached, the numbers are the same
    mtime = (out / "bench" / "r2d2_icdc" / "seed0" / "relative" / "results.json").stat().st_mtime
    assert main(argv[:argv.index("--out") + 2] + argv[argv.index("--out") + 2:] + ["--resume"]) == 0
    again = json.loads((out / "report.json").read_text())
    assert again["methods"]["r2d2_icdc"]["relative"] == t["relative"]
    assert (out / "bench" / "r2d2_icdc" / "seed0" / "relative" / "results.json").stat().st_mtime == mtime
    # an existing run directory is refused without --resume/--overwrite
    assert main(argv) == 2


def test_default_methods_are_the_r2d2_family():
    """SiLK methods run only when asked (--methods): the default set is the R2D2 family, default first."""
    import argparse

    from icdc_ros.experiment import DEFAULT_METHODS, ExperimentConfig, add_arguments

    assert DEFAULT_METHODS == ("r2d2_default", "r2d2_homography", "r2d2_sparse", "r2d2_icdc", "r2d2_oracle")
    assert ExperimentConfig().methods == DEFAULT_METHODS
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert tuple(p.parse_args(["--bags", "b", "--out", "o"]).methods) == DEFAULT_METHODS


def test_methods_table_is_complete():
    assert set(METHODS) == {"r2d2_default", "r2d2_homography", "r2d2_sparse", "r2d2_icdc", "r2d2_oracle",
                            "silk_homography", "silk_icdc"}
