"""Training/rendering configuration of block NeRFs (one dataclass; its hash names compatible weights), and the
process's compute device and thread count."""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, fields

import torch

from icdc_ros.utils import InputError


SAMPLERS = ("proposal", "occupancy", "naive")


@dataclass(frozen=True)
class NerfConfig:
    # blocks (paper: ≈ 64 m between the farthest frames, +20 % buffer per dimension)
    block_size_m: float = 64.0
    block_buffer: float = 0.2
    min_frames: int = 5
    min_points: int = 50
    # normalisation (paper: drop points > 64 m, unit box 3 m, nested boxes up to ×64, 128 steps/axis)
    max_point_distance_m: float = 64.0
    unit_box_m: float = 3.0
    cascades: int = 7                 # boxes ×1 … ×64
    grid_resolution: int = 32         # occupancy cells per axis per box (paper/instant-ngp: 128; CPU: 32)
    # field (sized so that one block's fp16 weights are ≈ 0.4 MB)
    hash_levels: int = 12
    hash_log2_size: int = 13
    hash_features: int = 2
    hash_base_res: int = 16           # cells per axis of the ×64 box, coarsest level
    hash_max_res: int = 4096          # finest level (192 m / 4096 ≈ 5 cm)
    hidden: int = 64
    geo_features: int = 15
    # sampling
    sampler: str = "proposal"         # proposal (a small density net bounds the field's weights, mip-NeRF 360)
                                      # | occupancy (grid-pruned, the field as its own proposal)
                                      # | naive (64 uniform in disparity)
    n_candidates: int = 64            # proposal samples per ray, log-spaced (pruned by the grid in occupancy)
    prop_levels: int = 5              # proposal density net: hash grid levels, table size, finest level, MLP width
    prop_log2_size: int = 12
    prop_max_res: int = 512
    prop_hidden: int = 16
    interlevel_weight: float = 1.0    # the proposal's weights must bound the field's (mip-NeRF 360 L_prop)
    distortion_weight: float = 0.0    # mip-NeRF 360 L_dist on every ray: compact, opaque surfaces
    n_fine: int = 32                  # importance samples per ray (these carry the gradients)
    n_naive: int = 64
    near_m: float = 0.5
    far_m: float = 100.0
    opacity_threshold: float = 0.5
    occupancy_threshold: float = 0.01  # a cell is occupied when its opacity over one cell exceeds this
    grid_update_every: int = 16
    grid_decay: float = 0.95
    # training
    rays_per_step: int = 512
    depth_rays_per_step: int = 128
    lr: float = 2e-2
    depth_weight: float = 0.2         # DS-NeRF ray-termination cross-entropy
    depth_l1_weight: float = 0.2      # relative L1 on the expected depth of keypoint rays
    depth_sigma_rel: float = 0.01     # σ of the keypoint depth prior: rel · z + abs
    depth_sigma_abs_m: float = 0.03
    # dense stereo depth (stereo bags only; icdc_ros.nerf.stereo): SGBM pixels per cam0 frame as extra depth
    # rays, each with σ = max(keypoint σ, z² σ_d / (f B)); 0 = off (the map's points only). Its effect:
    # bench/RESULTS_correspondences.md
    stereo_points_per_frame: int = 500
    stereo_rays_per_step: int = 128
    stereo_min_disparity_px: float = 3.0
    stereo_disparity_sigma_px: float = 0.3
    stereo_consistency_px: float = 0.0   # > 0: keep SGBM pixels that a neighbouring stereo frame sees alike
    stereo_filter: bool = True           # dark-image filters of SGBM (icdc_ros.nerf.stereo.sgbm_depth)
    stereo_consistency_min_share: float = 0.05   # fewer of a frame's pixels confirmed: it keeps them all
    # planarity prior (what stereo leaves unsupervised: a dark road, a plain wall): on random plus-shaped 5-pixel
    # patches (arms of planarity_stride_px) of the training images, the second differences of inverse depth along
    # x and y (zero on any plane: there 1/z is affine in the pixel coordinates) relative to the centre's inverse
    # depth, Charbonnier-penalised, down-weighted at image edges (exp(−|∇I| / tau)); 0 = off (the committed
    # blocks). bench/RESULTS_sample.md, "What the depth error is made of", measures it.
    planarity_weight: float = 0.0
    planarity_patches: int = 64
    planarity_stride_px: int = 4
    planarity_edge_tau: float = 0.05
    runs: int = 1                     # runs per try, each on a slightly transformed scene (paper: several)
    max_tries: int = 3                # tries (of `runs` runs) before the block is abandoned
    keypoint_error_threshold_m: float = 1.0  # a run is good when its mean keypoint depth error is below this
    collapse_ratio: float = 0.2       # collapse: median rendered keypoint depth < ratio · median keypoint depth
    check_every: int = 100
    checkpoint_every_s: float = 30.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.sampler not in SAMPLERS:
            raise InputError(f"nerf config: sampler must be one of {', '.join(SAMPLERS)}, got {self.sampler!r}")
        if not (0 < self.opacity_threshold < 1):
            raise InputError(f"nerf config: opacity_threshold must be in (0, 1), got {self.opacity_threshold}")
        if self.block_size_m <= 0 or self.block_buffer < 0:
            raise InputError("nerf config: block_size_m must be > 0 and block_buffer >= 0")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "NerfConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise InputError(f"nerf config: unknown keys {sorted(unknown)}")
        return cls(**d)

    def field_hash(self) -> str:
        """Hash of the options that shape the weights file (a checkpoint must match it to load)."""
        keys = ("cascades", "grid_resolution", "hash_levels", "hash_log2_size", "hash_features", "hash_base_res",
                "hash_max_res", "hidden", "geo_features")
        shape = {k: getattr(self, k) for k in keys}
        if self.sampler == "proposal":      # only then are the proposal net's weights in the file
            shape.update({k: getattr(self, k) for k in ("prop_levels", "prop_log2_size", "prop_max_res", "prop_hidden")})
        return sha256_json(shape)[:16]

    def hash(self) -> str:
        return sha256_json(self.to_dict())[:16]


def sha256_json(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def device() -> torch.device:
    """CUDA when present, else the CPU. No side effect on torch's thread count: that is the process's
    choice (its entry point calls :func:`threads_from_env`; ``icdc experiment`` and the main job set theirs)."""
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


def threads_from_env() -> int:
    """For the NeRF verbs' and the depth_renderer node's processes: on CPU, torch intra-op threads =
    $ICDC_TORCH_THREADS (default 1: on a shared, loaded machine more OpenMP threads spin against each other
    and a training step gets slower; docs/design.md §7). Returns the count. Only process entry points call it: a
    library call that changed it would change the thread count of every later stage of its caller."""
    n = max(1, int(os.environ.get("ICDC_TORCH_THREADS", "1")))
    if not torch.cuda.is_available():
        torch.set_num_threads(n)
    return n
