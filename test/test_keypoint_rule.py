"""The benchmarks' keypoint rule: under ``top-k`` every network keeps the same number of keypoints on the same
image (detection thresholds at zero); under ``thresholds`` the count is each network's own."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from icdc_ros.benchmark.relative import evaluate_pair
from icdc_ros.experiment.orchestrate import benchmark_options
from icdc_ros.features.r2d2 import R2D2Net
from icdc_ros.features.registry import keypoint_rule_options, make_extractor
from icdc_ros.features.silk import SiLKNet, arch_dict
from icdc_ros.utils import InputError


def _texture(h: int = 100, w: int = 200, seed: int = 0, blur: float = 6.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), blur)
    img = (255 * (img - img.min()) / (img.max() - img.min())).astype(np.uint8)
    return np.repeat(img[..., None], 3, axis=2)


def test_options_under_each_rule():
    assert keypoint_rule_options("r2d2", {"min_size": 64}) == {"min_size": 64, "reliability_thr": 0.0,
                                                                "repeatability_thr": 0.0}
    assert keypoint_rule_options("r2d2", {"min_size": 64}, "thresholds") == {"min_size": 64}
    assert keypoint_rule_options("silk", {}) == {"min_score": 0.0}
    # the experiment passes the pyramid options to R2D2 only, then the rule
    assert benchmark_options("silk", {"min_size": 64}, "top-k") == {"min_score": 0.0}
    with pytest.raises(InputError, match="contradict"):
        keypoint_rule_options("r2d2", {"reliability_thr": 0.7})
    with pytest.raises(InputError, match="unknown keypoint rule"):
        keypoint_rule_options("r2d2", {}, "some")
    with pytest.raises(InputError, match="no detection thresholds"):
        keypoint_rule_options("superpoint", {})


def test_every_r2d2_network_reaches_k_under_top_k(r2d2_weights, tmp_path):
    torch.manual_seed(0)
    other = R2D2Net().eval()  # a network other than the official one (as a fine-tuned one is)
    torch.save({"extractor": "r2d2", "arch": {"mchan": other.mchan, "dim": other.dim},
                "state_dict": other.state_dict()}, tmp_path / "other.pt")
    img, k, pyr = _texture(), 512, {"min_size": 64}
    counts = {}
    for rule in ("top-k", "thresholds"):
        for name, w in (("official", r2d2_weights), ("other", tmp_path / "other.pt")):
            ex = make_extractor("r2d2", w, k, keypoint_rule_options("r2d2", pyr, rule) | {"device": "cpu"})
            res = ex.extract(img)
            counts[rule, name] = len(res["keypoints"])
            assert np.all(np.diff(res["scores"]) <= 0)
    assert counts["top-k", "official"] == counts["top-k", "other"] == k
    # the official thresholds (0.7) keep fewer than k on this 200×100 image: the count is then the network's
    assert counts["thresholds", "official"] < k
    assert counts["thresholds", "official"] != counts["thresholds", "other"]


def test_silk_reaches_k_under_top_k(tmp_path):
    net = SiLKNet(width=0.25, dim=16).eval()
    torch.save(dict(extractor="silk", silk_arch=arch_dict(net), state_dict=net.state_dict(), step=0), tmp_path / "s.pt")
    ex = make_extractor("silk", tmp_path / "s.pt", 100, keypoint_rule_options("silk", {}) | {"device": "cpu"})
    assert len(ex.extract(_texture(blur=1.0))["keypoints"]) == 100


def test_relative_pairs_record_keypoint_counts():
    rng = np.random.default_rng(0)
    kp = rng.uniform(0, 100, (40, 2)).astype(np.float32)
    d = rng.normal(size=(16, 40)).astype(np.float32)
    d /= np.linalg.norm(d, axis=0)
    fa = {"keypoints": kp, "descriptors": d}
    fb = {"keypoints": kp[:25], "descriptors": d[:, :25]}
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = 1.0
    r = evaluate_pair(fa, fb, K, K, T, "poselib", 1.0, 0, None)
    assert (r["keypoints0"], r["keypoints1"]) == (40, 25) and r["matches"] == 25
    r = evaluate_pair(fa, {"keypoints": kp[:0], "descriptors": d[:, :0]}, K, K, T, "poselib", 1.0, 0, None)
    assert (r["keypoints0"], r["keypoints1"], r["matches"]) == (40, 0, 0)
