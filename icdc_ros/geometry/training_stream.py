"""Streaming form of the training-pair rule (paper §VI-A), shared by the ``correspondence_generator``
node and its offline twin ``icdc correspondences`` so both give the same pairs for the same bags.

Frames of the trajectories of one place arrive in stamp order per trajectory (trajectories may be
interleaved in any way). The rule:

1. **Reference keyframes**: per trajectory, a frame is a reference when the camera moved ≥
   ``ref_spacing_m`` from the trajectory's previous reference (the first frame is one) — exactly
   :func:`icdc_ros.geometry.pairs.keyframes_by_distance` applied incrementally.
2. **Visits ("trajectory loops")**: for a reference R and a trajectory B (B = R's own trajectory for
   intra-domain pairs), B's frames within ``max_distance_m`` and ``max_angle_deg`` of R are split into
   visits: runs of such frames with no stamp gap > ``visit_gap_s``. A trajectory that drives past R
   again (another loop) makes another visit.
3. **Query frames**: from each visit, at most ``per_visit`` frames, spaced out: the nearest to R, then
   the nearest that is ≥ ``query_spacing_m`` from every frame already picked.
4. **Rejection** of identical or degenerate pairs (here, not in the correspondence core): the same
   frame identity; a non-finite pose; for intra pairs, a frame within ``min_intra_baseline_m`` of R
   (a near-duplicate view).

A visit is decided once it is closed: when B's newest frame is more than ``visit_gap_s`` past the
visit's last frame, or at :meth:`TrainingStream.flush` (end of the stream). A closed visit depends only
on its frames, so the pairs do not depend on how trajectories interleave; they come out in the order
the visits close.

Memory is bounded by space, not time: the frames (with their payloads, i.e. pixels) that later
references may pair with are kept in a grid (``cell_m`` cells) holding at most ``max_frames_per_cell``
frames **per trajectory per cell**; a trajectory's frame arriving at its full cell evicts that
trajectory's oldest frame there (the references likewise). So a trajectory looping over the same
streets keeps its newest loops, frames of a trajectory replayed long before stay partners until the
same trajectory passes there again, and the memory is cells × trajectories × cap frames however long
the stream runs. Below the cap nothing is evicted and the pairs are those of an unbounded index.
Pure geometry (no rclpy, no I/O): a frame carries an opaque ``payload`` that the caller gets back
with each pair.
"""
from __future__ import annotations

import itertools
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from icdc_ros.geometry.poses import angle_between_deg


@dataclass(frozen=True)
class TrainingRule:
    """Parameters of the rule (defaults: the paper's 6 m / 2 per loop; ours: angle, gap, spacing)."""
    ref_spacing_m: float = 6.0
    max_distance_m: float = 6.0
    max_angle_deg: float = 45.0
    per_visit: int = 2
    query_spacing_m: float = 2.0
    visit_gap_s: float = 5.0
    min_intra_baseline_m: float = 1.0
    cell_m: float = 2.0
    max_frames_per_cell: int = 4  # per trajectory per cell: ~ the newest 4 loops at driving speed


@dataclass(frozen=True)
class StreamFrame:
    """One frame: identity ``<traj>/<cam>/<stamp_ns>``, its trajectory, stamp, pose T_w_c, payload."""
    name: str
    traj: str
    stamp_ns: int
    T_w_c: np.ndarray
    payload: Any = None

    @property
    def center(self) -> np.ndarray:
        return self.T_w_c[:3, 3]

    @property
    def axis(self) -> np.ndarray:
        return self.T_w_c[:3, 2]


@dataclass
class _Visit:
    ref: StreamFrame
    frames: list[StreamFrame] = field(default_factory=list)

    @property
    def last_ns(self) -> int:
        return self.frames[-1].stamp_ns


class SpatialIndex:
    """Frames in a grid of ``cell_m`` cells, at most ``cap`` per trajectory per cell (the oldest evicted)."""

    def __init__(self, cell_m: float, cap: int):
        if int(cap) < 1:
            raise ValueError(f"max_frames_per_cell must be >= 1, got {cap}")
        self.cell_m, self.cap = float(cell_m), int(cap)
        self.cells: dict[tuple[int, int, int], list[StreamFrame]] = defaultdict(list)
        self.evicted = 0

    def _key(self, c: np.ndarray) -> tuple[int, int, int]:
        return tuple(np.floor(np.asarray(c) / self.cell_m).astype(int))

    def add(self, f: StreamFrame) -> StreamFrame | None:
        """Index ``f``; returns the frame it evicted (its trajectory's oldest in the cell), if any."""
        cell = self.cells[self._key(f.center)]
        same = [k for k, g in enumerate(cell) if g.traj == f.traj]
        out = None
        if len(same) >= self.cap:
            out = cell.pop(same[0])  # cells keep arrival order, so this is the oldest
            self.evicted += 1
        cell.append(f)
        return out

    def within(self, c: np.ndarray, radius_m: float) -> Iterator[StreamFrame]:
        lo, hi = self._key(c - radius_m), self._key(c + radius_m)
        for i in range(lo[0], hi[0] + 1):
            for j in range(lo[1], hi[1] + 1):
                for k in range(lo[2], hi[2] + 1):
                    for f in self.cells.get((i, j, k), ()):
                        if np.linalg.norm(f.center - c) <= radius_m:
                            yield f

    def __len__(self) -> int:
        return sum(map(len, self.cells.values()))

    def __iter__(self) -> Iterator[StreamFrame]:
        for cell in self.cells.values():
            yield from cell


