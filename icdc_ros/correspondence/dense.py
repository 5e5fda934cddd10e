"""Dense correspondences from depth (paper §V-B "Correspondence generation").

For frames I and J with z-depth maps, intrinsics and poses, every valid pixel p of I is lifted with
I's depth, moved into J and projected to p′. J's depth is sampled at p′ (bilinear, NaN-aware), p′ is
lifted with it and brought back into I as p″. Two tests keep p ↔ p′:

* loop consistency:  ‖p − p″‖₂ ≤ α          (pixels, α = 2 px in the paper)
* depth consistency: |z_J(X_p) − D_J(p′)| ≤ β  (metres, β = 0.15 m in the paper)

where z_J(X_p) is the z of I's 3-D point in J's camera. The loop test alone (glue-factory's) passes
occluded points whose depth happens to reproject nearby; the metric test rejects them.

Conventions (docs/design.md §3): pixels (x = column, y = row) with centres at integer coordinates; depth is
z-depth in metres, NaN invalid; poses T_w_c camera-to-world. Works on numpy arrays or torch tensors
(CPU or CUDA); everything is vectorised over pixels.

What makes it fast (bench/RESULTS_correspondences.md): the relative pose and the matrices
``A = K_j R_ji K_i⁻¹``, ``b = K_j t_ji`` are composed once in float64 (so large world coordinates lose
nothing), then each pixel costs ``p′ ~ d · A[x y 1]ᵀ + b`` on H×W planes in float32, where
``A[x y 1]ᵀ`` is an outer sum of a row and a column (no N×3 point arrays, no matrix products per
pixel); J's depth and its validity mask are sampled in one ``grid_sample`` call (validity < 1 ⇒ a
contributing neighbour is NaN); matches are gathered once from the final mask.

On the CPU (``backend="auto"`` with numba installed) the same maths runs as one compiled pass over the
pixels instead (``_numba_kernel``): each row of I on its own thread, each pixel computed in float64
registers from its depth to both tests, with early exits for invalid, out-of-view and depth-less
pixels, so no H×W temporary is ever written (the torch form writes ~40 of them). On CUDA, or with
``backend="torch"``, the torch planes above run.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

ALPHA_PX = 2.0
BETA_M = 0.15
_FLOAT_DTYPES = (np.float16, np.float32, np.float64)


@dataclass
class DenseCorrespondences:
    """Result of :func:`dense_correspondences` (numpy arrays on the CPU).

    ``aflow``: H×W×2 pixel coordinates in J of each pixel of I (NaN where rejected), R2D2's absolute flow.
    ``matches``: N×4 float32 ``x_i y_i x_j y_j`` of the kept pixels (row-major order of I).
    ``loop_err_px`` / ``depth_err_m``: N errors of the kept matches.
    ``stats``: counts of valid source pixels and of each rejection reason.
    ``reason``: empty when matches were kept, else why none were (e.g. the frames do not overlap).
    """

    aflow: np.ndarray
    matches: np.ndarray
    loop_err_px: np.ndarray
    depth_err_m: np.ndarray
    stats: dict
    reason: str = field(default="")


# --- input checks (ValueError naming the argument) ---------------------------------------------

def _depth(x, name: str, device, dtype) -> torch.Tensor:
    dt = x.dtype if torch.is_tensor(x) else np.asarray(x).dtype
    ok = dt.is_floating_point if torch.is_tensor(x) else any(dt == d for d in _FLOAT_DTYPES)
    if not ok:
        hint = " (integer depth such as uint16 millimetres: convert to float metres, NaN for invalid)" \
            if not (torch.is_tensor(x) and dt == torch.bool) else ""
        raise ValueError(f"{name}: depth must be float z-depth in metres, got dtype {dt}{hint}")
    t = torch.as_tensor(x if torch.is_tensor(x) else np.require(x, requirements="W"), device=device)
    if t.ndim != 2 or min(t.shape) < 2:
        raise ValueError(f"{name}: depth must be an H×W map (H, W ≥ 2), got shape {tuple(t.shape)}")
    return t.to(dtype)


def _matrix(x, name: str, shape: tuple[int, int]) -> np.ndarray:
    a = (x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x))
    if a.shape != shape or not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{name}: expected a numeric {shape[0]}×{shape[1]} matrix, got shape {a.shape} dtype {a.dtype}")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or inf")
    if shape == (3, 3) and not (a[0, 0] > 0 and a[1, 1] > 0 and np.allclose(a[2], [0, 0, 1])):
        raise ValueError(f"{name}: not a pinhole intrinsics matrix (fx, fy > 0, last row 0 0 1): {a.tolist()}")
    if shape == (4, 4):
        R = a[:3, :3]
        if not np.allclose(a[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4) \
                or np.linalg.det(R) < 0:
            raise ValueError(f"{name}: not a rigid camera-to-world transform (rotation + translation, last row 0 0 0 1)")
    return a


def _threshold(x: float, name: str) -> float:
    x = float(x)
    if not x > 0:  # also rejects NaN
        raise ValueError(f"{name}: must be > 0 (or inf to switch the test off), got {x}")
    return x


# --- sampling ------------------------------------------------------------------------------------

def sample_bilinear_nan(img: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Bilinear sample of H×W ``img`` at float pixel coords (centres at integers), any shape of x/y.
    NaN outside [0, W−1]×[0, H−1] and wherever a neighbour with non-zero weight is NaN or inf
    (no blending across holes). One ``grid_sample`` of (image with holes zeroed, validity)."""
    H, W = img.shape
    valid = torch.isfinite(img)
    src = torch.stack([torch.where(valid, img, torch.zeros_like(img)), valid.to(img.dtype)])[None]
    inside = (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    gx = torch.nan_to_num(x, nan=0.0).clamp(0, W - 1) * (2.0 / max(W - 1, 1)) - 1.0
    gy = torch.nan_to_num(y, nan=0.0).clamp(0, H - 1) * (2.0 / max(H - 1, 1)) - 1.0
    grid = torch.stack([gx, gy], -1).reshape(1, 1, -1, 2).to(img.dtype)
    s = F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=True)[0, :, 0]
    ok = inside.reshape(-1) & (s[1] >= 1.0 - 1e-4)
    return torch.where(ok, s[0], torch.full_like(s[0], float("nan"))).reshape(x.shape)


