"""Dense stereo depth as NeRF supervision: OpenCV semi-global matching on the rectified cam0/cam1 pairs of a
stereo trajectory, sampled into extra depth rays for ``icdc train-nerf`` (``NerfConfig.stereo_points_per_frame``).

The sparse map gives few points per frame, and many of them are far off (road matches along their
epipolar lines under forward motion, ``bench/RESULTS_correspondences.md``); SGBM gives depth at a large
share of the pixels within its disparity floor. Its error grows as z² (σ_z = z² σ_d / (f B)), so each stereo point
carries its own prior width, and pixels below ``stereo_min_disparity_px`` (far, where one disparity step is
metres) are not used. The paper trains on both 4Seasons cameras; this is the dense form of that.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from icdc_ros.geometry.poses import invert
from icdc_ros.utils import InputError, logger

ROTATION_TOL_DEG = 0.5      # cam1 must be cam0 shifted along its x axis (a rectified pair)
OFFAXIS_TOL = 0.02          # |t_y|, |t_z| ≤ 2 % of the baseline


def rig_baseline(T_w_0: np.ndarray, T_w_1: np.ndarray) -> float:
    """Baseline (m) of a rectified pair: cam1 = cam0 translated by +B along cam0's x axis, same rotation.
    Raises InputError for any other rig (SGBM needs rectified images)."""
    T_0_1 = invert(T_w_0) @ T_w_1
    ang = math.degrees(math.acos(np.clip((np.trace(T_0_1[:3, :3]) - 1) / 2, -1.0, 1.0)))
    t = T_0_1[:3, 3]
    B = float(t[0])
    if ang > ROTATION_TOL_DEG or B <= 0 or max(abs(t[1]), abs(t[2])) > OFFAXIS_TOL * B:
        raise InputError(f"stereo depth needs a rectified pair (cam1 = cam0 + B·x): cam1 is rotated {ang:.2f}° "
                         f"and offset by {np.round(t, 3).tolist()} m from cam0")
    return B


# The filtered matcher (``sgbm_depth(filtered=True)``): on dark, noisy images (dusk, night) plain SGBM matches
# sensor noise on weakly textured surfaces and accepts disparities a pixel or more off. A light Gaussian
# pre-blur lifts the texture over the noise, a stricter uniqueness margin and larger blocks reject ambiguous
# minima, a sub-pixel left-right check (a second SGBM pass from the right image) drops occlusions and noise
# matches, and a local disparity-spread test drops the ragged patches noise leaves. Measured per domain in
# bench/RESULTS_stereo.md (bench/bench_stereo_quality.py).
DENOISE_SIGMA_PX = 1.0      # Gaussian pre-blur of both images
FILTERED_BLOCK = 7
FILTERED_UNIQUENESS = 15
LR_CHECK_PX = 0.5           # |d_left(x) − d_right(x − d_left(x))| ≤ this
LOCAL_STD_PX = 0.5          # std of the valid disparities in a 5×5 window ≤ this
LOCAL_WINDOW = 5


def _matcher(n_disp: int, block: int, uniqueness: int):
    return cv2.StereoSGBM_create(minDisparity=0, numDisparities=n_disp, blockSize=block, P1=8 * block ** 2,
                                 P2=32 * block ** 2, uniquenessRatio=uniqueness, speckleWindowSize=50,
                                 speckleRange=1, disp12MaxDiff=1, mode=cv2.STEREO_SGBM_MODE_HH)


def left_right_consistent(d_left: np.ndarray, d_right: np.ndarray, tol_px: float) -> np.ndarray:
    """Mask of the left pixels whose disparity d lands (x − d, rounded) on a right pixel of disparity within
    ``tol_px`` of d (``d_right`` indexed by right-image pixels)."""
    W = d_left.shape[1]
    xr = np.arange(W, dtype=np.float32)[None, :] - d_left
    at = np.take_along_axis(d_right, np.clip(np.rint(xr), 0, W - 1).astype(np.int64), 1)
    return (xr >= 0) & (np.abs(at - d_left) <= tol_px)


def smooth_disparity(d: np.ndarray, ok: np.ndarray, max_std_px: float, window: int = LOCAL_WINDOW) -> np.ndarray:
    """Mask of ``ok`` pixels whose ``window``² neighbourhood's valid disparities spread by ≤ ``max_std_px``
    (std) and fill at least half of it: surfaces are locally smooth in disparity, noise matches are not."""
    w = ok.astype(np.float32)
    v = np.where(ok, d, 0).astype(np.float32)
    k = (window, window)
    n = cv2.blur(w, k)
    mu = cv2.blur(v, k) / np.maximum(n, 1e-6)
    var = cv2.blur(v * v, k) / np.maximum(n, 1e-6) - mu * mu
    return ok & (n >= 0.5) & (np.sqrt(np.maximum(var, 0.0)) <= max_std_px)


def sgbm_depth(left: np.ndarray, right: np.ndarray, fx: float, baseline_m: float,
               min_disparity_px: float = 3.0, block: int | None = None, filtered: bool = True) -> np.ndarray:
    """z-depth (H×W float32, NaN invalid) of the left image from a rectified pair by semi-global matching
    (full 8-path mode, OpenCV's 1 px left-right check, speckle filter); disparities below
    ``min_disparity_px`` are invalid. The disparity range covers depths down to ~1.5 m. ``filtered`` (the
    default) adds the dark-image filters of the module comment above (7×7 blocks); without it, plain
    SGBM on 5×5 blocks."""
    gray = [x if x.ndim == 2 else cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (left, right)]
    if gray[0].shape != gray[1].shape:
        raise InputError(f"stereo pair of different sizes: {gray[0].shape} vs {gray[1].shape}")
    n_disp = 16 * max(1, math.ceil(fx * baseline_m / 1.5 / 16))
    if not filtered:
        d = _matcher(n_disp, block or 5, 10).compute(gray[0], gray[1]).astype(np.float32) / 16.0
        ok = d >= max(min_disparity_px, 1e-3)
    else:
        gray = [cv2.GaussianBlur(x, (0, 0), DENOISE_SIGMA_PX) for x in gray]
        m = _matcher(n_disp, block or FILTERED_BLOCK, FILTERED_UNIQUENESS)
        d = m.compute(gray[0], gray[1]).astype(np.float32) / 16.0
        # the right image's disparities: match the mirrored pair (mirrored right as the left image)
        d_r = m.compute(np.ascontiguousarray(gray[1][:, ::-1]),
                        np.ascontiguousarray(gray[0][:, ::-1])).astype(np.float32)[:, ::-1] / 16.0
        ok = (d >= max(min_disparity_px, 1e-3)) & left_right_consistent(d, d_r, LR_CHECK_PX)
        ok = smooth_disparity(d, ok, LOCAL_STD_PX)
    return np.where(ok, fx * baseline_m / np.where(ok, d, 1.0), np.nan).astype(np.float32)


def stereo_sigma(z: np.ndarray, fx: float, baseline_m: float, sigma_disparity_px: float) -> np.ndarray:
    """σ_z of stereo depth z for a disparity error σ_d: z² σ_d / (f B)."""
    return z ** 2 * sigma_disparity_px / (fx * baseline_m)


def consistent_pixels(z_i: np.ndarray, z_j: np.ndarray, cam, T_w_i: np.ndarray, T_w_j: np.ndarray, fB: float,
                      tol_px: float) -> np.ndarray:
    """H×W mask of the pixels of I whose stereo depth, moved into J, agrees with J's stereo depth at the nearest
    pixel within ``tol_px`` of disparity (|f B / z_in_J − f B / z_J| ≤ tol): stereo errors are disparity errors."""
    ys, xs = np.nonzero(np.isfinite(z_i))
    X = cam.unproject(np.stack([xs, ys], -1).astype(np.float64), z_i[ys, xs].astype(np.float64))
    T = invert(T_w_j) @ T_w_i
    uv, zj = cam.project(X @ T[:3, :3].T + T[:3, 3])
    ok = (zj > 1e-3) & cam.in_image(uv)
    nearest = np.rint(uv[ok]).astype(np.int64)
    dj = np.full(len(X), np.nan)
    dj[ok] = z_j[nearest[:, 1], nearest[:, 0]]
    with np.errstate(divide="ignore", invalid="ignore"):
        good = np.abs(fB / zj - fB / dj) <= tol_px
    out = np.zeros(z_i.shape, bool)
    out[ys[good], xs[good]] = True
    return out


def seen_by_neighbours(depth: list[np.ndarray], T_w_c: list[np.ndarray], k: int, cam, fB: float,
                       tol_px: float) -> np.ndarray:
    """Mask of the pixels of stereo frame ``k`` (of a time-ordered sequence of stereo depths and cam0 poses)
    that the previous or the next frame sees alike (``consistent_pixels``)."""
    seen = np.zeros(depth[k].shape, bool)
    for nb in (k - 1, k + 1):
        if 0 <= nb < len(depth):
            seen |= consistent_pixels(depth[k], depth[nb], cam, T_w_c[k], T_w_c[nb], fB, tol_px)
    return seen


def stereo_depth_points(fr, idx: list[int], cfg, seed: int = 0) -> list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
    """Per cam0 frame of ``idx`` whose cam1 image (same stamp) is in ``idx`` too: (i, uv N×2, z N, σ_z N) of up
    to ``cfg.stereo_points_per_frame`` pixels drawn uniformly from the valid SGBM depth in [near_m, far_m]
    (with ``cfg.stereo_consistency_px`` > 0, only pixels that the previous or next stereo frame sees alike,
    unless they are under ``cfg.stereo_consistency_min_share`` of its valid pixels: then the frame keeps them all,
    so that no stereo frame loses its supervision to a missing neighbour or an off pose). SGBM is filtered unless
    ``cfg.stereo_filter`` is off. Empty when the trajectory is mono, its rig is not rectified (a warning) or
    the option is 0."""
    n = cfg.stereo_points_per_frame
    if n <= 0:
        return []
    at = {(int(fr.stamps_ns[i]), fr.cams[i]): i for i in idx}
    pairs = [(i, at[(int(fr.stamps_ns[i]), "cam1")]) for i in sorted(idx, key=lambda k: fr.stamps_ns[k])
             if fr.cams[i] == "cam0" and (int(fr.stamps_ns[i]), "cam1") in at]
    depth, base = [], []
    for i, j in pairs:
        try:
            base.append(rig_baseline(fr.T_w_c[i], fr.T_w_c[j]))
        except InputError as exc:
            logger.warning("%s: no stereo depth supervision (%s)", fr.traj, exc)
            return []
        depth.append(sgbm_depth(fr.images[i], fr.images[j], fr.cameras[i].fx, base[-1], cfg.stereo_min_disparity_px,
                                 filtered=cfg.stereo_filter))
    rng = np.random.default_rng(seed)
    out = []
    for k, (i, _) in enumerate(pairs):
        cam, B, z = fr.cameras[i], base[k], depth[k]
        ok = np.isfinite(z) & (z >= cfg.near_m) & (z <= cfg.far_m)
        if cfg.stereo_consistency_px > 0:
            seen = ok & seen_by_neighbours(depth, [fr.T_w_c[p] for p, _ in pairs], k, cam, cam.fx * B,
                                           cfg.stereo_consistency_px)
            if seen.sum() >= cfg.stereo_consistency_min_share * ok.sum():
                ok = seen
            else:   # no neighbour, or a pose too far off to confirm anything: the frame's own filtered depth
                logger.debug("%s: %s: %d of %d stereo pixels confirmed by a neighbour: all kept", fr.traj,
                             fr.names[i], int(seen.sum()), int(ok.sum()))
        ys, xs = np.nonzero(ok)
        if not len(ys):
            continue
        pick = rng.choice(len(ys), size=min(n, len(ys)), replace=False)
        zz = z[ys[pick], xs[pick]].astype(np.float64)
        out.append((i, np.stack([xs[pick], ys[pick]], -1).astype(np.float64), zz,
                    stereo_sigma(zz, cam.fx, B, cfg.stereo_disparity_sigma_px)))
    return out
