"""Readers refuse broken files clearly: a NeRF directory with a missing or damaged partition, block
manifest or weights; a map directory without its model, features or poses; an h5 file without a
group, or no h5 at all; a correspondence dataset without its manifest; extractor weights that are
truncated or of another architecture. Each gives one InputError line naming the file (through the
CLI: exit 2, that one line, no traceback, nothing written)."""
from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import capture_package_log
import torch

from icdc_ros.data import bagio
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.utils import InputError

TRAJ = "T"


def refused(call, *args, match: str | None = None, names: Path | None = None) -> str:
    """The InputError message of ``call(*args)``; it is one line and names ``names``."""
    with pytest.raises(InputError) as e:
        call(*args)
    msg = str(e.value)
    assert "\n" not in msg, msg
    if names is not None:
        assert str(names) in msg, msg
    if match is not None:
        assert match in msg, msg
    return msg


@pytest.fixture
def errors(caplog):
    """ERROR records of the package logger, each once (``icdc_ros.cli.main`` stops it propagating)."""
    yield from capture_package_log(caplog, logging.ERROR)


# --- NeRF directories --------------------------------------------------------------------------------

def write_fake_nerf(root: Path) -> Path:
    """A NeRF directory of one untrained (random) block, laid out as ``icdc train-nerf`` writes it."""
    from icdc_ros.nerf import manifest as mf
    from icdc_ros.nerf.blocks import Block
    from icdc_ros.nerf.config import NerfConfig
    from icdc_ros.nerf.field import NerfField
    from icdc_ros.nerf.normalize import SceneTransform
    from icdc_ros.nerf.sampler import OccupancyGrid

    cfg = NerfConfig(hash_levels=2, hash_log2_size=8, hidden=8, grid_resolution=8)
    torch.manual_seed(0)
    field = NerfField(cfg, 1)
    grid = OccupancyGrid(cfg.cascades, cfg.grid_resolution, cfg.occupancy_threshold, cfg.grid_decay, "cpu")
    tdir = mf.traj_dir(root, TRAJ)
    sha = mf.save_tensors(tdir / "block_000.pt", {
        "field": {k: v.half() if v.is_floating_point() else v for k, v in field.state_dict().items()},
        "occupancy": grid.packed_bits(), "channels": torch.tensor(1)})
    blk = Block(0, np.zeros(3), np.ones(3), -np.ones(3), 2 * np.ones(3), [0], [0])
    mf.write_json(tdir / "block_000.json", {
        "format": mf.FORMAT, "name": blk.name, "block": blk.to_dict(), "provenance": "p", "config": cfg.to_dict(),
        "field_hash": cfg.field_hash(), "weights": "block_000.pt", "weights_sha256": sha, "status": "trained",
        "transform": SceneTransform(np.eye(3), np.zeros(3), 1.0).to_dict()})
    mf.write_json(tdir / "blocks.json", {"format": mf.FORMAT, "traj": TRAJ, "provenance": "p", "bag_digest": "",
                                         "blocks": [blk.to_dict()], "designated": {}, "held_out": []})
    return root


@pytest.fixture(scope="module")
def nerf(tmp_path_factory) -> Path:
    return write_fake_nerf(tmp_path_factory.mktemp("nerf") / "nerf")


def _edit_json(path: Path, fn) -> None:
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))


def _foreign_weights(tdir: Path) -> None:
    """Weights of another network (an R2D2 state dict), with the manifest's sha256 updated to match."""
    from icdc_ros.features.r2d2 import R2D2Net
    from icdc_ros.nerf import manifest as mf

    sha = mf.save_tensors(tdir / "block_000.pt", {"field": R2D2Net().state_dict(), "channels": torch.tensor(1)})
    _edit_json(tdir / "block_000.json", lambda d: d.update(weights_sha256=sha))


