"""Depth rendering from block NeRFs: ``load_renderer`` (the contract the correspondence generator and the
``depth_renderer`` node use) and ``icdc render-depth`` (docs/design.md §5 depth files).

``load_renderer(nerf_dir, traj).render_depth(T_w_c, camera)`` → H×W float32 z-depth in metres (NaN =
not absorbed / no block), rendered by the frame's designated block: the block whose core box holds the
camera centre (else the nearest among the buffered boxes that hold it). A pose outside every block gives
an all-NaN image and a diagnostic (``last_status``), never an exception.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from icdc_ros.data import bagio
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import camera_center
from icdc_ros.nerf import manifest as mf
from icdc_ros.nerf.blocks import Block, block_for_position
from icdc_ros.nerf.config import NerfConfig, device, threads_from_env
from icdc_ros.nerf.field import NerfField
from icdc_ros.nerf.normalize import SceneTransform, camera_rays
from icdc_ros.nerf.sampler import OccupancyGrid, render_batched
from icdc_ros.utils import InputError, atomic_write_bytes, check_output_path, load_weights_only, logger


@dataclass
class BlockModel:
    block: Block
    manifest: dict
    cfg: NerfConfig
    tf: SceneTransform
    field: NerfField
    grid: OccupancyGrid | None

    @classmethod
    def load(cls, tdir: Path, man: dict) -> "BlockModel":
        path = tdir / f"{man.get('name')}.json"
        with mf.reading(path, "block manifest"):
            mf.check_block_manifest(man, path)
            cfg = mf.config_of(man)
            wpath = tdir / man["weights"]
            sha = man["weights_sha256"]
            block, tf = Block.from_dict(man["block"]), SceneTransform.from_dict(man["transform"])
        if not wpath.is_file():
            raise InputError(f"{wpath}: the weights file that {path} names does not exist")
        if mf.sha256_file(wpath) != sha:
            raise InputError(f"{wpath}: weights do not match the manifest's sha256 (stale or damaged block)")
        w = load_weights_only(wpath, "NeRF block weights")
        dev = device()
        with mf.reading(wpath, "NeRF block weights"):
            field = NerfField(cfg, int(w["channels"])).to(dev)
            try:
                field.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in w["field"].items()})
            except RuntimeError as exc:
                raise InputError(f"{wpath}: weights do not fit the manifest's field config "
                                 f"({' '.join(str(exc).split())})") from exc
            field.eval()
            grid = None
            if cfg.sampler == "occupancy":
                grid = OccupancyGrid(cfg.cascades, cfg.grid_resolution, cfg.occupancy_threshold, cfg.grid_decay, dev)
                grid.load_bits(w["occupancy"])
        return cls(block, man, cfg, tf, field, grid)

    def render(self, T_w_c: np.ndarray, camera: PinholeCamera) -> dict[str, np.ndarray]:
        """depth (crossing), depth_expected, depth_spread (0.25 to 0.75 crossing; H×W float32 metres), rgb
        (H×W×C float32 in [0, 1])."""
        uv = camera.pixel_grid().reshape(-1, 2)
        o, d = camera_rays(np.asarray(T_w_c, np.float64), camera, uv, self.tf)
        dev = next(self.field.parameters()).device
        out = render_batched(self.field, self.grid, self.cfg, torch.from_numpy(o.astype(np.float32)).to(dev),
                             torch.from_numpy(d.astype(np.float32)).to(dev))
        H, W = camera.height, camera.width
        return {"depth": out["depth"].cpu().numpy().reshape(H, W).astype(np.float32),
                "depth_expected": out["depth_expected"].cpu().numpy().reshape(H, W).astype(np.float32),
                "depth_spread": out["depth_spread"].cpu().numpy().reshape(H, W).astype(np.float32),
                "rgb": out["rgb"].cpu().numpy().reshape(H, W, -1).astype(np.float32)}


class TrajectoryRenderer:
    """All trained blocks of one trajectory; picks each pose's designated block."""

    def __init__(self, nerf_dir: Path, traj: str):
        self.nerf_dir, self.traj = Path(nerf_dir), traj
        tdir = mf.traj_dir(nerf_dir, traj)
        self.partition = mf.read_partition(nerf_dir, traj)
        with mf.reading(tdir / "blocks.json", f"NeRF partition of {traj}"):
            self.blocks = [Block.from_dict(b) for b in self.partition["blocks"]]
            provenance, self.designated = self.partition["provenance"], self.partition["designated"]
            set(self.partition["held_out"])
        self.models: dict[int, BlockModel] = {}
        self.abandoned: dict[int, str] = {}
        for b in self.blocks:
            mpath = tdir / f"{b.name}.json"
            if not mpath.is_file():
                self.abandoned[b.index] = "not trained (yet): no manifest"
                continue
            man = mf.read_json(mpath, f"block manifest of {traj}")
            if not isinstance(man, dict):
                raise InputError(f"block manifest of {traj} {mpath} is not a JSON object")
            if man.get("provenance") != provenance:
                raise InputError(f"{mpath}: stale block (provenance {man.get('provenance')} ≠ the "
                                 f"partition's {provenance}); retrain with icdc train-nerf --overwrite")
            with mf.reading(mpath, "block manifest"):
                status = man["status"]
            if status == "trained":
                self.models[b.index] = BlockModel.load(tdir, man)
            else:
                self.abandoned[b.index] = man.get("reason", "")
        self.last_status = ""
        self.last_block: str | None = None

    def check_bag(self, bag: Path) -> None:
        """Refuse a bag whose content differs from the one the blocks were trained on."""
        from icdc_ros.nerf.inputs import bag_digest

        if bag_digest(bag) != self.partition["bag_digest"]:
            raise InputError(f"NeRF blocks of {self.traj} in {self.nerf_dir} were trained on other bag content than "
                             f"{bag} (stale); retrain with icdc train-nerf")

    def block_for(self, T_w_c: np.ndarray, frame: str | None = None) -> Block | None:
        if frame is not None and frame in self.designated:
            return self.blocks[int(self.designated[frame].split("_")[1])]
        return block_for_position(self.blocks, camera_center(T_w_c))

    def render(self, T_w_c: np.ndarray, camera: PinholeCamera, frame: str | None = None) -> dict[str, np.ndarray] | None:
        b = self.block_for(T_w_c, frame)
        self.last_block = b.name if b is not None else None
        if b is None:
            self.last_status = f"pose at {np.round(camera_center(T_w_c), 2).tolist()} is outside every block of {self.traj}"
        elif b.index not in self.models:
            self.last_status = f"{self.traj}/{b.name} was abandoned: {self.abandoned.get(b.index, '')}"
        else:
            self.last_status = ""
            return self.models[b.index].render(T_w_c, camera)
        logger.warning(self.last_status)
        return None

    def render_depth(self, T_w_c: np.ndarray, camera: PinholeCamera, frame: str | None = None) -> np.ndarray:
        """H×W float32 z-depth in metres, NaN invalid (all NaN when no trained block covers the pose)."""
        out = self.render(T_w_c, camera, frame)
        return out["depth"] if out is not None else np.full((camera.height, camera.width), np.nan, np.float32)


