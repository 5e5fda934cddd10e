"""The report layer of ``icdc experiment`` and the main job: per-run summaries from benchmark results.json,
aggregation over seeds, gap reduction per seed with its significance, the tables of report.md and the
per-domain-pair CDF — on constructed benchmark results whose numbers are known by hand."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from icdc_ros.benchmark.metrics import aggregate_relative
from icdc_ros.experiment.report import (assign_gap_reductions, domain_pair, mean_spread, pooled_std, report_markdown,
                                        summarize_absolute, summarize_relative, write_report)

TRAJS = ("P3_night", "P3_snow", "P3_sunny")


def relative_results(errors: dict[tuple[str, str], list[float]], keypoints: dict[str, int],
                     matches: int = 40, inliers: int = 20) -> dict:
    """A relative results.json: the real aggregation of ``errors``, one pair per error with its counts."""
    pairs = []
    for (ref, q), errs in errors.items():
        for i, e in enumerate(errs):
            a, b = f"{ref}/cam0/{i}", f"{q}/cam0/{100 + i}"
            pairs.append({"reference": ref, "query": q, "name0": a, "name1": b, "keypoints0": keypoints[ref],
                          "keypoints1": keypoints[q], "matches": matches, "inliers": inliers, "error_deg": e})
    return {**aggregate_relative(errors), "pairs": pairs}


def absolute_results(intra: float, cross: float, retrieval: str, recall1: float = 0.5) -> dict:
    keys = ["0.25m_2deg", "0.5m_5deg", "5m_10deg"]
    t4 = {"intra": {k: intra / (3 - i) for i, k in enumerate(keys)}, "cross": {k: cross / (3 - i) for i, k in enumerate(keys)}}
    recalls = [{"reference": r, "query": q, "recall@1": recall1, "recall@5": 0.75, "recall@10": 1.0}
               for r in TRAJS for q in TRAJS]
    return {"config": {"retrieval": retrieval}, "failed_not_localized": {"thresholds": keys, "table4": t4},
            "retrieval_recall": recalls}


def _errors(shift: float) -> dict[tuple[str, str], list[float]]:
    """Intra pairs small errors, cross pairs larger; ``shift`` moves the cross ones."""
    out = {}
    for r in TRAJS:
        for q in TRAJS:
            out[(r, q)] = [1.0, 2.0, 3.0] if r == q else [5.0 + shift, 15.0 + shift, 180.0]
    return out


def test_summarize_relative_per_trajectory_pair_and_counts():
    errors = {("P3_night", "P3_night"): [0.0, 0.0], ("P3_night", "P3_sunny"): [0.0, 10.0, 180.0, 180.0]}
    res = relative_results(errors, {"P3_night": 100, "P3_sunny": 300}, matches=30, inliers=12)
    res["pairs"][2]["matches"], res["pairs"][2]["inliers"] = 70, 28  # one pair with other counts
    s = summarize_relative(res)
    rows = {(x["reference"], x["query"]): x for x in s["per_trajectory_pair"]}
    cross = rows[("P3_night", "P3_sunny")]
    # SuperGlue's AUC by hand: recall 1/4 on [0, 10°), 1/2 on [10, 20°): (2.5 + 5) / 20 at 20°, 1/4 at 5 and 10°
    assert cross["auc20"] == pytest.approx(100 * (0.25 * 10 + 0.25 * 10 / 2 + 0.5 * 10) / 20)
    assert cross["auc5"] == pytest.approx(25.0) and cross["auc10"] == pytest.approx(25.0)
    assert cross["median_deg"] == pytest.approx(95.0) and cross["pairs"] == 4 and cross["intra"] is False
    intra = rows[("P3_night", "P3_night")]
    assert intra["intra"] is True and intra["auc20"] == pytest.approx(100.0) and intra["median_deg"] == 0.0
    # unchanged keys: the Table II means over trajectory pairs
    assert s["cross"]["auc20"] == pytest.approx(cross["auc20"]) and s["cross"]["pairs"] == 4
    assert s["intra"]["pairs"] == 2
    # every image once: night images 100 keypoints (2 + 4 of them, names distinct), sunny 300 (4 images)
    assert s["keypoints_mean"] == pytest.approx((6 * 100 + 4 * 300) / 10)
    assert s["matches_mean"] == pytest.approx((5 * 30 + 70) / 6)
    assert s["inliers_mean"] == pytest.approx((5 * 12 + 28) / 6)
    # an old results.json without counts
    for p in res["pairs"]:
        del p["keypoints0"], p["keypoints1"]
    assert summarize_relative(res)["keypoints_mean"] is None


def test_summarize_absolute_recall_only_for_global():
    truth = summarize_absolute(absolute_results(90.0, 30.0, "truth"))
    assert set(truth) == {"intra", "cross"}
    assert truth["cross"] == {"0.25m_2deg": 10.0, "0.5m_5deg": 15.0, "5m_10deg": 30.0}
    g = absolute_results(60.0, 15.0, "global", recall1=0.25)
    g["retrieval_recall"][0]["recall@1"] = float("nan")  # a trajectory pair without a query
    glob = summarize_absolute(g)
    assert set(glob) == {"intra", "cross", "recall_at"} and set(glob["cross"]) == set(truth["cross"])
    assert len(glob["recall_at"]) == 9
    assert glob["recall_at"][0]["1"] is None and glob["recall_at"][1] == {
        "reference": "P3_night", "query": "P3_snow", "intra": False, "1": 25.0, "5": 75.0, "10": 100.0}


def _run(intra20: float, cross20: float, kp: float = 500.0) -> dict:
    rel = {k: {"auc5": v / 4, "auc10": v / 2, "auc20": v, "median_deg": 100 - v, "pairs": 10}
           for k, v in (("intra", intra20), ("cross", cross20))}
    return {"relative": {**rel, "per_trajectory_pair": [], "keypoints_mean": kp, "matches_mean": kp / 10,
                         "inliers_mean": kp / 20}}


def _method(family: str, runs: list[dict]) -> dict:
    return {"family": family, "seeds": runs, **mean_spread(runs)}


def test_mean_spread_counts_and_lists():
    runs = [_run(60, 10, kp=400), _run(62, 12, kp=600)]
    runs[0]["keypoint_rule"] = runs[1]["keypoint_rule"] = "top-k"
    m = mean_spread(runs)
    assert m["keypoints_mean"] == 500.0 and m["matches_mean"] == 50.0 and m["inliers_mean"] == 25.0
    assert m["relative"]["cross"]["auc20"] == {"mean": 11.0, "std": 1.0, "n": 2}
    assert "per_trajectory_pair" not in m["relative"] and "keypoints_mean" not in m["relative"]
    assert m["keypoint_rule"] == "top-k"


def test_gap_reduction_seeds_and_significance():
    per_method = {
        "r2d2_default": _method("r2d2", [_run(60, 10), _run(62, 12)]),
        "r2d2_icdc": _method("r2d2", [_run(70, 30), _run(70, 37)]),        # far above the default's seeds
        "r2d2_homography": _method("r2d2", [_run(60, 9), _run(60, 15)]),   # within the seeds' spread
    }
    assign_gap_reductions(per_method)
    icdc, hom, d = per_method["r2d2_icdc"], per_method["r2d2_homography"], per_method["r2d2_default"]
    # seed by seed against the default's same seed: 100 (30 − 10) / 50, 100 (37 − 12) / 50
    assert icdc["gap_reduction_auc20_seeds"] == pytest.approx([40.0, 50.0])
    assert icdc["gap_reduction_auc20_std"] == pytest.approx(5.0)
    assert icdc["gap_reduction_auc20"] == pytest.approx(100 * (33.5 - 11) / (61 - 11))  # from the means
    assert icdc["pooled_std_auc20"] == pytest.approx(math.sqrt((24.5 + 2.0) / 2))
    assert icdc["cross_auc20_difference"] == pytest.approx(22.5) and icdc["significant"] is True
    assert hom["cross_auc20_difference"] == pytest.approx(1.0) and hom["significant"] is False
    assert d["gap_reduction_auc20"] is None and d["significant"] is None and d["gap_reduction_auc20_seeds"] == []
    # the default with fewer seeds: each seed against the default's means
    per_method = {"r2d2_default": _method("r2d2", [_run(60, 10)]),
                  "r2d2_icdc": _method("r2d2", [_run(70, 30), _run(70, 40)])}
    assign_gap_reductions(per_method)
    t = per_method["r2d2_icdc"]
    assert t["gap_reduction_auc20_seeds"] == pytest.approx([40.0, 60.0])
    assert t["pooled_std_auc20"] == pytest.approx(np.std([30, 40], ddof=1)) and t["significant"] is True
    # one seed each: nothing to pool, never significant
    per_method = {"r2d2_default": _method("r2d2", [_run(60, 10)]), "r2d2_icdc": _method("r2d2", [_run(70, 50)])}
    assign_gap_reductions(per_method)
    assert per_method["r2d2_icdc"]["pooled_std_auc20"] is None and per_method["r2d2_icdc"]["significant"] is None
    assert pooled_std([1.0], [2.0]) is None


def test_domain_pair_names():
    assert domain_pair("P3_sunny", "P3_night") == domain_pair("P3_night", "P3_sunny") == "night↔sunny"
    assert domain_pair("P3_night", "P3_night").startswith("intra")
    assert domain_pair("A", "B") == "A↔B"


def _experiment(tmp_path: Path) -> dict:
    """Three methods × two seeds written as benchmark results under tmp_path/bench, summarized like the
    experiment does (cross errors of icdc smaller than the default's, homography the default's)."""
    shifts = {"r2d2_default": (2.0, 2.5), "r2d2_homography": (2.0, 2.5), "r2d2_icdc": (-4.0, -3.5)}
    kps = {"r2d2_default": 100, "r2d2_homography": 200, "r2d2_icdc": 300}
    per_method = {}
    for m, seed_shifts in shifts.items():
        runs = []
        for s, shift in enumerate(seed_shifts):
            res = relative_results(_errors(shift), {t: kps[m] for t in TRAJS})
            d = tmp_path / "bench" / m / f"seed{s}" / "relative"
            d.mkdir(parents=True)
            (d / "results.json").write_text(json.dumps(res))
            runs.append({"relative": summarize_relative(res),
                         "absolute": summarize_absolute(absolute_results(90.0, 30.0, "truth")),
                         "absolute_global": summarize_absolute(absolute_results(60.0, 15.0, "global")),
                         "keypoint_rule": "top-k"})
        per_method[m] = {"note": m, "family": "r2d2", "source": None, "seeds": runs, **mean_spread(runs)}
        if m != "r2d2_default":
            per_method[m]["training"] = {"steps": 150, "batch": 2, "crop": 128, "lr": 3e-4, "pairs_seen": 300}
    assign_gap_reductions(per_method)
    return per_method


def test_write_report_tables_and_plots(tmp_path):
    from icdc_ros.experiment.plots import plot_run_cdf

    per_method = _experiment(tmp_path)
    per_method["superpoint"] = {"unavailable": "no weights"}
    report = {"train_places": ["P1", "P2"], "test_place": "P3", "started_utc": "2026-01-01T00:00:00+00:00",
              "machine": "test CPU", "stages_s": 10.0, "elapsed_s": 5.0, "config": {"seeds": 2},
              "bench_poses": "truth", "methods": per_method, "datasets": {"icdc/P1": {"pairs": 3, "intra": 1, "cross": 2}},
              "timings_s": {"benchmark_s": 3.0}}
    write_report(tmp_path, report)
    plot_run_cdf(tmp_path, ["r2d2_default", "r2d2_homography", "r2d2_icdc"], "test")
    assert (tmp_path / "cdf.png").stat().st_size > 10_000 and (tmp_path / "cdf_domains.png").stat().st_size > 10_000

    rep = json.loads((tmp_path / "report.json").read_text())
    icdc = rep["methods"]["r2d2_icdc"]
    assert icdc["keypoints_mean"] == 300 and icdc["matches_mean"] == 40 and icdc["inliers_mean"] == 20
    assert len(icdc["seeds"]) == 2 and len(icdc["seeds"][0]["relative"]["per_trajectory_pair"]) == 9
    assert set(icdc["absolute_global"]["cross"]) == {"0.25m_2deg", "0.5m_5deg", "5m_10deg"}
    assert len(icdc["gap_reduction_auc20_seeds"]) == 2 and icdc["significant"] is True
    assert rep["methods"]["r2d2_homography"]["significant"] is False
    assert icdc["training"]["pairs_seen"] == 300

    md = (tmp_path / "report.md").read_text()
    for heading in ("Table II layout", "Table III layout", "per domain pair", "global retrieval (headline)",
                    "truth retrieval (oracle)", "recall @1 / @5 / @10", "Keypoints, matches and inliers",
                    "Gap reduction at AUC@20 per trained method", "## Training", "cdf_domains.png"):
        assert heading in md, heading
    lines = md.splitlines()
    # Table III: the mean over the two query trajectories of the pair medians (15 + shift), over the seeds
    t3 = next(line for line in lines if line.startswith("| r2d2_icdc (cross) |"))
    assert t3.split(" | ")[1] == f"{15 - 3.75:.1f} ± 0.2"
    dom = next(line for line in lines if line.startswith("| night↔sunny |"))
    cells = dom.strip("| ").split(" | ")
    assert len(cells) == 4 and cells[3].startswith(f"{15 - 3.75:.1f} ± 0.2 / ")
    assert any(line.startswith("| intra (same trajectory) |") for line in lines)
    gap = next(line for line in lines if line.startswith("| r2d2_icdc |") and "yes" in line)
    s0, s1 = icdc["gap_reduction_auc20_seeds"]
    assert f"{s0:.0f}, {s1:.0f}" in gap
    assert next(line for line in lines if line.startswith("| r2d2_homography |") and line.endswith("| no |"))
    assert "| P3_night → P3_snow | 50 / 75 / 100 |" in md
    assert "| r2d2_icdc | 300 | 40 | 20 | top-k |" in md
    assert "| r2d2_icdc | 150 | 2 | 128 | 0.0003 | 300 |" in md
    assert "unavailable: no weights" in md
    assert md == report_markdown(rep)  # report.json alone renders the same report


def test_main_report_has_the_same_tables(tmp_path):
    """The main job's report: plain numbers of one seed, the same method tables."""
    from icdc_ros.pipeline.main_report import plain, report_markdown as main_markdown

    per_method = _experiment(tmp_path)
    one = {}
    for m in ("r2d2_default", "r2d2_icdc"):
        run = per_method[m]["seeds"][0]
        one[m] = {**mean_spread([run]), "seeds": [run], "family": "r2d2", "weights": "w.pt"}
    assign_gap_reductions(one)
    methods = {m: plain(r) for m, r in one.items()}
    assert methods["r2d2_icdc"]["relative"]["cross"]["auc20"] == pytest.approx(
        per_method["r2d2_icdc"]["seeds"][0]["relative"]["cross"]["auc20"])
    assert methods["r2d2_icdc"]["keypoints_mean"] == 300 and methods["r2d2_icdc"]["significant"] is None  # one seed: untested
    report = {"name": "run", "started_utc": "t", "machine": "m", "commit": "c", "elapsed_s": 1.0, "timings_s": {},
              "train_places": ["P1"], "test_place": "P3", "methods": methods, "bags": []}
    md = main_markdown(tmp_path, report)
    for heading in ("Table II layout", "Table III layout", "per domain pair", "global retrieval (headline)",
                    "truth retrieval (oracle)", "Keypoints, matches and inliers"):
        assert heading in md, heading
    assert next(line for line in md.splitlines() if line.startswith("| r2d2_icdc (cross) |")).split(" | ")[1] == \
        f"{15 - 4:.1f}"
