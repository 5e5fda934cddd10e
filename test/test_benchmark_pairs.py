"""icdc benchmark pairs on the real ScanNet pairs (SuperGlue format) with SIFT; malformed lines."""
import json

import numpy as np

from icdc_ros.benchmark.pairs_file import parse_pairs_file, unrotate_keypoints
from icdc_ros.cli import main as cli


def test_unrotate_keypoints_matches_rot90():
    img = np.arange(5 * 7).reshape(5, 7)
    for k in range(4):
        rot = np.rot90(img, k)
        ys, xs = np.mgrid[0:rot.shape[0], 0:rot.shape[1]]
        kp = np.stack([xs.ravel(), ys.ravel()], -1).astype(float)
        back = unrotate_keypoints(kp, k, img.shape).astype(int)
        np.testing.assert_array_equal(img[back[:, 1], back[:, 0]], rot.ravel())


def test_pairs_benchmark_scannet(shared_data, tmp_path):
    src = shared_data / "scannet_pairs" / "scannet_sample_pairs_with_gt.txt"
    lines = src.read_text().splitlines()
    pf = tmp_path / "pairs.txt"
    pf.write_text("\n".join([lines[7], lines[12], lines[0], lines[2], lines[4], "a.jpg b.jpg 0 0 1 2 3", lines[9]]) + "\n")
    ok, bad = parse_pairs_file(pf)
    assert len(ok) == 6 and bad[0]["line"] == 6
    out = tmp_path / "run"
    assert cli(["benchmark", "pairs", "--pairs", str(pf), "--images", str(shared_data / "scannet_pairs" / "images"),
                "--extractor", "sift", "--resize", "640", "480", "--max-keypoints", "2048", "--ratio", "0.8",
                "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["num_pairs"] == 7 and set(res["auc"]) == {"5", "10", "20"}
    malformed = [p for p in res["pairs"] if p["line"] == 6][0]
    assert not malformed["ok"] and "line 6" in malformed["reason"] and malformed["error_deg"] == 180
    good = [p for p in res["pairs"] if p["ok"]]
    assert len(good) >= 4
    for p in good:
        R = np.asarray(p["R"])
        assert R.shape == (3, 3) and np.allclose(R @ R.T, np.eye(3), atol=1e-6)
        assert len(p["t"]) == 3 and p["inliers"] <= p["matches"]
    # SIFT on these indoor pairs: some pairs are solved well (real signal, not noise)
    assert min(p["error_deg"] for p in good) < 10
    assert cli(["benchmark", "pairs", "--pairs", str(pf), "--images", str(tmp_path), "--out", str(out)]) == 2
