"""Training-pair augmentation (paper §V-C, R2D2's mechanism, also used for SiLK).

Both images are augmented individually: a random scale and crop around a random correspondence
(so the crops overlap), optional colour jitter and pixel noise. The second image is also warped by a
random homography (each crop corner moved by up to ``homography_px`` × crop side), and the
correspondences are mapped through exactly the warps applied to the pixels:

    p_crop  = A_i · p           (similarity: scale s_i about the anchor)
    p′_crop = H · A_j · T · p′  (tilt T of J's frame, scale s_j, then the random homography)

Pixel centres at integer coordinates (docs/design.md §3), the convention of ``cv2.warpPerspective``.
A homography-source pair is the same image twice with identity matches: the random warp is then
the whole supervision (R2D2's "web images" pairs).

``R2D2_AUGMENT`` is naver/r2d2's own pipeline in these terms (the ``r2d2`` sampler of the trainer):
only J is distorted — a random tilt (one side of J's frame stretched by up to ``tilt`` × its size) and
uniform pixel noise for synthetic (homography-source) pairs, colour jitter (brightness, contrast,
saturation, hue, in random order) for every pair; J's crop scale follows the local I→J scale at the
anchor so both crops show the scene at the same scale (naver/r2d2's window choice), and the crop
window is the best of a few random ones by how much of both crops the correspondences cover. With
``dense_flow`` the pair also carries the dense flow I-crop → J-crop (NaN where no correspondence) and
J's mask of real (not padded) pixels, what ``r2d2_sampler`` samples from.
"""
from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType

import cv2
import numpy as np
import torch

from icdc_ros.features.dataset import PairSample, matches_to_aflow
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
    hue_jitter: float = 0.0               # hue shift amplitude, fraction of the hue circle (naver/r2d2 0.1)
    pixel_noise: float = 0.0              # uniform pixel noise of this total width, grey levels (naver/r2d2 25)
    tilt: float = 0.0                     # random tilt of J: a side stretched by ≤ tilt × max(w, h) (naver/r2d2 0.5)
    distort: str = "all"                  # pairs that get tilt + pixel noise: "all" | "synthetic" (homography source)
    photometric_on: str = "both"          # images that get colour jitter and noise: "both" | "j" (naver/r2d2: J only)
    match_scale: bool = False             # s_j = s_i / (local I→J scale at the anchor): crops at the same scale
    window_trials: int = 1                # best of this many random windows by correspondence coverage (naver/r2d2 5)
    dense_flow: bool = False              # TrainPair.aflow / valid_j for the r2d2 sampler


# naver/r2d2's default pipeline (train.py's data sources and PairLoader) as AugmentConfig overrides.
R2D2_AUGMENT = MappingProxyType(dict(
    homography_px=0.0, noise_std=0.0, color_jitter=0.2, hue_jitter=0.1, pixel_noise=25.0, tilt=0.5,
    distort="synthetic", photometric_on="j", match_scale=True, window_trials=5, dense_flow=True))


@dataclass
class TrainPair:
    """A network-ready pair: normalised RGB (3, C, C) tensors, matches M×4 in crop pixels, domain flag;
    with ``dense_flow``: ``aflow`` (2, C, C) J-crop position of each I-crop pixel (NaN: none) and
    ``valid_j`` (C, C) bool, True where the J crop shows the image (not the padded border)."""

    image_i: torch.Tensor
    image_j: torch.Tensor
    matches: torch.Tensor
    intra: bool
    aflow: torch.Tensor | None = None
    valid_j: torch.Tensor | None = None


def _similarity(anchor: np.ndarray, scale: float, crop: int, jitter: np.ndarray) -> np.ndarray:
    """3×3 map source px → crop px: scale about ``anchor``, anchor lands at the crop centre + ``jitter``."""
    c = (crop - 1) / 2 + jitter
    return np.array([[scale, 0, c[0] - scale * anchor[0]], [0, scale, c[1] - scale * anchor[1]], [0, 0, 1]])


