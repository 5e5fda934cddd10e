"""Correspondence sources (truth, depth:DIR, nerf, sparse map, homography), the twin on every source,
and the core's bad-input behaviour."""
from __future__ import annotations

import importlib.machinery
import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from icdc_ros.cli import main as icdc
from icdc_ros.correspondence import dense_correspondences
from icdc_ros.correspondence.generate import bag_frames
from icdc_ros.data.synth.domains import PRESETS
from icdc_ros.evaluation.correspondence_quality import score_matches, true_targets
from icdc_ros.correspondence.sources import (DenseDepthSource, FileAgree, FileDepth, HomographySource, NerfAgree,
                                             NerfDepth, SparseMapSource, agreeing, make_source, truth_depth)
from icdc_ros.features.dataset import CorrespondenceDataset
from icdc_ros.geometry.poses import invert
from icdc_ros.utils import InputError

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "P1" / "P1_dusk"
# the committed sample's truth depth keeps few mantissa bits: the strict oracle's 5 cm visibility tolerance grows
# to the rounding of I's and J's depth (each up to 2^-(bits+1) relative)
TRUTH_REL = 2.0 ** -PRESETS["sample_next"].depth_bits


@pytest.fixture(scope="module")
def frames():
    return list(bag_frames(BAG, "ground_truth/pose", "ground_truth/depth"))[:6]


def write_depth_dir(root: Path, frames, scale: int = 1) -> Path:
    for f in frames:
        d = f.depth[::scale, ::scale]
        cam = f.camera.scaled(1 / scale)
        path = root / f"{f.name}.npy"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, d)
        (path.parent / "intrinsics.json").write_text(json.dumps(dict(width=cam.width, height=cam.height, fx=cam.fx,
                                                                     fy=cam.fy, cx=cam.cx, cy=cam.cy)))
    return root


def test_depth_dir_equals_truth_and_rescales(frames, tmp_path):
    truth = DenseDepthSource("truth", truth_depth).correspond(frames[0], frames[2])
    files = DenseDepthSource("depth", FileDepth(write_depth_dir(tmp_path / "full", frames))).correspond(frames[0], frames[2])
    np.testing.assert_array_equal(files.matches, truth.matches)
    half = DenseDepthSource("depth", FileDepth(write_depth_dir(tmp_path / "half", frames, 2)))
    r = half.correspond(frames[0], frames[2])  # depth at half scale, matches in image pixels
    gt = true_targets(frames[0].depth, frames[2].depth, frames[0].camera.K, frames[2].camera.K,
                      frames[0].T_w_c, frames[2].T_w_c, TRUTH_REL)
    s = score_matches(r.matches, gt)
    assert r.matches[:, :2].max() > 0.75 * frames[0].camera.width and s["within_2px"] > 0.9
    missing = DenseDepthSource("depth", FileDepth(tmp_path / "full"))
    frames_b = type(frames[0])(**{**vars(frames[0]), "name": "P1_dusk/cam0/1"})
    assert missing.correspond(frames_b, frames[1]).reason.startswith("no depth")


def test_each_frame_is_rendered_once_for_all_its_pairs_within_the_cache(frames):
    """The source keeps the image-grid depth of the ``cache`` most recently used frames: a frame in several
    pairs costs one depth call (a render in the node), a frame with no depth too, and the oldest frame drops out."""
    calls = []

    def depth(frame):
        calls.append(frame.name)
        return None if frame is frames[3] else truth_depth(frame)

    src = DenseDepthSource("truth", depth, cache=3)
    first = src.correspond(frames[0], frames[1])
    again = src.correspond(frames[0], frames[2])
    assert calls == [frames[0].name, frames[1].name, frames[2].name] and len(first.matches) > 1000
    np.testing.assert_array_equal(again.matches, DenseDepthSource("truth", truth_depth).correspond(frames[0], frames[2]).matches)
    assert src.correspond(frames[3], frames[0]).reason == f"no depth for {frames[3].name}"
    assert src.correspond(frames[3], frames[2]).reason.startswith("no depth") and calls.count(frames[3].name) == 1
    # frames[3] was the fourth frame: it evicted the least recently used, frames[1], which is asked for again;
    # frames[2], used since, is not
    src.correspond(frames[1], frames[2])
    assert calls.count(frames[1].name) == 2 and calls.count(frames[2].name) == 1
    assert len(src._image_cache) == 3


