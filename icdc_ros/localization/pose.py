"""Absolute pose of a query image from 2D–3D matches: pycolmap LO-RANSAC PnP + non-linear refinement,
and the 6×6 covariance of the solution.

2D–3D matches: the query's keypoints are matched (``features.matching``, mutual NN) with each
retrieved map image; a match to a map keypoint that has a 3D point gives one correspondence (as
hloc's ``localize_sfm``: all of them, a 3D point may appear more than once).

Covariance (ROS ``PoseWithCovariance`` order x y z rotX rotY rotZ): the pose is parameterised as the
camera centre ``c`` (world, m) and a rotation ``φ`` about the fixed world axes, ``R_w_c = Exp(φ)
R̂_w_c`` (rad). With J the Jacobian of the inlier reprojection residuals with respect to (c, φ) at
the refined pose and σ̂² = Σ‖r‖² / (2n − 6) the residual variance, Σ = σ̂² (JᵀJ)⁻¹ (Gauss–Newton).
pycolmap's ``return_covariance`` gives the cam_from_world covariance assuming σ = 1 px in its own
tangent convention; our own J keeps the convention explicit and scales by the observed noise
(test_localization checks it against a Monte-Carlo estimate).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import pycolmap

from icdc_ros.features.matching import match_numpy
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import invert, make_pose
from icdc_ros.localization.reference_map import ReferenceMap


@dataclass
class PoseConfig:
    min_inliers: int = 12          # below: a failure, not a pose
    max_error_px: float = 8.0      # RANSAC inlier threshold (hloc's localize_sfm default: 12)
    ratio: float | None = None     # matcher ratio test (off: MNN only, as the benchmark)
    seed: int = 0                  # RANSAC seed (deterministic: node and twin agree)


@dataclass
class PoseResult:
    ok: bool
    reason: str
    T_w_c: np.ndarray | None = None
    covariance: np.ndarray | None = None   # 6×6, x y z rotX rotY rotZ
    num_matches: int = 0
    num_inliers: int = 0
    retrieved: list[int] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)


def matches_2d3d(query_desc: np.ndarray, query_kps: np.ndarray, m: ReferenceMap, retrieved, ratio=None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(M×2 query pixels, M×3 world points) through the retrieved map images."""
    uv, X = [], []
    for i in retrieved:
        ids = m.point_ids[i]
        if not (ids >= 0).any() or query_desc.shape[1] == 0:
            continue
        has3d = np.flatnonzero(ids >= 0)
        m0, _ = match_numpy(query_desc, m.descriptors[i][:, has3d], ratio=ratio)
        q = np.flatnonzero(m0 >= 0)
        uv.append(query_kps[q])
        X.append(m.points[ids[has3d[m0[q]]]])
    if not uv:
        return np.zeros((0, 2)), np.zeros((0, 3))
    return np.concatenate(uv).astype(np.float64), np.concatenate(X).astype(np.float64)


def pose_covariance(T_w_c: np.ndarray, cam: PinholeCamera, uv: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Σ = σ̂² (JᵀJ)⁻¹ over (c, φ) (see the module docstring); inputs are the inliers."""
    R_wc, c = T_w_c[:3, :3], T_w_c[:3, 3]
    d = X - c                                   # world offset
    Xc = d @ R_wc                               # camera frame, R_wcᵀ d
    x, y, z = Xc.T
    proj = np.stack([cam.fx * x / z + cam.cx, cam.fy * y / z + cam.cy], -1)
    r = (proj - uv).ravel()
    dpi = np.zeros((len(X), 2, 3))
    dpi[:, 0, 0], dpi[:, 0, 2] = cam.fx / z, -cam.fx * x / z ** 2
    dpi[:, 1, 1], dpi[:, 1, 2] = cam.fy / z, -cam.fy * y / z ** 2
    skew = np.zeros((len(X), 3, 3))             # [d]×
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -d[:, 2], d[:, 1], -d[:, 0]
    skew -= np.swapaxes(skew, 1, 2)
    dXc_dphi = np.einsum("ji,njk->nik", R_wc, skew)   # R_wcᵀ [d]×
    dXc_dc = -R_wc.T
    J = np.concatenate([dpi @ dXc_dc, dpi @ dXc_dphi], axis=2).reshape(-1, 6)
    dof = max(len(r) - 6, 1)
    sigma2 = float(r @ r) / dof
    return sigma2 * np.linalg.pinv(J.T @ J)


def estimate_pose(uv: np.ndarray, X: np.ndarray, cam: PinholeCamera, cfg: PoseConfig) -> PoseResult:
    """PnP + LO-RANSAC + refinement (pycolmap) on M 2D–3D matches (our pixel convention)."""
    n = len(uv)
    if n < max(cfg.min_inliers, 4):
        return PoseResult(False, f"{n} 2D-3D matches, fewer than min_inliers {cfg.min_inliers}", num_matches=n)
    camera = pycolmap.Camera(model="PINHOLE", width=cam.width, height=cam.height,
                             params=[cam.fx, cam.fy, cam.cx + 0.5, cam.cy + 0.5])
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = cfg.max_error_px
    est.ransac.random_seed = cfg.seed
    res = pycolmap.estimate_and_refine_absolute_pose(uv + 0.5, X, camera, est, pycolmap.AbsolutePoseRefinementOptions())
    if res is None:
        return PoseResult(False, "PnP RANSAC found no pose", num_matches=n)
    inl = np.asarray(res["inlier_mask"], bool)
    cfw = res["cam_from_world"]
    T = invert(make_pose(cfw.rotation.matrix(), np.asarray(cfw.translation)))
    if inl.sum() < cfg.min_inliers:
        return PoseResult(False, f"{int(inl.sum())} inliers, fewer than min_inliers {cfg.min_inliers}", T,
                          num_matches=n, num_inliers=int(inl.sum()))
    return PoseResult(True, "", T, pose_covariance(T, cam, uv[inl], X[inl]), n, int(inl.sum()))


def localize_features(feats: dict, cam: PinholeCamera, m: ReferenceMap, retrieved, cfg: PoseConfig) -> PoseResult:
    """Match through ``retrieved`` map images, then ``estimate_pose``; timings in ``timings_s``."""
    t0 = time.perf_counter()
    uv, X = matches_2d3d(feats["descriptors"], feats["keypoints"], m, retrieved, cfg.ratio)
    t1 = time.perf_counter()
    res = estimate_pose(uv, X, cam, cfg)
    res.timings_s.update(matching=t1 - t0, pnp=time.perf_counter() - t1)
    res.retrieved = [int(i) for i in retrieved]
    return res