NERF_FAULTS = {
    "no partition": ("blocks.json", lambda t: (t / "blocks.json").unlink(), "does not exist"),
    "partition not JSON": ("blocks.json", lambda t: (t / "blocks.json").write_bytes(b"\x00\xff{"), "not valid JSON"),
    "partition without blocks": ("blocks.json", lambda t: _edit_json(t / "blocks.json", lambda d: d.pop("blocks")),
                                 "'blocks'"),
    "manifest not JSON": ("block_000.json", lambda t: (t / "block_000.json").write_text('{"format": '),
                          "not valid JSON"),
    "manifest without weights": ("block_000.json",
                                 lambda t: _edit_json(t / "block_000.json", lambda d: d.pop("weights")), "'weights'"),
    "manifest with a bad block": ("block_000.json",
                                  lambda t: _edit_json(t / "block_000.json", lambda d: d["block"].pop("lo")), "'lo'"),
    "weights missing": ("block_000.pt", lambda t: (t / "block_000.pt").unlink(), "does not exist"),
    "weights truncated": ("block_000.pt", lambda t: (t / "block_000.pt").write_bytes((t / "block_000.pt").read_bytes()[:999]),
                          "sha256"),
    "weights of another network": ("block_000.pt", _foreign_weights, "do not fit"),
}


def test_fake_nerf_loads(nerf):
    from icdc_ros.nerf.render import load_renderer

    r = load_renderer(nerf, TRAJ)
    assert list(r.models) == [0]
    d = r.render_depth(np.eye(4), PinholeCamera(8, 6, 5.0, 5.0, 3.5, 2.5))
    assert d.shape == (6, 8) and d.dtype == np.float32


@pytest.mark.parametrize("fault", list(NERF_FAULTS))
def test_broken_nerf_refused_naming_the_file(nerf, tmp_path, fault):
    from icdc_ros.nerf.render import load_renderer

    name, damage, match = NERF_FAULTS[fault]
    broken = tmp_path / "nerf"
    shutil.copytree(nerf, broken)
    damage(broken / TRAJ)
    refused(load_renderer, broken, TRAJ, match=match, names=broken / TRAJ / name)


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("bag") / TRAJ
    cam = PinholeCamera(16, 12, 10.0, 10.0, 7.5, 5.5)
    with bagio.BagWriter(path, {"icdc.trajectory": TRAJ}) as w:
        for i in range(3):
            s, fid = 1_000_000_000 * (i + 1), bagio.frame_id(TRAJ, "cam0")
            w.write(bagio.topic(TRAJ, "camera/image_raw"), bagio.IMAGE, s,
                    bagio.image_msg(np.full((12, 16), 10 * i, np.uint8), s, fid))
            w.write(bagio.topic(TRAJ, "camera/camera_info"), bagio.CAMERA_INFO, s, bagio.camera_info_msg(cam, s, fid))
            w.write(bagio.topic(TRAJ, "camera/pose"), bagio.POSE_STAMPED, s, bagio.pose_msg(np.eye(4), s))
    return path


@pytest.mark.parametrize("verb", ["render-depth", "eval-depth"])
def test_cli_broken_nerf_one_line_exit_2_nothing_written(nerf, bag, tmp_path, errors, verb):
    from icdc_ros.cli import main

    broken = tmp_path / "nerf"
    shutil.copytree(nerf, broken)
    (broken / TRAJ / "block_000.pt").unlink()
    out = tmp_path / "out"
    assert main([verb, "--nerf", str(broken), "--bag", str(bag), "--out", str(out)]) == 2
    recs = [r for r in errors.records if r.levelno >= logging.ERROR]
    assert len(recs) == 1 and "\n" not in recs[0].getMessage()
    assert str(broken / TRAJ / "block_000.pt") in recs[0].getMessage()
    assert not out.exists() and [p.name for p in tmp_path.iterdir()] == ["nerf"]


# --- map directories ---------------------------------------------------------------------------------

