"""The online graph's configuration (every knob of the graph) and the topics it plays."""
from __future__ import annotations

from dataclasses import dataclass, field

TRAIN_TOPICS = ["camera/image_raw", "camera/camera_info", "camera/pose", "domain"]
QUERY_TOPICS = ["camera/image_raw", "camera/camera_info"]
QUERY_NS = "query"


@dataclass
class OnlineConfig:
    """Every knob of the graph. The CPU defaults fit the sample's graph into about half the main job's
    9 minutes on 2 cores (bench/RESULTS_pipeline.md); GPU users scale up steps, batch, crop,
    query_every → 1, map_every → 1."""

    render_scale: float = 0.125            # 50×25 renders of the 400×200 sample (0.25: 8× the time per frame on 2 cores, bench/RESULTS_sample.md)
    train_steps: int = 60                  # extractor_trainer max_steps (≥ 60 of 2 × 128²: the experiment-protocol budget)
    batch: int = 2
    crop: int = 128
    checkpoint_every_steps: int = 60       # also the held-out loss period; one checkpoint (each costs the localizer a map re-description)
    r2d2_options: dict = field(default_factory=lambda: {"min_size": 64})  # R2D2 pyramid down to 64 px (the calibration's)
    max_keypoints: int = 512               # the sample's calibrated k (bench/RESULTS_sample.md)
    timeout_s: float = 1200.0              # hard bound on the whole graph (a hang ends with a report, not never)
    lr: float = 1e-4
    seed: int = 0
    device: str = ""                       # cpu | cuda ('' = cuda when present)
    held_out_fraction: float = 0.1
    query_every: int = 5                   # localize every N-th query frame per network
    map_every: int = 2                     # every N-th frame of map_bags in the localizer's map ...
    max_map_images: int = 20               # ... raised so the map holds at most this many (each is re-described per checkpoint)
    map_poses: str = "truth"               # poses of the map frames: truth (ground_truth/pose) | poses.txt | MAP_DIR
    k: int = 5                             # map images retrieved per query
    min_inliers: int = 12
    ref_spacing_m: float = 6.0             # generator's reference keyframe spacing (paper: 6 m)
    executor: str = "single"               # single | events (never multi-threaded)
    torch_threads: int = 0                 # 0 = leave torch's count as the process set it
    idle_s: float = 10.0                   # a stage with no progress for this long after its input ended is over
    view: bool = False                     # the Foxglove live view (icdc_ros.view) on 127.0.0.1:view_port
    view_port: int = 8765
    view_record: str = ""                  # MCAP file the live view's channels are recorded to ("" = none)


def set_torch_threads(cfg: OnlineConfig) -> None:
    """torch's intra-op threads for the whole graph (``cfg.torch_threads``; 0 leaves them)."""
    if cfg.torch_threads:
        import torch

        torch.set_num_threads(cfg.torch_threads)
