"""Geometry core: poses, quaternions, camera, errors, interpolation, pair selection."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from icdc_ros import geometry as g
from icdc_ros.utils import InputError

RNG = np.random.default_rng(0)


def random_pose(rng=RNG, scale=10.0):
    return g.make_pose(Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(), rng.normal(size=3) * scale)


def test_quaternion_roundtrip_and_order():
    T = random_pose()
    t, q = g.pose_to_tq(T)
    assert q[3] >= 0
    np.testing.assert_allclose(g.pose_from_tq(t, q), T, atol=1e-12)
    # 90° about z, in x,y,z,w order
    Tz = g.pose_from_tq([0, 0, 0], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    np.testing.assert_allclose(Tz[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(g.quat_wxyz_to_xyzw(g.quat_xyzw_to_wxyz(q)), q)


@pytest.mark.parametrize("q", [[0, 0, 0, 0], [np.nan, 0, 0, 1]])
def test_bad_quaternion_is_refused(q):
    with pytest.raises(InputError):
        g.pose_from_tq([0, 0, 0], q)


def test_invert_relative_and_transform():
    Ta, Tb = random_pose(), random_pose()
    np.testing.assert_allclose(g.invert(Ta) @ Ta, np.eye(4), atol=1e-12)
    X_a = RNG.normal(size=(5, 3))
    X_w = g.transform_points(Ta, X_a)
    X_b = g.transform_points(g.relative_pose(Ta, Tb), X_a)
    np.testing.assert_allclose(g.transform_points(Tb, X_b), X_w, atol=1e-9)
    batch = np.stack([Ta, Tb])
    np.testing.assert_allclose(g.invert(batch)[1], g.invert(Tb))


def test_camera_depths_is_the_z_of_the_points_in_the_camera():
    T = random_pose()
    X_c = np.array([[0.0, 0.0, 4.0], [1.0, -1.0, 7.5], [-2.0, 0.5, 0.25]])
    np.testing.assert_allclose(g.camera_depths(T, g.transform_points(T, X_c)), X_c[:, 2], atol=1e-9)


def test_angular_errors():
    R = Rotation.from_euler("y", 7, degrees=True).as_matrix()
    assert g.rotation_error_deg(R, np.eye(3)) == pytest.approx(7.0)
    assert g.translation_direction_error_deg([1, 0, 0], [2, 0, 0]) == pytest.approx(0.0, abs=1e-6)
    assert g.translation_direction_error_deg([1, 0, 0], [0, 3, 0]) == pytest.approx(90.0)
    assert g.translation_direction_error_deg([0, 0, 0], [1, 0, 0]) == pytest.approx(180.0)  # degenerate → failure
    T_gt = g.make_pose(np.eye(3), [1, 0, 0])
    T_est = g.make_pose(R, [np.cos(np.radians(3)), np.sin(np.radians(3)), 0])
    assert g.relative_pose_error_deg(T_est, T_gt) == pytest.approx(7.0)


def test_camera_project_unproject_and_scaling():
    cam = g.PinholeCamera(800, 400, 501.5, 501.5, 421.8, 167.7)
    uv = np.array([[0.0, 0.0], [421.8, 167.7], [799.0, 399.0]])
    d = np.array([2.0, 5.0, 40.0])
    X = cam.unproject(uv, d)
    uv2, z = cam.project(X)
    np.testing.assert_allclose(uv2, uv, atol=1e-9)
    np.testing.assert_allclose(z, d)
    assert np.isnan(cam.project(np.array([[0, 0, -1.0]]))[0]).all()
    assert cam.in_image(uv).all() and not cam.in_image(np.array([[800.0, 0.0]])).any()
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (400, 200)
    # the centre of the top-left 2×2 block (x = 0.5 at full res) maps to pixel 0 at half res
    np.testing.assert_allclose(half.project(cam.unproject(np.array([[0.5, 0.5]]), [3.0]))[0], [[0.0, 0.0]], atol=1e-9)
    np.testing.assert_allclose(cam.ray_directions()[167, 421] * 1.0, [(421 - 421.8) / 501.5, (167 - 167.7) / 501.5, 1])
    with pytest.raises(InputError):
        g.PinholeCamera(0, 10, 1, 1, 0, 0)


def test_interpolation_slerp_lerp():
    T0 = g.make_pose(np.eye(3), [0, 0, 0])
    T1 = g.make_pose(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [10, 0, 0])
    out = g.interpolate_poses(np.array([0.0, 1.0]), np.stack([T0, T1]), np.array([0.0, 0.25, 1.0]))
    np.testing.assert_allclose(out[1][:3, 3], [2.5, 0, 0])
    assert g.rotation_angle_deg(out[1][:3, :3]) == pytest.approx(22.5)
    np.testing.assert_allclose(out[2], T1, atol=1e-12)
    with pytest.raises(InputError):
        g.interpolate_poses(np.array([0.0, 1.0]), np.stack([T0, T1]), np.array([2.0]))


def test_distance_and_viewing_angle():
    Ta = g.make_pose(np.eye(3), [0, 0, 0])
    Tb = g.make_pose(Rotation.from_euler("y", 30, degrees=True).as_matrix(), [3, 4, 0])
    assert g.frame_distance_m(Ta, Tb) == pytest.approx(5.0)
    assert g.viewing_angle_deg(Ta, Tb) == pytest.approx(30.0)


def test_umeyama_recovers_similarity():
    s, R, t = 1.7, Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix(), np.array([1.0, 2, 3])
    src = RNG.normal(size=(50, 3)) * 5
    dst = s * src @ R.T + t
    s2, R2, t2 = g.umeyama_alignment(src, dst)
    assert s2 == pytest.approx(s)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-9)


def straight_track(n, step, offset=(0.0, 0.0, 0.0), yaw_deg=0.0):
    """Camera looking along +x (z_cam = world x), moving along x."""
    R = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix() @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    return np.stack([g.make_pose(R, np.array(offset) + [i * step, 0, 0]) for i in range(n)])


def test_keyframes_by_distance():
    c = np.stack([[i * 0.5, 0, 0] for i in range(41)])  # 20 m at 0.5 m steps
    k = g.keyframes_by_distance(c, 10.0)
    np.testing.assert_array_equal(k, [0, 20, 40])


def test_benchmark_pairs_follow_the_paper_rules():
    ref = g.FrameSet("A", [f"A/cam0/{i}" for i in range(61)], straight_track(61, 1.0))  # 60 m
    qry = g.FrameSet("B", [f"B/cam0/{i}" for i in range(121)], straight_track(121, 0.5, offset=(0, 1.0, 0)))
    pairs = g.benchmark_pairs(ref, qry)
    refs = sorted({int(a.split("/")[-1]) for a, _ in pairs})
    assert refs == [0, 10, 20, 30, 40, 50, 60]
    for a, b in pairs:
        ia, ib = int(a.split("/")[-1]), int(b.split("/")[-1])
        assert ib % 4 == 0  # queries every 2 m (0.5 m steps)
        assert np.hypot(ia - ib * 0.5, 1.0) <= 8.0
    # a query trajectory that looks sideways (90°) is never paired
    side = g.FrameSet("C", qry.names, straight_track(121, 0.5, yaw_deg=90))
    assert g.benchmark_pairs(ref, side) == []
    # intra pairs exclude the reference frame itself
    assert all(a != b for a, b in g.benchmark_pairs(ref, ref))


def test_training_and_map_pairs():
    A = g.FrameSet("A", [f"A/cam0/{i}" for i in range(31)], straight_track(31, 1.0))
    B = g.FrameSet("B", [f"B/cam0/{i}" for i in range(31)], straight_track(31, 1.0, offset=(0.3, 0.5, 0)))
    tp = g.training_pairs(A, [A, B], per_trajectory=2)
    per_ref: dict[tuple[str, str], int] = {}
    for a, b in tp:
        key = (a, b.split("/")[0])
        per_ref[key] = per_ref.get(key, 0) + 1
    assert max(per_ref.values()) <= 2
    assert {int(a.split("/")[-1]) for a, _ in tp} == {0, 6, 12, 18, 24, 30}
    intra = [(a, b) for a, b in tp if b.startswith("A/")]
    assert all(abs(int(a.split("/")[-1]) - int(b.split("/")[-1])) >= 5 for a, b in intra)
    mp = g.nearest_pairs([A, B], k_intra=2, k_inter=1, max_distance_m=3.0)
    assert len(mp) == len(set(tuple(sorted(p)) for p in mp))  # each unordered pair once
    assert any(a.startswith("A/") and b.startswith("B/") for a, b in mp)
    assert g.nearest_pairs([A, B], k_intra=2, k_inter=1, max_distance_m=3.0) == mp


def test_pairs_txt_roundtrip(tmp_path):
    pairs = [("A/cam0/1", "B/cam0/2"), ("A/cam0/3", "A/cam0/9")]
    g.write_pairs_txt(tmp_path / "pairs.txt", pairs)
    assert g.read_pairs_txt(tmp_path / "pairs.txt") == pairs
