"""The committed sample in bags/: its shape (places × trajectories, stereo, png camera images, 32FC1 depth
truth), its size budget, and its NeRF blocks — every block trained, loading, and made from exactly the bag
and the settings it sits beside (provenance). Depth quality and the domain calibration are benchmarks
(bench/RESULTS_sample.md), not tests; one rendered frame is checked only for being geometry at all."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from icdc_ros.data import bagio
from icdc_ros.data.synth.domains import PRESETS
from icdc_ros.nerf.inputs import bag_digest
from icdc_ros.nerf.render import load_renderer
from icdc_ros.sfm.frames import load_trajectory

REPO = Path(__file__).resolve().parents[1]
BAGS = REPO / "bags"
PRESET = PRESETS["sample_next"]      # the preset `make sample` writes
TRAIN_PLACES, TEST_PLACE = ("P1", "P2"), "P3"
pytestmark = pytest.mark.timeout(300)


def trajectories(place: str) -> list[Path]:
    return sorted(p for p in (BAGS / place).iterdir() if p.is_dir())


def test_places_trajectories_and_streams():
    places = sorted(p.name for p in BAGS.iterdir() if p.is_dir() and p.name != "nerf")
    assert places == sorted([*TRAIN_PLACES, TEST_PLACE])
    domains: dict[str, set] = {}
    for place in places:
        trajs = trajectories(place)
        assert len(trajs) == 3, place
        for bag in trajs:
            t = bag.name
            stored = bagio.bag_topics(bag, decompress=False)
            for cam in ("camera", "camera1"):   # stereo, as 4Seasons: cam0 + cam1, png camera images
                assert stored[f"/{t}/{cam}/image_raw/compressed"] == "sensor_msgs/msg/CompressedImage", (t, cam)
                assert stored[f"/{t}/{cam}/camera_info"] == "sensor_msgs/msg/CameraInfo"
            assert stored[f"/{t}/ground_truth/depth"] == "sensor_msgs/msg/Image"     # truth depth stays raw
            tr = load_trajectory(bag, images=False)
            assert (tr.camera.width, tr.camera.height) == (PRESET.width, PRESET.height)
            assert len(tr) == PRESET.frames
            domains.setdefault(place, set()).add(bagio.domain_labels(bag)["domain"])
    assert all(len(d) == 3 for d in domains.values()), domains      # one visual domain per trajectory
    trained = set().union(*(domains[p] for p in TRAIN_PLACES))
    assert domains[TEST_PLACE] <= trained and {"night", "snow", "sunny"} <= domains[TEST_PLACE]


def test_stereo_pair_and_truth_depth_decode():
    bag = trajectories("P1")[0]
    msgs = {}
    for m in bagio.iter_bag(bag):
        msgs.setdefault(m.topic.split("/", 2)[2], m.decode())
        if len(msgs) >= 9:
            break
    left, right = bagio.image_from_msg(msgs["camera/image_raw"]), bagio.image_from_msg(msgs["camera1/image_raw"])
    assert left.shape[:2] == right.shape[:2] == (PRESET.height, PRESET.width) and not np.array_equal(left, right)
    assert bagio.baseline_from_info(msgs["camera1/camera_info"]) > 0
    depth = bagio.image_from_msg(msgs["ground_truth/depth"])
    assert depth.dtype == np.float32 and depth.shape == (PRESET.height, PRESET.width)
    finite = depth[np.isfinite(depth)]
    mant = finite.view(np.uint32) & ((1 << 23) - 1)      # the preset's mantissa bits, the rest zero
    assert finite.size > 0.5 * depth.size and not (mant & ((1 << (23 - PRESET.depth_bits)) - 1)).any()


def test_size_budget():
    size = sum(f.stat().st_size for f in BAGS.rglob("*") if f.is_file())
    assert size <= 50e6, f"bags/ is {size / 1e6:.1f} MB (budget 50 MB)"


@pytest.mark.parametrize("place", TRAIN_PLACES)
def test_blocks_load_and_match_their_bags(place):
    for bag in trajectories(place):
        t = bag.name
        part = json.loads((BAGS / "nerf" / place / t / "blocks.json").read_text())
        assert part["traj"] == t and part["bag"] == f"bags/{place}/{t}"
        assert part["bag_digest"] == bag_digest(bag), f"{t}: blocks trained on other bag content (make sample-nerf)"
        assert part["config"]["stereo_points_per_frame"] > 0
        r = load_renderer(BAGS / "nerf" / place, t)
        r.check_bag(bag)
        assert not r.abandoned and len(r.models) == len(part["blocks"]) >= 1, r.abandoned
        for b in part["blocks"]:
            man = json.loads((BAGS / "nerf" / place / t / f"block_{b['index']:03d}.json").read_text())
            w = BAGS / "nerf" / place / t / man["weights"]
            assert man["status"] == "trained" and man["stereo_points"] > 0      # stereo supervision used
            assert hashlib.sha256(w.read_bytes()).hexdigest() == man["weights_sha256"]
            assert man["held_out"] and not set(man["held_out"]) & set(man["frames"])


def test_a_block_renders_geometry():
    """One held-out frame of a bright domain, at a quarter of the size: rendered depth is the scene's
    (median error well under a metre at ≤ 20 m), not the noise of an untrained or mismatched block."""
    from icdc_ros.correspondence.generate import bag_frames

    bag = BAGS / "P1" / "P1_sunny"
    part = json.loads((BAGS / "nerf" / "P1" / "P1_sunny" / "blocks.json").read_text())
    man = json.loads((BAGS / "nerf" / "P1" / "P1_sunny" / f"block_{part['blocks'][0]['index']:03d}.json").read_text())
    held = man["held_out"][0]
    f = next(f for f in bag_frames(bag, "ground_truth/pose", "ground_truth/depth") if f.name == held)
    cam = f.camera.scaled(0.25)
    got = load_renderer(BAGS / "nerf" / "P1", "P1_sunny").render_depth(f.T_w_c, cam, held)
    truth = f.depth[2::4, 2::4][: cam.height, : cam.width]
    ok = np.isfinite(truth) & (truth <= 20)
    err = np.abs(got[ok] - truth[ok])
    assert np.isfinite(got[ok]).mean() > 0.95 and np.nanmedian(err) < 1.0, np.nanmedian(err)
