"""SIFT (OpenCV) as an ``Extractor``: the embedded default, no weights needed.

Keypoints are OpenCV's (x = column, y = row, pixel centres at integers — our convention, docs/design.md §3);
descriptors are RootSIFT (L1-normalise, square root; Arandjelović & Zisserman 2012), 128×N float32,
so that the mutual-NN matcher's cosine similarity behaves like the Hellinger kernel. ``scores`` are
the detector responses, ``scales`` the keypoint sizes (px).
"""
from __future__ import annotations

import cv2
import numpy as np


def _gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"SIFT needs a uint8 image, got {image.dtype}")
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def root_sift(desc: np.ndarray) -> np.ndarray:
    """N×128 SIFT → N×128 RootSIFT (unit L2 norm)."""
    d = np.asarray(desc, np.float32)
    d = d / np.maximum(np.abs(d).sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d)


class SiftExtractor:
    name = "sift"
    descriptor_dim = 128

    def __init__(self, max_keypoints: int = 4096, contrast_threshold: float = 0.01, root: bool = True):
        self.max_keypoints = int(max_keypoints)
        self.root = root
        self._sift = cv2.SIFT_create(nfeatures=max(0, self.max_keypoints), contrastThreshold=contrast_threshold,
                                     enable_precise_upscale=True)

    def _pack(self, kps, desc) -> dict[str, np.ndarray]:
        n = len(kps)
        if n == 0 or desc is None:
            return {"keypoints": np.zeros((0, 2), np.float32), "descriptors": np.zeros((128, 0), np.float32),
                    "scores": np.zeros(0, np.float32), "scales": np.zeros(0, np.float32)}
        desc = root_sift(desc) if self.root else np.asarray(desc, np.float32)
        return {"keypoints": np.array([k.pt for k in kps], np.float32).reshape(n, 2),
                "descriptors": np.ascontiguousarray(desc.T),
                "scores": np.array([k.response for k in kps], np.float32),
                "scales": np.array([k.size for k in kps], np.float32)}

    def extract(self, image: np.ndarray) -> dict[str, np.ndarray]:
        kps, desc = self._sift.detectAndCompute(_gray(image), None)
        if len(kps) > self.max_keypoints > 0:  # OpenCV may keep ties beyond nfeatures
            order = np.argsort([-k.response for k in kps], kind="stable")[: self.max_keypoints]
            kps, desc = [kps[i] for i in order], desc[order]
        return self._pack(kps, desc)

    def describe(self, image: np.ndarray, keypoints: np.ndarray, scales: np.ndarray | None = None) -> np.ndarray:
        kp = np.asarray(keypoints, np.float32).reshape(-1, 2)
        sizes = np.full(len(kp), 8.0, np.float32) if scales is None else np.asarray(scales, np.float32)
        cv_kps = [cv2.KeyPoint(float(x), float(y), float(s)) for (x, y), s in zip(kp, sizes)]
        cv_kps, desc = self._sift.compute(_gray(image), cv_kps)
        if len(cv_kps) != len(kp):
            raise ValueError("SIFT dropped keypoints while describing (too close to the border?)")
        return self._pack(cv_kps, desc)["descriptors"]
