"""SGBM on dark images (icdc_ros.nerf.stereo.sgbm_depth): on a generated night stereo pair the filtered
matcher's depth is closer to the truth than plain SGBM's and still covers a good share of the near pixels;
the two filters on their own."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from icdc_ros.nerf.stereo import left_right_consistent, sgbm_depth, smooth_disparity

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def night_pairs(tmp_path_factory):
    """3 frames of a night trajectory at 320×160, severity 0.5 (the sample's size and severity): (cam0,
    cam1, true depth) per frame, f and baseline."""
    import cv2

    from icdc_ros.data.fourseasons import read_calibration
    from icdc_ros.data.synth import generate
    from icdc_ros.data.synth.domains import PRESETS, PlaceSpec, TrajectorySpec

    cv2.setNumThreads(1)
    preset = replace(PRESETS["sample_stereo"], width=320, height=160, frames=3, severity=0.5,
                     places=(PlaceSpec("Q", "straight", (TrajectorySpec("night"),)),))
    out = generate(tmp_path_factory.mktemp("night") / "synth", preset, seed=0, bags=False)
    rec = out / "recordings" / "Q" / "Q_night"
    calib = read_calibration(out / "recordings" / "calibration")
    pairs = []
    for p in sorted((rec / "undistorted_images" / "cam0").glob("*.png")):
        pairs.append((cv2.imread(str(p), cv2.IMREAD_GRAYSCALE),
                      cv2.imread(str(rec / "undistorted_images" / "cam1" / p.name), cv2.IMREAD_GRAYSCALE),
                      np.load(rec / "ground_truth" / "depth" / "cam0" / f"{p.stem}.npy")))
    return pairs, calib.cam0.fx, calib.baseline_m


def near_errors(pairs, fx, B, filtered):
    """|z − z_true| of the pixels with SGBM depth at true depth ≤ 10 m, their coverage, and the fewest
    pixels with depth in any frame."""
    errs, cover, fewest = [], [], []
    for left, right, t in pairs:
        z = sgbm_depth(left, right, fx, B, filtered=filtered)
        near = np.isfinite(t) & (t <= 10.0)
        v = near & np.isfinite(z)
        errs.append(np.abs(z[v] - t[v]))
        cover.append(v.sum() / near.sum())
        fewest.append(int(np.isfinite(z).sum()))
    return np.concatenate(errs), float(np.mean(cover)), min(fewest)


def test_filtered_sgbm_is_closer_to_the_truth_at_night(night_pairs):
    pairs, fx, B = night_pairs
    plain, plain_cover, _ = near_errors(pairs, fx, B, filtered=False)
    kept, cover, fewest = near_errors(pairs, fx, B, filtered=True)
    # plain SGBM accepts noise matches: median ≈ 0.55 m, ≈ 39 % more than 1 m off (bench/RESULTS_stereo.md)
    assert np.median(plain) > 0.38 and np.mean(plain > 1.0) > 0.30
    # filtered: median ≈ 0.26 m, ≈ 22 % more than 1 m off
    assert np.median(kept) < 0.38 and np.mean(kept > 1.0) < 0.30
    assert np.mean(kept <= 0.15) > np.mean(plain <= 0.15)
    # the domain keeps stereo supervision: ≈ 30 % of the near pixels (plain ≈ 44 %), ≥ 10 000 per frame
    assert cover > 0.2 and cover < plain_cover
    assert fewest >= 2000


def test_left_right_consistency():
    d_left = np.full((2, 10), 3.0, np.float32)
    d_right = np.full((2, 10), 3.0, np.float32)
    d_right[0, 4] = 4.0                     # left pixel x = 7 lands on right x = 4: 1 px apart
    ok = left_right_consistent(d_left, d_right, 0.5)
    assert not ok[:, :3].any()              # x − d < 0: no right pixel
    assert ok[1, 3:].all() and ok[0, 3:].sum() == 6 and not ok[0, 7]
    assert left_right_consistent(d_left, d_right, 1.0)[0, 7]


def test_smooth_disparity_drops_ragged_patches():
    rng = np.random.default_rng(0)
    d = np.full((20, 40), 8.0, np.float32)
    d[:, 20:] = rng.uniform(3.0, 20.0, (20, 20)).astype(np.float32)     # a noise patch
    ok = np.ones(d.shape, bool)
    keep = smooth_disparity(d, ok, 0.5)
    assert keep[:, :17].all() and not keep[:, 23:].any()
    ok[:, :10] = False
    assert not smooth_disparity(d, ok, 0.5)[:, :9].any()                 # invalid stays invalid