def test_nerf_source_through_the_renderer_contract(frames):
    calls = []

    class Fake:
        def __init__(self, traj):
            self.traj = traj

        def render_depth(self, T_w_c, camera):
            calls.append((self.traj, camera.width))
            f = next(f for f in frames if np.allclose(f.T_w_c, T_w_c))
            return f.depth + 0.01  # a renderer with a 1 cm bias

    src = DenseDepthSource("nerf", NerfDepth(Path("/nowhere"), loader=lambda d, traj: Fake(traj)))
    r = src.correspond(frames[0], frames[2])
    W = frames[0].camera.width
    assert len(r.matches) > 1000 and calls == [("P1_dusk", W), ("P1_dusk", W)]
    assert np.abs(r.depth_err_m).max() <= 0.15


def build_sparse_map(map_dir: Path, frames, n_points: int = 400) -> dict:
    from icdc_ros.sfm.triangulate import build_reconstruction  # the maps engineer's model writer

    rng = np.random.default_rng(0)
    f0 = frames[0]
    ok = np.argwhere(np.isfinite(f0.depth) & (f0.depth < 60))
    pick = ok[rng.choice(len(ok), n_points, replace=False)]
    X = (f0.camera.unproject(pick[:, ::-1].astype(float), f0.depth[pick[:, 0], pick[:, 1]]) @ f0.T_w_c[:3, :3].T
         + f0.T_w_c[:3, 3])
    kps, tracks = [], [[] for _ in range(n_points)]
    for i, f in enumerate(frames):
        T = invert(f.T_w_c)
        uv, z = f.camera.project(X @ T[:3, :3].T + T[:3, 3])
        vis = (z > 0) & f.camera.in_image(np.nan_to_num(uv, nan=-9))
        d = np.full(n_points, np.nan)
        r, c = np.rint(uv[vis, 1]).astype(int), np.rint(uv[vis, 0]).astype(int)
        d[vis] = f.depth[r, c]
        vis &= np.abs(d - z) < 0.3  # seen (not occluded) in this frame
        kps.append(uv[vis])
        for k, p in enumerate(np.flatnonzero(vis)):
            tracks[p].append((i, k))
    keep = [k for k in range(n_points) if len(tracks[k]) >= 2]
    rec = build_reconstruction([f.name for f in frames], [f.camera for f in frames], [1] * len(frames),
                               np.stack([f.T_w_c for f in frames]), kps, X[keep], [np.array(tracks[k]) for k in keep])
    (map_dir / "joint").mkdir(parents=True)
    rec.write(str(map_dir / "joint"))
    return {"points": len(keep)}


def test_sparse_map_source_both_observed(frames, tmp_path):
    pytest.importorskip("pycolmap")
    info = build_sparse_map(tmp_path / "map", frames)
    src = make_source(f"sparse-both:{tmp_path / 'map'}")
    assert isinstance(src, SparseMapSource) and src.mode == "both" and src.name == "sparse-both"
    r = src.correspond(frames[0], frames[2])
    assert 20 < len(r.matches) <= info["points"]
    assert np.abs(r.loop_err_px).max() < 1e-3  # projections = observed keypoints (exact synthetic map)
    gt = true_targets(frames[0].depth, frames[2].depth, frames[0].camera.K, frames[2].camera.K,
                      frames[0].T_w_c, frames[2].T_w_c, TRUTH_REL)
    # the rest lie where the strict oracle (0.5 px / 5 cm) has no target: depth edges
    assert score_matches(r.matches, gt)["within_1px"] > 0.85
    other = type(frames[0])(**{**vars(frames[0]), "name": "P1_dusk/cam0/1"})
    assert "not in the sparse map" in src.correspond(other, frames[1]).reason


def test_homography_source_and_make_source(frames):
    r = HomographySource().correspond(frames[0], frames[0])
    cam = frames[0].camera
    assert r.matches.shape == (cam.width * cam.height, 4) and (r.matches[:, :2] == r.matches[:, 2:]).all()
    for bad in ("nerf", "depth:", "sparse", "sparse-both", "truth:x", "warpc"):
        with pytest.raises(InputError, match="--source"):
            make_source(bad)
    with pytest.raises(InputError, match="does not exist"):
        make_source("depth:/nonexistent/dir")


