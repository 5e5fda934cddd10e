"""Importer: the real 4Seasons sample → one MCAP bag, read with rosbags (bagio) and, independently,
with mcap + mcap_ros2; synthetic truth; CLI; refusal to overwrite; nothing half-written."""
from __future__ import annotations

import json
import warnings
from collections import defaultdict

import cv2
import numpy as np
import pytest
from test_fourseasons import DROPPED, REC, gnss_table, make_sample_recording, metric_pose, pose_err

from icdc_ros import cli
from icdc_ros.data import bagio
from icdc_ros.data.importer import anchor_stamps, import_recording, trajectory_name
from icdc_ros.utils import InputError

TRAJ = "rec_2020_10_08_09_57_28"
FRAMES = 7  # times.txt stamps with a GNSS or VIO pose (the others have neither)


@pytest.fixture
def sample(tmp_path, shared_data):
    return make_sample_recording(tmp_path / "in", shared_data)


@pytest.fixture
def bag(sample, tmp_path):
    rec, calib = sample
    return import_recording(rec, calib, tmp_path / "out" / "bag")


def by_topic(bag_path) -> dict[str, list]:
    out = defaultdict(list)
    for m in bagio.iter_bag(bag_path):
        out[m.topic].append((m.stamp_ns, m.decode()))
    return out


def test_trajectory_name():
    assert trajectory_name(REC) == TRAJ
    assert trajectory_name("x/2020-01-01") == "t_2020_01_01"
    assert trajectory_name("whatever", "BC1") == "BC1"
    for bad in ("1abc", "a-b", "", "a/b", "_x"):
        with pytest.raises(InputError, match="not a valid ROS name token"):
            trajectory_name("x", bad)


def test_bag_topics_intrinsics_and_poses(bag, shared_data):
    msgs = by_topic(bag)
    t = lambda name: bagio.topic(TRAJ, name)
    assert set(msgs) == {t(n) for n in ("camera/image_raw", "camera/camera_info", "camera/pose", "camera1/image_raw",
                                        "camera1/camera_info", "camera1/pose", "domain")}
    assert {k: len(v) for k, v in msgs.items() if k != t("domain")} == dict.fromkeys(set(msgs) - {t("domain")}, FRAMES)
    for topic_msgs in msgs.values():  # log time = header stamp
        assert all(bagio.stamp_ns_of(m.header) == s for s, m in topic_msgs if hasattr(m, "header"))
    # CameraInfo equals the calibration files' values
    _, info0 = msgs[t("camera/camera_info")][0]
    _, info1 = msgs[t("camera1/camera_info")][0]
    K = [501.4757919305817, 0.0, 421.7953735163109, 0.0, 501.4757919305817, 167.65799492501083, 0.0, 0.0, 1.0]
    assert info0.k.tolist() == K and info1.k.tolist() == K and (info0.width, info0.height) == (800, 400)
    assert info0.p[3] == 0.0 and info1.p[3] == -501.4757919305817 * 0.3004961618953472
    assert bagio.baseline_from_info(info1) == pytest.approx(0.3004961618953472, abs=1e-15)
    assert info0.header.frame_id == f"{TRAJ}_cam0" and info1.header.frame_id == f"{TRAJ}_cam1"
    # images: the real PNG pixels, mono8
    s0, img0 = msgs[t("camera/image_raw")][1]
    assert img0.encoding == "mono8" and img0.header.frame_id == f"{TRAJ}_cam0"
    png = (bagio.bag_metadata(bag)["icdc.source"] + f"/undistorted_images/cam0/{s0}.png")
    np.testing.assert_array_equal(bagio.image_from_msg(img0), cv2.imread(png, cv2.IMREAD_UNCHANGED))
    # poses: anchors equal the GNSSPoses values (translation × scale column); VIO frames recovered
    table = gnss_table(shared_data)
    anchors = anchor_stamps(bag)
    assert anchors == set(table) & {s for s, _ in msgs[t("camera/pose")]} - set(DROPPED) and len(anchors) == 4
    for (s, pose), (s1, pose1) in zip(msgs[t("camera/pose")], msgs[t("camera1/pose")]):
        assert pose.header.frame_id == "map" and s == s1
        T, truth = bagio.pose_from_msg(pose), metric_pose(table[s])
        if s in anchors:
            p = pose.pose.position
            assert [p.x, p.y, p.z] == (table[s][:3] * table[s][7]).tolist()
        dt, dr = pose_err(T, truth)
        assert dt < 1e-6 and dr < 1e-6
        np.testing.assert_allclose(np.linalg.inv(T) @ bagio.pose_from_msg(pose1)[:, 3], [0.3004961618953472, 0, 0, 1],
                                   atol=1e-9)
    meta = bagio.bag_metadata(bag)
    assert meta["icdc.trajectory"] == TRAJ and meta["icdc.frame_count"] == str(FRAMES) and meta["icdc.anchor_count"] == "4"
    labels = {"dataset": "4seasons", "recording": REC, "date": "2020-10-08", "time": "09:57:28"}
    assert bagio.domain_labels(bag) == labels
    assert json.loads(msgs[t("domain")][0][1].data) == labels


