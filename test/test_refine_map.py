"""icdc refine-map on a tiny synthetic place (2 trajectories × 12 frames, 192×96, mono) and poses.txt IO."""
import json

import numpy as np
import pycolmap
import pytest

from icdc_ros.cli import main as cli
from icdc_ros.data.poses_io import read_poses_txt, write_poses_txt
from icdc_ros.geometry.poses import pose_from_tq
from icdc_ros.utils import InputError


@pytest.fixture(scope="module")
def place(tmp_path_factory):
    from icdc_ros.data.synth import generate
    from icdc_ros.data.synth.domains import PlaceSpec, Preset, TrajectorySpec
    p = Preset("tiny", 192, 96, 12, 24.0, rate_hz=5.0, stereo=False,
               places=(PlaceSpec("P1", "straight", (TrajectorySpec("sunny"), TrajectorySpec("overcast"))),))
    out = generate(tmp_path_factory.mktemp("synth") / "tiny", p, seed=0, supersample=1)
    return sorted((out / "bags" / "P1").iterdir())


def test_poses_txt_roundtrip(tmp_path):
    T = {"A/cam0/1": pose_from_tq([1, 2, 3], [0, 0, 0.38268343, 0.92387953]), "A/cam0/2": np.eye(4)}
    write_poses_txt(tmp_path / "p.txt", T)
    back = read_poses_txt(tmp_path / "p.txt")
    assert list(back) == list(T)
    for k in T:
        np.testing.assert_allclose(back[k], T[k], atol=1e-8)
    (tmp_path / "bad.txt").write_text("A/cam0/1 1 2 3 0 0 0\n")
    with pytest.raises(InputError, match="bad.txt:1"):
        read_poses_txt(tmp_path / "bad.txt")


@pytest.fixture(scope="module")
def map_dir(place, tmp_path_factory):
    out = tmp_path_factory.mktemp("map") / "m"
    assert cli(["refine-map", "--bags", *map(str, place), "--out", str(out), "--pairs-too"]) == 0
    return out


def test_refine_map_layout_and_quality(map_dir, place):
    joint = map_dir / "joint"
    for f in ("poses.txt", "features.h5", "matches.h5", "pairs.txt", "report.json", "report.md"):
        assert (joint / f).is_file(), f
    rec = pycolmap.Reconstruction(str(joint / "model"))
    assert rec.num_reg_images() == 24 and rec.num_points3D() > 100
    poses = read_poses_txt(joint / "poses.txt")
    assert len(poses) == 24
    rep = json.loads((joint / "report.json").read_text())
    assert rep["reprojection_error_px"]["median"] < 1.0
    assert rep["track_length"]["mean"] > 2.0
    assert rep["cross_trajectory"]["points"] > 10  # both trajectories share points
    assert rep["pose_correction"]["position_m"]["max"] < 0.5
    # pose of a model image = poses.txt pose (T_w_c is the inverse of cam_from_world)
    im = next(iter(rec.images.values()))
    cfw = im.cam_from_world()
    np.testing.assert_allclose(np.linalg.inv(poses[im.name])[:3, 3], cfw.translation, atol=1e-5)
    t = rep["truth"]
    assert t["after"]["rotation_deg"]["median"] < 0.5
    assert t["before"]["position_m"]["median"] > 0.01 and t["after"]["position_m"]["median"] < 0.15
    pair_dirs = list((map_dir / "pairs").iterdir())
    assert [d.name for d in pair_dirs] == ["P1_overcast__P1_sunny"]
    assert len(read_poses_txt(pair_dirs[0] / "poses.txt")) == 24


def test_refinement_cuts_the_position_error_on_the_small_place(map_dir):
    """192×96, 2 × 12 frames, 6 anchors: the priors BA (anchor poses, VIO steps) cuts the median
    position error to ×0.76 (fixed anchors: ×1.5) — not in half: with 6 anchors and ~60 keypoint
    observations per image the GNSS noise cannot average out that far (the 400 px place below halves it)."""
    rep = json.loads((map_dir / "joint" / "report.json").read_text())
    assert rep["refinement"]["anchors"] == "priors"
    t = rep["truth"]
    assert t["median_position_ratio"] < 0.85
    assert t["after"]["rotation_deg"]["median"] < 0.1


def test_refinement_halves_median_position_error(tmp_path_factory):
    """Issue 3: refinement cuts the median position error at least in half on synthetic data — three
    50-frame trajectories at 400×200 over 100 m, 33 anchors (before 3.8 cm median; priors ×0.46, fixed
    anchors ×1.14; the default preset's 3 × 100 frames: ×0.45)."""
    from icdc_ros.data.synth import generate
    from icdc_ros.data.synth.domains import PlaceSpec, Preset, TrajectorySpec
    p = Preset("t400", 400, 200, 50, 100.0, rate_hz=5.0, stereo=False,
               places=(PlaceSpec("P1", "straight", tuple(TrajectorySpec(d) for d in ("sunny", "overcast", "dusk"))),))
    bags = sorted((generate(tmp_path_factory.mktemp("synth400") / "s", p, seed=0, supersample=1) / "bags" / "P1").iterdir())
    out = tmp_path_factory.mktemp("map400") / "m"
    assert cli(["refine-map", "--bags", *map(str, bags), "--out", str(out)]) == 0
    rep = json.loads((out / "joint" / "report.json").read_text())
    assert rep["refinement"]["anchors"] == "priors"
    t = rep["truth"]
    assert t["before"]["position_m"]["median"] > 0.03
    assert t["median_position_ratio"] <= 0.5
    assert t["after"]["rotation_deg"]["median"] < 0.1


