"""Quality of correspondence sources against the synthetic oracle, and a small
analytic street scene (ray-cast, independent of the code under test) for benchmarks and the
forward-motion demonstration.

Ground truth for a pair: the true target of each pixel of I, from true depth and true poses
(``dense_correspondences`` with true depth and the tests switched off, i.e. plain reprojection, kept
only where the true geometry is mutually visible: true loop error ≤ 0.5 px and true depth error ≤ 5 cm).
For a source's matches: precision = share within 2 px (and 1 px) of the true target, in full-resolution
image pixels (a match whose source pixel has no true target counts as wrong); density = kept matches ÷
the full-resolution pixels of I, and relative to the oracle's: true depth at full resolution, default α, β
(α in full-resolution pixels, as every dense source applies it: ``docs/correspondences.md``).
"""
from __future__ import annotations

import numpy as np
import torch

from icdc_ros.correspondence.dense import dense_correspondences
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import make_pose

# world: z up, street along +x; camera (OpenCV) looks along +x: x_c = −y_w, y_c = −z_w, z_c = x_w
R_STREET = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
BOXES = np.array([  # axis-aligned boxes (xmin, ymin, zmin, xmax, ymax, zmax): parked cars, a kiosk, pillars
    [8, -4.0, 0, 12, -2.2, 1.5], [20, 2.0, 0, 23, 3.8, 1.6], [30, -1.0, 0, 31, 0.2, 3.0],
    [45, -4.0, 0, 49, -2.0, 2.0], [60, 1.0, 0, 61, 2.0, 4.0], [75, -3.0, 0, 80, 3.0, 6.0]], float)
HALF_WIDTH_M, MAX_DEPTH_M = 5.0, 80.0


