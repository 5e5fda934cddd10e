"""The main job (`make demo`) on a tiny synthetic bag set: report files, numbers that match the bags."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from icdc_ros.data import bagio


@pytest.mark.timeout(300)
def test_main_job_writes_report_and_links_latest(synth_test_dir, tmp_path, repo_root):
    bags = synth_test_dir / "bags"
    runs = tmp_path / "runs"
    proc = subprocess.run([sys.executable, str(repo_root / "launch_scripts" / "main_job.py"), "--bags", str(bags),
                           "--runs", str(runs), "--name", "t"], capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (runs / "latest").resolve() == (runs / "t").resolve()
    report = json.loads((runs / "t" / "report.json").read_text())
    md = (runs / "t" / "report.md").read_text()
    assert (runs / "t" / "overview.png").stat().st_size > 10_000
    trajs = sorted(b["trajectory"] for b in report["bags"])
    assert trajs == ["P1_snow", "P1_sunny"]
    for b in report["bags"]:
        n_images = sum(1 for _ in bagio.iter_bag(b["bag"], topics=[bagio.topic(b["trajectory"], "camera/image_raw")]))
        assert b["frames"] == n_images == 8
        assert 0 < b["pose_error_median_m"] < 1.0  # camera/pose (GNSS + VIO) is close to, not equal to, the truth
        assert b["trajectory"] in md
    r = report["replay"]
    assert r["missing"] == 0 and r["out_of_order"] == 0 and r["received"] == r["expected"] > 0
    # a second run with the same name is refused (never overwrites a report)
    again = subprocess.run([sys.executable, str(repo_root / "launch_scripts" / "main_job.py"), "--bags", str(bags),
                            "--runs", str(runs), "--name", "t"], capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and "exists" in again.stderr