def test_mcap_library_reads_the_same_content(bag):
    with warnings.catch_warnings():  # mcap_ros2.reader's import warns about its own deprecation
        warnings.simplefilter("ignore", DeprecationWarning)
        from mcap_ros2.reader import read_ros2_messages
    ours = {(m.topic, m.stamp_ns): m.decode() for m in bagio.iter_bag(bag)}
    theirs = {}
    for m in read_ros2_messages(str(next(bag.glob("*.mcap")))):
        theirs[(m.channel.topic, m.log_time_ns)] = m.ros_msg
    assert set(ours) == set(theirs) and len(ours) == 6 * FRAMES + 1
    for key, a in ours.items():
        b = theirs[key]
        if key[0].endswith("image_raw"):
            assert (a.height, a.width, a.encoding, a.step) == (b.height, b.width, b.encoding, b.step)
            assert bytes(a.data) == bytes(b.data)
        elif key[0].endswith("camera_info"):
            assert list(a.k) == list(b.k) and list(a.p) == list(b.p)
        elif key[0].endswith("pose"):
            pa, pb = a.pose, b.pose
            assert (pa.position.x, pa.position.y, pa.position.z, pa.orientation.w) == \
                   (pb.position.x, pb.position.y, pb.position.z, pb.orientation.w)
            assert b.header.frame_id == "map"
        else:
            assert a.data == b.data


def test_synthetic_truth_and_domain_json(sample, tmp_path, shared_data):
    rec, calib = sample
    stamps = sorted(set(gnss_table(shared_data)) & {int(l.split()[0]) for l in (rec / "times.txt").read_text().splitlines()})
    gt = rec / "ground_truth"
    (gt / "depth" / "cam0").mkdir(parents=True)
    truth = {s: metric_pose(gnss_table(shared_data)[s]) for s in stamps}
    lines = []
    for k, s in enumerate(stamps):
        t, q = bagio.pose_to_tq(truth[s])
        lines.append(f"{s} " + " ".join(f"{v:.12f}" for v in [*t, *q]))
        d = np.full((400, 800), 5.0 + k, np.float32)
        d[0, :10] = np.nan
        np.save(gt / "depth" / "cam0" / f"{s}.npy", d)
    (gt / "poses.txt").write_text("\n".join(lines) + "\n")
    (rec / "domain.json").write_text(json.dumps({"place": "street", "weather": "snow"}))
    out = import_recording(rec, calib, tmp_path / "synth_bag", name="S1", domain={"extra": 1})
    msgs = by_topic(out)
    assert len(msgs["/S1/ground_truth/pose"]) == len(msgs["/S1/ground_truth/depth"]) == FRAMES
    for k, ((s, pose), (s2, depth)) in enumerate(zip(msgs["/S1/ground_truth/pose"], msgs["/S1/ground_truth/depth"])):
        assert s == s2 == stamps[k]
        np.testing.assert_allclose(bagio.pose_from_msg(pose), truth[s], atol=1e-9)
        assert depth.encoding == "32FC1" and depth.header.frame_id == "S1_cam0"
        d = bagio.image_from_msg(depth)
        assert np.isnan(d[0, :10]).all() and d[1, 1] == 5.0 + k
    assert bagio.domain_labels(out) == {"place": "street", "weather": "snow", "extra": 1}
    (gt / "depth" / "cam0" / f"{stamps[2]}.npy").unlink()
    with pytest.raises(InputError, match="1 truth depth file"):
        import_recording(rec, calib, tmp_path / "synth_bag2", name="S1")
    assert not (tmp_path / "synth_bag2").exists()


def test_cli_verb(sample, tmp_path):
    rec, calib = sample
    out = tmp_path / "cli_bag"
    assert cli.main(["import-4seasons", str(rec), "--calibration", str(calib), "--out", str(out),
                     "--name", "A1", "--domain", '{"season": "autumn"}']) == 0
    assert bagio.bag_trajectory(out) == "A1" and bagio.domain_labels(out)["season"] == "autumn"
    assert cli.main(["import-4seasons", str(rec), "--calibration", str(calib), "--out", str(out)]) == 2  # exists
    assert cli.main(["import-4seasons", str(rec), "--calibration", str(calib), "--out", str(tmp_path / "x"),
                     "--name", "9lives"]) == 2
    assert not (tmp_path / "x").exists()


