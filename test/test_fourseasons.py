"""4Seasons reader on the real sample files (in a temporary recording folder) and on bad input.

``make_sample_recording`` (also used by test_importer.py) builds, in tmp_path only, a recording
from ../shared/data/fourseasons_sample: the ``*_head.txt`` files under their real names, the two
real stereo images linked under every times.txt stamp, and a ``result.txt`` made from the GNSS
anchors through a known similarity (VIO frame and unit differ from ``map``), after which some GNSS
rows are dropped so that those frames must be placed from VIO.
"""
from __future__ import annotations

import logging
import shutil
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from icdc_ros.data import fourseasons as fs
from icdc_ros.geometry.poses import invert, make_pose, pose_from_tq, pose_to_tq
from icdc_ros.utils import InputError, logger

REC = "recording_2020-10-08_09-57-28"
DROPPED = (1602143852246626816, 1602143852345627136, 1602143852444627456)  # GNSS rows removed
NO_POSE = (1602143852213626880, 1602143852411627264, 1602143852510627584)  # in times.txt, no GNSS row
VIO_SCALE = 1.7  # x_vio = s R x_map + t
VIO_WORLD = make_pose(Rotation.from_euler("zyx", [40, -10, 5], degrees=True).as_matrix(), [12.0, -3.0, 1.5])


def gnss_rows(shared_data: Path) -> list[str]:
    return (shared_data / "fourseasons_sample" / REC / "GNSSPoses_head.txt").read_text().splitlines()


def gnss_table(shared_data: Path) -> dict[int, np.ndarray]:
    """stamp → the file's 9 numbers (t, q, scale) of each GNSS row."""
    return {int(r.split(",")[0]): np.array([float(v) for v in r.split(",")[1:10]]) for r in gnss_rows(shared_data)[1:]}


def metric_pose(row: np.ndarray) -> np.ndarray:
    return pose_from_tq(row[:3] * row[7], row[3:7])


def make_sample_recording(root: Path, shared_data: Path, drop=DROPPED, with_vio: bool = True) -> tuple[Path, Path]:
    """(recording dir, calibration dir) in ``root``; see the module docstring."""
    sample = shared_data / "fourseasons_sample"
    rec = root / REC
    src_imgs = sample / REC / "undistorted_images"
    times = (sample / REC / "times_head.txt").read_text()
    for cam in ("cam0", "cam1"):
        d = rec / "undistorted_images" / cam
        d.mkdir(parents=True)
        srcs = sorted((src_imgs / cam).glob("*.png"))
        for i, line in enumerate(times.splitlines()):
            (d / f"{line.split()[0]}.png").symlink_to(srcs[i % len(srcs)])
    (rec / "times.txt").write_text(times)
    (rec / "Transformations.txt").symlink_to(sample / REC / "Transformations.txt")
    rows = gnss_rows(shared_data)
    (rec / "GNSSPoses.txt").write_text("\n".join([rows[0]] + [r for r in rows[1:] if int(r.split(",")[0]) not in drop]) + "\n")
    if with_vio:
        lines = []
        for stamp, row in gnss_table(shared_data).items():
            T = metric_pose(row)
            V = VIO_WORLD @ make_pose(T[:3, :3], VIO_SCALE * T[:3, 3])  # similarity applied to the pose
            t, q = pose_to_tq(V)
            lines.append(f"{stamp // 1_000_000_000}.{stamp % 1_000_000_000:09d} " + " ".join(f"{v:.12f}" for v in [*t, *q]))
        (rec / "result.txt").write_text("\n".join(lines) + "\n")
    calib = root / "calibration"
    shutil.copytree(sample / "calibration", calib)
    return rec, calib


@contextmanager
def captured_warnings():
    records: list[logging.LogRecord] = []
    handler = logging.Handler(logging.WARNING)
    handler.emit = records.append
    logger.addHandler(handler)
    try:
        yield records
    finally:
        logger.removeHandler(handler)


