"""SIFT plug-in: registry default, pixel convention, RootSIFT, empty images."""
import numpy as np
import pytest

from icdc_ros.features.matching import match_numpy
from icdc_ros.features.registry import DEFAULT_EXTRACTOR, REGISTRY, build_extractor


def _texture(seed=0, shape=(120, 160)):
    rng = np.random.default_rng(seed)
    import cv2
    img = cv2.GaussianBlur(rng.uniform(0, 255, shape).astype(np.float32), (0, 0), 2.0)
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return img.astype(np.uint8)


def test_sift_is_registered_default():
    assert DEFAULT_EXTRACTOR == "sift" and "sift" in REGISTRY
    ex = build_extractor("sift", max_keypoints=300)
    f = ex.extract(_texture())
    n = len(f["keypoints"])
    assert 50 < n <= 300
    assert f["descriptors"].shape == (128, n) and f["scores"].shape == (n,)
    np.testing.assert_allclose(np.linalg.norm(f["descriptors"], axis=0), 1.0, atol=1e-4)  # RootSIFT, unit L2


def test_sift_shift_moves_keypoints_and_matches():
    img = _texture(1, (140, 180))
    ex = build_extractor("sift", max_keypoints=500)
    f0, f1 = ex.extract(img[10:130, 10:170]), ex.extract(img[7:127, 5:165])  # content shifted by (+5, +3)
    m0, _ = match_numpy(f0["descriptors"], f1["descriptors"])
    idx = np.flatnonzero(m0 >= 0)
    assert len(idx) > 30
    d = f1["keypoints"][m0[idx]] - f0["keypoints"][idx]
    np.testing.assert_allclose(np.median(d, axis=0), [5.0, 3.0], atol=0.05)


def test_sift_keypoints_sit_on_the_blob_centres():
    """Pixel centres at integers, no localisation bias: OpenCV's default ×2 upscale of the first octave
    shifts every keypoint by +0.25 px in x and y (a principal-point error for SfM); the extractor uses
    the precise upscale."""
    H, W = 160, 200
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    rng = np.random.default_rng(0)
    centres = np.array([(cx + rng.uniform(-0.5, 0.5), cy + rng.uniform(-0.5, 0.5))
                        for cy in range(20, H - 10, 30) for cx in range(20, W - 10, 30)])
    img = sum(np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * 2.0 ** 2)) for x0, y0 in centres)
    img = (img / img.max() * 200 + 20).astype(np.uint8)
    kp = build_extractor("sift").extract(img)["keypoints"].astype(np.float64)
    d = np.linalg.norm(kp[:, None] - centres[None], axis=2)
    near = d.min(1) < 1.5
    assert near.sum() >= len(centres)
    offset = kp[near] - centres[d.argmin(1)[near]]
    assert np.abs(offset.mean(0)).max() < 0.03 and offset.std(0).max() < 0.05


def test_sift_no_features_and_rgb():
    ex = build_extractor("sift")
    f = ex.extract(np.full((64, 64), 128, np.uint8))
    assert f["keypoints"].shape == (0, 2) and f["descriptors"].shape == (128, 0)
    rgb = np.repeat(_texture(2)[..., None], 3, axis=2)
    assert len(ex.extract(rgb)["keypoints"]) > 0
    with pytest.raises(ValueError):
        ex.extract(np.zeros((8, 8), np.float32))


def test_sift_describe_at_given_keypoints():
    ex = build_extractor("sift")
    img = _texture(3)
    kp = np.array([[40.0, 50.0], [80.0, 60.0], [120.0, 70.0]], np.float32)
    d = ex.describe(img, kp)
    assert d.shape == (128, 3) and np.all(np.isfinite(d))
    assert not np.allclose(d[:, 0], d[:, 1])
