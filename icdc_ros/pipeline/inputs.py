"""The online graph's inputs: every bad input refused before any node exists, the training places'
poses files merged into the one file the player publishes, and each trajectory's NeRF directory."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from icdc_ros.data import bagio
from icdc_ros.data.poses_io import read_poses_txt, write_poses_txt
from icdc_ros.pipeline.config import OnlineConfig
from icdc_ros.utils import InputError


def check_inputs(train_bags: list[Path], query_bag: Path, map_bags: list[Path], nerf_dir_for: dict[str, Path],
                 poses_files: list[Path], r2d2_weights: Path, cfg: OnlineConfig) -> dict[str, Path]:
    """Every bad input as one InputError before any node exists; returns {traj: bag} of the training bags."""
    if not Path(r2d2_weights).is_file():
        raise InputError(f"R2D2 weights {r2d2_weights} not found (download r2d2_WASF_N16.pt from naver/r2d2; "
                         "they are CC BY-NC-SA and do not ship with the code)")
    if not train_bags:
        raise InputError("no training bags")
    trajs: dict[str, Path] = {}
    for b in [*train_bags, query_bag, *map_bags]:
        if not (Path(b) / "metadata.yaml").is_file():
            raise InputError(f"bag {b} does not exist (no metadata.yaml)")
    for b in train_bags:
        t = bagio.bag_trajectory(b)
        if t in trajs:
            raise InputError(f"trajectory {t} appears twice in the training bags ({trajs[t]}, {b})")
        trajs[t] = Path(b)
    if not map_bags:
        raise InputError("no map bags for the localizer's reference map")
    from icdc_ros.nerf.render import load_renderer

    for t, b in trajs.items():
        nd = nerf_dir_for.get(t)
        if nd is None or not (Path(nd) / t / "blocks.json").is_file():
            raise InputError(f"no NeRF for training trajectory {t}: {nd or 'no NERF_DIR given'}/{t}/blocks.json missing "
                             "(icdc train-nerf)")
        r = load_renderer(nd, t)  # stale blocks are refused here
        r.check_bag(b)
        if not r.models:
            raise InputError(f"NeRF of {t} in {nd}: no trained block ({r.abandoned})")
    if not poses_files:
        raise InputError("no refined poses files (the player publishes them as camera/pose)")
    for f in poses_files:
        if not Path(f).is_file():
            raise InputError(f"poses file {f} not found")
    if cfg.executor not in ("single", "events"):
        raise InputError(f"executor must be single or events, got {cfg.executor!r}")
    if cfg.train_steps < 1 or cfg.checkpoint_every_steps < 1:
        raise InputError("train_steps and checkpoint_every_steps must be >= 1")
    return trajs


def merge_poses(files: list[Path], out: Path) -> int:
    """One poses.txt of every frame of ``files`` (frame identities carry the trajectory, so places never clash)."""
    poses: dict[str, np.ndarray] = {}
    for f in files:
        for name, T in read_poses_txt(Path(f)).items():
            if name in poses and not np.allclose(poses[name], T):
                raise InputError(f"frame {name} has two different poses in {files}")
            poses[name] = T
    write_poses_txt(out, poses, "merged by launch_scripts/pipeline.py from " + " ".join(map(str, files)))
    return len(poses)


def nerf_map(nerf_dirs: list[Path], trajs: list[str]) -> dict[str, Path]:
    """Trajectory → the first NERF_DIR holding <traj>/blocks.json (missing ones are left out: InputError later)."""
    return {t: next(d for d in nerf_dirs if (d / t / "blocks.json").is_file())
            for t in trajs if any((d / t / "blocks.json").is_file() for d in nerf_dirs)}