def pose_err(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    d = invert(T_a) @ T_b
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])), float(np.degrees(Rotation.from_matrix(d[:3, :3]).magnitude()))


# --- real files ------------------------------------------------------------------------------------

def test_calibration_files(shared_data):
    calib = fs.read_calibration(shared_data / "fourseasons_sample" / "calibration")
    c = calib.cam0
    assert (c.width, c.height) == (800, 400)
    assert (c.fx, c.fy, c.cx, c.cy) == (501.4757919305817, 501.4757919305817, 421.7953735163109, 167.65799492501083)
    assert calib.cam1 == c  # no undistorted_calib_1.txt: the rectified pair shares intrinsics
    assert calib.baseline_m == pytest.approx(0.3004961618953472, abs=1e-15)
    assert calib.T_c1_c0[0, 3] < 0  # cam1 is right of cam0: x_c1 = x_c0 − B
    assert calib.camchain["cam0"]["resolution"] == [800, 400]


def test_transformations_match_camchain(shared_data):
    tr = fs.read_transformations(shared_data / "fourseasons_sample" / REC / "Transformations.txt")
    assert set(tr) == {"transform_S_AS", "TS_cam_imu", "transform_w_gpsw", "transform_gps_imu", "transform_e_gpsw", "GNSS scale"}
    assert tr["GNSS scale"] == 0.953278
    calib = fs.read_calibration(shared_data / "fourseasons_sample" / "calibration")
    T_cam_imu = np.array(calib.camchain["cam0"]["T_cam_imu"])
    np.testing.assert_allclose(tr["TS_cam_imu"], T_cam_imu, atol=2e-6)  # q is x, y, z, w (6 decimals)


def test_gnss_poses_parsed_by_position(shared_data):
    path = shared_data / "fourseasons_sample" / REC / "GNSSPoses_head.txt"
    assert len(gnss_rows(shared_data)[0].split(",")) == 11 and len(gnss_rows(shared_data)[1].split(",")) == 10
    g = fs.read_gnss_poses(path)
    assert len(g.stamps_ns) == 29 and g.stamps_ns[0] == 1602143852246626816
    np.testing.assert_array_equal(g.scale, 0.953278)
    np.testing.assert_array_equal(g.fusion_quality, 2)
    np.testing.assert_allclose(g.T_w_c[0, :3, 3], [0.045161, 0.231061, -0.046488])
    np.testing.assert_allclose(g.metric()[0, :3, 3], np.array([0.045161, 0.231061, -0.046488]) * 0.953278)


def test_recording_without_vio_keeps_anchors_and_skips_the_rest(tmp_path, shared_data):
    rec_dir, calib = make_sample_recording(tmp_path, shared_data, drop=(), with_vio=False)
    with captured_warnings() as logs:
        rec = fs.read_recording(rec_dir, calib)
    table = gnss_table(shared_data)
    anchors = [s for s in map(int, np.loadtxt(rec_dir / "times.txt", dtype=np.int64, usecols=0)) if s in table]
    assert rec.stamps_ns.tolist() == anchors and rec.is_anchor.all()
    for s, T in zip(rec.stamps_ns, rec.T_w_c):
        row = table[int(s)]
        np.testing.assert_array_equal(T[:3, 3], row[:3] * row[7])  # the file's translation × its scale column
        q = pose_to_tq(T)[1]
        q_file = row[3:7] / np.linalg.norm(row[3:7])
        assert min(np.abs(q - q_file).max(), np.abs(q + q_file).max()) < 1e-12
    assert any("3 frame(s) have neither a GNSS nor a VIO pose" in r.getMessage() for r in logs)
    assert rec.domain == {"dataset": "4seasons", "recording": REC, "date": "2020-10-08", "time": "09:57:28"}
    assert rec.stereo and len(rec.image_paths["cam1"]) == len(rec)
    np.testing.assert_allclose(invert(rec.T_w_c[0]) @ rec.T_w_c1[0], invert(rec.calibration.T_c1_c0), atol=1e-12)


