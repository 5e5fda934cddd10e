"""Writing correspondence datasets (docs/design.md §5); training reads them with ``icdc_ros.features.dataset``.

Layout of ``DATA_DIR``:

* ``frames/<traj>/<cam>/<stamp_ns>.npz``: ``image`` (uint8 H×W or H×W×3 RGB), ``K`` (3×3 float64),
  ``T_w_c`` (4×4 float64), written once per frame identity.
* ``pairs/<pair_id>.npz``: ``frame_i``, ``frame_j`` (frame identities), ``intra`` (same domain),
  ``source`` (``nerf`` | ``depth`` | ``sparse`` | ``sparse-both`` | ``truth`` | ``homography``), ``matches``
  N×4 float32 ``x_i y_i x_j y_j`` (docs/design.md §3 pixels), ``loop_err_px`` and ``depth_err_m`` (N float32).
* ``manifest.jsonl``: one JSON line per pair (``pair_id``, ``path``, ``frame_i``, ``frame_j``,
  ``intra``, ``source``, ``count``), appended (and flushed) only after the pair file was renamed into
  place, so a reader never sees a line whose file is half written.
"""
from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from icdc_ros.utils import atomic_write_bytes

MANIFEST = "manifest.jsonl"


def pair_id_of(frame_i: str, frame_j: str) -> str:
    """A file-name-safe pair id from two frame identities (``/`` → ``-``, joined by ``__``)."""
    return f"{frame_i.replace('/', '-')}__{frame_j.replace('/', '-')}"


def _npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def write_frame(data_dir: Path, frame: str, image: np.ndarray, K: np.ndarray, T_w_c: np.ndarray) -> Path:
    """Store one frame once (atomic); an existing frame file is kept as it is."""
    path = Path(data_dir) / "frames" / f"{frame}.npz"
    if not path.exists():
        atomic_write_bytes(path, _npz_bytes(image=np.asarray(image, np.uint8), K=np.asarray(K, np.float64),
                                            T_w_c=np.asarray(T_w_c, np.float64)))
    return path


def write_pair(data_dir: Path, frame_i: str, frame_j: str, matches: np.ndarray, intra: bool, source: str,
               loop_err_px: np.ndarray | None = None, depth_err_m: np.ndarray | None = None,
               pair_id: str | None = None, extra: dict | None = None) -> dict:
    """Write ``pairs/<pair_id>.npz`` atomically, then append its manifest line; returns that line's dict."""
    data_dir = Path(data_dir)
    matches = np.asarray(matches, np.float32).reshape(-1, 4)
    n = len(matches)
    loop = np.zeros(n, np.float32) if loop_err_px is None else np.asarray(loop_err_px, np.float32)
    depth = np.full(n, np.nan, np.float32) if depth_err_m is None else np.asarray(depth_err_m, np.float32)
    pair_id = pair_id or pair_id_of(frame_i, frame_j)
    rel = f"pairs/{pair_id}.npz"
    atomic_write_bytes(data_dir / rel, _npz_bytes(frame_i=np.str_(frame_i), frame_j=np.str_(frame_j),
                                                  intra=np.bool_(intra), source=np.str_(source), matches=matches,
                                                  loop_err_px=loop, depth_err_m=depth))
    entry = dict(pair_id=pair_id, path=rel, frame_i=frame_i, frame_j=frame_j, intra=bool(intra), source=source,
                 count=n, **(extra or {}))
    with open(data_dir / MANIFEST, "a", encoding="utf-8") as f:
        f.write(json.dumps(entry) + "\n")
        f.flush()
        os.fsync(f.fileno())
    return entry
