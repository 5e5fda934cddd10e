"""What the live view draws, as plain numpy: rendered depth as a colour image, a correspondence pair
side by side with its matches, and the position covariance of a pose as an ellipsoid.

Pixels follow docs/design.md §3 (x = column, y = row, centre at integer coordinates), which is also OpenCV's
drawing convention, so match coordinates are drawn as they are.
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from icdc_ros.utils import InputError


@lru_cache(maxsize=4)
def colormap_lut(name: str = "turbo") -> np.ndarray:
    """256×3 uint8 RGB lookup table of a matplotlib colour map."""
    from matplotlib import colormaps

    try:
        cmap = colormaps[name]
    except KeyError as exc:
        raise InputError(f"unknown colour map {name!r} (any matplotlib colour map, e.g. turbo, viridis)") from exc
    return np.round(cmap(np.linspace(0.0, 1.0, 256))[:, :3] * 255).astype(np.uint8)


def as_rgb(image: np.ndarray) -> np.ndarray:
    """H×W×3 uint8 view or copy of a mono8 (H×W or H×W×1) or rgb8 (H×W×3) image."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise InputError(f"expected a uint8 image, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 3:
        return image
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim != 2:
        raise InputError(f"expected an H×W or H×W×3 image, got shape {image.shape}")
    return np.repeat(image[:, :, None], 3, axis=2)


def colorize_depth(depth: np.ndarray, near_m: float, far_m: float, cmap: str = "turbo") -> np.ndarray:
    """H×W×3 uint8 RGB of a z-depth map (metres): ``near_m`` and closer at the top of the colour map
    (red for turbo), ``far_m`` and beyond at its bottom (dark blue), NaN, ±inf and depth ≤ 0 black.
    The range is fixed (not per frame) so that colours compare across frames and trajectories."""
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise InputError(f"expected an H×W depth map, got shape {depth.shape}")
    if not (0 < near_m < far_m):
        raise InputError(f"depth range needs 0 < near < far, got near={near_m}, far={far_m}")
    d = np.ascontiguousarray(depth if depth.dtype in (np.float32, np.float64) else depth.astype(np.float32))
    s = 255.0 / (far_m - near_m)
    # (far − d)·s saturated to 0…255 and rounded by OpenCV in one pass; invalid pixels masked black
    idx = cv2.addWeighted(d, -s, d, 0.0, far_m * s, dtype=cv2.CV_8U)
    valid = ((d > 0) & (d < np.inf)).view(np.uint8)
    rgb = cv2.LUT(cv2.merge([idx, idx, idx]), colormap_lut(cmap).reshape(256, 1, 3))
    out = np.zeros_like(rgb)
    cv2.copyTo(rgb, valid, out)
    return out


def draw_pair(image_i: np.ndarray, image_j: np.ndarray, matches: np.ndarray, errors: np.ndarray | None = None,
              max_error: float = 2.0, max_lines: int = 200, cmap: str = "turbo") -> np.ndarray:
    """One RGB image: frame i on the left, frame j on the right (top-aligned, black padding), and a
    line per match ``x_i y_i x_j y_j`` (N×4, each frame's own pixels). At most ``max_lines`` matches
    are drawn, evenly spread over the list (deterministic). Lines are coloured by ``errors`` (N, e.g.
    the loop error in px) from 0 (blue) to ``max_error`` and above (red), else green."""
    a, b = as_rgb(image_i), as_rgb(image_j)
    m = np.asarray(matches, dtype=np.float64).reshape(-1, 4) if np.size(matches) else np.zeros((0, 4))
    if errors is not None and len(errors) != len(m):
        raise InputError(f"{len(m)} matches but {len(errors)} errors")
    h = max(a.shape[0], b.shape[0])
    canvas = np.zeros((h, a.shape[1] + b.shape[1], 3), np.uint8)
    canvas[:a.shape[0], :a.shape[1]] = a
    canvas[:b.shape[0], a.shape[1]:] = b
    if len(m) == 0 or max_lines <= 0:
        return canvas
    keep = np.unique(np.linspace(0, len(m) - 1, min(len(m), max_lines)).round().astype(int))
    m = m[keep]
    finite = np.isfinite(m).all(1)
    if errors is None:
        colors = np.tile(np.array([[0, 255, 0]], np.uint8), (len(m), 1))
    else:
        e = np.nan_to_num(np.asarray(errors, dtype=np.float64)[keep], nan=max_error)
        colors = colormap_lut(cmap)[np.clip(e / max(max_error, 1e-9) * 255, 0, 255).astype(np.uint8)]
    shift = 4  # sub-pixel endpoints: OpenCV takes coordinates × 2^shift
    pts = np.round(m * (1 << shift)).astype(np.int64)
    off = a.shape[1] << shift
    for (xi, yi, xj, yj), c, ok in zip(pts, colors, finite):
        if ok:
            color = tuple(int(v) for v in c)
            cv2.line(canvas, (int(xi), int(yi)), (int(xj) + off, int(yj)), color, 1, cv2.LINE_AA, shift)
            cv2.circle(canvas, (int(xi), int(yi)), 2 << shift, color, 1, cv2.LINE_AA, shift)
            cv2.circle(canvas, (int(xj) + off, int(yj)), 2 << shift, color, 1, cv2.LINE_AA, shift)
    return canvas


def covariance_ellipsoid(covariance: np.ndarray, sigma: float = 3.0) -> tuple[np.ndarray, np.ndarray] | None:
    """(R 3×3, diameters 3) of the ``sigma``-σ ellipsoid of the position block of a 6×6 (or 3×3)
    covariance (order x y z …, metres²): the columns of R (a proper rotation) are the principal
    axes. None when the block is not finite or not positive semi-definite."""
    cov = np.asarray(covariance, dtype=np.float64)
    if cov.size == 36:
        cov = cov.reshape(6, 6)
    elif cov.size != 9:
        raise InputError(f"expected a 6×6 or 3×3 covariance, got shape {cov.shape}")
    P = cov.reshape(cov.shape[0], -1)[:3, :3]
    if not np.isfinite(P).all():
        return None
    w, V = np.linalg.eigh(0.5 * (P + P.T))
    if w.min() < -1e-9 * max(abs(w.max()), 1e-30):
        return None
    if np.linalg.det(V) < 0:
        V[:, 2] = -V[:, 2]
    return V, 2.0 * sigma * np.sqrt(np.clip(w, 0.0, None))