def test_vio_frames_recovered_through_similarity(tmp_path, shared_data):
    rec_dir, calib = make_sample_recording(tmp_path, shared_data)
    rec = fs.read_recording(rec_dir, calib)
    table = gnss_table(shared_data)
    expected = sorted(set(table) & set(np.loadtxt(rec_dir / "times.txt", dtype=np.int64, usecols=0).tolist()))
    assert rec.stamps_ns.tolist() == expected
    assert sorted(rec.stamps_ns[~rec.is_anchor].tolist()) == sorted(DROPPED)  # 246…: before the first anchor
    for s, T, anchor in zip(rec.stamps_ns, rec.T_w_c, rec.is_anchor):
        truth = metric_pose(table[int(s)])
        dt, dr = pose_err(T, truth)
        assert (dt, dr) < (1e-6, 1e-6) if not anchor else (dt == 0.0 and dr < 1e-6), (s, dt, dr)


def test_initialise_poses_with_drift_beats_raw_vio():
    """A 190 m curve; VIO with 3 % scale error and yaw drift; exact anchors every 8th frame. Without the
    local scale the worst VIO-placed frame is 0.20 m off; with it 0.06 m."""
    n = 200
    ang = np.linspace(0, np.pi, n)
    truth = np.stack([make_pose(Rotation.from_euler("z", a).as_matrix(), [60 * np.sin(a), 60 * (1 - np.cos(a)), 0])
                      for a in ang])
    stamps = (1_000_000_000 + np.arange(n) * 100_000_000).astype(np.int64)
    vio = [truth[0]]
    for i in range(1, n):
        rel = invert(truth[i - 1]) @ truth[i]
        rel = make_pose(Rotation.from_euler("z", 0.002).as_matrix() @ rel[:3, :3], rel[:3, 3] * 1.03)
        vio.append(vio[-1] @ rel)
    vio = np.stack(vio)
    a = np.arange(0, n, 8)
    T, is_anchor, valid = fs.initialise_poses(stamps, stamps[a], truth[a], np.ones(len(a)), stamps, vio)
    assert valid.all() and is_anchor.tolist() == (np.arange(n) % 8 == 0).tolist()
    err = np.linalg.norm(T[:, :3, 3] - truth[:, :3, 3], axis=1)
    raw = np.linalg.norm(vio[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert err[~is_anchor].max() < 0.1 and raw.max() > 5.0
    np.testing.assert_array_equal(T[is_anchor], truth[a])


# --- bad input ------------------------------------------------------------------------------------

@pytest.fixture
def sample(tmp_path, shared_data):
    return make_sample_recording(tmp_path, shared_data)


def replace_line(path: Path, lineno: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[lineno - 1] = text
    path.unlink()  # may be a link to the read-only sample
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("content, match", [
    (None, "missing file .*undistorted_calib_0.txt"),
    ("Pinhole 501.4 abc 421.7 167.6 0 0 0 0\n800 400\n", "undistorted_calib_0.txt:1: not a number"),
    ("Equidistant 527.9 527.9 399.1 172.8 0 0 0 0\n800 400\n", "need the rectified 'Pinhole' model"),
    ("Pinhole 501.4 501.4 421.7 167.6 0 0 0 0\n800\n", "undistorted_calib_0.txt:2: expected the image size"),
    ("Pinhole -501.4 501.4 421.7 167.6 0 0 0 0\n800 400\n", "invalid pinhole camera"),
])
def test_bad_pinhole_calibration(sample, content, match):
    rec, calib = sample
    (calib / "undistorted_calib_0.txt").unlink()
    if content is not None:
        (calib / "undistorted_calib_0.txt").write_text(content)
    with pytest.raises(InputError, match=match):
        fs.read_recording(rec, calib)


@pytest.mark.parametrize("name, content, match", [
    ("undistorted_calib_stereo.txt", "1 0 0 -0.3\n0 1 0 0\n0 0 1 0\n", "expected a 4×4 matrix"),
    ("undistorted_calib_stereo.txt", "1 0 0 -0.3\n0 1 0 0\n0 0 1 0\n0 0 0 2\n", "not a rigid"),
    ("undistorted_calib_stereo.txt", "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "zero stereo baseline"),
    ("camchain.yaml", "cam0: [unclosed\n", "garbled YAML"),
])
def test_bad_stereo_calibration(sample, name, content, match):
    rec, calib = sample
    (calib / name).write_text(content)
    with pytest.raises(InputError, match=match):
        fs.read_recording(rec, calib)


def test_calibration_folder_missing(sample, tmp_path):
    with pytest.raises(InputError, match="calibration folder .* does not exist"):
        fs.read_recording(sample[0], tmp_path / "nope")


@pytest.mark.parametrize("lineno, text, match", [
    (1, None, "missing the '# timestamp_ns"),  # header removed
    (3, "1602143852312626944,0.044918,nan,-0.041500,0.005226,-0.671105,0.741341,0.002007,0.953278,2",
     r"GNSSPoses.txt:3: NaN/inf in tran_y"),
    (3, "1602143852312626944,0.044918,0.189288,-0.041500,0,0,0,0,0.953278,2", "GNSSPoses.txt:3: zero-norm quaternion"),
    (3, "1602143852312626944,0.044918,0.189288", "GNSSPoses.txt:3: 3 columns"),
    (3, "1602143852.312,0.044918,0.189288,-0.041500,0.005226,-0.671105,0.741341,0.002007,0.953278,2", "not an integer"),
])
def test_bad_gnss_poses(sample, lineno, text, match):
    rec, calib = sample
    path = rec / "GNSSPoses.txt"
    if text is None:
        path.write_text("\n".join(path.read_text().splitlines()[1:]) + "\n")
    else:
        replace_line(path, lineno, text)
    with pytest.raises(InputError, match=match):
        fs.read_recording(rec, calib)


def test_zero_quaternion_in_vio(sample):
    rec, calib = sample
    first = (rec / "result.txt").read_text().splitlines()[1].split()
    replace_line(rec / "result.txt", 2, " ".join(first[:4] + ["0", "0", "0", "0"]))
    with pytest.raises(InputError, match=r"result.txt:2: zero-norm quaternion"):
        fs.read_recording(rec, calib)


def test_stamp_without_image_is_skipped_with_a_count(sample):
    rec, calib = sample
    (rec / "undistorted_images" / "cam0" / "1602143852279627008.png").unlink()
    (rec / "undistorted_images" / "cam1" / "1602143852312626944.png").unlink()
    with captured_warnings() as logs:
        r = fs.read_recording(rec, calib)
    assert 1602143852279627008 not in r.stamps_ns.tolist()
    assert any("1 of 10 times.txt stamps have no cam0 image" in m.getMessage() for m in logs)
    i = r.stamps_ns.tolist().index(1602143852312626944)
    assert r.image_paths["cam1"][i] is None and r.image_paths["cam0"][i] is not None
    assert any("1 frame(s) have no cam1 image" in m.getMessage() for m in logs)


def test_not_a_recording(tmp_path, sample):
    rec, calib = sample
    with pytest.raises(InputError, match="does not exist"):
        fs.read_recording(tmp_path / "nope", calib)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="not a 4Seasons recording: missing times.txt, undistorted_images/cam0"):
        fs.read_recording(tmp_path / "empty", calib)
    with pytest.raises(InputError, match="not a directory"):
        fs.read_recording(rec / "times.txt", calib)
    (rec / "times.txt").unlink()
    (rec / "times.txt").write_text("1602143852213626880 1602143852.21 0.05\n1602143852213626880 1602143852.21 0.05\n")
    with pytest.raises(InputError, match="times.txt:2: timestamps not strictly increasing"):
        fs.read_recording(rec, calib)
