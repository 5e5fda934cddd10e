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


@pytest.mark.xfail(reason="issue 3 gap: GNSS noise (3 cm/axis) dominates the initial error on this data; "
                          "fixed anchors cannot halve it (see bench/NOTES_maps.md)", strict=True)
def test_refinement_halves_median_position_error(map_dir):
    t = json.loads((map_dir / "joint" / "report.json").read_text())["truth"]
    assert t["median_position_ratio"] <= 0.5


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
