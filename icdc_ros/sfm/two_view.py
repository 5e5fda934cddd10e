"""Calibrated relative pose from 2D-2D matches: poselib, pycolmap or OpenCV USAC behind one call.

Keypoints are in our pixel convention (centres at integers); ``K0``/``K1`` are the matching
intrinsics. The result (R, t) maps camera-0 points into camera 1: x₁ = R x₀ + t (= ``T_1_0`` of
``geometry.relative_pose``), t of unit norm. A failed estimate (too few matches, no model) has
``ok = False`` and a ``reason``; callers count it as 180° (docs/design.md §6). ``threshold_px`` is the
Sampson/epipolar inlier threshold in pixels. Every estimator is seeded.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

ESTIMATORS = ("poselib", "pycolmap", "opencv")
MIN_MATCHES = 8


@dataclass
class TwoViewResult:
    ok: bool
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    reason: str = ""

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def _fail(n: int, reason: str) -> TwoViewResult:
    return TwoViewResult(False, inliers=np.zeros(n, bool), reason=reason)


def _cam_dict(K: np.ndarray, wh: tuple[int, int]) -> dict:
    return {"model": "PINHOLE", "width": int(wh[0]), "height": int(wh[1]),
            "params": [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]}  # COLMAP/poselib centres at +0.5


def estimate_relative_pose(kp0: np.ndarray, kp1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                           method: str = "poselib", threshold_px: float = 1.0, seed: int = 0,
                           image_sizes: tuple[tuple[int, int], tuple[int, int]] | None = None) -> TwoViewResult:
    kp0, kp1 = np.asarray(kp0, np.float64).reshape(-1, 2), np.asarray(kp1, np.float64).reshape(-1, 2)
    K0, K1 = np.asarray(K0, np.float64), np.asarray(K1, np.float64)
    n = len(kp0)
    if n < MIN_MATCHES:
        return _fail(n, f"only {n} matches (< {MIN_MATCHES})")
    if np.ptp(kp0, axis=0).max() < 1e-6 or np.ptp(kp1, axis=0).max() < 1e-6:
        return _fail(n, "degenerate matches (all keypoints at one place)")
    sizes = image_sizes or tuple((int(2 * K[0, 2] + 1), int(2 * K[1, 2] + 1)) for K in (K0, K1))
    if method == "poselib":
        import poselib
        pose, info = poselib.estimate_relative_pose(
            kp0 + 0.5, kp1 + 0.5, _cam_dict(K0, sizes[0]), _cam_dict(K1, sizes[1]),
            {"max_epipolar_error": threshold_px, "seed": int(seed) & 0xFFFFFFFF}, {})
        inl = np.asarray(info.get("inliers", []), bool)
        if len(inl) != n or inl.sum() < 5:
            return _fail(n, "poselib found no model")
        R, t = np.asarray(pose.R), np.asarray(pose.t)
    elif method == "pycolmap":
        import pycolmap
        cams = [pycolmap.Camera(model="PINHOLE", width=s[0], height=s[1],
                                params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]) for K, s in zip((K0, K1), sizes)]
        opts = pycolmap.TwoViewGeometryOptions(compute_relative_pose=True)
        opts.ransac.max_error = threshold_px
        opts.ransac.random_seed = int(seed)
        geo = pycolmap.estimate_calibrated_two_view_geometry(
            cams[0], kp0 + 0.5, cams[1], kp1 + 0.5, np.stack([np.arange(n)] * 2, -1).astype(np.uint32), opts)
        im = np.asarray(geo.inlier_matches)
        if len(im) < 5 or str(geo.config).endswith(("UNDEFINED", "DEGENERATE", "PLANAR_OR_PANORAMIC", "PANORAMIC")):
            return _fail(n, f"pycolmap: {str(geo.config).split('.')[-1]}")
        inl = np.zeros(n, bool)
        inl[im[:, 0]] = True
        R, t = geo.cam2_from_cam1.rotation.matrix(), np.asarray(geo.cam2_from_cam1.translation)
    elif method == "opencv":
        p0 = cv2.undistortPoints(kp0[:, None], K0, None).reshape(-1, 2)
        p1 = cv2.undistortPoints(kp1[:, None], K1, None).reshape(-1, 2)
        f = 0.5 * (K0[0, 0] + K1[0, 0])
        cv2.setRNGSeed(int(seed))
        E, mask = cv2.findEssentialMat(p0, p1, np.eye(3), method=cv2.USAC_ACCURATE, prob=0.9999,
                                       threshold=threshold_px / f)
        if E is None or E.shape != (3, 3):
            return _fail(n, "OpenCV found no essential matrix")
        _, R, t, mask2 = cv2.recoverPose(E, p0, p1, np.eye(3), mask=mask.copy())
        inl = mask2.ravel() > 0
        if inl.sum() < 5:
            return _fail(n, "OpenCV: too few inliers in front of both cameras")
        t = t.ravel()
    else:
        raise ValueError(f"unknown estimator {method!r}; known: {', '.join(ESTIMATORS)}")
    norm = np.linalg.norm(t)
    if not np.isfinite(norm) or norm < 1e-12:
        return _fail(n, "estimate has no translation")
    return TwoViewResult(True, np.asarray(R, np.float64), np.asarray(t, np.float64) / norm, inl)
