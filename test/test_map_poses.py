"""Depth rendered at, and correspondences reprojected with, a map's poses (``--poses`` of ``icdc render-depth``
and ``icdc correspondences``) instead of the bag's ``camera/pose``; frames without a map pose are skipped."""
from __future__ import annotations

import json
import types

import numpy as np
import pytest

from icdc_ros.cli import main as icdc
from icdc_ros.correspondence.generate import bag_frames, generate_dataset
from icdc_ros.data.poses_io import read_map_poses
from icdc_ros.data.poses_io import write_poses_txt
from icdc_ros.features.dataset import CorrespondenceDataset
from icdc_ros.geometry.training_stream import TrainingRule
from icdc_ros.nerf import render
from icdc_ros.utils import InputError


@pytest.fixture(scope="module")
def bag(synth_test_dir):
    return synth_test_dir / "bags" / "P1" / "P1_sunny"


@pytest.fixture(scope="module")
def map_dir(bag, tmp_path_factory):
    """A map directory whose joint/poses.txt holds the true poses of every frame but the fourth."""
    truth = {f.name: f.T_w_c for f in bag_frames(bag, "ground_truth/pose")}
    names = list(truth)
    out = tmp_path_factory.mktemp("map") / "map"
    write_poses_txt(out / "joint" / "poses.txt", {n: truth[n] for n in names if n != names[3]})
    return out


def test_read_map_poses_accepts_file_joint_dir_and_map_dir(map_dir, tmp_path):
    a = read_map_poses(map_dir / "joint" / "poses.txt")
    assert len(a) == 7
    for p in (map_dir / "joint", map_dir):
        b = read_map_poses(p)
        assert list(b) == list(a) and all(np.array_equal(a[k], b[k]) for k in a)
    with pytest.raises(InputError, match="does not exist"):
        read_map_poses(tmp_path)
    (tmp_path / "poses.txt").write_text("# nothing\n")
    with pytest.raises(InputError, match="holds no pose"):
        read_map_poses(tmp_path)


def test_correspondences_at_the_map_poses(bag, map_dir, tmp_path):
    poses = read_map_poses(map_dir)
    vio = {f.name: f.T_w_c for f in bag_frames(bag, "camera/pose")}
    skipped = next(n for n in vio if n not in poses)
    assert max(np.abs(vio[n][:3, 3] - poses[n][:3, 3]).max() for n in poses) > 0.01  # the bag's poses differ
    rule = TrainingRule(ref_spacing_m=4.0)
    rep = generate_dataset([bag], "truth", tmp_path / "data", pose_topic="camera/pose", rule=rule, poses=map_dir)
    assert rep["frames_without_map_pose"] == 1 and rep["poses"] == str(map_dir) and rep["pairs"] > 0
    ds = CorrespondenceDataset([tmp_path / "data"])
    used = set()
    for k in range(len(ds)):
        s = ds.load(k)
        used |= {s.frame_i, s.frame_j}
    assert used and skipped not in used
    for name in used:
        T = np.load(tmp_path / "data" / "frames" / f"{name}.npz")["T_w_c"]
        np.testing.assert_allclose(T, poses[name], atol=1e-9)   # the map's pose, not camera/pose
    plain = generate_dataset([bag], "truth", tmp_path / "plain", pose_topic="camera/pose", rule=rule)
    assert "frames_without_map_pose" not in plain and plain["poses"] == "camera/pose"
    # the CLI flag, with the map's joint directory
    assert icdc(["correspondences", "--bags", str(bag), "--source", "truth", "--pose-topic", "camera/pose",
                 "--out", str(tmp_path / "cli"), "--ref-spacing-m", "4", "--poses", str(map_dir / "joint")]) == 0
    assert json.loads((tmp_path / "cli" / "report.json").read_text())["frames_without_map_pose"] == 1
    assert icdc(["correspondences", "--bags", str(bag), "--source", "truth", "--out", str(tmp_path / "bad"),
                 "--poses", str(tmp_path / "nowhere")]) == 2


def _fake_renderer(calls):
    def load(nerf_dir, traj):
        def render_depth(T, cam, name=None):
            calls.append((name, np.asarray(T).copy(), cam.width))
            return np.full((cam.height, cam.width), 5.0, np.float32)
        return types.SimpleNamespace(partition={"held_out": []}, check_bag=lambda b: None, last_status="",
                                     render_depth=render_depth)
    return load


def test_render_bag_at_the_map_poses(bag, map_dir, tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(render, "load_renderer", _fake_renderer(calls))
    poses = read_map_poses(map_dir)
    res = render.render_bag(tmp_path / "nerf", bag, tmp_path / "depth", "all", 0.5,
                            poses=map_dir / "joint" / "poses.txt")
    assert res["frames"] == 7 and res["without_map_pose"] == 1
    assert [c[0] for c in calls] == list(poses)
    for name, T, w in calls:
        np.testing.assert_array_equal(T, poses[name])
        assert w == 48
    files = sorted(p.stem for p in (tmp_path / "depth" / "P1_sunny" / "cam0").glob("*.npy"))
    assert files == sorted(n.split("/")[2] for n in poses)
    calls.clear()
    plain = render.render_bag(tmp_path / "nerf", bag, tmp_path / "plain", "all", 0.5)
    vio = {f.name: f.T_w_c for f in bag_frames(bag, "camera/pose")}
    assert plain["frames"] == 8 and "without_map_pose" not in plain
    assert all(np.allclose(T, vio[n]) for n, T, _ in calls)
    calls.clear()
    assert icdc(["render-depth", "--nerf", str(tmp_path / "nerf"), "--bag", str(bag), "--out", str(tmp_path / "cli"),
                 "--scale", "0.5", "--poses", str(map_dir)]) == 0
    assert len(calls) == 7 and len(list((tmp_path / "cli" / "P1_sunny" / "cam0").glob("*.npy"))) == 7


def test_render_bag_with_another_trajectorys_blocks(bag, map_dir, tmp_path, monkeypatch):
    """--nerf-traj: the bag's frames rendered by another trajectory's blocks at the map's poses, filed under the
    bag's own frame identities; the bag's own blocks are neither loaded nor checked."""
    loaded, calls = [], []

    def load(nerf_dir, traj):
        loaded.append(traj)
        return _fake_renderer(calls)(nerf_dir, traj)

    monkeypatch.setattr(render, "load_renderer", load)
    poses = read_map_poses(map_dir)
    res = render.render_bag(tmp_path / "nerf", bag, tmp_path / "by" / "P1_snow", "all", 0.5, poses=map_dir,
                            nerf_traj="P1_snow")
    assert loaded == ["P1_snow"] and res["nerf_traj"] == "P1_snow" and res["frames"] == 7
    assert [c[0] for c in calls] == [None] * 7   # no designated block: another trajectory's frames are not its own
    assert all(np.array_equal(T, poses[n]) for (_, T, _), n in zip(calls, poses))
    assert len(list((tmp_path / "by" / "P1_snow" / "P1_sunny" / "cam0").glob("*.npy"))) == 7
    with pytest.raises(InputError, match="needs --poses"):
        render.render_bag(tmp_path / "nerf", bag, tmp_path / "x", nerf_traj="P1_snow")
    with pytest.raises(InputError, match="every frame"):
        render.render_bag(tmp_path / "nerf", bag, tmp_path / "x", "held-out", poses=map_dir, nerf_traj="P1_snow")
    assert icdc(["render-depth", "--nerf", str(tmp_path / "nerf"), "--bag", str(bag), "--out", str(tmp_path / "cli"),
                 "--nerf-traj", "P1_snow"]) == 2