def load_renderer(nerf_dir: Path, traj: str) -> TrajectoryRenderer:
    return TrajectoryRenderer(Path(nerf_dir), traj)


def write_depth(out_dir: Path, frame: str, depth: np.ndarray) -> Path:
    """docs/design.md §5: DIR/<traj>/<cam>/<stamp_ns>.npy (float32, NaN invalid), atomically."""
    import io

    traj, cam, stamp = bagio.parse_frame_identity(frame)
    path = Path(out_dir) / traj / cam / f"{stamp}.npy"
    buf = io.BytesIO()
    np.save(buf, np.asarray(depth, np.float32))
    atomic_write_bytes(path, buf.getvalue())
    return path


def write_intrinsics(out_dir: Path, traj: str, cam: str, camera: PinholeCamera, scale: float) -> None:
    from icdc_ros.utils import atomic_write_text

    atomic_write_text(Path(out_dir) / traj / cam / "intrinsics.json", json.dumps(
        {"width": camera.width, "height": camera.height, "fx": camera.fx, "fy": camera.fy, "cx": camera.cx,
         "cy": camera.cy, "K": camera.K.tolist(), "scale": scale,
         "convention": "z-depth metres float32, NaN invalid; pixel centres at integer coordinates"}, indent=1))


def bag_frames(bag: Path, frames: str, renderer: TrajectoryRenderer, tr=None):
    """(frame identity, T_w_c, camera) of the bag's frames in the NeRF's partition (all or held-out);
    ``tr``: the bag's cam0 trajectory when the caller has already loaded it."""
    from icdc_ros.sfm.frames import load_trajectory

    tr = tr if tr is not None else load_trajectory(bag, "cam0", images=False)
    held = set(renderer.partition["held_out"])
    for name, T in zip(tr.names, tr.T_w_c):
        if frames == "held-out" and name not in held:
            continue
        yield name, T, tr.camera


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--nerf", required=True, type=Path, metavar="NERF_DIR")
    parser.add_argument("--bag", required=True, type=Path, metavar="BAG")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR")
    parser.add_argument("--frames", choices=("all", "held-out"), default="all")
    parser.add_argument("--scale", type=float, default=1.0, metavar="S", help="render scale (e.g. 0.5)")
    parser.add_argument("--poses", type=Path, default=None, metavar="MAP_DIR/joint",
                        help="render at the refined map's poses (poses.txt or its directory) instead of the bag's "
                             "camera/pose; frames without a map pose are skipped and counted")
    parser.add_argument("--nerf-traj", default=None, metavar="TRAJ",
                        help="render the bag's frames with another trajectory's blocks of the same place (a second "
                             "domain's geometry at these poses, e.g. for icdc correspondences --agree); needs --poses "
                             "(a joint map's poses, the frame both trajectories' blocks share)")
    parser.add_argument("--overwrite", action="store_true")


