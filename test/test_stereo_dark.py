"""SGBM on dark images (icdc_ros.nerf.stereo): on generated night stereo pairs the filtered matcher's depth
is closer to the truth than plain SGBM's and still covers a good share of the near pixels, the two-view check
brings the sampled stereo points closer still, and a frame whose neighbours confirm nothing keeps its own
points; the two filters on their own."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from icdc_ros.nerf.stereo import left_right_consistent, sgbm_depth, smooth_disparity

pytestmark = pytest.mark.timeout(300)


def night_drive(out, frames: int, length_m: float):
    """A generated night trajectory at 320×160, severity 0.5 (the sample's size and severity): its
    (cam0, cam1, true depth) per frame, stamps, truth poses of cam0 and cam1, and the calibration."""
    import cv2

    from icdc_ros.data.fourseasons import read_calibration, read_ground_truth
    from icdc_ros.data.synth import generate
    from icdc_ros.data.synth.domains import PRESETS, PlaceSpec, TrajectorySpec

    cv2.setNumThreads(1)
    preset = replace(PRESETS["sample_stereo"], width=320, height=160, frames=frames, length_m=length_m,
                     severity=0.5, places=(PlaceSpec("Q", "straight", (TrajectorySpec("night"),)),))
    out = generate(out, preset, seed=0, bags=False)
    rec = out / "recordings" / "Q" / "Q_night"
    names = sorted((rec / "undistorted_images" / "cam0").glob("*.png"), key=lambda p: int(p.stem))
    pairs = [(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE),
              cv2.imread(str(rec / "undistorted_images" / "cam1" / p.name), cv2.IMREAD_GRAYSCALE),
              np.load(rec / "ground_truth" / "depth" / "cam0" / f"{p.stem}.npy")) for p in names]
    stamps = np.array([int(p.stem) for p in names], np.int64)
    gt = read_ground_truth(rec, stamps)
    return pairs, stamps, gt.T_w_c, gt.T_w_c1, read_calibration(out / "recordings" / "calibration")


@pytest.fixture(scope="module")
def night_pairs(tmp_path_factory):
    """3 night frames ~55 m apart: (cam0, cam1, true depth) per frame, f and baseline."""
    pairs, _, _, _, calib = night_drive(tmp_path_factory.mktemp("night") / "synth", 3, 110.0)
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
    # plain SGBM accepts noise matches at night; the filters drop most of them (bench/RESULTS_stereo.md)
    assert np.median(kept) < 0.9 * np.median(plain) and np.mean(kept > 1.0) < 0.8 * np.mean(plain > 1.0)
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


@pytest.fixture(scope="module")
def night_frames(tmp_path_factory):
    """4 night stereo frames ~2.6 m apart (the sample's spacing) as training Frames on truth poses, and the
    truth depth per cam0 frame index."""
    from icdc_ros.nerf.inputs import Frames

    pairs, stamps, T0, T1, calib = night_drive(tmp_path_factory.mktemp("night4") / "synth", 4, 8.8)
    fr = Frames(traj="Q/Q_night", names=[], cams=[], stamps_ns=np.repeat(stamps, 2), cameras=[], T_w_c=None,
                images=[])
    poses = []
    for k, (left, right, _) in enumerate(pairs):
        for cam, img, T in (("cam0", left, T0[k]), ("cam1", right, T1[k])):
            fr.names.append(f"{cam}/{stamps[k]}")
            fr.cams.append(cam)
            fr.cameras.append(calib.cam0)
            fr.images.append(img)
            poses.append(T)
    fr.T_w_c = np.stack(poses)
    return fr, {2 * k: p[2] for k, p in enumerate(pairs)}


def point_errors(pts, truth):
    """|z − z_true| of stereo points at true depth ≤ 10 m."""
    e = []
    for i, uv, z, _ in pts:
        t = truth[i][uv[:, 1].astype(int), uv[:, 0].astype(int)]
        near = np.isfinite(t) & (t <= 10.0)
        e.append(np.abs(z[near] - t[near]))
    return np.concatenate(e)


def test_two_view_check_and_its_fallback_at_night(night_frames):
    from icdc_ros.nerf.config import NerfConfig
    from icdc_ros.nerf.stereo import stereo_depth_points

    fr, truth = night_frames
    idx = list(range(len(fr)))
    every = 10 ** 6
    run = lambda **kw: stereo_depth_points(fr, idx, NerfConfig(stereo_points_per_frame=every, **kw))  # noqa: E731
    plain, filt, both = run(stereo_filter=False), run(), run(stereo_consistency_px=0.5)
    assert [i for i, *_ in both] == [0, 2, 4, 6]
    e_plain, e_filt, e_both = (point_errors(p, truth) for p in (plain, filt, both))
    # each filter removes gross errors (bench/RESULTS_stereo.md: the generated start of a night drive)
    assert np.median(e_plain) > np.median(e_filt) > np.median(e_both)
    assert np.mean(e_plain > 1.0) > 1.3 * np.mean(e_filt > 1.0) > 1.3 * np.mean(e_both > 1.0)
    n_filt = [len(z) for _, _, z, _ in filt]
    assert all(1000 <= len(z) < n for (_, _, z, _), n in zip(both, n_filt))   # confirmed: fewer, yet many
    # no neighbour in the block (one stereo pair), or neighbours too far off to confirm anything: the frame
    # keeps its own filtered points instead of losing its stereo supervision
    alone = stereo_depth_points(fr, [2, 3], NerfConfig(stereo_points_per_frame=every, stereo_consistency_px=0.5))
    assert [len(z) for _, _, z, _ in alone] == [n_filt[1]]
    saved = fr.T_w_c
    fr.T_w_c = saved.copy()
    fr.T_w_c[[2, 3], :3, 3] -= 2.0 * fr.T_w_c[2, :3, 1]       # frame 1's rig 2 m up
    off = run(stereo_consistency_px=0.5)
    fr.T_w_c = saved
    assert len(off[0][2]) == n_filt[0]                          # frame 0's only neighbour is off: all kept
    assert len(off[3][2]) < n_filt[3]                           # frame 3 is still checked against frame 2
