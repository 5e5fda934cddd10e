"""Dense correspondences from depth (paper §V-B "Correspondence generation").

For frames I and J with z-depth maps, intrinsics and poses, every valid pixel p of I is lifted with
I's depth, moved into J and projected to p′. J's depth is sampled at p′ (bilinear, NaN-aware), p′ is
lifted with it and brought back into I as p″. Two tests keep p ↔ p′:

* loop consistency:  ‖p − p″‖₂ ≤ α          (pixels, α = 2 px in the paper)
* depth consistency: |z_J(X_p) − D_J(p′)| ≤ β  (metres, β = 0.15 m in the paper)

where z_J(X_p) is the z of I's 3-D point in J's camera. The loop test alone (glue-factory's) passes
occluded points whose depth happens to reproject nearby; the metric test rejects them.

Conventions (DESIGN §3): pixels (x = column, y = row) with centres at integer coordinates; depth is
z-depth in metres, NaN invalid; poses T_w_c camera-to-world. Works on numpy arrays or torch tensors
(CPU or CUDA); everything is vectorised over pixels.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

ALPHA_PX = 2.0
BETA_M = 0.15


@dataclass
class DenseCorrespondences:
    """Result of :func:`dense_correspondences` (numpy arrays on the CPU).

    ``aflow``: H×W×2 pixel coordinates in J of each pixel of I (NaN where rejected), R2D2's absolute flow.
    ``matches``: N×4 float32 ``x_i y_i x_j y_j`` of the kept pixels (row-major order of I).
    ``loop_err_px`` / ``depth_err_m``: N errors of the kept matches.
    ``stats``: counts of valid source pixels and of each rejection reason.
    """

    aflow: np.ndarray
    matches: np.ndarray
    loop_err_px: np.ndarray
    depth_err_m: np.ndarray
    stats: dict


def _t(x, device, dtype=torch.float64) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x) if not torch.is_tensor(x) else x, device=device).to(dtype)


def sample_bilinear_nan(img: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Bilinear sample of H×W ``img`` at float pixel coords (centres at integers). NaN outside
    [0, W−1]×[0, H−1] and wherever a neighbour with non-zero weight is NaN (no blending across holes)."""
    H, W = img.shape
    inside = (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    x, y = torch.nan_to_num(x, nan=0.0).clamp(0, W - 1), torch.nan_to_num(y, nan=0.0).clamp(0, H - 1)
    x0, y0 = x.floor().long().clamp(max=W - 2 if W > 1 else 0), y.floor().long().clamp(max=H - 2 if H > 1 else 0)
    fx, fy = x - x0, y - y0
    x1, y1 = (x0 + 1).clamp(max=W - 1), (y0 + 1).clamp(max=H - 1)
    out = torch.zeros_like(x)
    bad = ~inside
    for v, w in ((img[y0, x0], (1 - fx) * (1 - fy)), (img[y0, x1], fx * (1 - fy)),
                 (img[y1, x0], (1 - fx) * fy), (img[y1, x1], fx * fy)):
        used = w > 0
        bad |= used & torch.isnan(v)
        out = out + torch.where(used, v, torch.zeros_like(v)) * w
    return torch.where(bad, torch.full_like(out, float("nan")), out)


def dense_correspondences(depth_i, depth_j, K_i, K_j, T_w_i, T_w_j, alpha_px: float = ALPHA_PX,
                          beta_m: float = BETA_M, device: str | torch.device | None = None) -> DenseCorrespondences:
    """Dense, filtered correspondences from frame I to frame J (see module docstring).

    ``depth_i`` (H×W) and ``depth_j`` (H′×W′): z-depth in metres, NaN invalid (numpy or torch).
    ``K_i``, ``K_j``: 3×3 intrinsics at the depth maps' resolution. ``T_w_i``, ``T_w_j``: 4×4 T_w_c.
    ``alpha_px``: loop-consistency threshold; ``beta_m``: depth-consistency threshold (metres); pass
    ``float('inf')`` to switch a test off. Computed in float64 on ``device`` (default: the depth's device).
    """
    if device is None:
        device = depth_i.device if torch.is_tensor(depth_i) else "cpu"
    Di, Dj = _t(depth_i, device), _t(depth_j, device)
    if Di.ndim != 2 or Dj.ndim != 2:
        raise ValueError(f"depth maps must be H×W, got {tuple(Di.shape)} and {tuple(Dj.shape)}")
    Ki, Kj, Twi, Twj = (_t(a, device) for a in (K_i, K_j, T_w_i, T_w_j))
    T_j_i = torch.linalg.inv(Twj) @ Twi
    T_i_j = torch.linalg.inv(T_j_i)
    H, W = Di.shape
    ys, xs = torch.meshgrid(torch.arange(H, device=device, dtype=torch.float64),
                            torch.arange(W, device=device, dtype=torch.float64), indexing="ij")
    d = Di.reshape(-1)
    x, y = xs.reshape(-1), ys.reshape(-1)
    valid_src = torch.isfinite(d) & (d > 0)

    def lift(u, v, z, K):
        return torch.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)

    def move(T, X):
        return X @ T[:3, :3].T + T[:3, 3]

    def proj(X, K):
        z = X[:, 2]
        return K[0, 0] * X[:, 0] / z + K[0, 2], K[1, 1] * X[:, 1] / z + K[1, 2], z

    X_j = move(T_j_i, lift(x, y, d, Ki))
    xj, yj, zj = proj(X_j, Kj)
    in_front = zj > 0
    Hj, Wj = Dj.shape
    in_bounds = in_front & (xj >= -0.5) & (xj <= Wj - 0.5) & (yj >= -0.5) & (yj <= Hj - 0.5)
    # Sample J's depth at p′ (coordinates in [-0.5, 0) or (W−1, W−0.5] clamp to the border pixel).
    dj = sample_bilinear_nan(Dj, xj.clamp(0, Wj - 1), yj.clamp(0, Hj - 1))
    has_depth_j = in_bounds & torch.isfinite(dj) & (dj > 0)
    # Loop: lift p′ with J's depth, back into I, project to p″.
    X_back = move(T_i_j, lift(xj, yj, dj, Kj))
    xb, yb, _ = proj(X_back, Ki)
    loop_err = torch.hypot(xb - x, yb - y)
    depth_err = (zj - dj).abs()
    candidate = valid_src & has_depth_j
    loop_ok = candidate & (loop_err <= alpha_px)
    depth_ok = candidate & (depth_err <= beta_m)
    keep = loop_ok & depth_ok
    aflow = torch.full((H * W, 2), float("nan"), dtype=torch.float64, device=device)
    aflow[keep] = torch.stack([xj[keep], yj[keep]], -1)
    matches = torch.stack([x[keep], y[keep], xj[keep], yj[keep]], -1).float()
    stats = {
        "pixels": int(H * W),
        "valid_source": int(valid_src.sum()),
        "out_of_view": int((valid_src & ~in_bounds).sum()),
        "no_target_depth": int((valid_src & in_bounds & ~has_depth_j).sum()),
        "loop_rejected": int((candidate & ~loop_ok).sum()),
        "depth_rejected": int((candidate & ~depth_ok).sum()),
        "kept": int(keep.sum()),
    }
    return DenseCorrespondences(
        aflow=aflow.reshape(H, W, 2).float().cpu().numpy(), matches=matches.cpu().numpy(),
        loop_err_px=loop_err[keep].float().cpu().numpy(), depth_err_m=depth_err[keep].float().cpu().numpy(),
        stats=stats)
