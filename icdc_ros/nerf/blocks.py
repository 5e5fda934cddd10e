"""Blocks of one trajectory (paper §V-B): frames are partitioned *by position* (so revisits of a place
fall into the same block) into axis-aligned boxes whose farthest frames are at most ``block_size_m``
apart; each box is expanded by ``block_buffer`` (20 %) of its size along each dimension, and the frames
inside the expanded box train the block. Every frame has exactly one designated block (the partition
cell it fell into) — the one that renders it."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Block:
    index: int
    lo: np.ndarray          # 3, core box (designated frames' camera centres), world metres
    hi: np.ndarray
    lo_buf: np.ndarray      # 3, buffered box (training frames)
    hi_buf: np.ndarray
    designated: list[int]   # frame indices rendered by this block
    training: list[int]     # frame indices inside the buffered box (⊇ designated)

    @property
    def name(self) -> str:
        return f"block_{self.index:03d}"

    def to_dict(self) -> dict:
        return {"index": self.index, "lo": self.lo.tolist(), "hi": self.hi.tolist(), "lo_buf": self.lo_buf.tolist(),
                "hi_buf": self.hi_buf.tolist(), "designated": self.designated, "training": self.training}

    @classmethod
    def from_dict(cls, d: dict) -> "Block":
        return cls(int(d["index"]), *(np.asarray(d[k], np.float64) for k in ("lo", "hi", "lo_buf", "hi_buf")),
                   list(d["designated"]), list(d["training"]))


def _split(idx: np.ndarray, C: np.ndarray, size_m: float) -> list[np.ndarray]:
    """Recursive split along the longest box axis into ceil(extent / size) quantile slabs until the
    farthest two frames of each cell are ≤ size apart."""
    P = C[idx]
    ext = P.max(0) - P.min(0)
    if len(idx) <= 1 or np.linalg.norm(ext) <= size_m:
        return [idx]
    ax = int(np.argmax(ext))
    k = max(2, int(np.ceil(np.linalg.norm(ext) / size_m)))
    order = idx[np.argsort(P[:, ax], kind="stable")]
    return [c for part in np.array_split(order, k) if len(part) for c in _split(np.sort(part), C, size_m)]


def make_blocks(centers: np.ndarray, block_size_m: float = 64.0, buffer: float = 0.2,
                min_buffer_m: float = 2.0) -> list[Block]:
    """Partition camera centres (N×3, world metres) into blocks; blocks are ordered by their first frame."""
    C = np.asarray(centers, np.float64)
    cells = sorted(_split(np.arange(len(C)), C, block_size_m), key=lambda c: int(c.min()))
    blocks = []
    for i, cell in enumerate(cells):
        lo, hi = C[cell].min(0), C[cell].max(0)
        pad = np.maximum(buffer * (hi - lo), min_buffer_m * buffer) / 2 + 1e-6
        lo_b, hi_b = lo - pad, hi + pad
        inside = np.flatnonzero(np.all((C >= lo_b) & (C <= hi_b), axis=1))
        training = sorted(set(inside.tolist()) | set(cell.tolist()))
        blocks.append(Block(i, lo, hi, lo_b, hi_b, sorted(cell.tolist()), training))
    return blocks


def block_for_position(blocks: list[Block], center: np.ndarray) -> Block | None:
    """The block that renders a camera at ``center``: the core box that contains it, else the nearest core
    box among the buffered boxes that contain it, else None (outside every block)."""
    c = np.asarray(center, np.float64)

    def dist(b: Block) -> float:
        return float(np.linalg.norm(np.maximum(0, np.maximum(b.lo - c, c - b.hi))))

    cands = [b for b in blocks if np.all(c >= b.lo_buf) and np.all(c <= b.hi_buf)]
    return min(cands, key=dist) if cands else None
