"""poses.txt (docs/design.md §5): ``frame_identity tx ty tz qx qy qz qw`` per line, T_w_c (camera-to-world),
quaternion x, y, z, w; ``#`` starts a comment line. The one reader/writer of the format."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from icdc_ros.data import bagio
from icdc_ros.geometry.poses import pose_from_tq, pose_to_tq
from icdc_ros.utils import InputError, atomic_write_text


def read_poses_txt(path: Path) -> dict[str, np.ndarray]:
    """{frame identity: 4×4 T_w_c}; a malformed line raises InputError naming file and line number."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"poses file {path} does not exist")
    poses: dict[str, np.ndarray] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            bagio.parse_frame_identity(parts[0])
            vals = [float(v) for v in parts[1:]]
            if len(vals) != 7 or not np.all(np.isfinite(vals)):
                raise ValueError("expected 7 finite numbers tx ty tz qx qy qz qw")
            poses[parts[0]] = pose_from_tq(vals[:3], vals[3:])
        except (ValueError, InputError) as exc:
            raise InputError(f"{path}:{n}: bad pose line {line!r}: {exc}") from exc
    return poses


def read_map_poses(path: Path) -> dict[str, np.ndarray]:
    """{frame identity: T_w_c} of a map: ``path`` is a poses.txt, a directory holding one (``MAP_DIR/joint``)
    or a map directory holding ``joint/poses.txt``. What ``--poses`` of ``icdc render-depth`` and ``icdc
    correspondences`` reads, so that depth is rendered at, and matches reprojected with, the refined poses."""
    p = Path(path)
    if p.is_dir():
        p = next((c for c in (p / "poses.txt", p / "joint" / "poses.txt") if c.is_file()), p / "poses.txt")
    poses = read_poses_txt(p)
    if not poses:
        raise InputError(f"--poses {path}: {p} holds no pose")
    return poses


def write_poses_txt(path: Path, poses: Mapping[str, np.ndarray], comment: str = "") -> None:
    """Write {frame identity: T_w_c} atomically, in the mapping's order."""
    head = "# frame_identity tx ty tz qx qy qz qw (T_w_c, camera-to-world)\n"
    if comment:
        head += "".join(f"# {c}\n" for c in comment.splitlines())
    rows = []
    for name, T in poses.items():
        t, q = pose_to_tq(np.asarray(T))
        rows.append(" ".join([name] + [f"{x:.9f}" for x in (*t, *q)]) + "\n")
    atomic_write_text(path, head + "".join(rows))
