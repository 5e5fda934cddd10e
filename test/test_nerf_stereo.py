"""Dense stereo depth supervision of block NeRFs (icdc_ros.nerf.stereo): SGBM depth against known geometry,
the rig check, cam1 following the map's cam0 pose, and a training run that uses the stereo rays."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from icdc_ros.geometry.poses import make_pose
from icdc_ros.nerf.config import NerfConfig
from icdc_ros.nerf.stereo import rig_baseline, sgbm_depth, stereo_sigma
from icdc_ros.utils import InputError

pytestmark = pytest.mark.timeout(300)


def test_sgbm_depth_of_a_textured_plane():
    """A fronto-parallel textured plane seen with a 6 px disparity: z = f B / 6 where SGBM answers."""
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur((rng.random((120, 260)) * 255).astype(np.uint8), (3, 3), 0)
    left, right = tex[:, 30:230], tex[:, 36:236]          # right(x) = left(x + 6): disparity 6 px
    fx, B = 120.0, 0.3
    z = sgbm_depth(left, right, fx, B, min_disparity_px=3.0)
    assert z.shape == left.shape and z.dtype == np.float32
    ok = np.isfinite(z)
    assert ok[:, 40:].mean() > 0.8                          # the left border has no match within the range
    assert np.median(z[ok]) == pytest.approx(fx * B / 6, rel=0.01)
    assert np.isnan(sgbm_depth(left, right, fx, B, min_disparity_px=8.0)).mean() > 0.95   # below the floor
    with pytest.raises(InputError, match="different sizes"):
        sgbm_depth(left, right[:, :-1], fx, B)


def test_rig_baseline_and_unrectified_rigs():
    T0 = make_pose(np.eye(3), np.array([1.0, 2.0, 3.0]))
    rig = make_pose(np.eye(3), np.array([0.3, 0.0, 0.0]))
    assert rig_baseline(T0, T0 @ rig) == pytest.approx(0.3)
    c, s = np.cos(0.05), np.sin(0.05)
    turned = make_pose(np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), np.array([0.3, 0.0, 0.0]))
    for bad in (turned, make_pose(np.eye(3), np.array([0.3, 0.05, 0.0])), make_pose(np.eye(3), np.array([-0.3, 0, 0]))):
        with pytest.raises(InputError, match="rectified"):
            rig_baseline(T0, T0 @ bad)
    assert stereo_sigma(np.array([5.0, 10.0]), 125.0, 0.3, 0.3) == pytest.approx([0.2, 0.8])


def test_consistent_pixels_between_two_views_of_a_wall():
    """A wall 8 m ahead seen from two poses 1 m apart along the optical axis: its depth agrees; a pixel of I
    whose depth is 20 % off (≈ 1 px of disparity at f B = 37.5 px m) does not."""
    from icdc_ros.geometry.camera import PinholeCamera
    from icdc_ros.nerf.stereo import consistent_pixels

    cam = PinholeCamera(80, 40, 50.0, 50.0, 39.5, 19.5)
    T_i, T_j = np.eye(4), make_pose(np.eye(3), np.array([0.0, 0.0, 1.0]))
    z_i, z_j = np.full((40, 80), 8.0, np.float32), np.full((40, 80), 7.0, np.float32)
    z_i[0, :5] = np.nan
    z_i[20, 40] = 8.0 * 1.2
    ok = consistent_pixels(z_i, z_j, cam, T_i, T_j, 125.0 * 0.3, 0.5)
    assert ok[5:35, 10:70].sum() == 30 * 60 - 1 and not ok[20, 40]
    assert not ok[0, :5].any()                                   # no depth: never consistent
    assert not consistent_pixels(z_i, z_j * 1.5, cam, T_i, T_j, 125.0 * 0.3, 0.5).any()


@pytest.fixture(scope="module")
def stereo_bag(synth_test_dir, tmp_path_factory):
    """The stereo test preset's sunny bag and a truth-pose TEST map of its cam0 frames."""
    from icdc_ros.evaluation.truth_map import write_truth_map

    bag = synth_test_dir / "bags" / "P1" / "P1_sunny"
    root = tmp_path_factory.mktemp("stereo")
    write_truth_map([bag], root / "map", per_frame=150, poses="truth")
    return bag, root