def test_twin_builds_a_dataset_for_every_source(frames, tmp_path, monkeypatch):
    depth_dir = tmp_path / "depth"
    all_frames = list(bag_frames(BAG, "camera/pose", "ground_truth/depth"))
    write_depth_dir(depth_dir, all_frames)
    build_sparse_map(tmp_path / "map", all_frames)
    fake = types.ModuleType("icdc_ros.nerf.render")  # the NeRF engineer's contract, faked with true depth
    fake.__spec__ = importlib.machinery.ModuleSpec("icdc_ros.nerf.render", None)
    by_pose = {f.T_w_c.tobytes(): f.depth for f in all_frames}
    fake.load_renderer = lambda nerf_dir, traj: types.SimpleNamespace(
        render_depth=lambda T, cam: by_pose.get(np.asarray(T, np.float64).tobytes()))
    monkeypatch.setitem(sys.modules, "icdc_ros.nerf.render", fake)
    counts = {}
    for spec in ("truth", f"depth:{depth_dir}", f"sparse:{tmp_path / 'map'}", f"sparse-both:{tmp_path / 'map'}",
                 "homography", "nerf:/x"):
        out = tmp_path / spec.split(":")[0] / "data"
        assert icdc(["correspondences", "--bags", str(BAG), "--source", spec, "--out", str(out),
                     "--ref-spacing-m", "12"]) == 0
        rep = json.loads((out / "report.json").read_text())
        counts[spec.split(":")[0]] = rep
        ds = CorrespondenceDataset([out])
        assert len(ds) == rep["pairs"]
        if rep["pairs"]:
            s = ds.load(0)
            assert s.source == spec.split(":")[0] and s.image_i.shape == (frames[0].camera.height, frames[0].camera.width)
    assert counts["truth"]["pairs"] > 10 and counts["depth"]["pairs"] == counts["truth"]["pairs"]
    assert counts["sparse"]["pairs"] >= counts["sparse-both"]["pairs"] > 0
    assert counts["homography"]["pairs"] == counts["truth"]["stream"]["references"]
    assert counts["nerf"]["pairs"] == counts["depth"]["pairs"]
    assert icdc(["correspondences", "--bags", str(BAG), "--source", "truth", "--out",
                 str(tmp_path / "truth" / "data")]) == 2  # exists: refused without --overwrite


# --- the core's bad input ----------------------------------------------------------------------------

def test_core_bad_input(frames):
    f0, f1 = frames[0], frames[1]
    K, D = f0.camera.K, f0.depth
    with pytest.raises(ValueError, match="depth_i.*uint16"):
        dense_correspondences(np.nan_to_num(D * 1000).astype(np.uint16), D, K, K, f0.T_w_c, f1.T_w_c)
    with pytest.raises(ValueError, match="depth_j.*H×W"):
        dense_correspondences(D, D[None], K, K, f0.T_w_c, f1.T_w_c)
    T_nan = f1.T_w_c.copy()
    T_nan[0, 3] = np.nan
    with pytest.raises(ValueError, match="T_w_j.*NaN"):
        dense_correspondences(D, D, K, K, f0.T_w_c, T_nan)
    with pytest.raises(ValueError, match="K_i"):
        dense_correspondences(D, D, np.zeros((3, 3)), K, f0.T_w_c, f1.T_w_c)
    with pytest.raises(ValueError, match="beta_m"):
        dense_correspondences(D, D, K, K, f0.T_w_c, f1.T_w_c, beta_m=-1)
    behind = f0.T_w_c.copy()
    behind[:3, :3] = behind[:3, :3] @ np.diag([-1.0, 1.0, -1.0])  # J looks backwards: no overlap
    r = dense_correspondences(D, D, K, K, f0.T_w_c, behind)
    assert r.stats["kept"] == 0 and len(r.matches) == 0 and "no overlap" in r.reason
    assert np.isnan(r.aflow).all()
    empty = dense_correspondences(np.full_like(D, np.nan), D, K, K, f0.T_w_c, f1.T_w_c)
    assert empty.reason == "no valid depth in depth_i"


def test_drop_depth_edges_removes_both_sides_of_a_step_and_sky_borders():
    from icdc_ros.correspondence.sources import drop_depth_edges

    D = np.full((6, 10), 10.0, np.float32)
    D[:, 5:] = 5.0                           # a step at column 5
    D[0, 0] = np.nan                         # an invalid (sky) pixel
    D[:, 8] *= 1.1                           # a 10 % slope change: not an edge at ratio 1.2
    out = drop_depth_edges(D, 1.2)
    assert out.dtype == D.dtype
    assert np.isnan(out[:, 4:6]).all()                              # both sides of the step
    assert np.isnan(out[:2, :2]).all() and np.isfinite(out[2:, :2]).all()   # the sky pixel's neighbours
    assert np.isfinite(out[:, 2:4]).all() and np.isfinite(out[:, 6:]).all()
    assert np.isnan(drop_depth_edges(D, 1.05)[:, 7:10]).all()      # 10 % is an edge at 1.05
    assert drop_depth_edges(D, None) is D


