"""Augmentation: correspondences follow the pixels through crop, scale and the random homography."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from icdc_ros.features.augment import AugmentConfig, apply_homography, augment_pair, random_homography
from icdc_ros.features.dataset import PairSample, identity_matches
from icdc_ros.features.losses import sample_at

pytestmark = pytest.mark.timeout(60)


def smooth_image(seed: int, h: int = 120, w: int = 160) -> np.ndarray:
    """Smooth colour gradients + blobs (so bilinear sampling is nearly exact)."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    rng = np.random.default_rng(seed)
    chans = [127 + 120 * np.sin(xs / rng.uniform(8, 15) + rng.uniform(0, 6)) * np.cos(ys / rng.uniform(8, 15))
             for _ in range(3)]
    return np.clip(np.stack(chans, -1), 0, 255).astype(np.uint8)


def pair(img: np.ndarray) -> PairSample:
    return PairSample("p", "a/cam0/1", "a/cam0/1", img, img, identity_matches(*img.shape[:2], step=3), True, "homography")


def _crop_values(tp):
    mean = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)
    a, b = (t * std + mean for t in (tp.image_i, tp.image_j))
    return sample_at(a, tp.matches[:, :2]), sample_at(b, tp.matches[:, 2:])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_follow_pixels_through_crop_scale_homography(seed):
    cfg = AugmentConfig(crop=64, noise_std=0.0, homography_px=0.15, scale_range=(0.8, 1.25))
    tp = augment_pair(pair(smooth_image(seed)), cfg, np.random.default_rng(seed))
    assert tp is not None and tp.image_i.shape == (3, 64, 64) and len(tp.matches) >= cfg.min_matches
    assert tp.matches.min() >= 0 and tp.matches.max() <= 63
    vi, vj = _crop_values(tp)
    err = (vi - vj).abs().mean().item()
    shuffled = (vi - vj[torch.randperm(len(vj))]).abs().mean().item()
    assert err < 0.03 and shuffled > 5 * err


def test_second_image_gets_a_homography():
    img = smooth_image(3)
    cfg = AugmentConfig(crop=64, noise_std=0.0, scale_range=(1.0, 1.0), homography_px=0.0)
    m = augment_pair(pair(img), cfg, np.random.default_rng(0)).matches.numpy()
    assert np.allclose(m[:, 2:] - m[:, :2], (m[:, 2:] - m[:, :2]).mean(0), atol=1e-3)  # a pure translation
    m = augment_pair(pair(img), AugmentConfig(crop=64, noise_std=0.0, scale_range=(1.0, 1.0), homography_px=0.2),
                     np.random.default_rng(0)).matches.numpy()
    A, *_ = np.linalg.lstsq(np.c_[m[:, :2], np.ones(len(m))], m[:, 2:], rcond=None)  # best affine fit
    assert np.abs(np.c_[m[:, :2], np.ones(len(m))] @ A - m[:, 2:]).max() > 0.5  # not affine: perspective


def test_random_homography_and_its_points():
    H = random_homography(100, 0.1, np.random.default_rng(0))
    corners = np.array([[0, 0], [99, 0], [99, 99], [0, 99]], float)
    moved = apply_homography(H, corners)
    assert np.abs(moved - corners).max() <= 10.0 + 1e-6 and np.abs(moved - corners).max() > 1


def test_noise_jitter_and_too_few_matches():
    img = smooth_image(4)
    quiet = augment_pair(pair(img), AugmentConfig(crop=48, noise_std=0.0), np.random.default_rng(5))
    noisy = augment_pair(pair(img), AugmentConfig(crop=48, noise_std=10.0, color_jitter=0.3), np.random.default_rng(5))
    assert torch.equal(quiet.matches, noisy.matches)  # photometric changes leave the geometry alone
    assert (quiet.image_i - noisy.image_i).abs().mean() > 0.05
    few = PairSample("p", "a", "b", img, img, np.array([[10, 10, 10, 10]], np.float32), True, "truth")
    assert augment_pair(few, AugmentConfig(crop=48), np.random.default_rng(0)) is None
    gray = PairSample("g", "a", "a", img[..., 0], img[..., 0], identity_matches(120, 160, 4), False, "homography")
    tp = augment_pair(gray, AugmentConfig(crop=48), np.random.default_rng(0))
    assert tp.image_i.shape == (3, 48, 48) and tp.intra is False