def random_homography(crop: int, amplitude: float, rng: np.random.Generator) -> np.ndarray:
    """A random 3×3 homography of the crop: each corner moved by up to ``amplitude`` × crop per axis."""
    corners = np.array([[0, 0], [crop - 1, 0], [crop - 1, crop - 1], [0, crop - 1]], np.float32)
    moved = corners + rng.uniform(-amplitude, amplitude, (4, 2)).astype(np.float32) * crop
    return cv2.getPerspectiveTransform(corners, moved).astype(np.float64)


def random_tilt(width: int, height: int, magnitude: float, rng: np.random.Generator) -> np.ndarray:
    """naver/r2d2's random tilting as a 3×3 map of the frame: one side (left, right, top or bottom) has
    both its corners pushed outwards along it by k ~ U{1 … ⌈magnitude · max(w, h)⌉} pixels."""
    w, h = width - 1, height - 1
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float32)
    k = float(rng.integers(1, int(np.ceil(magnitude * max(width, height))) + 1))
    side = int(rng.integers(4))
    moved = corners.copy()
    if side == 0:                      # left side longer
        moved[0, 1] -= k; moved[3, 1] += k  # noqa: E702
    elif side == 1:                    # right side longer
        moved[1, 1] -= k; moved[2, 1] += k  # noqa: E702
    elif side == 2:                    # top side longer
        moved[0, 0] -= k; moved[1, 0] += k  # noqa: E702
    else:                              # bottom side longer
        moved[3, 0] -= k; moved[2, 0] += k  # noqa: E702
    return cv2.getPerspectiveTransform(corners, moved).astype(np.float64)


