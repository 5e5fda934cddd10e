"""Drives through a place: true camera poses, timestamps, drifting "VIO" and sparse noisy "GNSS".

Poses are ``T_w_c`` (camera-to-world, OpenCV camera axes: x right, y down, z forward) in the
place's world frame (z up). The VIO trajectory integrates the true relative motions with a
scale error (offset + random walk) and a yaw-rate bias (random walk) plus white noise, starting at
the identity, so it lives in its own rotated/translated frame and drifts by a few percent of the
distance travelled — what the map refinement has to fix. GNSS anchors are about a fifth to a
quarter of the frames with a few centimetres and ~0.15° of noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from icdc_ros.geometry.poses import invert, make_pose

# body (x forward, y left, z up) <- camera (x right, y down, z forward)
R_BODY_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass
class Drive:
    """One drive: per-frame stamps (ns since epoch) and true cam0 poses T_w_c (N×4×4)."""
    stamps_ns: np.ndarray
    T_w_c: np.ndarray
    distance_m: float


def _smooth_noise(rng: np.random.Generator, n: int, sigma: float, corr: int) -> np.ndarray:
    """Band-limited noise of standard deviation ~``sigma`` with correlation length ``corr`` samples."""
    k = max(1, corr)
    raw = rng.standard_normal(n + 4 * k)
    kern = np.exp(-0.5 * (np.arange(-2 * k, 2 * k + 1) / k) ** 2)
    out = np.convolve(raw, kern / np.sqrt((kern ** 2).sum()), mode="valid")[:n]
    return sigma * out


def _arc(poly: np.ndarray) -> np.ndarray:
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))]


def drive(route: np.ndarray, closed: bool, lane_m: float, distance_m: float, n_frames: int, rate_hz: float,
          start_ns: int, rng: np.random.Generator) -> Drive:
    """Drive ``distance_m`` along the route's lane with a lateral offset, speed changes and small
    camera motion; ``n_frames`` frames at ``rate_hz`` (stamp jitter ±0.2 ms)."""
    if not closed:  # extend both ends straight by 20 m so that look-ahead/behind stays defined
        a, b = route[1] - route[0], route[-1] - route[-2]
        route = np.concatenate([route[:1] - a / np.linalg.norm(a) * 20.0, route,
                                route[-1:] + b / np.linalg.norm(b) * 20.0])
    arc = _arc(route) - (20.0 if not closed else 0.0)
    total = arc[-1] - (20.0 if not closed else 0.0)
    # arc length of every frame: constant mean speed with ±12 % slow variation
    speed = 1.0 + 0.12 * np.sin(2 * np.pi * (np.arange(n_frames) / max(n_frames, 1) * rng.uniform(0.7, 1.6)
                                             + rng.uniform(0, 2 * np.pi)))
    steps = np.r_[0.0, np.cumsum(speed[:-1])]
    s = rng.uniform(0.0, 4.0) + steps / max(steps[-1], 1e-9) * distance_m
    if not closed and s[-1] > total - 2.0 or s[0] < 0:
        raise ValueError(f"route of {total:.0f} m too short for a {distance_m:.0f} m drive")
    s_dense = np.arange(s[0] - 3.0, s[-1] + 3.0, 0.1)
    lat = lane_m + rng.uniform(-0.4, 0.4) + _smooth_noise(rng, len(s_dense), 0.08, 40)

    def on_route(sq: np.ndarray) -> np.ndarray:
        sq = np.mod(sq, total) if closed else sq
        return np.stack([np.interp(sq, arc, route[:, 0]), np.interp(sq, arc, route[:, 1])], -1)

    c = on_route(s_dense)
    d = on_route(s_dense + 0.5) - on_route(s_dense - 0.5)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    lane = c + lat[:, None] * np.stack([-d[:, 1], d[:, 0]], -1)
    # heading of the driven path (look-ahead 1.5 m), then frame positions by interpolation
    ahead = np.clip(np.arange(len(s_dense)) + 15, 0, len(s_dense) - 1)
    behind = np.clip(np.arange(len(s_dense)) - 15, 0, len(s_dense) - 1)
    hd = lane[ahead] - lane[behind]
    yaw_dense = np.unwrap(np.arctan2(hd[:, 1], hd[:, 0]))
    xy = np.stack([np.interp(s, s_dense, lane[:, 0]), np.interp(s, s_dense, lane[:, 1])], -1)
    yaw = np.interp(s, s_dense, yaw_dense) + np.radians(_smooth_noise(rng, n_frames, 0.4, 3))
    pitch = np.radians(rng.uniform(-1.5, 0.0) + _smooth_noise(rng, n_frames, 0.3, 2))
    roll = np.radians(_smooth_noise(rng, n_frames, 0.3, 2))
    height = rng.uniform(1.45, 1.65) + _smooth_noise(rng, n_frames, 0.01, 2)
    # vehicle rotation: yaw about z, then pitch about the body y axis (nose down = positive y rotation)
    R_w_b = Rotation.from_euler("ZYX", np.stack([yaw, -pitch, roll], -1)).as_matrix()
    T = np.stack([make_pose(R @ R_BODY_CAM, [x, y, z]) for R, (x, y), z in zip(R_w_b, xy, height)])
    dt_ns = int(round(1e9 / rate_hz))
    stamps = start_ns + np.r_[0, np.cumsum(dt_ns + np.round(rng.uniform(-2e5, 2e5, n_frames - 1)))].astype(np.int64)
    return Drive(stamps, T, float(np.sum(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1))))


def simulate_vio(T_w_c: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """VIO poses T_vio_c: integrate the true relative motions with scale and yaw drift, from identity.

    Scale error: ±(2–3.5) % offset + random walk 0.1 %/frame; yaw: bias ±(0.8–2)°/100 m
    random-walking, plus white noise of 2 mm and 0.02° per frame. Gives 1.5–5 % endpoint drift."""
    n = len(T_w_c)
    scale0 = rng.choice([-1, 1]) * rng.uniform(0.02, 0.035)
    scale = 1.0 + scale0 + np.cumsum(rng.normal(0, 0.001, n))
    yaw_bias_per_m = np.radians(rng.choice([-1, 1]) * rng.uniform(0.008, 0.02)) + np.cumsum(
        rng.normal(0, np.radians(0.001), n))
    T_vio = [np.eye(4)]
    for i in range(1, n):
        rel = invert(T_w_c[i - 1]) @ T_w_c[i]  # true motion in camera i−1
        step = np.linalg.norm(rel[:3, 3])
        psi_i = yaw_bias_per_m[i] * step + np.radians(rng.normal(0, 0.02))
        # yaw about the world vertical expressed in camera i−1 (camera −y is up for a level camera)
        up_c = T_w_c[i - 1][:3, :3].T @ np.array([0.0, 0.0, 1.0])
        R_err = Rotation.from_rotvec(up_c * psi_i).as_matrix()
        noisy = make_pose(R_err @ rel[:3, :3], R_err @ rel[:3, 3] * scale[i] + rng.normal(0, 0.002, 3))
        T_vio.append(T_vio[-1] @ noisy)
    return np.stack(T_vio)


def gnss_anchors(T_w_c: np.ndarray, rng: np.random.Generator, fraction: float = 0.22,
                 sigma_t_m: float = 0.03, sigma_r_deg: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """(frame indices, noisy T_w_c) of the GNSS anchor frames: about ``fraction`` of the frames,
    spread along the drive with ±1 frame jitter; noise N(0, σ_t) per axis and a random rotation of
    N(0, σ_r) about a random axis."""
    n = len(T_w_c)
    k = max(2, int(round(fraction * n)))
    base = np.round(np.linspace(0, n - 1, k)).astype(int)
    jittered = np.clip(base + rng.integers(-1, 2, k), 0, n - 1)
    idx = jittered if len(np.unique(jittered)) == k and np.all(np.diff(jittered) > 0) else np.unique(base)
    noisy = []
    for i in idx:
        axis = rng.normal(size=3)
        R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(rng.normal(0, sigma_r_deg))).as_matrix()
        noisy.append(make_pose(R @ T_w_c[i][:3, :3], T_w_c[i][:3, 3] + rng.normal(0, sigma_t_m, 3)))
    return idx, np.stack(noisy)