def test_cam1_follows_the_maps_cam0_and_stereo_points_are_true(stereo_bag):
    from icdc_ros.evaluation.truth_map import truth_depths
    from icdc_ros.nerf.inputs import find_model, load_frames, read_map_observations
    from icdc_ros.nerf.stereo import stereo_depth_points
    from icdc_ros.sfm.frames import load_trajectory

    bag, root = stereo_bag
    fr = load_frames(bag, read_map_observations(find_model(root / "map")))
    gt0, bag1 = load_trajectory(bag, "cam0", images=False), load_trajectory(bag, "cam1", images=False)
    rig = make_pose(np.eye(3), np.array([0.3, 0.0, 0.0]))     # the preset's rectified rig, baseline 0.3 m
    c1 = [k for k in range(len(fr)) if fr.cams[k] == "cam1"]
    assert c1 and len(c1) == len(fr.cam0_index())
    for k in c1:   # the map holds true cam0 poses, so cam1 (the bag's rig offset applied) is at its true pose
        s = list(gt0.stamps_ns).index(fr.stamps_ns[k])
        assert np.abs(fr.T_w_c[k] - gt0.T_gt[s] @ rig).max() < 1e-6
        assert np.abs(fr.T_w_c[k] - bag1.T_w_c[s]).max() > 1e-3   # not the bag's (VIO) cam1 pose
    cfg = NerfConfig(stereo_points_per_frame=100)
    pts = stereo_depth_points(fr, list(range(len(fr))), cfg)
    assert len(pts) == len(c1) and all(fr.cams[i] == "cam0" and len(z) <= 100 for i, _, z, _ in pts)
    truth = truth_depths(bag)
    rel = np.concatenate([np.abs(z - truth[int(fr.stamps_ns[i])][uv[:, 1].astype(int), uv[:, 0].astype(int)])
                          / z for i, uv, z, _ in pts])
    assert np.median(rel) < 0.08 and np.mean(rel > 0.2) < 0.2
    assert all(np.all(s > 0) for *_, s in pts)
    assert stereo_depth_points(fr, fr.cam0_index().tolist(), cfg) == []     # no cam1 image: nothing
    assert stereo_depth_points(fr, list(range(len(fr))), NerfConfig(stereo_points_per_frame=0)) == []  # off
    bent = fr.T_w_c.copy()
    c, s = np.cos(0.05), np.sin(0.05)
    for k in c1:   # cam1 turned by 3°: not a rectified pair, so no stereo supervision (and no exception)
        bent[k] = bent[k] @ make_pose(np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), np.zeros(3))
    fr.T_w_c, saved = bent, fr.T_w_c
    assert stereo_depth_points(fr, list(range(len(fr))), cfg) == []
    fr.T_w_c = saved
    strict = stereo_depth_points(fr, list(range(len(fr))), NerfConfig(stereo_points_per_frame=10 ** 6,
                                                                       stereo_consistency_px=0.5))
    every = stereo_depth_points(fr, list(range(len(fr))), NerfConfig(stereo_points_per_frame=10 ** 6))
    assert 0 < sum(len(z) for _, _, z, _ in strict) < sum(len(z) for _, _, z, _ in every)
    capped = stereo_depth_points(fr, list(range(len(fr))), NerfConfig(stereo_points_per_frame=50,
                                                                       stereo_consistency_px=1.0))
    assert [len(z) for _, _, z, _ in capped] == [50] * len(c1)     # the cap, whichever filter


def test_training_with_stereo_rays(stereo_bag, tmp_path, one_torch_thread, monkeypatch):
    from icdc_ros.nerf import train as T
    from icdc_ros.nerf.train import train

    bag, root = stereo_bag
    seen = []   # (rays, σ given) of every depth-loss call: the stereo rays reach the loss with their own σ

    def spy(out, z, cfg, sigma=None):
        seen.append((len(z), sigma is not None and bool((sigma > 0).all())))
        return real(out, z, cfg, sigma)
    real = T.depth_losses
    monkeypatch.setattr(T, "depth_losses", spy)
    cfg = NerfConfig(hash_levels=6, hash_log2_size=10, hidden=16, grid_resolution=16, rays_per_step=128,
                     depth_rays_per_step=64, n_candidates=32, n_fine=16, check_every=20, max_tries=1,
                     keypoint_error_threshold_m=50.0, min_points=20, stereo_points_per_frame=200,
                     stereo_rays_per_step=64)
    mans = train([bag], root / "map", tmp_path / "nerf", cfg, 1.0, steps=30)
    assert mans and all(m["status"] == "trained" for m in mans), [m.get("reason") for m in mans]
    assert all(m["stereo_points"] > 0 and m["steps"] == 30 for m in mans)
    assert seen.count((64, True)) == 30 * len(mans) and seen.count((64, False)) == 30 * len(mans)
    seen.clear()
    mono = train([bag], root / "map", tmp_path / "mono", NerfConfig.from_dict(
        {**cfg.to_dict(), "stereo_points_per_frame": 0}), 1.0, steps=2)
    assert all("stereo_points" not in m for m in mono) and not any(g for _, g in seen)
    assert NerfConfig().stereo_points_per_frame > 0        # on by default (a mono bag has no pairs: no effect)
