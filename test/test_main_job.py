"""The main job (`make demo`) on two tiny synthetic places: the paper's pipeline end to end, the report's
numbers traceable to the benchmark files, the experiment's cached table labelled as such."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

TINY = json.dumps({"train_steps": 2, "checkpoint_every_steps": 1, "render_scale": 0.5, "max_keypoints": 256,
                   "r2d2_options": {"min_size": 32}, "timeout_s": 240, "query_every": 3})


def _job(repo_root, bags, runs, name, *extra, env=None, timeout=420):
    return subprocess.run([sys.executable, str(repo_root / "launch_scripts" / "main_job.py"), "--bags", str(bags),
                           "--runs", str(runs), "--name", name, "--nerf-minutes", "0.05", "--online-config", TINY,
                           "--nerf-config", json.dumps({"keypoint_error_threshold_m": 100.0, "max_tries": 1}),
                           "--r2d2-options", '{"min_size": 32}', "--max-keypoints", "256", *extra],
                          capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})})


@pytest.mark.timeout(480)
def test_main_job_runs_the_pipeline(synth_split_dir, r2d2_weights, tmp_path, repo_root):
    runs = tmp_path / "runs"
    exp = tmp_path / "experiment_report.json"
    exp.write_text(json.dumps({"started_utc": "2026-01-01T00:00:00+00:00", "machine": "test machine",
                               "config": {"seeds": 3, "r2d2_steps": 40, "silk_steps": 40}, "test_place": "P2",
                               "places": {"P1": ["bags/P1/a"]},
                               "methods": {"silk_icdc": {"unavailable": "cached marker"}}}))
    proc = _job(repo_root, synth_split_dir / "bags", runs, "t", "--r2d2-weights",
                str(r2d2_weights), "--experiment-report", str(exp))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    run = runs / "t"
    assert (runs / "latest").resolve() == run.resolve()
    rep = json.loads((run / "report.json").read_text())
    assert rep["train_places"] == ["P1"] and rep["test_place"] == "P2"
    assert rep["bench_frames"] == 16 and rep["methods"]["r2d2_default"]["seeds"][0]["max_frames"] == 16  # the default
    on = rep["online"]["summary"]
    assert on["checkpoint"] and (run / on["checkpoint"]).is_file()  # relative to the run: no machine path
    assert str(tmp_path) not in (run / "report.json").read_text()
    for m in ("r2d2_default", "r2d2_icdc"):
        r = rep["methods"][m]
        res = json.loads((run / "bench" / m / "seed0" / "relative" / "results.json").read_text())
        for kind in ("intra", "cross"):
            assert r["relative"][kind]["auc20"] == pytest.approx(100 * res["table2"][kind]["auc"]["20"])
            assert r["relative"][kind]["median_deg"] == pytest.approx(res["table2"][kind]["median_deg"])
            assert set(r["absolute"][kind]) == {"0.25m_2deg", "0.5m_5deg", "5m_10deg"}
    assert rep["methods"]["r2d2_icdc"]["weights"] == on["checkpoint"]
    md = (run / "report.md").read_text()
    assert "first 16 frames (`--bench-frames`" in md
    assert "cached `icdc experiment` results (not this run)" in md and "2026-01-01" in md and "cached marker" in md
    assert (run / "cdf.png").stat().st_size > 10_000 and (run / "overview.png").is_file()
    # a second run with the same name is refused (never overwrites a report)
    again = _job(repo_root, synth_split_dir / "bags", runs, "t", timeout=120)
    assert again.returncode == 2 and "exists" in again.stderr


@pytest.mark.timeout(300)
def test_main_job_without_weights_says_why(synth_split_dir, tmp_path, repo_root):
    runs = tmp_path / "runs"
    proc = _job(repo_root, synth_split_dir / "bags", runs, "nw", "--experiment-report", str(tmp_path / "none.json"),
                env={"ICDC_R2D2_WEIGHTS": str(tmp_path / "absent.pt")})
    assert proc.returncode == 1, proc.stdout[-3000:] + proc.stderr[-5000:]  # r2d2_default cannot run: a failure
    rep = json.loads((runs / "nw" / "report.json").read_text())
    for m in ("r2d2_default", "r2d2_icdc"):
        assert "absent.pt" in rep["methods"][m]["unavailable"]
    assert "online" not in rep  # resolved before any stage: no map, NeRF or graph was run
    assert "no cached experiment results" in rep["experiment_missing"]
    assert sorted(b["trajectory"] for b in rep["bags"]) == ["P1_snow", "P1_sunny", "P2_night", "P2_overcast"]


@pytest.mark.timeout(300)
def test_main_job_download_failure_names_url_and_cache(synth_split_dir, tmp_path, repo_root):
    """No weights anywhere and an unreachable download: exit 1, the report names the URL and the cache."""
    runs, cache = tmp_path / "runs", tmp_path / "xdg"
    env = {k: v for k, v in os.environ.items() if k != "ICDC_R2D2_WEIGHTS"}
    env.update(XDG_CACHE_HOME=str(cache), ICDC_R2D2_WEIGHTS_URL="http://127.0.0.1:9/r2d2_WASF_N16.pt")
    proc = subprocess.run([sys.executable, str(repo_root / "launch_scripts" / "main_job.py"), "--bags",
                           str(synth_split_dir / "bags"), "--runs", str(runs), "--name", "dl",
                           "--experiment-report", str(tmp_path / "none.json")],
                          capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 1, proc.stdout[-3000:] + proc.stderr[-5000:]
    why = json.loads((runs / "dl" / "report.json").read_text())["methods"]["r2d2_default"]["unavailable"]
    assert "http://127.0.0.1:9/r2d2_WASF_N16.pt" in why and str(cache / "icdc_ros") in why and "ICDC_R2D2_WEIGHTS" in why
    assert not any((cache / "icdc_ros").glob("*")) if (cache / "icdc_ros").exists() else True
