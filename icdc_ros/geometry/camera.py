"""Pinhole camera: pixels are (x = column, y = row) with the pixel centre at integer coordinates
(docs/design.md §3, as hloc's features and R2D2 at full scale). Depth is z-depth in metres."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from icdc_ros.utils import InputError


@dataclass(frozen=True)
class PinholeCamera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if self.width <= 0 or self.height <= 0 or not all(np.isfinite(vals)) or self.fx <= 0 or self.fy <= 0:
            raise InputError(f"invalid pinhole camera {self}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "PinholeCamera":
        K = np.asarray(K, dtype=np.float64)
        return cls(int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))

    def scaled(self, sx: float, sy: float | None = None) -> "PinholeCamera":
        """Camera of the image resized by (sx, sy), keeping integer-centre pixel convention:
        x' = (x + 0.5)·s − 0.5."""
        sy = sx if sy is None else sy
        return PinholeCamera(
            int(round(self.width * sx)), int(round(self.height * sy)),
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
        )

    def project(self, X_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """N×3 camera-frame points → (N×2 pixels, N z-depths). Points with z ≤ 0 give NaN pixels."""
        X = np.asarray(X_c, dtype=np.float64)
        z = X[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * X[:, 0] / z + self.cx, self.fy * X[:, 1] / z + self.cy], axis=-1)
        uv[z <= 0] = np.nan
        return uv, z

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """N×2 pixels with N z-depths → N×3 camera-frame points."""
        uv = np.asarray(uv, dtype=np.float64)
        d = np.asarray(depth, dtype=np.float64)
        x = (uv[:, 0] - self.cx) / self.fx * d
        y = (uv[:, 1] - self.cy) / self.fy * d
        return np.stack([x, y, d], axis=-1)

    def in_image(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Mask of pixels inside [−0.5, W−0.5)×[−0.5, H−0.5) shrunk by ``margin``."""
        uv = np.asarray(uv)
        return (
            (uv[:, 0] >= -0.5 + margin) & (uv[:, 0] < self.width - 0.5 - margin)
            & (uv[:, 1] >= -0.5 + margin) & (uv[:, 1] < self.height - 0.5 - margin)
        )

    def pixel_grid(self) -> np.ndarray:
        """H×W×2 grid of pixel coordinates (x, y)."""
        ys, xs = np.mgrid[0 : self.height, 0 : self.width]
        return np.stack([xs, ys], axis=-1).astype(np.float64)

    def ray_directions(self) -> np.ndarray:
        """H×W×3 camera-frame directions with z = 1 (so depth · dir is the point)."""
        g = self.pixel_grid()
        return np.stack([(g[..., 0] - self.cx) / self.fx, (g[..., 1] - self.cy) / self.fy, np.ones(g.shape[:2])], -1)