def test_pose_priors_follow_the_importer_and_colmap_conventions():
    """The priors BA's residuals vanish at the importer's poses (absolute priors on the anchors, relative
    priors on the VIO steps, in COLMAP's cam_from_world convention), and a GNSS anchor pulled off its
    prior by 10 σ comes back; no relative prior joins two anchors."""
    import pyceres  # noqa: F401
    import pycolmap.cost_functions as cf
    from scipy.spatial.transform import Rotation
    from icdc_ros.geometry.camera import PinholeCamera
    from icdc_ros.geometry.poses import invert, make_pose
    from icdc_ros.sfm import triangulate as tri
    from icdc_ros.sfm.refine import Frames, MapConfig, pose_priors
    rng = np.random.default_rng(1)
    n = 8
    T = np.stack([make_pose(Rotation.from_rotvec(rng.normal(0, 0.05, 3)).as_matrix(), [2.0 * i, rng.normal(), 1.5])
                  for i in range(n)])
    anchor = np.zeros(n, bool)
    anchor[[0, 1, 4, 7]] = True
    cam = PinholeCamera(400, 200, 250.0, 250.0, 199.5, 99.5)
    fr = Frames([f"A/cam0/{i}" for i in range(n)], ["A"] * n, [cam] * n, [1] * n, T, anchor, None)
    absolute, relative = pose_priors(fr, MapConfig())
    assert [p.index for p in absolute] == [0, 1, 4, 7]
    assert [(r.i, r.j) for r in relative] == [(1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (6, 7)]  # not (0, 1)
    for r in relative:
        blocks = [np.r_[Rotation.from_matrix(invert(T[k])[:3, :3]).as_quat(), invert(T[k])[:3, 3]] for k in (r.i, r.j)]
        problem = pyceres.Problem()
        problem.add_residual_block(cf.RelativePosePriorCost(np.eye(6), tri._rigid(r.T_i_j)), None, blocks)
        assert np.abs(problem.evaluate_residuals()).max() < 1e-9
    # a model with points seen by every camera; anchor 4 moved 0.3 m (10 σ) before the BA
    X = np.c_[rng.uniform(0, 2 * n + 20, 150), rng.uniform(-8, 8, 150), rng.uniform(0, 6, 150)]
    kps, tracks = [[] for _ in range(n)], []
    for x in X:
        tr = []
        for i in range(n):
            xc = invert(T[i]) @ np.r_[x, 1.0]
            if xc[2] > 1:
                tr.append((i, len(kps[i])))
                kps[i].append(cam.K[:2, :2] @ (xc[:2] / xc[2]) + cam.K[:2, 2])
        tracks.append(np.array(tr))
    keep = [k for k, tr in enumerate(tracks) if len(tr) >= 2]
    T0 = T.copy()
    T0[4, :3, 3] += [0.0, 0.3, 0.0]
    rec = tri.build_reconstruction(fr.names, [cam] * n, [1] * n, T0, [np.array(k).reshape(-1, 2) for k in kps],
                                   X[keep], [tracks[k] for k in keep])
    st = tri.bundle_adjust_pose_priors(rec, absolute, relative, keypoint_sigma_px=0.3)
    assert st.residuals > 0
    T1 = tri.poses_of(rec, n)
    assert np.linalg.norm(T1[:, :3, 3] - T[:, :3, 3], axis=1).max() < 0.01


def test_refine_map_refuses_overwrite_and_bad_bag(map_dir, place, tmp_path):
    before = (map_dir / "joint" / "poses.txt").read_bytes()
    assert cli(["refine-map", "--bags", *map(str, place), "--out", str(map_dir)]) == 2
    assert (map_dir / "joint" / "poses.txt").read_bytes() == before
    (tmp_path / "nobag").mkdir()
    assert cli(["refine-map", "--bags", str(tmp_path / "nobag"), "--out", str(tmp_path / "m2")]) == 2
    assert not (tmp_path / "m2").exists()


def test_gnss_only_map(place, tmp_path):
    out = tmp_path / "g"
    assert cli(["refine-map", "--bags", *map(str, place), "--out", str(out), "--gnss-only", "--k-intra", "3"]) == 0
    rep = json.loads((out / "joint" / "report.json").read_text())
    assert rep["frames"] == rep["anchors"] and 2 <= rep["frames"] < 24