# --- the compiled CPU pass -------------------------------------------------------------------------

@functools.cache
def _numba_kernel():
    """The per-pixel pass of :func:`dense_correspondences` and the gather of its kept pixels, compiled by
    numba (None without numba).

    Arguments: Di (H×W), Dj (H′×W′) float depth; A, B (3×4 float64): [A_ji | b_ji], [A_ij | b_ij];
    alpha, beta; outputs aflow (H×W×2 f32, NaN-initialised by the kernel), loop/depth error planes (f32),
    keep (H×W bool) and counts (H×6 int64 per row: valid, in view, with target depth, loop ok, depth ok, kept).
    The bilinear sample is :func:`sample_bilinear_nan`'s: border-clamped coordinates, NaN/≤ 0 neighbours
    dropped, the sample invalid once they carry ≥ 1e-4 of the weight, the kept neighbours' weighted sum.
    """
    try:
        import numba
    except ImportError:
        return None

    @numba.njit(parallel=True, cache=True, fastmath=False, nogil=True)
    def kernel(Di, Dj, A, B, alpha, beta, aflow, loop_e, depth_e, keep, counts):
        H, W = Di.shape
        Hj, Wj = Dj.shape
        nan = np.float32(np.nan)
        for y in numba.prange(H):
            n_valid = n_in = n_cand = n_loop = n_depth = n_keep = 0
            fy = float(y)
            ax, ay, az = A[0, 1] * fy + A[0, 2], A[1, 1] * fy + A[1, 2], A[2, 1] * fy + A[2, 2]
            for x in range(W):
                aflow[y, x, 0] = nan
                aflow[y, x, 1] = nan
                keep[y, x] = False
                d = float(Di[y, x])
                if not (d > 0.0 and d < np.inf):
                    continue
                n_valid += 1
                fx = float(x)
                zj = d * (A[2, 0] * fx + az) + A[2, 3]
                if not zj > 0.0:
                    continue
                xj = (d * (A[0, 0] * fx + ax) + A[0, 3]) / zj
                yj = (d * (A[1, 0] * fx + ay) + A[1, 3]) / zj
                if not (xj >= -0.5 and xj <= Wj - 0.5 and yj >= -0.5 and yj <= Hj - 0.5):
                    continue
                n_in += 1
                u = min(max(xj, 0.0), Wj - 1.0)
                v = min(max(yj, 0.0), Hj - 1.0)
                x0, y0 = int(np.floor(u)), int(np.floor(v))
                tx, ty = u - x0, v - y0
                x1, y1 = min(x0 + 1, Wj - 1), min(y0 + 1, Hj - 1)
                acc = wsum = 0.0
                for k in range(4):
                    xx = x1 if k & 1 else x0
                    yy = y1 if k & 2 else y0
                    w = (tx if k & 1 else 1.0 - tx) * (ty if k & 2 else 1.0 - ty)
                    if w > 0.0:
                        val = float(Dj[yy, xx])
                        if val > 0.0 and val < np.inf:
                            acc += w * val
                            wsum += w
                if wsum < 1.0 - 1e-4:
                    continue
                n_cand += 1
                dj = acc
                zb = dj * (B[2, 0] * xj + B[2, 1] * yj + B[2, 2]) + B[2, 3]
                xb = (dj * (B[0, 0] * xj + B[0, 1] * yj + B[0, 2]) + B[0, 3]) / zb
                yb = (dj * (B[1, 0] * xj + B[1, 1] * yj + B[1, 2]) + B[1, 3]) / zb
                le = np.hypot(xb - fx, yb - fy)
                de = abs(zj - dj)
                lok, dok = le <= alpha, de <= beta
                n_loop += lok
                n_depth += dok
                if lok and dok:
                    n_keep += 1
                    keep[y, x] = True
                    aflow[y, x, 0] = xj
                    aflow[y, x, 1] = yj
                    loop_e[y, x] = le
                    depth_e[y, x] = de
            counts[y, 0], counts[y, 1], counts[y, 2] = n_valid, n_in, n_cand
            counts[y, 3], counts[y, 4], counts[y, 5] = n_loop, n_depth, n_keep

    @numba.njit(parallel=True, cache=True, nogil=True)
    def gather(keep, aflow, loop_e, depth_e, start, matches, loop_out, depth_out):
        """The kept pixels in row-major order, each row written from its offset ``start[y]``."""
        H, W = keep.shape
        for y in numba.prange(H):
            k = start[y]
            for x in range(W):
                if keep[y, x]:
                    matches[k, 0], matches[k, 1] = x, y
                    matches[k, 2], matches[k, 3] = aflow[y, x, 0], aflow[y, x, 1]
                    loop_out[k], depth_out[k] = loop_e[y, x], depth_e[y, x]
                    k += 1

    return kernel, gather