def test_map_without_model_or_features(tmp_path):
    from icdc_ros.localization.reference_map import load_map
    from icdc_ros.nerf.inputs import find_model, read_map_observations

    empty = tmp_path / "map"
    (empty / "joint").mkdir(parents=True)
    refused(find_model, empty, match="no COLMAP model", names=empty)            # icdc train-nerf --map
    refused(load_map, empty, match="no model/ and features.h5", names=empty)   # icdc localize, benchmark absolute
    model = empty / "joint" / "model"
    model.mkdir()
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        (model / f).write_bytes(b"\x07" * 5)                                   # truncated binaries
    refused(read_map_observations, model, match="cannot read the COLMAP model", names=model)
    with h5py.File(empty / "joint" / "features.h5", "w"):
        pass
    refused(load_map, empty, match="cannot read model/", names=empty / "joint")


def test_map_without_poses_txt(tmp_path, bag):
    from icdc_ros.benchmark.relative import load_benchmark_trajectories
    from icdc_ros.data.player import read_poses_txt

    (tmp_path / "joint").mkdir()
    refused(load_benchmark_trajectories, [bag], str(tmp_path / "joint"), match="no poses.txt", names=tmp_path / "joint")
    refused(read_poses_txt, tmp_path / "joint" / "poses.txt", match="does not exist", names=tmp_path / "joint")


# --- h5 files ----------------------------------------------------------------------------------------

def test_features_h5_missing_group_key_or_not_h5(tmp_path):
    from icdc_ros.features.h5io import list_names, read_features, read_matches, write_features, write_matches

    f = tmp_path / "features.h5"
    write_features(f, "T/cam0/1", {"keypoints": np.zeros((3, 2)), "descriptors": np.zeros((8, 3))})
    assert set(read_features(f, "T/cam0/1")) == {"keypoints", "descriptors"}
    refused(read_features, f, "T/cam0/2", match="holds no features for image 'T/cam0/2'", names=f)
    refused(read_features, f, "T/cam0/1", ("keypoints", "scores"), match="have no scores", names=f)
    refused(read_features, tmp_path / "absent.h5", "x", match="does not exist", names=tmp_path / "absent.h5")
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5 at all" * 10)
    for call in (lambda: read_features(junk, "x"), lambda: list_names(junk), lambda: read_matches(junk, "a", "b")):
        refused(call, match="not a readable HDF5 file", names=junk)
    cut = tmp_path / "cut.h5"
    cut.write_bytes(f.read_bytes()[:600])
    refused(read_features, cut, "T/cam0/1", names=cut)
    m = tmp_path / "matches.h5"
    write_matches(m, "a", "b", np.array([0, -1]), np.array([1.0, 0.0]))
    refused(read_matches, m, "a", "c", match="no matches for pair", names=m)


def test_map_features_without_descriptors(tmp_path, monkeypatch):
    """load_map names the image whose features lack descriptors (instead of a KeyError)."""
    from icdc_ros.localization import reference_map as rm

    d = tmp_path / "map"
    (d / "model").mkdir(parents=True)
    rm.write_features(d / "features.h5", "T/cam0/1", {"keypoints": np.zeros((3, 2))})
    (d / "report.json").write_text(json.dumps({"config": {"extractor": "sift"}}))

    class Img:
        name, camera_id = "T/cam0/1", 1

    class Rec:
        def __init__(self, _):
            self.images = {1: Img()}

    monkeypatch.setattr(rm.pycolmap, "Reconstruction", Rec)
    refused(rm.load_map, d, match="has no descriptors for image 'T/cam0/1'", names=d)
    (d / "report.json").write_text("{not json")
    refused(rm.load_map, d, match="report.json is not valid JSON", names=d)