def apply_homography(M: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """N×2 points through a 3×3 matrix (with perspective division)."""
    h = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ M.T
    return h[:, :2] / h[:, 2:3]


def homography_scale(M: np.ndarray, xy: np.ndarray) -> float:
    """Local linear scale sqrt|det J| of a 3×3 map at one point (finite differences of 1 px)."""
    p = apply_homography(M, np.array([xy, xy + [1, 0], xy + [0, 1]], np.float64))
    return float(np.sqrt(abs(np.linalg.det(np.stack([p[1] - p[0], p[2] - p[0]], 1)))))


def local_scale(matches: np.ndarray, anchor: np.ndarray, radius: float = 12.0) -> float:
    """Local linear scale of the I→J correspondence at ``anchor`` (an affine fit to the matches within
    ``radius`` px of it in I); 1 where too few matches or a degenerate fit."""
    near = matches[np.abs(matches[:, :2] - anchor[:2]).max(1) <= radius]
    if len(near) < 6:
        return 1.0
    X = np.c_[near[:, :2] - anchor[:2], np.ones(len(near))]
    A, _, rank, _ = np.linalg.lstsq(X, near[:, 2:] - anchor[2:], rcond=None)
    det = abs(np.linalg.det(A[:2]))
    return float(np.sqrt(det)) if rank == 3 and 1 / 16 < det < 16 else 1.0


def _color_jitter(img: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast, saturation (factors U[max(0, 1−a), 1+a]) and hue (shift U[−h, h] of the
    circle) in random order, as torchvision's / naver/r2d2's ColorJitter (grey = ITU-R 601 luma)."""
    a = cfg.color_jitter
    luma = lambda x: x @ np.array([0.299, 0.587, 0.114], np.float32)  # noqa: E731

    def hue(x):
        hsv = cv2.cvtColor(np.clip(x, 0, 255) / 255, cv2.COLOR_RGB2HSV)
        hsv[..., 0] = (hsv[..., 0] + 360 * rng.uniform(-cfg.hue_jitter, cfg.hue_jitter)) % 360
        return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * 255

    ops = [lambda x: x * rng.uniform(max(0, 1 - a), 1 + a),                                        # brightness
           lambda x: (x - luma(x).mean()) * rng.uniform(max(0, 1 - a), 1 + a) + luma(x).mean(),   # contrast
           lambda x: luma(x)[..., None] + (x - luma(x)[..., None]) * rng.uniform(max(0, 1 - a), 1 + a)] if a > 0 else []
    if cfg.hue_jitter > 0:
        ops.append(hue)
    for k in rng.permutation(len(ops)):
        img = np.clip(ops[k](img), 0, 255).astype(np.float32)
    return img


def _photometric(img: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator, distort: bool = True) -> np.ndarray:
    img = img.astype(np.float32)
    if cfg.color_jitter > 0 or cfg.hue_jitter > 0:
        img = _color_jitter(img, cfg, rng)
    if cfg.noise_std > 0:
        img = img + rng.normal(0, cfg.noise_std, img.shape).astype(np.float32)
    if cfg.pixel_noise > 0 and distort:
        img = img + rng.uniform(0.5 - cfg.pixel_noise / 2, 0.5 + cfg.pixel_noise / 2, img.shape).astype(np.float32)
    return np.clip(img, 0, 255)


def normalise(img: np.ndarray) -> torch.Tensor:
    """float/uint8 H×W×3 RGB (0..255) → (3, H, W) ImageNet-normalised, as R2D2's loader."""
    x = torch.from_numpy(np.ascontiguousarray(img, np.float32)).permute(2, 0, 1) / 255
    return (x - torch.tensor(RGB_MEAN).view(3, 1, 1)) / torch.tensor(RGB_STD).view(3, 1, 1)


def _rgb(img: np.ndarray) -> np.ndarray:
    return np.repeat(img[..., None], 3, axis=2) if img.ndim == 2 else img


def is_synthetic(sample: PairSample) -> bool:
    """A homography-source pair: one frame with itself, identity matches (the warp is the supervision)."""
    return sample.source == "homography" and sample.frame_i == sample.frame_j


def _window(sample: PairSample, cfg: AugmentConfig, rng: np.random.Generator, distort: bool):
    """One random window: (A_i, M_j) maps source px → crop px of I and J."""
    m, C = sample.matches, cfg.crop
    a = m[rng.integers(len(m))]
    lo, hi = np.log(cfg.scale_range[0]), np.log(cfg.scale_range[1])
    scales = np.exp(rng.uniform(lo, hi, 1 if cfg.match_scale else 2))  # match_scale: s_j follows below
    s_i, s_j = float(scales[0]), float(scales[-1])
    T = np.eye(3)
    if cfg.tilt > 0 and distort:
        h, w = sample.image_j.shape[:2]
        T = random_tilt(w, h, cfg.tilt, rng)
    if cfg.match_scale:
        s_j = s_i / float(np.clip(local_scale(m, a) * homography_scale(T, a[2:]), 0.25, 4.0))
    A_i = _similarity(a[:2], s_i, C, rng.uniform(-C / 4, C / 4, 2))
    A_j = _similarity(apply_homography(T, a[None, 2:])[0], s_j, C, rng.uniform(-C / 4, C / 4, 2)) @ T
    M_j = random_homography(C, cfg.homography_px, rng) @ A_j if cfg.homography_px > 0 else A_j
    return A_i, M_j


def _in_crop(xy: np.ndarray, C: int) -> np.ndarray:
    return ((xy >= 0) & (xy <= C - 1)).all(1)


def _coverage(p_i: np.ndarray, p_j: np.ndarray, C: int, cells: int = 16) -> float:
    """min over both crops of the fraction of a cells×cells grid that holds a correspondence (naver/r2d2)."""
    if not len(p_i):
        return 0.0
    def cover(p):
        cell = np.minimum((p * cells / C).astype(int), cells - 1)
        return len(np.unique(cell[:, 1] * cells + cell[:, 0])) / cells ** 2
    return min(cover(p_i), cover(p_j))


def _inside_source(M: np.ndarray, shape: tuple, C: int) -> np.ndarray:
    """(C, C) bool: crop pixels whose source position (through M⁻¹) lies in the source image."""
    ys, xs = np.mgrid[0:C, 0:C]
    src = apply_homography(np.linalg.inv(M), np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64))
    h, w = shape[:2]
    return ((src[:, 0] >= 0) & (src[:, 0] <= w - 1) & (src[:, 1] >= 0) & (src[:, 1] <= h - 1)).reshape(C, C)


def dense_flow(sample: PairSample, A_i: np.ndarray, M_j: np.ndarray, crop_matches: np.ndarray, C: int) -> np.ndarray:
    """(C, C, 2) J-crop position of each I-crop pixel, NaN where unknown: for a synthetic pair the warp
    itself (on every real pixel of the I crop); otherwise the correspondences — each I-crop pixel takes
    the match of its nearest source pixel, and the crop's own matches (rounded to crop pixels) win."""
    ys, xs = np.mgrid[0:C, 0:C]
    grid = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)
    if is_synthetic(sample):
        flow = apply_homography(M_j @ np.linalg.inv(A_i), grid).reshape(C, C, 2).astype(np.float32)
        flow[~_inside_source(A_i, sample.image_i.shape, C)] = np.nan
    else:
        h, w = sample.image_i.shape[:2]
        src_flow = matches_to_aflow(sample.matches, h, w)
        q = np.rint(apply_homography(np.linalg.inv(A_i), grid)).astype(int)
        ok = (q[:, 0] >= 0) & (q[:, 0] < w) & (q[:, 1] >= 0) & (q[:, 1] < h)
        target = np.full((C * C, 2), np.nan)
        hit = src_flow[q[ok, 1], q[ok, 0]]
        fin = np.isfinite(hit).all(1)
        idx = np.flatnonzero(ok)[fin]
        target[idx] = apply_homography(M_j, hit[fin].astype(np.float64))
        flow = target.reshape(C, C, 2).astype(np.float32)
        own = matches_to_aflow(crop_matches, C, C)
        fin = np.isfinite(own).all(-1)
        flow[fin] = own[fin]
    out = ~((flow >= -0.5) & (flow < C - 0.5)).all(-1)  # rounds outside the J crop
    flow[out] = np.nan
    return flow


