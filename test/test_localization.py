"""Localization core: PnP covariance against Monte Carlo, hloc results round trip, retrieval, bad input."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import make_pose
from icdc_ros.localization.localize import read_hloc_results, write_hloc_results
from icdc_ros.localization.pose import PoseConfig, estimate_pose
from icdc_ros.localization.reference_map import load_map
from icdc_ros.localization.retrieval import GlobalRetrieval, build_global_descriptor, retrieval_recall, retrieve_by_pose
from icdc_ros.utils import InputError

CAM = PinholeCamera(200, 100, 100.0, 100.0, 99.5, 49.5)


def scene(rng, n=120):
    T = make_pose(Rotation.from_euler("xyz", [0.3, -0.5, 1.0]).as_matrix(), np.array([3.0, -1.0, 2.0]))
    Xc = rng.uniform([-5, -3, 5], [5, 3, 20], (n, 3))
    uv, _ = CAM.project(Xc)
    return T, Xc @ T[:3, :3].T + T[:3, 3], uv


def test_pose_and_covariance_match_monte_carlo():
    rng = np.random.default_rng(0)
    T, X, uv = scene(rng)
    pos, rot, covs = [], [], []
    for _ in range(150):
        res = estimate_pose(uv + rng.normal(0, 1.0, uv.shape), X, CAM, PoseConfig())
        assert res.ok and res.num_inliers > 100
        pos.append(res.T_w_c[:3, 3] - T[:3, 3])
        rot.append(Rotation.from_matrix(res.T_w_c[:3, :3] @ T[:3, :3].T).as_rotvec())  # world-axes rotation
        covs.append(res.covariance)
    emp = np.cov(np.concatenate([pos, rot], 1).T)
    pred = np.mean(covs, 0)
    d_emp, d_pred = np.diag(emp), np.diag(pred)
    assert np.all((d_pred / d_emp > 0.6) & (d_pred / d_emp < 1.6)), (d_pred, d_emp)
    assert np.abs(pred[0, 1] / np.sqrt(pred[0, 0] * pred[1, 1]) - emp[0, 1] / np.sqrt(emp[0, 0] * emp[1, 1])) < 0.3


def test_too_few_matches_is_a_failure_not_a_pose():
    rng = np.random.default_rng(1)
    T, X, uv = scene(rng, 8)
    res = estimate_pose(uv, X, CAM, PoseConfig(min_inliers=12))
    assert not res.ok and res.T_w_c is None and "min_inliers" in res.reason


def test_hloc_results_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    poses = {f"A/cam0/{i}": make_pose(Rotation.random(random_state=i).as_matrix(), rng.normal(size=3)) for i in range(5)}
    write_hloc_results(tmp_path / "r.txt", poses)
    first = (tmp_path / "r.txt").read_text().splitlines()[0].split()
    T = poses["A/cam0/0"]
    q_wxyz = np.roll(Rotation.from_matrix(T[:3, :3].T).as_quat(), 1)  # cam_from_world, w first (hloc)
    assert np.allclose(np.abs(np.dot(q_wxyz, np.array(first[1:5], float))), 1.0)
    np.testing.assert_allclose(np.array(first[5:8], float), -T[:3, :3].T @ T[:3, 3], atol=1e-12)
    back = read_hloc_results(tmp_path / "r.txt")
    for n in poses:
        np.testing.assert_allclose(back[n], poses[n], atol=1e-12)
    (tmp_path / "bad.txt").write_text("x 1 2 3\n")
    with pytest.raises(InputError, match="bad.txt:1"):
        read_hloc_results(tmp_path / "bad.txt")


def test_retrieval_by_pose_and_global(repo_root):
    from icdc_ros.sfm.frames import load_trajectory

    t = load_trajectory(repo_root / "bags" / "P1" / "P1_sunny")
    m_idx, q_idx = np.arange(0, len(t), 2), np.arange(1, len(t), 2)
    r = retrieve_by_pose(t.T_gt[m_idx], t.T_gt[q_idx[3]][None], k=3)
    d = np.linalg.norm(t.T_gt[m_idx[r], :3, 3] - t.T_gt[q_idx[3], :3, 3], axis=1)
    assert len(r) == 3 and np.all(np.diff(d) >= 0) and d[0] < 3.0
    g = GlobalRetrieval([t.images[i] for i in m_idx])
    rec = retrieval_recall([g(t.images[i], 5) for i in q_idx], t.T_gt[m_idx], t.T_gt[q_idx])
    assert rec["recall@1"] >= 0.7 and rec["recall@5"] >= 0.9
    with pytest.raises(InputError, match="unknown global descriptor"):
        build_global_descriptor("netvlad")
    with pytest.raises(InputError, match="TorchScript"):
        build_global_descriptor("torchscript:/nonexistent.pt")


def test_empty_map_dir_is_refused(tmp_path):
    with pytest.raises(InputError, match="no model/ and features.h5"):
        load_map(tmp_path)