def render_bag(nerf_dir: Path, bag: Path, out: Path, frames: str = "all", scale: float = 1.0,
               overwrite: bool = False, poses: Path | None = None, nerf_traj: str | None = None) -> dict:
    """The library twin of ``icdc render-depth``: depth files of the bag's frames (docs/design.md §5) under ``out``
    (refused when ``out/<traj>`` exists, unless ``overwrite``); returns counts.

    ``poses`` (a map's poses.txt or its directory, :func:`~icdc_ros.data.poses_io.read_map_poses`):
    render at the map's poses instead of the bag's ``camera/pose``; frames without a map pose are skipped,
    counted as ``without_map_pose``.

    ``nerf_traj``: render with that trajectory's blocks instead of the bag's own (its held-out partition
    does not apply: every frame of the bag is rendered; needs ``poses``, since another trajectory's blocks
    share only the joint map's frame with this bag). The files keep the bag's frame identities, so
    ``out`` holds one NeRF's view of the bag."""
    from tqdm import tqdm

    if not (0 < scale <= 4):
        raise InputError(f"--scale must be in (0, 4], got {scale}")
    traj = bagio.bag_trajectory(bag)
    if nerf_traj is not None and poses is None:
        raise InputError("render-depth --nerf-traj needs --poses MAP_DIR/joint (the joint map's frame)")
    if nerf_traj is not None and frames != "all":
        raise InputError("render-depth --nerf-traj renders every frame (--frames held-out is its own NeRF's split)")
    check_output_path(Path(out) / traj, overwrite, "render-depth")
    map_poses = None
    if poses is not None:
        from icdc_ros.data.poses_io import read_map_poses

        map_poses = read_map_poses(poses)
    own = load_renderer(nerf_dir, traj) if nerf_traj is None else None
    if own is not None:
        own.check_bag(bag)
    r = own or load_renderer(nerf_dir, nerf_traj)
    todo = list(bag_frames(bag, frames, own)) if own is not None else list(bag_frames(bag, "all", r))
    without_pose = 0
    if map_poses is not None:
        n = len(todo)
        todo = [(name, map_poses[name], cam) for name, _, cam in todo if name in map_poses]
        without_pose = n - len(todo)
        if without_pose:
            logger.warning("%d frames of %s have no pose in %s: not rendered", without_pose, traj, poses)
    misses = 0
    for name, T, cam in tqdm(todo, desc=f"render {traj}" + (f" with {nerf_traj}" if nerf_traj else "")):
        c = cam.scaled(scale)
        write_depth(out, name, r.render_depth(T, c, name if own is not None else None))
        misses += bool(r.last_status)
        write_intrinsics(out, traj, "cam0", c, scale)
    logger.info("%d depth maps of %s → %s (%d without a trained block)", len(todo), traj, out, misses)
    res = {"traj": traj, "frames": len(todo), "without_block": misses, "nerf_traj": nerf_traj or traj}
    if map_poses is not None:
        res.update(poses=str(poses), without_map_pose=without_pose)
    return res


def run(args: argparse.Namespace) -> int:
    threads_from_env()
    check_output_path(args.out, args.overwrite, "render-depth")
    render_bag(args.nerf, args.bag, args.out, args.frames, args.scale, overwrite=True, poses=args.poses,
               nerf_traj=args.nerf_traj)
    return 0
