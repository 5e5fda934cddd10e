"""SE(3) poses, quaternions, angular errors and interpolation.

Convention (docs/design.md §3): a pose is ``T_w_c`` (camera-to-world), a 4×4 float64 array; the camera
frame is OpenCV's (x right, y down, z forward). Quaternions are (x, y, z, w) everywhere in this
package; COLMAP text and hloc pose files write (w, x, y, z) and are converted at that boundary.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from icdc_ros.utils import InputError


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4×4 pose from a 3×3 rotation and a 3-vector translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def check_quat(q_xyzw: np.ndarray, what: str = "quaternion") -> np.ndarray:
    """Return the unit quaternion; raise InputError for NaN or (near-)zero norm."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    norms = np.linalg.norm(q, axis=-1)
    if not np.all(np.isfinite(q)):
        raise InputError(f"{what} contains NaN/inf: {q.tolist()}")
    if np.any(norms < 1e-8):
        raise InputError(f"{what} has zero norm: {q.tolist()}")
    return q / norms[..., None]


def pose_from_tq(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """Pose(s) from translation(s) (…×3) and quaternion(s) x,y,z,w (…×4)."""
    t = np.asarray(t, dtype=np.float64)
    q = check_quat(q_xyzw)
    single = q.ndim == 1
    q2, t2 = np.atleast_2d(q), np.atleast_2d(t)
    T = np.tile(np.eye(4), (len(q2), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(q2).as_matrix()
    T[:, :3, 3] = t2
    return T[0] if single else T


def pose_to_tq(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translation, quaternion x,y,z,w) of pose(s); quaternion sign chosen with w ≥ 0."""
    T = np.asarray(T, dtype=np.float64)
    q = Rotation.from_matrix(T[..., :3, :3]).as_quat()
    q = np.where(q[..., 3:4] < 0, -q, q)
    return T[..., :3, 3].copy(), q


def quat_xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid pose(s) (…×4×4)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    Ti[..., 3, 3] = 1.0
    return Ti


def relative_pose(T_w_i: np.ndarray, T_w_j: np.ndarray) -> np.ndarray:
    """``T_j_i``: maps points from camera i to camera j (x_j = T_j_i x_i)."""
    return invert(T_w_j) @ T_w_i


def transform_points(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply a 4×4 transform to N×3 points."""
    X = np.asarray(X, dtype=np.float64)
    return X @ T[:3, :3].T + T[:3, 3]


def camera_depths(T_w_c: np.ndarray, X: np.ndarray) -> np.ndarray:
    """z-depth (along the optical axis) of N×3 world points ``X`` in the camera at pose ``T_w_c``."""
    return ((np.asarray(X, dtype=np.float64) - T_w_c[:3, 3]) @ T_w_c[:3, :3])[:, 2]


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle of rotation matrix/matrices in degrees (numerically safe)."""
    tr = np.trace(np.asarray(R), axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Angle of R_est · R_gtᵀ in degrees."""
    return rotation_angle_deg(np.asarray(R_est) @ np.swapaxes(np.asarray(R_gt), -1, -2))


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unsigned angle between vectors in degrees (NaN-safe: zero vectors give 180°)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    na, nb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.sum(a * b, axis=-1) / (na * nb)
    c = np.where((na > 0) & (nb > 0), c, -1.0)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def translation_direction_error_deg(t_est: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """Angle between translation directions (scale-free, as in relative pose from E)."""
    return angle_between_deg(t_est, t_gt)


def relative_pose_error_deg(T_est_j_i: np.ndarray, T_gt_j_i: np.ndarray) -> float:
    """Relative-pose error of the paper / SuperGlue: max(rotation error, translation-direction error)."""
    er = float(rotation_error_deg(T_est_j_i[:3, :3], T_gt_j_i[:3, :3]))
    et = float(translation_direction_error_deg(T_est_j_i[:3, 3], T_gt_j_i[:3, 3]))
    return max(er, et)


def camera_center(T_w_c: np.ndarray) -> np.ndarray:
    return np.asarray(T_w_c)[..., :3, 3]


def viewing_direction(T_w_c: np.ndarray) -> np.ndarray:
    """Optical axis (camera +z) in world coordinates."""
    return np.asarray(T_w_c)[..., :3, 2]


def frame_distance_m(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """Distance between camera centres."""
    return np.linalg.norm(camera_center(T_w_a) - camera_center(T_w_b), axis=-1)


def viewing_angle_deg(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """Angle between the optical axes of two camera frames."""
    return angle_between_deg(viewing_direction(T_w_a), viewing_direction(T_w_b))


def interpolate_poses(stamps: np.ndarray, T_w_c: np.ndarray, query_stamps: np.ndarray) -> np.ndarray:
    """Poses at ``query_stamps``: slerp for rotation, lerp for translation (stamps ascending).

    Queries outside [stamps[0], stamps[-1]] raise; callers decide how to extrapolate.
    """
    stamps = np.asarray(stamps, dtype=np.float64)
    q = np.asarray(query_stamps, dtype=np.float64)
    if len(stamps) < 2 or np.any(np.diff(stamps) <= 0):
        raise InputError("interpolate_poses needs ≥ 2 strictly increasing stamps")
    if q.min() < stamps[0] or q.max() > stamps[-1]:
        raise InputError("interpolate_poses: query stamps outside the pose stamps")
    T_w_c = np.asarray(T_w_c, dtype=np.float64)
    R = Slerp(stamps, Rotation.from_matrix(T_w_c[:, :3, :3]))(q).as_matrix()
    t = np.stack([np.interp(q, stamps, T_w_c[:, :3, 3][:, k]) for k in range(3)], axis=-1)
    out = np.tile(np.eye(4), (len(q), 1, 1))
    out[:, :3, :3] = R
    out[:, :3, 3] = t
    return out


def umeyama_alignment(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising ||dst − (s R src + t)||² (Umeyama 1991); N×3 inputs."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if len(src) < 3:
        raise InputError("umeyama_alignment needs at least 3 point pairs")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / xs.var(0).sum()) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t
