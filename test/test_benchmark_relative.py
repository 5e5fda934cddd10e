"""icdc benchmark relative on a tiny synthetic place: tables, CDF, results, bad input."""
import json

import numpy as np
import pytest

from icdc_ros.cli import main as cli


@pytest.fixture(scope="module")
def place(tmp_path_factory):
    from icdc_ros.data.synth import generate
    from icdc_ros.data.synth.domains import PlaceSpec, Preset, TrajectorySpec
    p = Preset("tiny", 192, 96, 12, 24.0, rate_hz=5.0, stereo=False,
               places=(PlaceSpec("P1", "straight", (TrajectorySpec("sunny"), TrajectorySpec("overcast"))),))
    out = generate(tmp_path_factory.mktemp("synth") / "tiny", p, seed=0, supersample=1)
    return sorted((out / "bags" / "P1").iterdir())


def test_relative_benchmark_truth_poses(place, tmp_path):
    out = tmp_path / "run"
    assert cli(["benchmark", "relative", "--bags", *map(str, place), "--poses", "truth", "--ratio", "0.9",
                "--out", str(out), "--workers", "2"]) == 0
    res = json.loads((out / "results.json").read_text())
    # the pairs run on two threads, each with its serial-order seed: one thread gives the same numbers
    assert cli(["benchmark", "relative", "--bags", *map(str, place), "--poses", "truth", "--ratio", "0.9",
                "--out", str(tmp_path / "serial"), "--workers", "1"]) == 0
    serial = json.loads((tmp_path / "serial" / "results.json").read_text())
    assert [(p["name0"], p["name1"], p["inliers"], p["error_deg"]) for p in serial["pairs"]] == \
        [(p["name0"], p["name1"], p["inliers"], p["error_deg"]) for p in res["pairs"]]
    kinds = {(r["reference"], r["query"]): r for r in res["trajectory_pairs"]}
    assert len(kinds) == 4 and sum(r["intra"] for r in kinds.values()) == 2
    assert res["table2"]["intra"]["median_deg"] < 10  # same domain: easy
    assert 0 <= res["table2"]["cross"]["auc"]["20"] <= 1
    for p in res["pairs"]:
        assert 0 <= p["error_deg"] <= 180
        assert p["error_deg"] == pytest.approx(max(p["rotation_error_deg"], p["translation_error_deg"]))
        if p["ok"]:
            assert np.allclose(np.asarray(p["R"]) @ np.asarray(p["R"]).T, np.eye(3), atol=1e-6)
    # Table III cells are means over query trajectories of the per-pair medians
    for ref, cell in res["table3"]["cells"].items():
        cross = [r["median_deg"] for r in res["trajectory_pairs"] if r["reference"] == ref and not r["intra"]]
        assert cell["cross"] == pytest.approx(np.mean(cross))
    md = (out / "tables.md").read_text()
    assert "Table II" in md and "Table III" in md and "ALL" in md
    assert (out / "cdf.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # refused without --overwrite, output untouched
    assert cli(["benchmark", "relative", "--bags", *map(str, place), "--poses", "truth", "--out", str(out)]) == 2


def test_relative_benchmark_bad_inputs(place, tmp_path):
    (tmp_path / "emptymap").mkdir()
    assert cli(["benchmark", "relative", "--bags", str(place[0]), "--poses", str(tmp_path / "emptymap"),
                "--out", str(tmp_path / "r1")]) == 2
    assert not (tmp_path / "r1").exists()
    # trajectory pairs with no keyframes in range are reported, not a crash
    from icdc_ros.benchmark.relative import main
    res = main([place[0]], "truth", tmp_path / "r2", max_distance_m=0.01, max_angle_deg=0.01)
    assert res["empty_trajectory_pairs"][0]["reason"] == "no keyframes in range"
    assert res["trajectory_pairs"] == []


def test_max_frames_benchmarks_a_stretch_of_the_place(place, tmp_path):
    """--max-frames N: each trajectory's first N frames, for the relative benchmark (the CLI) and both benchmarks'
    shared loader; 0 keeps all, a negative N is refused."""
    from icdc_ros.benchmark.relative import load_benchmark_trajectories
    from icdc_ros.utils import InputError

    full, _ = load_benchmark_trajectories(place, "truth")
    cut, _ = load_benchmark_trajectories(place, "truth", 5)
    assert [len(t) for t in full] == [12, 12] and [len(t) for t in cut] == [5, 5]
    for a, b in zip(full, cut):
        assert b.names == a.names[:5] and np.array_equal(b.T_w_c, a.T_w_c[:5]) and len(b.images) == 5
    assert [len(t) for t in load_benchmark_trajectories(place, "truth", 0)[0]] == [12, 12]
    with pytest.raises(InputError, match="max-frames"):
        load_benchmark_trajectories(place, "truth", -1)
    out = tmp_path / "cut"
    assert cli(["benchmark", "relative", "--bags", *map(str, place), "--poses", "truth", "--max-frames", "5",
                "--out", str(out), "--workers", "1"]) == 0
    used = {n for p in json.loads((out / "results.json").read_text())["pairs"] for n in (p["name0"], p["name1"])}
    assert used and used <= {n for t in cut for n in t.names}
