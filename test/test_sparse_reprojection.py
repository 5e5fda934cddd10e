"""The sparse baseline as the paper's (``sparse:MAP_DIR``: the map keypoints of I with their map depth
reprojected into J) against the both-observed variant (``sparse-both:MAP_DIR``), on a tiny generated place."""
from __future__ import annotations

import numpy as np
import pytest

from icdc_ros.correspondence.generate import bag_frames
from icdc_ros.correspondence.sources import SparseMapSource, make_source
from icdc_ros.evaluation.correspondence_quality import true_targets
from icdc_ros.geometry.poses import invert
from test_correspondence_sources import build_sparse_map

pytest.importorskip("pycolmap")


@pytest.fixture(scope="module")
def place(synth_test_dir, tmp_path_factory):
    """Frames of both trajectories of the test preset (truth poses and depth) and a map built from the truth:
    points picked in the first frame, observed in every frame that sees them unoccluded."""
    bags = sorted((synth_test_dir / "bags" / "P1").iterdir())
    frames = [f for b in bags for f in bag_frames(b, "ground_truth/pose", "ground_truth/depth")]
    map_dir = tmp_path_factory.mktemp("sparse") / "map"
    build_sparse_map(map_dir, frames, n_points=400)
    return frames, map_dir


def _pairs(frames):
    by = {}
    for f in frames:
        by.setdefault(f.traj, []).append(f)
    a, b = sorted(by)
    return [(by[a][0], by[a][k]) for k in (1, 2, 3)] + [(by[a][0], by[b][k]) for k in (0, 1, 2)]


def test_specs_and_modes(place):
    frames, map_dir = place
    src = make_source(f"sparse:{map_dir}")
    assert isinstance(src, SparseMapSource) and src.mode == "reproject" and src.name == "sparse"
    both = make_source(f"sparse-both:{map_dir}")
    assert both.mode == "both" and both.name == "sparse-both"
    with pytest.raises(ValueError, match="mode"):
        SparseMapSource(map_dir, "all")


def test_reprojection_keeps_more_in_view_and_in_front(place):
    frames, map_dir = place
    rep, both = SparseMapSource(map_dir), SparseMapSource(map_dir, "both")
    more = 0
    for fi, fj in _pairs(frames):
        r, b = rep.correspond(fi, fj), both.correspond(fi, fj)
        assert len(r.matches) >= len(b.matches) > 0, (fi.name, fj.name)
        more += len(r.matches) > len(b.matches)
        # every reprojection lands in J's image, in front of J
        assert fj.camera.in_image(r.matches[:, 2:]).all()
        # the map point behind each match (the observation of I at that keypoint) is in front of J and projects there
        _, xy, X = rep.obs[fi.name]
        k = np.argmin(np.linalg.norm(xy[None] - r.matches[:, None, :2], axis=2), axis=1)
        assert np.linalg.norm(xy[k] - r.matches[:, :2], axis=1).max() < 1e-3
        Tj = invert(fj.T_w_c)
        uv, z = fj.camera.project(X[k] @ Tj[:3, :3].T + Tj[:3, 3])
        assert (z > 0).all() and np.abs(uv - r.matches[:, 2:]).max() < 1e-2
        assert r.stats["pixels"] == fi.camera.width * fi.camera.height and np.isnan(r.depth_err_m).all()
        assert np.abs(r.loop_err_px).max() < 1e-3  # an exact map: the map points project onto their keypoints
    assert more >= 3  # keypoints of I that J does not observe (occluded or not triangulated there) are added


def test_reprojections_match_the_truth_with_true_poses_and_depth(place):
    frames, map_dir = place
    src = SparseMapSource(map_dir)
    errs = []
    for fi, fj in _pairs(frames):
        r = src.correspond(fi, fj)
        gt = true_targets(fi.depth, fj.depth, fi.camera.K, fj.camera.K, fi.T_w_c, fj.T_w_c)
        xi, yi = np.rint(r.matches[:, 0]).astype(int), np.rint(r.matches[:, 1]).astype(int)
        t = gt[yi, xi]
        seen = np.isfinite(t).all(1)  # where the truth has a target (not occluded in J)
        assert seen.mean() > 0.5
        errs.append(np.linalg.norm(t[seen] - r.matches[seen, 2:], axis=1))
    e = np.concatenate(errs)
    # the keypoint's own sub-pixel position vs the truth at its pixel centre: within a few px
    assert np.median(e) < 1.0 and (e <= 3.0).mean() > 0.95


def test_a_view_facing_away_gets_no_match(place):
    frames, map_dir = place
    fi = frames[0]
    away = type(fi)(**{**vars(fi), "name": frames[2].name,
                       "T_w_c": fi.T_w_c @ np.diag([-1.0, 1.0, -1.0, 1.0])})  # same centre, looking backwards
    r = SparseMapSource(map_dir).correspond(fi, away)
    assert len(r.matches) == 0 and r.reason == "no map keypoint of I reprojects into J"
    assert r.matches.shape == (0, 4)
    assert "not in the sparse map" in SparseMapSource(map_dir).correspond(
        type(fi)(**{**vars(fi), "name": "P1_sunny/cam0/1"}), fi).reason
