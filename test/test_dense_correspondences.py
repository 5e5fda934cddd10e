"""Dense correspondences from depth: identity, exact reprojection, loop and depth tests, occlusion."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from icdc_ros.correspondence import dense_correspondences
from icdc_ros.correspondence.dense import sample_bilinear_nan
from icdc_ros.geometry import PinholeCamera, make_pose

CAM = PinholeCamera(80, 40, 50.0, 50.0, 39.5, 19.5)


def plane_depth(cam, T_w_c, n_w, d_w):
    """z-depth of the plane n·X = d seen from T_w_c (ray casting, independent of the code under test)."""
    dirs_c = cam.ray_directions().reshape(-1, 3)
    dirs_w = dirs_c @ T_w_c[:3, :3].T
    o = T_w_c[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (d_w - n_w @ o) / (dirs_w @ n_w)
    s[s <= 0] = np.nan
    return s.reshape(cam.height, cam.width).astype(np.float64)  # z-depth since dirs have z = 1


def test_identity_gives_identity_flow():
    depth = np.full((40, 80), 5.0)
    depth[10:20, 30:40] = np.nan
    r = dense_correspondences(depth, depth, CAM.K, CAM.K, np.eye(4), np.eye(4))
    grid = CAM.pixel_grid()
    valid = np.isfinite(depth)
    np.testing.assert_allclose(r.aflow[valid], grid[valid], atol=1e-4)
    assert np.isnan(r.aflow[~valid]).all()
    assert r.stats["kept"] == valid.sum() == len(r.matches)
    np.testing.assert_allclose(r.loop_err_px, 0, atol=1e-4)


def test_matches_reproject_exactly_on_a_plane():
    T_w_i = np.eye(4)
    T_w_j = make_pose(Rotation.from_euler("y", 4, degrees=True).as_matrix(), [0.4, 0.05, 0.6])
    n, dist = np.array([0.1, 0.0, -1.0]) / np.linalg.norm([0.1, 0, -1]), -8.0
    Di, Dj = plane_depth(CAM, T_w_i, n, dist), plane_depth(CAM, T_w_j, n, dist)
    r = dense_correspondences(Di, Dj, CAM.K, CAM.K, T_w_i, T_w_j)
    assert r.stats["kept"] > 0.8 * r.stats["valid_source"]
    # independent check: project I's points with the true geometry
    xi, yi = r.matches[:, 0].astype(int), r.matches[:, 1].astype(int)
    X_i = CAM.unproject(np.stack([xi, yi], -1), Di[yi, xi])
    X_j = (X_i - T_w_j[:3, 3] @ np.eye(3)) @ T_w_j[:3, :3]  # R_wjᵀ (X − t) since T_w_i = I
    uv, _ = CAM.project(X_j)
    np.testing.assert_allclose(r.matches[:, 2:], uv, atol=1e-3)
    assert np.nanmax(r.depth_err_m) < 0.02 and np.nanmax(r.loop_err_px) < 0.05


def test_occlusion_is_rejected_by_depth_not_by_loop():
    """A wall in front of J hides the far plane: the loop test may still pass (J's depth lifts onto the
    wall along the same ray), the metric depth test must reject it."""
    T_w_i = np.eye(4)
    T_w_j = make_pose(np.eye(3), [0.0, 0.0, 1.0])  # J moved forward along the optical axis
    Di = np.full((40, 80), 10.0)
    Dj = np.full((40, 80), 9.0)
    Dj[:, :40] = 3.0  # occluder in the left half of J
    strict = dense_correspondences(Di, Dj, CAM.K, CAM.K, T_w_i, T_w_j)
    loop_only = dense_correspondences(Di, Dj, CAM.K, CAM.K, T_w_i, T_w_j, beta_m=float("inf"))
    left = strict.matches[:, 2] < 39
    assert left.sum() == 0  # no match lands on the occluder
    assert (loop_only.matches[:, 2] < 39).sum() > 100  # the loop test alone lets them through
    assert strict.stats["depth_rejected"] > 100


def test_loop_threshold_rejects_wrong_depth():
    T_w_j = make_pose(np.eye(3), [0.5, 0.0, 0.0])
    Di = np.full((40, 80), 5.0)
    Dj = np.full((40, 80), 5.0)
    Dj[:, 50:] = 2.5  # wrong depth in J's right part → p″ moves away from p
    r = dense_correspondences(Di, Dj, CAM.K, CAM.K, np.eye(4), T_w_j, beta_m=float("inf"))
    r_loose = dense_correspondences(Di, Dj, CAM.K, CAM.K, np.eye(4), T_w_j, alpha_px=1e9, beta_m=float("inf"))
    assert r.stats["loop_rejected"] > 0 and r_loose.stats["kept"] > r.stats["kept"]
    assert (r.loop_err_px <= 2.0).all()


def test_bilinear_nan_aware_and_torch_input():
    img = torch.tensor([[0.0, 1.0, 2.0], [10.0, float("nan"), 12.0]], dtype=torch.float64)
    x = torch.tensor([0.5, 0.0, 2.0, 0.25, 3.5], dtype=torch.float64)
    y = torch.tensor([0.0, 1.0, 0.0, 0.5, 0.0], dtype=torch.float64)
    v = sample_bilinear_nan(img, x, y)
    assert v[0] == pytest.approx(0.5) and v[1] == pytest.approx(10.0) and v[2] == pytest.approx(2.0)
    assert torch.isnan(v[3]) and torch.isnan(v[4])  # touches the NaN / outside
    r = dense_correspondences(torch.full((40, 80), 5.0), torch.full((40, 80), 5.0), CAM.K, CAM.K, np.eye(4), np.eye(4))
    assert r.stats["kept"] == 3200


def occluded_scene():
    """A tilted plane seen by I and by a rotated, translated J, with NaN holes, a non-positive patch and an
    occluder in J: every branch of the per-pixel pass (invalid, out of view, no target depth, loop, depth)."""
    T_w_i = np.eye(4)
    T_w_j = make_pose(Rotation.from_euler("xy", [2, -6], degrees=True).as_matrix(), [0.7, -0.1, 0.9])
    n, dist = np.array([0.15, 0.05, -1.0]) / np.linalg.norm([0.15, 0.05, -1]), -7.0
    Di, Dj = plane_depth(CAM, T_w_i, n, dist), plane_depth(CAM, T_w_j, n, dist)
    rng = np.random.default_rng(3)
    Di[rng.random(Di.shape) < 0.05] = np.nan
    Dj[rng.random(Dj.shape) < 0.05] = np.nan
    Dj[5:12, 60:70] = 0.0
    Dj[20:35, 10:30] *= 0.6  # occluder
    return Di, Dj, T_w_i, T_w_j


@pytest.mark.parametrize("alpha,beta", [(2.0, 0.15), (0.5, float("inf")), (float("inf"), 0.05)])
def test_compiled_pass_equals_the_torch_planes(alpha, beta):
    pytest.importorskip("numba")
    Di, Dj, T_w_i, T_w_j = occluded_scene()
    fast = dense_correspondences(Di, Dj, CAM.K, CAM.K, T_w_i, T_w_j, alpha, beta, backend="numba", dtype=torch.float64)
    ref = dense_correspondences(Di, Dj, CAM.K, CAM.K, T_w_i, T_w_j, alpha, beta, backend="torch", dtype=torch.float64)
    assert fast.stats == ref.stats
    assert min(ref.stats[k] for k in ("out_of_view", "no_target_depth", "kept")) > 0
    assert ref.stats["loop_rejected"] + ref.stats["depth_rejected"] > 0
    np.testing.assert_array_equal(fast.matches[:, :2], ref.matches[:, :2])
    np.testing.assert_allclose(fast.matches[:, 2:], ref.matches[:, 2:], atol=1e-4)
    np.testing.assert_allclose(fast.loop_err_px, ref.loop_err_px, atol=1e-4)
    np.testing.assert_allclose(fast.depth_err_m, ref.depth_err_m, atol=1e-5)
    np.testing.assert_array_equal(np.isnan(fast.aflow), np.isnan(ref.aflow))


def test_backend_is_checked():
    D = np.full((40, 80), 5.0)
    with pytest.raises(ValueError, match="backend"):
        dense_correspondences(D, D, CAM.K, CAM.K, np.eye(4), np.eye(4), backend="cuda")