def test_correspondence_dataset_without_manifest_or_with_a_broken_pair(tmp_path):
    from icdc_ros.correspondence.dataset import write_frame, write_pair
    from icdc_ros.features.dataset import CorrespondenceDataset

    refused(CorrespondenceDataset, [tmp_path], match="no manifest.jsonl", names=tmp_path)
    img = np.zeros((8, 8), np.uint8)
    for f in ("T/cam0/1", "T/cam0/2"):
        write_frame(tmp_path, f, img, np.eye(3), np.eye(4))
    e = write_pair(tmp_path, "T/cam0/1", "T/cam0/2", np.ones((4, 4)), True, "truth")
    ds = CorrespondenceDataset([tmp_path])
    assert ds.load(0) is not None
    (tmp_path / e["path"]).write_bytes((tmp_path / e["path"]).read_bytes()[:50])   # truncated pair file
    assert ds.load(0) is None and ds.skipped["broken_file"] == 1                # skipped and counted, no crash


# --- extractor weights -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> dict[str, Path]:
    from icdc_ros.features import silk
    from icdc_ros.features.r2d2 import R2D2Net

    d = tmp_path_factory.mktemp("weights")
    net = R2D2Net()
    torch.save({"extractor": "r2d2", "arch": dict(mchan=net.mchan, dim=net.dim), "state_dict": net.state_dict()},
               d / "r2d2.pt")
    s = silk.SiLKNet()
    torch.save({"extractor": silk.ARCHITECTURE, "silk_arch": silk.arch_dict(s), "state_dict": s.state_dict()},
               d / "silk.pt")
    for name in ("r2d2", "silk"):
        data = (d / f"{name}.pt").read_bytes()
        (d / f"{name}_cut.pt").write_bytes(data[: len(data) // 2])
    torch.save({"extractor": silk.ARCHITECTURE, "silk_arch": {"channels": [8, 8], "dim": 16},
                "state_dict": s.state_dict()}, d / "silk_other_arch.pt")
    torch.save({"state_dict": {"conv.weight": torch.zeros(3, 3)}}, d / "foreign.pt")
    return {p.stem: p for p in d.iterdir()}


def test_weights_truncated_or_of_another_architecture(weights):
    from icdc_ros.features.r2d2 import load_r2d2
    from icdc_ros.features.silk import load_silk

    assert load_r2d2(weights["r2d2"], "cpu") is not None and load_silk(weights["silk"], "cpu") is not None
    refused(load_r2d2, weights["r2d2_cut"], "cpu", match="cannot read R2D2 weights", names=weights["r2d2_cut"])
    refused(load_silk, weights["silk_cut"], "cpu", match="cannot read SiLK weights", names=weights["silk_cut"])
    refused(load_r2d2, weights["silk"], "cpu", match="holds a silk network", names=weights["silk"])
    refused(load_silk, weights["r2d2"], "cpu", match="not a silk network", names=weights["r2d2"])
    refused(load_r2d2, weights["foreign"], "cpu", match="does not fit", names=weights["foreign"])
    refused(load_silk, weights["silk_other_arch"], "cpu", match="does not fit SiLKNet", names=weights["silk_other_arch"])


def test_cli_reports_multiline_input_errors_and_named_os_errors_in_one_line(nerf, bag, tmp_path, errors, monkeypatch):
    from icdc_ros.cli import main
    from icdc_ros.nerf import render

    argv = ["render-depth", "--nerf", str(nerf), "--bag", str(bag), "--out", str(tmp_path / "out")]
    for exc, text in [(InputError("checkpoint x.pt does not fit:\n\tMissing key(s) a"), "checkpoint x.pt does not fit: Missing key(s) a"),
                      (PermissionError(13, "Permission denied", str(tmp_path / "f.npy")), f"{tmp_path / 'f.npy'}: Permission denied")]:
        errors.clear()
        monkeypatch.setattr(render, "run", lambda args, exc=exc: (_ for _ in ()).throw(exc))
        assert main(argv) == 2
        assert [r.getMessage() for r in errors.records] == [text]
    monkeypatch.setattr(render, "run", lambda args: (_ for _ in ()).throw(OSError("no file named")))
    with pytest.raises(OSError):   # an OSError naming no file is a bug, not bad input: it keeps its traceback
        main(argv)