def _numba_threads() -> int:
    """Threads for the compiled pass: torch's intra-op count (what the process was told to use)."""
    import numba

    return max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))


def _dense_numba(kernels, Di: np.ndarray, Dj: np.ndarray, A: np.ndarray, B: np.ndarray, alpha: float, beta: float):
    import numba

    kernel, gather = kernels
    H, W = Di.shape
    aflow = np.empty((H, W, 2), np.float32)
    loop_e, depth_e = np.empty((H, W), np.float32), np.empty((H, W), np.float32)
    keep, counts = np.empty((H, W), np.bool_), np.zeros((H, 6), np.int64)
    numba.set_num_threads(_numba_threads())
    kernel(Di, Dj, A, B, alpha, beta, aflow, loop_e, depth_e, keep, counts)
    start = np.concatenate([[0], np.cumsum(counts[:, 5])])
    n = int(start[-1])
    matches, loop_out, depth_out = np.empty((n, 4), np.float32), np.empty(n, np.float32), np.empty(n, np.float32)
    gather(keep, aflow, loop_e, depth_e, start, matches, loop_out, depth_out)
    return aflow, matches, loop_out, depth_out, counts[:, :5].sum(0).tolist()


# --- the core --------------------------------------------------------------------------------------

def _ray_planes(A: torch.Tensor, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The three H×W planes of A·[x y 1]ᵀ over the pixel grid, as outer sums of a row and a column."""
    x = torch.arange(W, device=A.device, dtype=A.dtype)[None, :]
    y = torch.arange(H, device=A.device, dtype=A.dtype)[:, None]
    return tuple(A[k, 0] * x + (A[k, 1] * y + A[k, 2]) for k in range(3))


def dense_correspondences(depth_i, depth_j, K_i, K_j, T_w_i, T_w_j, alpha_px: float = ALPHA_PX,
                          beta_m: float = BETA_M, device: str | torch.device | None = None,
                          dtype: torch.dtype = torch.float32, backend: str = "auto") -> DenseCorrespondences:
    """Dense, filtered correspondences from frame I to frame J (see module docstring).

    ``depth_i`` (H×W) and ``depth_j`` (H′×W′): float z-depth in metres, NaN invalid (numpy or torch).
    ``K_i``, ``K_j``: 3×3 intrinsics at the depth maps' resolution. ``T_w_i``, ``T_w_j``: 4×4 T_w_c.
    ``alpha_px``: loop-consistency threshold; ``beta_m``: depth-consistency threshold (metres); pass
    ``float('inf')`` to switch a test off. Per-pixel maths in ``dtype`` (float32 by default: the pose
    composition is float64, so coordinates stay within ~1e-4 px of float64) on ``device`` (default:
    the depth's device). Bad input raises ``ValueError`` naming the argument; frames that share no
    pixel give an empty result whose ``reason`` says why. ``backend``: ``"auto"`` (the compiled numba
    pass on the CPU when numba is installed — float64 per pixel whatever ``dtype`` — else torch),
    ``"numba"`` or ``"torch"``; both give the same keep decisions up to threshold ties.
    """
    if backend not in ("auto", "numba", "torch"):
        raise ValueError(f"backend: 'auto', 'numba' or 'torch', got {backend!r}")
    if device is None:
        device = depth_i.device if torch.is_tensor(depth_i) else "cpu"
    Di, Dj = _depth(depth_i, "depth_i", device, dtype), _depth(depth_j, "depth_j", device, dtype)
    Ki, Kj = _matrix(K_i, "K_i", (3, 3)), _matrix(K_j, "K_j", (3, 3))
    Twi, Twj = _matrix(T_w_i, "T_w_i", (4, 4)), _matrix(T_w_j, "T_w_j", (4, 4))
    alpha_px, beta_m = _threshold(alpha_px, "alpha_px"), _threshold(beta_m, "beta_m")
    T_j_i = np.linalg.solve(Twj, Twi)  # float64 composition
    T_i_j = np.linalg.inv(T_j_i)
    A_ji = Kj @ T_j_i[:3, :3] @ np.linalg.inv(Ki)
    A_ij = Ki @ T_i_j[:3, :3] @ np.linalg.inv(Kj)
    b_ji, b_ij = Kj @ T_j_i[:3, 3], Ki @ T_i_j[:3, 3]
    AB = [np.concatenate([M, v[:, None]], 1) for M, v in ((A_ji, b_ji), (A_ij, b_ij))]  # [A_ji | b_ji], [A_ij | b_ij]
    H, W = Di.shape
    Hj, Wj = Dj.shape
    compiled = backend != "torch" and Di.device.type == "cpu" and dtype in (torch.float32, torch.float64)
    kernels = _numba_kernel() if compiled else None
    if backend == "numba" and kernels is None:
        raise ValueError("backend: 'numba' needs numba installed, CPU depth maps and dtype float32 or float64")
    if kernels is not None:
        aflow, matches, loop_err, depth_err, counts = _dense_numba(
            kernels, np.ascontiguousarray(Di.detach().numpy()), np.ascontiguousarray(Dj.detach().numpy()), *AB,
            alpha_px, beta_m)
        return _result(aflow, matches, loop_err, depth_err, counts, H * W)
    A, B = (torch.as_tensor(M, device=device, dtype=dtype) for M in AB)
    with torch.no_grad():
        r0, r1, r2 = _ray_planes(A[:, :3], H, W)
        zj = Di * r2 + A[2, 3]               # z of I's point in J
        xj = (Di * r0 + A[0, 3]) / zj         # p′
        yj = (Di * r1 + A[1, 3]) / zj
        valid_src = torch.isfinite(Di) & (Di > 0)
        in_bounds = valid_src & (zj > 0) & (xj >= -0.5) & (xj <= Wj - 0.5) & (yj >= -0.5) & (yj <= Hj - 0.5)
        # coordinates in [-0.5, 0) or (W−1, W−0.5] sample the border pixel
        Dj = torch.where(Dj > 0, Dj, torch.full_like(Dj, float("nan")))  # depth ≤ 0 is invalid too
        dj = sample_bilinear_nan(Dj, xj.clamp(0, Wj - 1), yj.clamp(0, Hj - 1))
        candidate = in_bounds & ~torch.isnan(dj)
        zb = dj * (B[2, 0] * xj + B[2, 1] * yj + B[2, 2]) + B[2, 3]   # lift p′ with D_J, back into I
        xb = (dj * (B[0, 0] * xj + B[0, 1] * yj + B[0, 2]) + B[0, 3]) / zb
        yb = (dj * (B[1, 0] * xj + B[1, 1] * yj + B[1, 2]) + B[1, 3]) / zb
        xs = torch.arange(W, device=device, dtype=dtype)[None, :]
        ys = torch.arange(H, device=device, dtype=dtype)[:, None]
        loop_err = torch.hypot(xb - xs, yb - ys)
        depth_err = (zj - dj).abs()
        loop_ok = candidate & (loop_err <= alpha_px)
        depth_ok = candidate & (depth_err <= beta_m)
        keep = loop_ok & depth_ok
        nan = torch.full_like(xj, float("nan"))
        aflow = torch.stack([torch.where(keep, xj, nan), torch.where(keep, yj, nan)], -1)
        idx = keep.reshape(-1).nonzero().squeeze(1)
        gather = lambda t: t.reshape(-1)[idx].float()  # noqa: E731
        matches = torch.stack([(idx % W).float(), (idx // W).float(), gather(xj), gather(yj)], -1)
        counts = torch.stack([t.sum() for t in (valid_src, in_bounds, candidate, loop_ok, depth_ok)]).tolist()
    return _result(aflow.float().cpu().numpy(), matches.cpu().numpy(), gather(loop_err).cpu().numpy(),
                   gather(depth_err).cpu().numpy(), counts, H * W)


def _result(aflow: np.ndarray, matches: np.ndarray, loop_err: np.ndarray, depth_err: np.ndarray, counts: list,
            pixels: int) -> DenseCorrespondences:
    """Either backend's arrays and counts (valid, in view, with target depth, loop ok, depth ok) → result."""
    n_valid, n_in, n_cand, n_loop, n_depth = (int(c) for c in counts)
    stats = {"pixels": pixels, "valid_source": n_valid, "out_of_view": n_valid - n_in,
             "no_target_depth": n_in - n_cand, "loop_rejected": n_cand - n_loop,
             "depth_rejected": n_cand - n_depth, "kept": int(len(matches))}
    reason = ""
    if not len(matches):
        reason = ("no valid depth in depth_i" if not n_valid else
                  "no overlap: no pixel of I projects into J" if not n_in else
                  "no overlap: J has no depth where I's pixels land" if not n_cand else
                  "every candidate failed the loop or depth test")
        stats["reason"] = reason
    return DenseCorrespondences(aflow=aflow, matches=matches, loop_err_px=loop_err, depth_err_m=depth_err,
                                stats=stats, reason=reason)
