"""Benchmark metrics: SuperGlue's AUC and the DESIGN §6 aggregation."""
import numpy as np

from icdc_ros.benchmark.metrics import FAILED_DEG, aggregate_relative, pose_auc, tables_markdown


def test_pose_auc_superglue_definition():
    # recall steps 0.25 at 1, 2, 3°; trapezoid up to 5°: (0.125 + 0.375 + 0.625 + 1.5) / 5
    np.testing.assert_allclose(pose_auc([1, 2, 3, 30], [5]), [0.525])
    np.testing.assert_allclose(pose_auc([0, 0, 0], [5, 10]), [1.0, 1.0])
    np.testing.assert_allclose(pose_auc([FAILED_DEG] * 4), [0.0, 0.0, 0.0])
    assert all(np.isnan(pose_auc([])))


def test_aggregation_tables():
    errs = {("A", "A"): [1, 2, 3], ("A", "B"): [10, 20, 180], ("A", "C"): [4, 6],
            ("B", "B"): [2], ("B", "A"): [30, 40], ("C", "A"): []}
    agg = aggregate_relative(errs)
    rows = {(r["reference"], r["query"]): r for r in agg["trajectory_pairs"]}
    assert ("C", "A") not in rows  # empty trajectory pair skipped
    assert rows[("A", "B")]["median_deg"] == 20 and rows[("A", "B")]["failed"] == 1
    t3 = agg["table3"]
    assert t3["cells"]["A"]["cross"] == np.mean([20, 5])  # mean over query trajectories of medians
    assert t3["cells"]["B"]["cross"] == 35
    assert t3["ALL"]["cross"] == np.mean([12.5, 35])  # mean over reference trajectories
    assert t3["ALL"]["intra"] == np.mean([2, 2])
    t2 = agg["table2"]
    assert t2["cross"]["trajectory_pairs"] == 3 and t2["intra"]["trajectory_pairs"] == 2
    np.testing.assert_allclose(t2["cross"]["median_deg"], np.mean([20, 5, 35]))
    a5 = [pose_auc(e, [5])[0] for e in ([10, 20, 180], [4, 6], [30, 40])]
    np.testing.assert_allclose(t2["cross"]["auc"]["5"], np.mean(a5))
    md = tables_markdown(agg, "m")
    assert "Table II" in md and "Table III" in md and "| m (cross) | 12.50 | 35.00 | 23.75 |" in md  # C has no non-empty pair as reference
