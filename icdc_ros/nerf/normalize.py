"""Scene normalisation of one block (paper appendix): drop map points farther than 64 m from their
camera, scale so that the unit box is 3 m, centre on the median point, rotate so that the principal
axis lies along the box body diagonal (1, 1, 1)/√3. Normalised coordinates x_n = s · R (x_w − m) with
s = 1 / unit_box_m; nested boxes ×2^k (k < cascades) are centred on the origin, box k has half-size 2^k / 2."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass
class SceneTransform:
    R: np.ndarray      # 3×3 world → normalised rotation
    center: np.ndarray  # 3, world metres
    scale: float       # normalised units per metre

    def apply(self, X_w: np.ndarray) -> np.ndarray:
        return (np.asarray(X_w, np.float64) - self.center) @ self.R.T * self.scale

    def apply_dir(self, d_w: np.ndarray) -> np.ndarray:
        """Direction vectors (not normalised): world metres → normalised units."""
        return np.asarray(d_w, np.float64) @ self.R.T * self.scale

    def matrix(self) -> np.ndarray:
        """4×4 similarity x_n = M x_w."""
        M = np.eye(4)
        M[:3, :3] = self.scale * self.R
        M[:3, 3] = -self.scale * self.R @ self.center
        return M

    def to_dict(self) -> dict:
        return {"R": self.R.tolist(), "center": self.center.tolist(), "scale": self.scale, "matrix": self.matrix().tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "SceneTransform":
        return cls(np.asarray(d["R"], np.float64), np.asarray(d["center"], np.float64), float(d["scale"]))

    def jittered(self, rng: np.random.Generator, rot_deg: float = 2.0, shift: float = 0.1,
                 scale_rel: float = 0.03) -> "SceneTransform":
        """A slightly transformed scene for a restart (paper: several runs with slightly transformed scenes)."""
        dR = Rotation.from_rotvec(rng.normal(size=3) * np.deg2rad(rot_deg) / np.sqrt(3)).as_matrix()
        s = self.scale * (1 + rng.uniform(-scale_rel, scale_rel))
        c = self.center + rng.normal(size=3) * shift / self.scale
        return SceneTransform(dR @ self.R, c, s)


def camera_rays(T_w_c: np.ndarray, cam, uv: np.ndarray, tf: SceneTransform) -> tuple[np.ndarray, np.ndarray]:
    """Normalised (o_n, d_n) of pixels uv (N×2) so that x_n = o_n + z · d_n at z-depth z (metres)."""
    d_c = np.stack([(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy, np.ones(len(uv))], -1)
    d_n = tf.apply_dir(d_c @ T_w_c[:3, :3].T)
    o_n = np.broadcast_to(tf.apply(T_w_c[None, :3, 3]), d_n.shape)
    return o_n, d_n


def drop_far_points(X_w: np.ndarray, cam_centers: np.ndarray, max_dist_m: float) -> np.ndarray:
    """Mask of points within ``max_dist_m`` of the camera that observes them (N×3 each)."""
    return np.linalg.norm(np.asarray(X_w) - np.asarray(cam_centers), axis=1) <= max_dist_m


def fit_transform(X_w: np.ndarray, unit_box_m: float = 3.0) -> SceneTransform:
    """Median centre, principal axis → body diagonal, 1 normalised unit = ``unit_box_m`` metres."""
    X = np.asarray(X_w, np.float64)
    m = np.median(X, axis=0)
    _, _, Vt = np.linalg.svd(X - m, full_matrices=False)
    e1 = Vt[0]
    diag = np.ones(3) / np.sqrt(3)
    R, _ = Rotation.align_vectors(diag[None], e1[None])
    return SceneTransform(R.as_matrix(), m, 1.0 / unit_box_m)


def share_inside_box(X_n: np.ndarray, factor: float) -> float:
    """Share of normalised points inside the box ×factor (half-size factor / 2); paper's check: ~80 % at ×16."""
    X = np.asarray(X_n)
    return float(np.mean(np.max(np.abs(X), axis=1) <= factor / 2)) if len(X) else 0.0