class TrainingStream:
    """Incremental training-pair selection for the trajectories of one place (see module docstring).

    ``add(frame)`` → list of (reference, query) ``StreamFrame`` pairs decided by this frame;
    ``flush()`` → the pairs of all visits still open. Counters in ``stats``; :meth:`held` → the frames
    (and so payloads) the stream keeps.
    """

    def __init__(self, rule: TrainingRule | None = None):
        self.rule = rule or TrainingRule()
        self.frames: dict[str, SpatialIndex] = {}     # per trajectory
        self.refs = SpatialIndex(self.rule.cell_m, self.rule.max_frames_per_cell)
        self._last_ref: dict[str, np.ndarray] = {}
        self._latest_ns: dict[str, int] = {}
        self._open: dict[str, list[_Visit]] = defaultdict(list)   # by query trajectory
        self.stats = defaultdict(int)
        self.last_was_reference = False  # whether the last frame added became a reference keyframe

    # -- helpers ---------------------------------------------------------------------------------
    def _covisible(self, ref: StreamFrame, f: StreamFrame) -> bool:
        r = self.rule
        return (np.linalg.norm(f.center - ref.center) <= r.max_distance_m
                and float(angle_between_deg(f.axis[None], ref.axis[None])[0]) <= r.max_angle_deg)

    def _select(self, visit: _Visit) -> list[tuple[StreamFrame, StreamFrame]]:
        r, ref = self.rule, visit.ref
        cands = []
        for f in visit.frames:
            if f.name == ref.name:
                self.stats["rejected_identical"] += 1
                continue
            if f.traj == ref.traj and np.linalg.norm(f.center - ref.center) < r.min_intra_baseline_m:
                self.stats["rejected_degenerate"] += 1
                continue
            cands.append(f)
        cands.sort(key=lambda f: (float(np.linalg.norm(f.center - ref.center)), f.stamp_ns))
        picked: list[StreamFrame] = []
        for f in cands:
            if len(picked) >= r.per_visit:
                break
            if all(np.linalg.norm(f.center - p.center) >= r.query_spacing_m for p in picked):
                picked.append(f)
        self.stats["visits"] += 1
        self.stats["pairs"] += len(picked)
        return [(ref, q) for q in picked]

    def _close_ready(self, traj: str, final: bool = False) -> list[tuple[StreamFrame, StreamFrame]]:
        gap = int(self.rule.visit_gap_s * 1e9)
        now = self._latest_ns.get(traj, 0)
        out, still = [], []
        for v in self._open[traj]:
            if final or now - v.last_ns > gap:
                out += self._select(v)
            else:
                still.append(v)
        self._open[traj] = still
        return out

    def _extend(self, ref: StreamFrame, f: StreamFrame) -> None:
        """Put ``f`` (newest frame of its trajectory) into ref's open visit of that trajectory, or open one."""
        gap = int(self.rule.visit_gap_s * 1e9)
        for v in self._open[f.traj]:
            if v.ref.name == ref.name and f.stamp_ns - v.last_ns <= gap:
                v.frames.append(f)
                return
        self._open[f.traj].append(_Visit(ref, [f]))

    # -- API ---------------------------------------------------------------------------------------
    def add(self, frame: StreamFrame) -> list[tuple[StreamFrame, StreamFrame]]:
        """Feed one frame (stamp order within its trajectory); returns the pairs this frame decided."""
        r = self.rule
        self.last_was_reference = False
        T = np.asarray(frame.T_w_c, np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            self.stats["rejected_bad_pose"] += 1
            return []
        if frame.stamp_ns <= self._latest_ns.get(frame.traj, -1):
            self.stats["rejected_out_of_order"] += 1
            return []
        self.stats["frames"] += 1
        self._latest_ns[frame.traj] = frame.stamp_ns
        index = self.frames.setdefault(frame.traj, SpatialIndex(r.cell_m, r.max_frames_per_cell))
        if index.add(frame) is not None:
            self.stats["evicted_cell_full"] += 1
        # 1. as a query frame: extend the visits of the references near it
        for ref in self.refs.within(frame.center, r.max_distance_m):
            if self._covisible(ref, frame):
                self._extend(ref, frame)
        # 2. is it a reference? then collect its visits among the frames already indexed (itself included)
        last = self._last_ref.get(frame.traj)
        if last is None or np.linalg.norm(frame.center - last) >= r.ref_spacing_m:
            self._last_ref[frame.traj] = frame.center
            self.stats["references"] += 1
            self.last_was_reference = True
            if self.refs.add(frame) is not None:
                self.stats["evicted_refs_cell_full"] += 1
            for idx in self.frames.values():
                near = sorted((f for f in idx.within(frame.center, r.max_distance_m) if self._covisible(frame, f)),
                              key=lambda f: f.stamp_ns)
                for f in near:
                    self._extend(frame, f)
            return [p for traj in sorted(self._open) for p in self._close_ready(traj)]
        return self._close_ready(frame.traj)

    def held(self) -> list[StreamFrame]:
        """The distinct frames the stream keeps (indexed, references, in open visits): what its memory is."""
        seen: dict[str, StreamFrame] = {}
        for f in itertools.chain(*self.frames.values(), self.refs,
                                 (g for vs in self._open.values() for v in vs for g in (v.ref, *v.frames))):
            seen.setdefault(f.name, f)
        return list(seen.values())

    def flush(self) -> list[tuple[StreamFrame, StreamFrame]]:
        """End of stream: decide every open visit (in trajectory then opening order)."""
        out = []
        for traj in sorted(self._open):
            out += self._close_ready(traj, final=True)
        return out