def test_existing_output_refused_and_untouched(sample, tmp_path):
    rec, calib = sample
    out = tmp_path / "taken"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(InputError, match="exists; pass --overwrite"):
        import_recording(rec, calib, out)
    with pytest.raises(InputError, match="not a bag directory"):
        import_recording(rec, calib, out, overwrite=True)
    assert [p.name for p in out.iterdir()] == ["keep.txt"] and (out / "keep.txt").read_text() == "mine"
    bag = import_recording(rec, calib, tmp_path / "bag", name="A")
    import_recording(rec, calib, bag, name="B", overwrite=True)
    assert bagio.bag_trajectory(bag) == "B"


def test_failure_mid_import_leaves_nothing_half_written(sample, tmp_path):
    rec, calib = sample
    old = import_recording(rec, calib, tmp_path / "out" / "bag", name="OLD")
    before = sorted((p.name, p.stat().st_size) for p in old.iterdir())
    last = sorted((rec / "undistorted_images" / "cam1").glob("*.png"))[-3]  # a late frame's image
    last.unlink()
    last.write_bytes(b"\x89PNG garbage")
    with pytest.raises(InputError, match="cannot decode image"):
        import_recording(rec, calib, tmp_path / "out" / "new")
    with pytest.raises(InputError, match="cannot decode image"):
        import_recording(rec, calib, old, overwrite=True)
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["bag"]  # no staging folder, no half bag
    assert sorted((p.name, p.stat().st_size) for p in old.iterdir()) == before
    assert bagio.bag_trajectory(old) == "OLD"


def test_image_size_must_match_calibration(sample, tmp_path):
    rec, calib = sample
    (calib / "undistorted_calib_0.txt").write_text("Pinhole 500 500 400 200 0 0 0 0\n640 480\n")
    with pytest.raises(InputError, match="image is 800×400, calibration says 640×480"):
        import_recording(rec, calib, tmp_path / "bag")
    assert not (tmp_path / "bag").exists()


@pytest.mark.parametrize("codec", ["png", "jpeg"])
def test_compressed_import_reads_back_as_raw(codec, sample, bag, tmp_path):
    """``--compressed``: camera images as CompressedImage on <image topic>/compressed; through bagio the
    bag reads like the raw one (png: every message byte for byte; jpeg: the same but close pixels)."""
    rec, calib = sample
    out = tmp_path / f"bag_{codec}"
    assert cli.main(["import-4seasons", str(rec), "--calibration", str(calib), "--out", str(out),
                     "--compressed", codec]) == 0
    stored = bagio.bag_topics(out, decompress=False)
    t = lambda name: bagio.topic(TRAJ, name)
    for ns in ("camera", "camera1"):
        assert stored[t(f"{ns}/image_raw/compressed")] == bagio.COMPRESSED_IMAGE and t(f"{ns}/image_raw") not in stored
    fmt = {m.decode().format for m in bagio.iter_bag(out, [t("camera/image_raw/compressed")])}
    assert fmt == {f"mono8; {codec} compressed mono8"}
    assert bagio.bag_metadata(out)["icdc.image_format"] == codec
    assert "icdc.image_format" not in bagio.bag_metadata(bag)
    assert bagio.bag_topics(out) == bagio.bag_topics(bag)
    ours = [(m.topic, m.msgtype, m.stamp_ns, m) for m in bagio.iter_bag(out)]
    raw = [(m.topic, m.msgtype, m.stamp_ns, m) for m in bagio.iter_bag(bag)]
    assert [r[:3] for r in ours] == [r[:3] for r in raw] and len(ours) == 6 * FRAMES + 1
    for (topic, _, _, a), (_, _, _, b) in zip(ours, raw):
        if not topic.endswith("image_raw") or codec == "png":
            assert a.data == b.data
        else:
            x, y = bagio.image_from_msg(a.decode()), bagio.image_from_msg(b.decode())
            assert x.shape == y.shape == (400, 800)
            assert np.abs(x.astype(int) - y.astype(int)).mean() < 2.0
    if codec == "jpeg":  # and it is smaller than the raw images
        size = lambda p: sum(f.stat().st_size for f in p.glob("*.mcap"))
        assert size(out) < size(bag) / 2
