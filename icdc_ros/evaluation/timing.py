"""Per-stage timing of the library's hot loops, measured on the library's own code path (for bench/)."""
from __future__ import annotations

import time

import numpy as np
import torch

from icdc_ros.features.r2d2 import FusedR2D2, R2D2Extractor, extract_multiscale, to_tensor


class _StageClock:
    """``tick(stage)`` adds the time since the previous tick to ``seconds[stage]``."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self.last = time.perf_counter()

    def tick(self, stage: str) -> None:
        now = time.perf_counter()
        self.seconds[stage] = self.seconds.get(stage, 0.0) + now - self.last
        self.last = now


class _TrunkTimed:
    """A ``FusedR2D2`` whose ``maps`` ticks "trunk" between the trunk and the heads, so that the "network"
    tick ``extract_multiscale`` gives right after ``maps`` times the heads alone."""

    def __init__(self, net: FusedR2D2, tick):
        self.net, self.tick = net, tick

    def maps(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.net.trunk(x)
        self.tick("trunk")
        return (x, *self.net.detection_maps(x))


def r2d2_breakdown(extractor: R2D2Extractor, image: np.ndarray) -> dict[str, float]:
    """Seconds per stage of one multiscale extraction (``extract_multiscale`` itself): resize, trunk,
    heads, nms (NMS, thresholds, scores, descriptors), topk. CPU timings; on CUDA the stages overlap."""
    img = to_tensor(image, extractor.device)
    clock = _StageClock()
    extract_multiscale(_TrunkTimed(extractor.fused, clock.tick), img, extractor.max_keypoints, extractor.conf,
                       tick=clock.tick)
    t = clock.seconds
    return dict(resize=t.get("resize", 0.0), trunk=t.get("trunk", 0.0), heads=t.get("network", 0.0),
                nms=t.get("nms", 0.0), topk=t.get("topk", 0.0))
