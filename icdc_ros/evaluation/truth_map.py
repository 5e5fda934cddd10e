"""TESTS AND BENCHMARKS ONLY: a stand-in map built from a synthetic bag's *ground-truth* depth.

Samples ``per_frame`` pixels per frame, takes their true z-depth with multiplicative noise
(``noise_rel``), lifts them into the world with the frame's pose — the bag's ``camera/pose`` (GNSS + VIO,
what a recording gives) or, with ``poses="truth"``, ``ground_truth/pose`` (a map without pose error, to
measure the NeRF alone) — and writes a COLMAP model
(pycolmap) whose image names are frame identities — the same format ``icdc refine-map`` writes, so that
the NeRF code consumes the standard model either way. Never use it to train for real: it reads the truth.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from icdc_ros.data import bagio
from icdc_ros.sfm.frames import load_trajectory
from icdc_ros.sfm.triangulate import build_reconstruction


def truth_depths(bag: Path) -> dict[int, np.ndarray]:
    traj = bagio.bag_trajectory(bag)
    t = bagio.topic(traj, "ground_truth/depth")
    return {bagio.stamp_ns_of(m.decode().header): bagio.image_from_msg(m.decode()) for m in bagio.iter_bag(bag, [t])}


def write_truth_map(bags: list[Path], out: Path, per_frame: int = 300, noise_rel: float = 0.01,
                    max_depth_m: float = 64.0, seed: int = 0, poses: str = "bag") -> Path:
    """Write ``out/joint/`` (COLMAP model + poses.txt); returns the model path. Each point is exact in its
    camera's frame (up to the depth noise) and placed in the world by the frame's ``poses`` pose, so a
    ``bag`` map carries the recording's pose error and a ``truth`` map none."""
    if poses not in ("bag", "truth"):
        raise ValueError(f"poses must be 'bag' or 'truth', got {poses!r}")
    rng = np.random.default_rng(seed)
    names, cams, cam_ids, frame_poses, kps, pts, tracks = [], [], [], [], [], [], []
    for b, bag in enumerate(bags):
        tr = load_trajectory(bag, "cam0", images=False)
        if poses == "truth" and tr.T_gt is None:
            raise ValueError(f"{bag}: no ground_truth/pose for poses='truth'")
        depth = truth_depths(bag)
        for i, (name, s) in enumerate(zip(tr.names, tr.stamps_ns)):
            D = depth[int(s)]
            ys, xs = np.nonzero(np.isfinite(D) & (D > 0.5) & (D < max_depth_m))
            sel = rng.choice(len(xs), size=min(per_frame, len(xs)), replace=False)
            uv = np.stack([xs[sel], ys[sel]], -1).astype(np.float64)
            z = D[ys[sel], xs[sel]] * (1 + noise_rel * rng.standard_normal(len(sel)))
            Xc = tr.camera.unproject(uv, z)
            T = tr.T_gt[i] if poses == "truth" else tr.T_w_c[i]
            k = len(names)
            for j, X in enumerate(Xc @ T[:3, :3].T + T[:3, 3]):
                pts.append(X)
                tracks.append(np.array([[k, j]]))
            names.append(name), cams.append(tr.camera), cam_ids.append(b + 1), frame_poses.append(T), kps.append(uv)
    rec = build_reconstruction(names, cams, cam_ids, np.stack(frame_poses), kps, np.array(pts), tracks)
    model = Path(out) / "joint"
    model.mkdir(parents=True, exist_ok=True)
    rec.write(str(model))
    from icdc_ros.data.poses_io import write_poses_txt

    write_poses_txt(model / "poses.txt", dict(zip(names, frame_poses)), "truth-derived TEST map")
    return model