def test_agreeing_counts_the_others_within_tolerance():
    d = np.array([[1.0, 2.0, 10.0, np.nan]], np.float32)
    a = np.array([[1.1, 2.1, 10.4, 3.0]], np.float32)
    b = np.array([[np.nan, 1.9, 12.0, 3.0]], np.float32)
    keep = lambda *args, **kw: np.isfinite(agreeing(d, *args, **kw))[0].tolist()  # noqa: E731
    assert keep([a, b], 0.15) == [True, True, False, False]
    assert keep([b], 0.15) == [False, True, False, False]
    assert keep([a, b], 0.15, need=2) == [False, True, False, False]
    assert keep([a], 0.15, rel=0.05) == [True, True, True, False]     # 5 % of 10 m = 0.5 m > 0.4 m
    assert keep([], 0.15) == [False] * 4                                # unchecked depth never passes as checked
    np.testing.assert_array_equal(agreeing(d, [a], 0.15)[0, :2], d[0, :2])   # kept pixels keep their own depth
    with pytest.raises(InputError, match="does not match"):
        agreeing(d, [a[:, :2]], 0.15)


def test_agreement_with_other_nerfs_filters_both_frames(frames, tmp_path):
    """NerfAgree renders the frame with every other trajectory's blocks of the place (never its own); the source
    keeps only pixels that enough of them confirm, in I and in J."""
    for t in ("P1_dusk", "P1_snow", "P1_sunny"):
        (tmp_path / "nerf" / t).mkdir(parents=True)
        (tmp_path / "nerf" / t / "blocks.json").write_text("{}")
    calls = []
    W = frames[0].camera.width

    class Fake:
        def __init__(self, traj):
            self.traj = traj

        def render_depth(self, T_w_c, camera):
            calls.append(self.traj)
            d = next(f for f in frames if np.allclose(f.T_w_c, T_w_c)).depth.copy()
            if self.traj == "P1_snow":       # agrees on the right half of the image only
                d[:, : W // 2] += 1.0
            elif self.traj == "P1_sunny":    # covers nothing
                d[:] = np.nan
            return d

    agree = NerfAgree(tmp_path / "nerf", loader=lambda d, traj: Fake(traj))
    plain = DenseDepthSource("truth", truth_depth).correspond(frames[0], frames[2])
    src = DenseDepthSource("truth", truth_depth, agree=agree)
    r = src.correspond(frames[0], frames[2])
    assert sorted(set(calls)) == ["P1_snow", "P1_sunny"] and len(calls) == 4   # two frames × two other NeRFs
    assert 100 < len(r.matches) < len(plain.matches)
    assert r.matches[:, 0].min() >= W // 2 - 1 and r.matches[:, 2].min() >= W // 2 - 1   # I and J filtered
    kept = {tuple(m) for m in plain.matches.round(3)}
    assert all(tuple(m) in kept for m in r.matches.round(3))   # a filter: no match moves
    assert len(DenseDepthSource("truth", truth_depth, agree=agree, agree_need=2).correspond(frames[0], frames[2]).matches) == 0
    with pytest.raises(InputError, match="no trajectory's blocks"):
        NerfAgree(tmp_path)


def test_file_agreement_and_the_cli_flag(frames, tmp_path):
    """depth-by:DIR (icdc render-depth --nerf-traj's layout): the frame's own trajectory folder is ignored; an
    exact other view keeps every match; --agree applies to rendered depth only."""
    write_depth_dir(tmp_path / "by" / "P1_snow", frames)
    bad = [type(f)(**{**vars(f), "depth": f.depth + 3.0}) for f in frames]
    write_depth_dir(tmp_path / "by" / "P1_dusk", bad)   # the frames' own trajectory: must not count
    agree = FileAgree(tmp_path / "by")
    assert [len(agree(f)) for f in frames[:2]] == [1, 1]
    depth = FileDepth(write_depth_dir(tmp_path / "own", frames))
    plain = DenseDepthSource("depth", depth).correspond(frames[0], frames[2])
    same = DenseDepthSource("depth", depth, agree=agree).correspond(frames[0], frames[2])
    np.testing.assert_array_equal(same.matches, plain.matches)
    off = FileAgree(tmp_path / "none") if (tmp_path / "none").mkdir() is None else None
    assert len(DenseDepthSource("depth", depth, agree=off).correspond(frames[0], frames[2]).matches) == 0
    src = make_source(f"depth:{tmp_path / 'own'}", agree=f"depth-by:{tmp_path / 'by'}", agree_m=0.3)
    assert src.agree is not None and src.agree_m == 0.3
    with pytest.raises(InputError, match="applies to rendered depth"):
        make_source("truth", agree=f"depth-by:{tmp_path / 'by'}")
    with pytest.raises(InputError, match="expected one of"):
        make_source(f"depth:{tmp_path / 'own'}", agree="bogus:x")
    assert icdc(["correspondences", "--bags", str(BAG), "--source", "truth", "--out", str(tmp_path / "cli"),
                 "--agree", f"depth-by:{tmp_path / 'by'}"]) == 2
    assert not (tmp_path / "cli").exists()
