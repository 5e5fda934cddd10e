"""Training-pair augmentation (paper §V-C, R2D2's mechanism, also used for SiLK).

Both images are augmented individually: a random scale and crop around a random correspondence
(so the crops overlap), optional colour jitter and pixel noise. The second image is also warped by a
random homography (each crop corner moved by up to ``homography_px`` × crop side), and the
correspondences are mapped through exactly the warps applied to the pixels:

    p_crop  = A_i · p           (similarity: scale s_i about the anchor)
    p′_crop = H · A_j · p′      (scale s_j, then the random homography)

Pixel centres at integer coordinates (DESIGN §3), the convention of ``cv2.warpPerspective``.
A homography-source pair is the same image twice with identity matches: the random warp is then
the whole supervision (R2D2's "web images" pairs).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from icdc_ros.features.dataset import PairSample
from icdc_ros.features.r2d2 import RGB_MEAN, RGB_STD


@dataclass(frozen=True)
class AugmentConfig:
    crop: int = 192                       # crop side in pixels (naver/r2d2 default 192)
    scale_range: tuple[float, float] = (0.7, 1.4)  # random scale s (crop px per source px), log-uniform
    homography_px: float = 0.15           # corner displacement of the random homography, fraction of crop
    noise_std: float = 6.0                # Gaussian pixel noise, grey levels (0..255)
    color_jitter: float = 0.0             # brightness/contrast/saturation amplitude (0 = off)
    max_matches: int = 1024               # correspondences kept per pair (random subset)
    min_matches: int = 16                 # fewer after cropping → the pair is dropped (counted)


@dataclass
class TrainPair:
    """A network-ready pair: normalised RGB (3, C, C) tensors, matches M×4 in crop pixels, domain flag."""

    image_i: torch.Tensor
    image_j: torch.Tensor
    matches: torch.Tensor
    intra: bool


def _similarity(anchor: np.ndarray, scale: float, crop: int, jitter: np.ndarray) -> np.ndarray:
    """3×3 map source px → crop px: scale about ``anchor``, anchor lands at the crop centre + ``jitter``."""
    c = (crop - 1) / 2 + jitter
    return np.array([[scale, 0, c[0] - scale * anchor[0]], [0, scale, c[1] - scale * anchor[1]], [0, 0, 1]])


def random_homography(crop: int, amplitude: float, rng: np.random.Generator) -> np.ndarray:
    """A random 3×3 homography of the crop: each corner moved by up to ``amplitude`` × crop per axis."""
    corners = np.array([[0, 0], [crop - 1, 0], [crop - 1, crop - 1], [0, crop - 1]], np.float32)
    moved = corners + rng.uniform(-amplitude, amplitude, (4, 2)).astype(np.float32) * crop
    return cv2.getPerspectiveTransform(corners, moved).astype(np.float64)


def apply_homography(M: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """N×2 points through a 3×3 matrix (with perspective division)."""
    h = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ M.T
    return h[:, :2] / h[:, 2:3]


def _photometric(img: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    img = img.astype(np.float32)
    if cfg.color_jitter > 0:
        a = cfg.color_jitter
        grey = img.mean(-1, keepdims=True)
        img = grey + (img - grey) * rng.uniform(1 - a, 1 + a)          # saturation
        img = (img - img.mean()) * rng.uniform(1 - a, 1 + a) + img.mean()  # contrast
        img = img * rng.uniform(1 - a, 1 + a)                          # brightness
    if cfg.noise_std > 0:
        img = img + rng.normal(0, cfg.noise_std, img.shape).astype(np.float32)
    return np.clip(img, 0, 255)


def normalise(img: np.ndarray) -> torch.Tensor:
    """float/uint8 H×W×3 RGB (0..255) → (3, H, W) ImageNet-normalised, as R2D2's loader."""
    x = torch.from_numpy(np.ascontiguousarray(img, np.float32)).permute(2, 0, 1) / 255
    return (x - torch.tensor(RGB_MEAN).view(3, 1, 1)) / torch.tensor(RGB_STD).view(3, 1, 1)


def _rgb(img: np.ndarray) -> np.ndarray:
    return np.repeat(img[..., None], 3, axis=2) if img.ndim == 2 else img


def augment_pair(sample: PairSample, cfg: AugmentConfig, rng: np.random.Generator) -> TrainPair | None:
    """Random crops/scales of both images, homography on the second; None if < ``min_matches`` survive."""
    m = sample.matches
    if not len(m):
        return None
    C = cfg.crop
    a = m[rng.integers(len(m))]
    lo, hi = np.log(cfg.scale_range[0]), np.log(cfg.scale_range[1])
    s_i, s_j = np.exp(rng.uniform(lo, hi, 2))
    A_i = _similarity(a[:2], s_i, C, rng.uniform(-C / 4, C / 4, 2))
    A_j = _similarity(a[2:], s_j, C, rng.uniform(-C / 4, C / 4, 2))
    M_j = random_homography(C, cfg.homography_px, rng) @ A_j if cfg.homography_px > 0 else A_j
    img_i = cv2.warpPerspective(_rgb(sample.image_i), A_i, (C, C), flags=cv2.INTER_LINEAR)
    img_j = cv2.warpPerspective(_rgb(sample.image_j), M_j, (C, C), flags=cv2.INTER_LINEAR)
    p_i, p_j = apply_homography(A_i, m[:, :2]), apply_homography(M_j, m[:, 2:])
    inside = ((p_i >= 0) & (p_i <= C - 1)).all(1) & ((p_j >= 0) & (p_j <= C - 1)).all(1)
    out = np.concatenate([p_i, p_j], 1)[inside].astype(np.float32)
    if len(out) < cfg.min_matches:
        return None
    if len(out) > cfg.max_matches:
        out = out[rng.choice(len(out), cfg.max_matches, replace=False)]
    return TrainPair(normalise(_photometric(img_i, cfg, rng)), normalise(_photometric(img_j, cfg, rng)),
                     torch.from_numpy(out), bool(sample.intra))