def augment_pair(sample: PairSample, cfg: AugmentConfig, rng: np.random.Generator) -> TrainPair | None:
    """Random crops/scales of both images, homography on the second; None if < ``min_matches`` survive."""
    m = sample.matches
    if not len(m):
        return None
    C = cfg.crop
    distort = cfg.distort == "all" or is_synthetic(sample)
    best = None
    for _ in range(max(1, cfg.window_trials)):
        A_i, M_j = _window(sample, cfg, rng, distort)
        p_i, p_j = apply_homography(A_i, m[:, :2]), apply_homography(M_j, m[:, 2:])
        inside = _in_crop(p_i, C) & _in_crop(p_j, C)
        score = _coverage(p_i[inside], p_j[inside], C) if cfg.window_trials > 1 else 0.0
        if best is None or score > best[0]:
            best = score, A_i, M_j, p_i, p_j, inside
    _, A_i, M_j, p_i, p_j, inside = best
    img_i = cv2.warpPerspective(_rgb(sample.image_i), A_i, (C, C), flags=cv2.INTER_LINEAR)
    img_j = cv2.warpPerspective(_rgb(sample.image_j), M_j, (C, C), flags=cv2.INTER_LINEAR)
    out = np.concatenate([p_i, p_j], 1)[inside].astype(np.float32)
    if len(out) < cfg.min_matches:
        return None
    aflow = valid_j = None
    if cfg.dense_flow:
        aflow = torch.from_numpy(dense_flow(sample, A_i, M_j, out, C)).permute(2, 0, 1).contiguous()
        valid_j = torch.from_numpy(_inside_source(M_j, sample.image_j.shape, C))
    if len(out) > cfg.max_matches:
        out = out[rng.choice(len(out), cfg.max_matches, replace=False)]
    both = cfg.photometric_on == "both"
    img_i = _photometric(img_i, cfg, rng, distort) if both else img_i.astype(np.float32)
    return TrainPair(normalise(img_i), normalise(_photometric(img_j, cfg, rng, distort)),
                     torch.from_numpy(out), bool(sample.intra), aflow, valid_j)
