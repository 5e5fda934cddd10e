"""Image retrieval for localization: which map images a query is matched against.

* ``retrieve_by_pose``: the k map images nearest to the query's (ground-truth) pose, within a distance
  and a viewing-angle limit (``geometry.pairs.covisible_candidates``, the benchmark's oracle retrieval).
* ``GlobalRetrieval``: k nearest neighbours of a global image descriptor (cosine similarity). The
  descriptor is pluggable (``GLOBAL_DESCRIPTORS``, ``build_global_descriptor``): a callable
  ``image (H×W[×3] uint8) -> unit vector``.

  - ``thumbnail`` (default, no weights): SeqSLAM's patch-normalised thumbnail (Milford & Wyeth 2012):
    the grey image shrunk to 32×16 (area average), each pixel normalised by the mean and standard
    deviation of its 5×5 neighbourhood, flattened and L2-normalised — a classic cross-condition
    (day/night, season) place descriptor that needs no training.
  - ``torchscript:PATH``: any TorchScript module mapping a 1×3×H×W float image in [0, 1] to a 1×D
    descriptor — the way to plug in NetVLAD where a user has its weights: with hloc installed,
    ``m = hloc.extractors.netvlad.NetVLAD({"model_name": "VGG16-NetVLAD-Pitts30K"}).eval()`` then
    ``torch.jit.trace(lambda x: m({"image": x})["global_descriptor"], torch.rand(1, 3, 480, 640)).save("netvlad.pt")``
    (or a small ``nn.Module`` wrapper around it) and ``--retrieval global --global-descriptor torchscript:netvlad.pt``.
  - a new descriptor registers with ``GLOBAL_DESCRIPTORS[name] = factory`` (``factory(arg) -> callable``).
"""
from __future__ import annotations

from typing import Callable

import cv2
import numpy as np

from icdc_ros.geometry.pairs import covisible_candidates, pose_arrays
from icdc_ros.utils import InputError

GlobalDescriptor = Callable[[np.ndarray], np.ndarray]


def retrieve_by_pose(map_T_w_c: np.ndarray, query_T_w_c: np.ndarray, k: int = 10, max_distance_m: float = 15.0,
                     max_angle_deg: float = 45.0) -> np.ndarray:
    """Indices of the ≤ k map images nearest to the query pose (distance ≤ max, viewing angle ≤ max)."""
    cm, am = pose_arrays(map_T_w_c)
    cq, aq = pose_arrays(query_T_w_c)
    return covisible_candidates(cq, aq, cm, am, max_distance_m, max_angle_deg)[0][:k]


def _gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def thumbnail_descriptor(size: tuple[int, int] = (32, 16), patch: int = 5) -> GlobalDescriptor:
    """SeqSLAM's patch-normalised thumbnail (see the module docstring); ``size`` = (width, height)."""
    def describe(image: np.ndarray) -> np.ndarray:
        g = cv2.resize(_gray(image).astype(np.float32), size, interpolation=cv2.INTER_AREA)
        mean = cv2.blur(g, (patch, patch), borderType=cv2.BORDER_REFLECT)
        std = np.sqrt(np.maximum(cv2.blur(g * g, (patch, patch), borderType=cv2.BORDER_REFLECT) - mean ** 2, 0))
        v = ((g - mean) / (std + 1.0)).ravel()
        return v / max(float(np.linalg.norm(v)), 1e-12)
    return describe


def torchscript_descriptor(path: str) -> GlobalDescriptor:
    """A TorchScript global descriptor (e.g. NetVLAD traced from hloc): 1×3×H×W in [0, 1] → 1×D."""
    import torch

    try:
        model = torch.jit.load(path, map_location="cpu").eval()
    except Exception as exc:  # noqa: BLE001 — missing file, not TorchScript
        raise InputError(f"global descriptor {path}: cannot load a TorchScript module ({exc})") from exc

    @torch.inference_mode()
    def describe(image: np.ndarray) -> np.ndarray:
        img = np.asarray(image)
        img = np.repeat(img[..., None], 3, -1) if img.ndim == 2 else img
        x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float() / 255.0
        v = model(x).reshape(-1).double().numpy()
        return v / max(float(np.linalg.norm(v)), 1e-12)
    return describe


GLOBAL_DESCRIPTORS: dict[str, Callable[[str], GlobalDescriptor]] = {
    "thumbnail": lambda arg: thumbnail_descriptor(),
    "torchscript": torchscript_descriptor,
}


def build_global_descriptor(spec: str = "thumbnail") -> GlobalDescriptor:
    """``name`` or ``name:ARG`` of ``GLOBAL_DESCRIPTORS``."""
    name, _, arg = spec.partition(":")
    if name not in GLOBAL_DESCRIPTORS:
        raise InputError(f"unknown global descriptor {spec!r}; known: {', '.join(GLOBAL_DESCRIPTORS)} (torchscript:PATH)")
    return GLOBAL_DESCRIPTORS[name](arg)


class GlobalRetrieval:
    """k nearest map images by cosine similarity of global descriptors (computed once per map image)."""

    def __init__(self, map_images: list[np.ndarray], descriptor: GlobalDescriptor | str = "thumbnail"):
        self.describe = build_global_descriptor(descriptor) if isinstance(descriptor, str) else descriptor
        self.db = np.stack([self.describe(im) for im in map_images]) if map_images else np.zeros((0, 1))

    def __call__(self, image: np.ndarray, k: int = 10) -> np.ndarray:
        if len(self.db) == 0:
            return np.zeros(0, np.int64)
        sim = self.db @ self.describe(image)
        return np.argsort(-sim, kind="stable")[:k].astype(np.int64)


def retrieval_recall(retrieved: list[np.ndarray], map_T_w_c: np.ndarray, query_T_w_c: np.ndarray,
                     ks: tuple[int, ...] = (1, 5, 10), max_distance_m: float = 5.0, max_angle_deg: float = 30.0) -> dict:
    """Recall@k: fraction of queries with at least one of their top-k map images within the limits."""
    cm, am = pose_arrays(map_T_w_c)
    cq, aq = pose_arrays(query_T_w_c)
    good = covisible_candidates(cq, aq, cm, am, max_distance_m, max_angle_deg)
    out = {}
    for k in ks:
        hits = [bool(set(r[:k].tolist()) & set(g.tolist())) for r, g in zip(retrieved, good)]
        out[f"recall@{k}"] = float(np.mean(hits)) if hits else float("nan")
    return out
