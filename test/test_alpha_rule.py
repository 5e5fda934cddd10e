"""The α rule: the loop test's α counts full-resolution image pixels whatever the depth's render scale
(depth at another scale is upsampled to the image before the tests), and density is kept matches ÷ the
image's pixels."""
from __future__ import annotations

import numpy as np
import pytest

from icdc_ros.correspondence.dense import dense_correspondences
from icdc_ros.correspondence.sources import DenseDepthSource, Frame, truth_depth, upsample_depth
from icdc_ros.evaluation.correspondence_quality import quality_table
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import make_pose

CAM = PinholeCamera(320, 160, 200.0, 200.0, 159.5, 79.5)
Z, BASELINE = 4.0, 2.0   # a fronto-parallel wall 4 m ahead, J 2 m to the right of I


def loop_px(delta: float) -> float:
    """Loop error (full-resolution px) when J's depth is the wall's + delta: f·b·δ / (Z (Z + δ))."""
    return CAM.fx * BASELINE * delta / (Z * (Z + delta))


def frames(delta: float, scale: float) -> tuple[Frame, Frame]:
    """I and J with depth rendered at ``scale`` (I's true, J's offset by ``delta``), the wall exact at any scale."""
    dc = CAM.scaled(scale)
    Ti, Tj = make_pose(np.eye(3), [0.0, 0, 0]), make_pose(np.eye(3), [BASELINE, 0, 0])
    img = np.zeros((CAM.height, CAM.width), np.uint8)
    fi = Frame("W/cam0/1", Ti, CAM, img, np.full((dc.height, dc.width), Z, np.float32), dc)
    fj = Frame("W/cam0/2", Tj, CAM, img, np.full((dc.height, dc.width), Z + delta, np.float32), dc)
    return fi, fj


@pytest.mark.parametrize("scale", [0.25, 0.5, 1.0])
def test_alpha_counts_full_resolution_pixels(scale):
    src = DenseDepthSource("depth", truth_depth)  # α = 2 px, β = 0.15 m
    near, far = 0.05, 0.12                       # both pass the depth test (≤ β)
    assert 1.0 <= loop_px(near) <= 1.5 and 2.8 <= loop_px(far) <= 3.2
    r = src.correspond(*frames(near, scale))
    assert len(r.matches) > 0.5 * CAM.width * CAM.height  # kept: ≈ 1.2 full-res px < α
    np.testing.assert_allclose(r.loop_err_px, loop_px(near), atol=0.02)
    np.testing.assert_allclose(r.depth_err_m, near, atol=1e-4)
    assert r.stats["pixels"] == CAM.width * CAM.height    # density's denominator: the image's pixels
    assert r.valid_ratio == len(r.matches) / (CAM.width * CAM.height)
    assert (r.matches[:, :2] == np.rint(r.matches[:, :2])).all() and r.matches[:, 0].max() > CAM.width - 3
    np.testing.assert_allclose(r.matches[:, 2] - r.matches[:, 0], -CAM.fx * BASELINE / Z, atol=1e-3)
    gone = DenseDepthSource("depth", truth_depth).correspond(*frames(far, scale))  # (a fresh depth cache)
    # ≈ 2.9 full-res px > α: dropped at every render scale
    assert len(gone.matches) == 0 and gone.stats["loop_rejected"] > 0 and gone.stats["depth_rejected"] == 0


def test_alpha_in_render_pixels_would_keep_the_far_offset():
    """What the rule guards against: at scale 0.25 the 2.9 px loop error is 0.73 render px, under α = 2."""
    fi, fj = frames(0.12, 0.25)
    r = dense_correspondences(fi.depth, fj.depth, fi.depth_camera.K, fj.depth_camera.K, fi.T_w_c, fj.T_w_c)
    assert len(r.matches) > 0 and np.allclose(r.loop_err_px, loop_px(0.12) / 4, atol=0.01)


def test_upsample_depth_bilinear_nan_aware_and_aligned():
    dc = CAM.scaled(0.25)
    # a plane whose depth is linear in the pixel: bilinear upsampling is exact away from the clamped border
    xs = np.arange(dc.width, dtype=np.float32)
    D = np.tile(10.0 + 0.1 * xs, (dc.height, 1)).astype(np.float32)
    D[5, 7] = np.nan
    U = upsample_depth(D, dc, CAM)
    assert U.shape == (CAM.height, CAM.width) and U.dtype == np.float32
    x_full = np.arange(CAM.width)
    x_render = (x_full + 0.5) * 0.25 - 0.5
    inner = (x_render >= 0) & (x_render <= dc.width - 1)
    row = 2 * 4 + 1   # far from the hole
    np.testing.assert_allclose(U[row, inner], 10.0 + 0.1 * x_render[inner], atol=1e-5)
    np.testing.assert_allclose(U[row, ~inner & (x_render < 0)], 10.0, atol=1e-6)   # clamped border
    hole = (np.argwhere(np.isnan(U)) + 0.5) * 0.25 - 0.5   # in render pixels
    # exactly the full-res pixels whose bilinear footprint touches the invalid render pixel (5, 7)
    assert len(hole) == 64 and (np.abs(hole - [5, 7]) < 1).all()
    assert upsample_depth(D, dc, dc) is D


def test_quality_table_scores_in_full_resolution_pixels():
    """precision within 2 full-res px; density = kept ÷ the image's pixels; the oracle at full resolution
    (true depth at full scale) even when the source's depth is a quarter-scale render."""
    fi, fj = frames(0.0, 0.25)
    wall = np.full((CAM.height, CAM.width), Z, np.float32)
    pairs = [tuple(Frame(f.name, f.T_w_c, f.camera, f.image, wall) for f in (fi, fj))]  # true depth, full res
    quarter = {f.name: (g.depth, g.depth_camera) for f, g in zip(pairs[0], (fi, fj))}
    rows = quality_table(pairs, {"quarter": lambda a, b: DenseDepthSource("q", lambda f: quarter[f.name], a, b)})
    r = rows[0]
    assert r["precision"] == r["within_2px"] > 0.99
    overlap = (CAM.width - CAM.fx * BASELINE / Z) * CAM.height   # I's pixels that land in J
    assert abs(r["oracle_density"] - overlap / (CAM.width * CAM.height)) < 0.02
    assert abs(r["density"] - r["oracle_density"]) < 0.02 and 0.95 < r["rel_density"] <= 1.01
