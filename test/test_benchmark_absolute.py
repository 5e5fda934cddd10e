"""icdc benchmark absolute on two committed sample trajectories (SIFT, truth poses): full tables,
both counts (failed = not localized, hloc way), hloc result files; bad input refused."""
from __future__ import annotations

import json

import pytest

from icdc_ros.cli import main as icdc
from icdc_ros.localization.localize import read_hloc_results
from icdc_ros.sfm.frames import load_trajectory

pytestmark = pytest.mark.timeout(120, method="thread")


def test_absolute_benchmark_tables(repo_root, tmp_path):
    bags = [str(repo_root / "bags" / "P1" / t) for t in ("P1_sunny", "P1_snow")]
    out = tmp_path / "abs"
    assert icdc(["benchmark", "absolute", "--bags", *bags, "--poses", "truth", "--max-keypoints", "1024", "--k", "5",
                 "--query-every", "2", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    ours, hloc = res["failed_not_localized"], res["hloc_way"]
    assert {r["reference"] for r in ours["trajectory_pairs"]} == {"P1_sunny", "P1_snow"}
    # queries: the frames left out of the map (every 2nd), every 2nd of them
    n = len(load_trajectory(bags[0], images=False))
    assert len(ours["trajectory_pairs"]) == 4 and all(r["queries"] == len(range(1, n, 2)[::2]) for r in ours["trajectory_pairs"])
    intra = ours["table4"]["intra"]
    assert intra["0.5m_5deg"] >= 80.0 and intra["0.25m_2deg"] <= intra["0.5m_5deg"] <= intra["5m_10deg"]
    for kind in ("intra", "cross"):  # the hloc way never counts fewer
        for k in ours["thresholds"]:
            assert hloc["table4"][kind][k] >= ours["table4"][kind][k]
    assert set(ours["table5"]["cells"]) == {"P1_sunny", "P1_snow"}
    md = (out / "tables.md").read_text()
    assert md.count("Table IV") == 2 and md.count("Table V ") == 2 and "hloc way" in md
    loc = read_hloc_results(out / "results_hloc" / "P1_sunny.txt")
    n_ok = sum(q["ok"] for q in res["queries"] if q["reference"] == "P1_sunny")
    assert len(loc) == n_ok and len(read_hloc_results(out / "results_hloc" / "P1_sunny_with_fallback.txt")) >= n_ok
    assert icdc(["benchmark", "absolute", "--bags", *bags, "--poses", "truth", "--out", str(out)]) == 2  # exists


def test_bad_poses_refused(repo_root, tmp_path):
    bag = str(repo_root / "bags" / "P1" / "P1_sunny")
    assert icdc(["benchmark", "absolute", "--bags", bag, "--poses", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()
