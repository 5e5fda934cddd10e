"""Pose-based pair selection: the one module that maps, the benchmark and training use
(docs/design.md §5, last paragraph). Every function walks frames in stamp order and is deterministic, so
a ROS node and its offline twin that feed the same frames get the same pairs.

Frames are given as arrays: ``centers`` N×3 camera centres and ``axes`` N×3 optical axes (or whole
poses via :func:`pose_arrays`), in stamp order per trajectory.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from icdc_ros.geometry.poses import angle_between_deg, camera_center, viewing_direction


def pose_arrays(T_w_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centres N×3, optical axes N×3) of N poses T_w_c."""
    T = np.asarray(T_w_c, dtype=np.float64).reshape(-1, 4, 4)
    return camera_center(T), viewing_direction(T)


def keyframes_by_distance(centers: np.ndarray, spacing_m: float) -> np.ndarray:
    """Indices of frames taken whenever the camera has moved ≥ ``spacing_m`` (straight-line, from the
    last keyframe) along the trajectory, starting with frame 0. Stamp order is the array order."""
    centers = np.asarray(centers, dtype=np.float64)
    if len(centers) == 0:
        return np.zeros(0, dtype=np.int64)
    keep = [0]
    last = centers[0]
    for i in range(1, len(centers)):
        if np.linalg.norm(centers[i] - last) >= spacing_m:
            keep.append(i)
            last = centers[i]
    return np.asarray(keep, dtype=np.int64)


def covisible_candidates(
    centers_q: np.ndarray, axes_q: np.ndarray, centers_r: np.ndarray, axes_r: np.ndarray,
    max_distance_m: float, max_angle_deg: float,
) -> list[np.ndarray]:
    """For each query frame, the reference indices within ``max_distance_m`` whose optical axes
    differ by at most ``max_angle_deg``; each list sorted by distance, then index."""
    out: list[np.ndarray] = []
    if len(centers_r) == 0:
        return [np.zeros(0, dtype=np.int64) for _ in range(len(centers_q))]
    tree = cKDTree(centers_r)
    for c, a in zip(np.asarray(centers_q), np.asarray(axes_q)):
        idx = np.asarray(tree.query_ball_point(c, max_distance_m), dtype=np.int64)
        if len(idx):
            ang = angle_between_deg(axes_r[idx], a[None])
            idx = idx[ang <= max_angle_deg]
            d = np.linalg.norm(centers_r[idx] - c, axis=1)
            idx = idx[np.lexsort((idx, d))]
        out.append(idx)
    return out


@dataclass(frozen=True)
class FrameSet:
    """Frames of one trajectory in stamp order: ``names`` (frame identities) and poses T_w_c."""
    traj: str
    names: Sequence[str]
    T_w_c: np.ndarray


def nearest_pairs(
    frames: Sequence[FrameSet], k_intra: int = 5, k_inter: int = 5,
    max_distance_m: float = 20.0, max_angle_deg: float = 45.0, min_index_gap: int = 1,
) -> list[tuple[str, str]]:
    """Map pairs: for every frame, its ``k_intra`` nearest frames of the same trajectory (excluding
    itself and neighbours closer than ``min_index_gap`` in index... i.e. ≥ gap apart) and its
    ``k_inter`` nearest of every other trajectory, under distance and viewing-angle limits.
    Pairs are unordered and returned once each as (name_a, name_b) in first-seen order."""
    seen: set[tuple[str, str]] = set()
    pairs: list[tuple[str, str]] = []
    arrays = [pose_arrays(f.T_w_c) for f in frames]
    for qi, fq in enumerate(frames):
        cq, aq = arrays[qi]
        for ri, fr in enumerate(frames):
            cr, ar = arrays[ri]
            k = k_intra if qi == ri else k_inter
            if k <= 0:
                continue
            cands = covisible_candidates(cq, aq, cr, ar, max_distance_m, max_angle_deg)
            for i, idx in enumerate(cands):
                if qi == ri:
                    idx = idx[np.abs(idx - i) >= max(1, min_index_gap)]
                for j in idx[:k]:
                    a, b = fq.names[i], fr.names[int(j)]
                    key = (a, b) if a < b else (b, a)
                    if key not in seen:
                        seen.add(key)
                        pairs.append((a, b))
    return pairs


def benchmark_pairs(
    ref: FrameSet, query: FrameSet, ref_spacing_m: float = 10.0, query_spacing_m: float = 2.0,
    max_distance_m: float = 8.0, max_angle_deg: float = 45.0,
) -> list[tuple[str, str]]:
    """Relative-pose benchmark pairs (paper §IV-A): reference frames every ``ref_spacing_m`` along the
    reference trajectory; query frames every ``query_spacing_m`` along the query trajectory; each
    reference frame paired with every query keyframe within ``max_distance_m`` and ``max_angle_deg``.
    For an intra pair (ref is query) the reference frame itself is excluded."""
    cr, ar = pose_arrays(ref.T_w_c)
    cq, aq = pose_arrays(query.T_w_c)
    rk = keyframes_by_distance(cr, ref_spacing_m)
    qk = keyframes_by_distance(cq, query_spacing_m)
    cands = covisible_candidates(cr[rk], ar[rk], cq[qk], aq[qk], max_distance_m, max_angle_deg)
    same = ref.traj == query.traj
    pairs = []
    for i, idx in zip(rk, cands):
        for j in qk[idx]:
            if same and int(j) == int(i):
                continue
            pairs.append((ref.names[int(i)], query.names[int(j)]))
    return pairs


def training_pairs(
    ref: FrameSet, others: Sequence[FrameSet], ref_spacing_m: float = 6.0, max_distance_m: float = 6.0,
    max_angle_deg: float = 45.0, per_trajectory: int = 2, min_intra_index_gap: int = 5,
) -> list[tuple[str, str]]:
    """Training pairs (paper §V): reference frames ≈ ``ref_spacing_m`` apart along ``ref``; for each,
    up to ``per_trajectory`` query frames of every trajectory in ``others`` within ``max_distance_m``
    and ``max_angle_deg`` (nearest first). For ``ref`` itself (intra pairs), frames closer than
    ``min_intra_index_gap`` in index are skipped so that pairs are not near-duplicates."""
    cr, ar = pose_arrays(ref.T_w_c)
    rk = keyframes_by_distance(cr, ref_spacing_m)
    pairs = []
    for other in others:
        co, ao = pose_arrays(other.T_w_c)
        cands = covisible_candidates(cr[rk], ar[rk], co, ao, max_distance_m, max_angle_deg)
        for i, idx in zip(rk, cands):
            if other.traj == ref.traj:
                idx = idx[np.abs(idx - i) >= min_intra_index_gap]
            for j in idx[:per_trajectory]:
                pairs.append((ref.names[int(i)], other.names[int(j)]))
    return pairs


def write_pairs_txt(path, pairs: Sequence[tuple[str, str]]) -> None:
    """hloc's pairs format: one ``name0 name1`` per line."""
    from icdc_ros.utils import atomic_write_text

    atomic_write_text(path, "".join(f"{a} {b}\n" for a, b in pairs))


def read_pairs_txt(path) -> list[tuple[str, str]]:
    from pathlib import Path

    out = []
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if len(parts) >= 2 and not line.startswith("#"):
            out.append((parts[0], parts[1]))
    return out
