"""The experiment's methods (family, training source) and its configuration."""
from __future__ import annotations

from dataclasses import dataclass, field

FAMILY_DEFAULT = {"r2d2": "r2d2_default", "silk": "silk_homography"}


@dataclass(frozen=True)
class Method:
    family: str            # r2d2 | silk
    source: str | None     # training correspondences (None: not trained)
    note: str


METHODS: dict[str, Method] = {
    "r2d2_default": Method("r2d2", None, "official r2d2_WASF_N16 weights"),
    "r2d2_homography": Method("r2d2", "homography", "fine-tuned on random homographies of the training images"),
    "r2d2_sparse": Method("r2d2", "sparse", "fine-tuned on sparse-map correspondences (the refined map's keypoints of I with their map depth, "
                           "reprojected into J: the paper's variant)"),
    "r2d2_icdc": Method("r2d2", "icdc", "fine-tuned on iCDC correspondences (NeRF depth)"),
    "r2d2_oracle": Method("r2d2", "oracle", "fine-tuned on true-depth correspondences (upper reference)"),
    "silk_homography": Method("silk", "homography", "SiLK from scratch on random homographies"),
    "silk_icdc": Method("silk", "icdc", "SiLK from scratch on iCDC correspondences"),
}
# The default method set: the R2D2 family (SiLK trains from scratch, which the CPU budget cannot show; its
# methods run when asked with --methods)
DEFAULT_METHODS = tuple(m for m, v in METHODS.items() if v.family == "r2d2")
UNAVAILABLE = {"superpoint": "SuperPoint (the paper's lower bound): no weights reachable offline"}


@dataclass
class ExperimentConfig:
    methods: tuple[str, ...] = DEFAULT_METHODS
    seeds: int = 3
    test_place: str | None = None          # default: the last place in sorted order
    r2d2_weights: str | None = None        # default: registry.R2D2_DEFAULT_WEIGHTS
    nerf_root: str | None = None           # ROOT/<place>/<traj>/blocks.json; None: <bags>/nerf when present
    nerf_minutes: float = 2.0              # per block, when the NeRFs are trained here
    nerf_config: dict = field(default_factory=dict)  # NerfConfig overrides for blocks trained here
    render_scale: float = 0.25             # NeRF depth scale for correspondences (CPU)
    r2d2_steps: int = 150                  # fine-tuning steps per run (5× the 30 steps of 2 × 128² before)
    silk_steps: int = 150
    batch: int | None = None               # None: the trainer's device default
    crop: int | None = None
    lr: float = 1e-4
    sampler: str = "r2d2"                  # R2D2 training pipeline: naver/r2d2's (r2d2) or our own (ours)
    poses: str = "map"                     # render and reproject at the refined map's poses (map) or the bags' (bag)
    max_keypoints: int = 512               # per image, every network (keypoint_rule); the sample's calibrated k
    keypoint_rule: str = "top-k"           # features.registry.KEYPOINT_RULES
    r2d2_options: dict = field(default_factory=lambda: {"min_size": 64})  # pyramid down to 64 px (calibrated with the sample)
    bench_poses: str = "auto"              # truth | map | auto (truth when the bags have it)
    threads: int = 0                       # torch intra-op threads (0: leave as is)
    jobs: int = 1                          # worker processes the runs (method × seed) were split over (experiment/jobs.py)