def street_poses(along_m, lateral_m: float = 0.0, height_m: float = 1.5, yaw_deg: float = 0.0) -> list[np.ndarray]:
    """T_w_c of cameras at positions ``along_m`` on the street, looking down it."""
    a = np.deg2rad(yaw_deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return [make_pose(Rz @ R_STREET, [float(s), lateral_m, height_m]) for s in np.atleast_1d(along_m)]


def street_depth(cam: PinholeCamera, T_w_c: np.ndarray) -> np.ndarray:
    """H×W float64 z-depth of the street (ground z=0, walls y=±5 m, boxes), NaN beyond 80 m (sky)."""
    d_c = cam.ray_directions().reshape(-1, 3)      # z = 1, so the ray parameter is the z-depth
    d = d_c @ T_w_c[:3, :3].T
    o = T_w_c[:3, 3]
    best = np.full(len(d), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, value in ((2, 0.0), (1, HALF_WIDTH_M), (1, -HALF_WIDTH_M)):
            s = (value - o[axis]) / d[:, axis]
            best = np.where((s > 0) & (s < best), s, best)
        for b in BOXES:  # slab method
            t1, t2 = (b[:3] - o) / d, (b[3:] - o) / d
            tn, tf = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
            hit = (tn <= tf) & (tn > 0) & (tn < best)
            best = np.where(hit, tn, best)
    best[~np.isfinite(best) | (best > MAX_DEPTH_M)] = np.nan
    return best.reshape(cam.height, cam.width)


def true_targets(depth_i, depth_j, K_i, K_j, T_w_i, T_w_j, rel_depth: float = 0.0) -> np.ndarray:
    """H×W×2 true targets in J of I's pixels (NaN where occluded or out of view), from true depth/poses.
    ``rel_depth`` > 0: the visibility test's depth tolerance is max(5 cm, rel_depth × z) instead of 5 cm — for
    truth depth stored with fewer mantissa bits (relative rounding error up to 2^−(bits+1) in each of I's and
    J's depth), where 5 cm rejects correct far pixels."""
    r = dense_correspondences(depth_i, depth_j, K_i, K_j, T_w_i, T_w_j, alpha_px=0.5,
                              beta_m=0.05 if rel_depth <= 0 else float("inf"), dtype=torch.float64)
    if rel_depth <= 0:
        return r.aflow
    xi, yi = np.rint(r.matches[:, 0]).astype(int), np.rint(r.matches[:, 1]).astype(int)
    far = np.abs(r.depth_err_m) > np.maximum(0.05, rel_depth * np.asarray(depth_i)[yi, xi])
    aflow = r.aflow.copy()
    aflow[yi[far], xi[far]] = np.nan
    return aflow


def score_matches(matches: np.ndarray, truth_aflow: np.ndarray) -> dict:
    """Precision at 1 px / 2 px and counts of N×4 matches against a true aflow (H×W×2, the image's full
    resolution); ``precision`` is the 2 px share; density = kept ÷ H·W."""
    H, W = truth_aflow.shape[:2]
    m = np.asarray(matches, np.float64).reshape(-1, 4)
    xi, yi = np.rint(m[:, 0]).astype(int), np.rint(m[:, 1]).astype(int)
    ok = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
    err = np.full(len(m), np.inf)
    err[ok] = np.linalg.norm(truth_aflow[yi[ok], xi[ok]] - m[ok, 2:], axis=1)
    err[~np.isfinite(err)] = np.inf
    n = max(len(m), 1)
    w2 = float((err <= 2).sum() / n)
    return dict(kept=len(m), within_1px=float((err <= 1).sum() / n), within_2px=w2, precision=w2,
                density=len(m) / (H * W))


def full_resolution_truth(frame) -> np.ndarray:
    """A frame's true depth at its image's resolution (upsampled when it is stored at another scale)."""
    from icdc_ros.correspondence.sources import upsample_depth

    d = np.asarray(frame.depth)
    cam = getattr(frame, "depth_camera", None) or frame.camera
    if d.shape != (frame.camera.height, frame.camera.width):
        d = upsample_depth(d, cam, frame.camera)
    return d


def quality_table(pairs, sources: dict, alphas_betas=((2.0, 0.15),), truth_rel_depth: float = 0.0) -> list[dict]:
    """Rows (source, α, β, precision = within 2 px, within 1 px, density, oracle density, density vs oracle)
    over ``pairs`` of (frame_i, frame_j) Frames with true depth (``.depth``) and true poses; ``sources``:
    name → factory(α, β) of a source (``DenseDepthSource``-like; a sparse source may ignore α, β). Pixels are
    the images' full-resolution pixels throughout; the oracle is true depth at full resolution.
    ``truth_rel_depth``: :func:`true_targets`' ``rel_depth`` (for truth depth of fewer mantissa bits)."""
    truths, oracle = {}, {}
    for fi, fj in pairs:
        Di, Dj = full_resolution_truth(fi), full_resolution_truth(fj)
        key = (fi.name, fj.name)
        truths[key] = true_targets(Di, Dj, fi.camera.K, fj.camera.K, fi.T_w_c, fj.T_w_c, truth_rel_depth)
        oracle[key] = dense_correspondences(Di, Dj, fi.camera.K, fj.camera.K, fi.T_w_c, fj.T_w_c).stats["kept"]
    pixels = sum(fi.camera.width * fi.camera.height for fi, _ in pairs)
    n_oracle = sum(oracle.values())
    rows = []
    for name, make in sources.items():
        for a, b in alphas_betas:
            src = make(a, b)
            kept, w1, w2 = 0, 0.0, 0.0
            for fi, fj in pairs:
                s = score_matches(src.correspond(fi, fj).matches, truths[(fi.name, fj.name)])
                kept += s["kept"]
                w1 += s["within_1px"] * s["kept"]
                w2 += s["within_2px"] * s["kept"]
            k = max(kept, 1)
            rows.append(dict(source=name, alpha_px=a, beta_m=b, pairs=len(pairs), kept=kept, within_1px=w1 / k,
                             within_2px=w2 / k, precision=w2 / k, density=kept / max(pixels, 1),
                             oracle_density=n_oracle / max(pixels, 1), rel_density=kept / max(n_oracle, 1)))
    return rows
