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


@pytest.mark.xfail(reason="issue 3 gap: at 192×96 the visual constraints are weaker than the GNSS (3 cm/axis) and "
                          "the VIO; with 6 anchors even a perfect shape could not halve it (see bench/NOTES_maps.md)",
                   strict=True)
def test_refinement_halves_median_position_error(map_dir):
    t = json.loads((map_dir / "joint" / "report.json").read_text())["truth"]
    assert t["median_position_ratio"] <= 0.5


def test_priors_refinement_cuts_the_position_error_at_400px(tmp_path_factory):
    """From 320 px width on, ``--anchors auto`` ties the poses to the GNSS and VIO positions by priors:
    three 24-frame trajectories at 400×200 (before ≈ 4.2 cm median; priors ×0.75, fixed anchors ×1.2)."""
    from icdc_ros.data.synth import generate
    from icdc_ros.data.synth.domains import PlaceSpec, Preset, TrajectorySpec
    p = Preset("t400", 400, 200, 24, 48.0, rate_hz=5.0, stereo=False,
               places=(PlaceSpec("P1", "straight", tuple(TrajectorySpec(d) for d in ("sunny", "overcast", "dusk"))),))
    bags = sorted((generate(tmp_path_factory.mktemp("synth400") / "s", p, seed=0, supersample=1) / "bags" / "P1").iterdir())
    out = tmp_path_factory.mktemp("map400") / "m"
    assert cli(["refine-map", "--bags", *map(str, bags), "--out", str(out)]) == 0
    rep = json.loads((out / "joint" / "report.json").read_text())
    assert rep["refinement"]["anchors"] == "priors"
    t = rep["truth"]
    assert t["before"]["position_m"]["median"] > 0.03
    assert t["median_position_ratio"] < 0.85
    assert t["after"]["rotation_deg"]["median"] < 0.15


def _line_model(n: int = 8):
    """A pycolmap model of ``n`` cameras along x (a straight drive) with points around them."""
    from icdc_ros.geometry.camera import PinholeCamera
    from icdc_ros.geometry.poses import make_pose
    from icdc_ros.sfm import triangulate as tri
    from icdc_ros.data.synth.trajectories import R_BODY_CAM
    cam = PinholeCamera(400, 200, 250.0, 250.0, 199.5, 99.5)
    rng = np.random.default_rng(0)
    T = np.stack([make_pose(R_BODY_CAM, [2.0 * i, 0.05 * np.sin(i), 1.5 + 0.01 * i]) for i in range(n)])
    X = np.c_[rng.uniform(0, 2 * n + 20, 200), rng.uniform(-8, 8, 200), rng.uniform(0, 6, 200)]
    kps, tracks = [[] for _ in range(n)], []
    for j, x in enumerate(X):
        tr = []
        for i in range(n):
            xc = np.linalg.inv(T[i]) @ np.r_[x, 1.0]
            if xc[2] > 1:
                tr.append((i, len(kps[i])))
                kps[i].append(cam.K[:2, :2] @ (xc[:2] / xc[2]) + cam.K[:2, 2])
        tracks.append(np.array(tr))
    keep = [k for k, tr in enumerate(tracks) if len(tr) >= 2]
    rec = tri.build_reconstruction([f"c{i}" for i in range(n)], [cam] * n, [1] * n, T,
                                   [np.array(k).reshape(-1, 2) for k in kps], X[keep], [tracks[k] for k in keep])
    return rec, T


def test_restore_orientation_turns_only_about_the_anchor_line():
    """Position priors cannot see a roll about a straight drive: restore_orientation undoes such a
    roll about the anchors' line and leaves the anchors where they are (a turn about their centroid,
    as before, moved them by centimetres)."""
    from scipy.spatial.transform import Rotation
    from icdc_ros.sfm import triangulate as tri
    rec, T = _line_model()
    A = T[:, :3, 3]
    c = A.mean(0)
    R = Rotation.from_rotvec(np.radians([3.0, 0.0, 0.0])).as_matrix()  # roll about the drive (x)
    rec.transform(pycolmap.Sim3d(1.0, pycolmap.Rotation3d(R), c - R @ c))
    angle = tri.restore_orientation(rec, T, A)
    assert angle == pytest.approx(3.0, abs=0.05)
    T2 = tri.poses_of(rec, len(T))
    assert np.abs(T2[:, :3, 3] - A).max() < 0.01
    np.testing.assert_allclose(T2[:, :3, :3], T[:, :3, :3], atol=2e-3)
    # a pitch (observable by the priors) is left alone: only the twist about the line is undone
    rec, T = _line_model()
    Rp = Rotation.from_rotvec(np.radians([0.0, 1.0, 0.0])).as_matrix()
    rec.transform(pycolmap.Sim3d(1.0, pycolmap.Rotation3d(Rp), c - Rp @ c))
    assert tri.restore_orientation(rec, T, A) < 0.05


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
