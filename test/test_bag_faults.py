"""Truncated and broken bags: every reader (``bagio.iter_bag``, ``icdc play``, the trajectory loader
of refine-map/train-nerf/localize/benchmarks) replays the complete chunks of a cut-short MCAP with
one warning, and refuses a file that is not MCAP, or a bag without the topics a verb needs, in
one line naming it."""
from __future__ import annotations

import logging
import shutil
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest
from conftest import capture_package_log

from icdc_ros.data import bagio
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.utils import InputError

N = 48                      # frames; 192×256 noise images (48 KiB) → rosbags closes a 1 MiB chunk every ~21 frames
T0 = 1_700_000_000_000_000_000
PERIOD_NS = 50_000_000
TRAJ = "A"


def stamp(i: int) -> int:
    return T0 + i * PERIOD_NS


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    rng = np.random.default_rng(24)
    path = tmp_path_factory.mktemp("faults") / "A"
    cam = PinholeCamera(256, 192, 150.0, 150.0, 127.5, 95.5)
    with bagio.BagWriter(path, {"icdc.trajectory": TRAJ}) as w:
        for i in range(N):
            s, fid = stamp(i), bagio.frame_id(TRAJ, "cam0")
            w.write(bagio.topic(TRAJ, "camera/image_raw"), bagio.IMAGE, s,
                    bagio.image_msg(rng.integers(0, 256, (192, 256), dtype=np.uint8), s, fid))
            w.write(bagio.topic(TRAJ, "camera/camera_info"), bagio.CAMERA_INFO, s, bagio.camera_info_msg(cam, s, fid))
            T = np.eye(4)
            T[:3, 3] = [0.1 * i, 0.0, 0.0]
            w.write(bagio.topic(TRAJ, "camera/pose"), bagio.POSE_STAMPED, s, bagio.pose_msg(T, s))
    return path


@pytest.fixture
def warnings_(caplog):
    """WARNING and above of the package logger, each record once (``icdc_ros.cli.main`` may have
    stopped it propagating to the root logger, where caplog listens)."""
    yield from capture_package_log(caplog, logging.WARNING)


def mcap_of(bag_dir: Path) -> Path:
    return next(bag_dir.glob("*.mcap"))


def chunk_spans(mcap: Path) -> list[tuple[int, int]]:
    """(start, end) byte ranges of the chunk records of an intact file, from its own index."""
    from mcap.reader import make_reader

    with open(mcap, "rb") as f:
        idx = make_reader(f).get_summary().chunk_indexes
    return [(c.chunk_start_offset, c.chunk_start_offset + c.chunk_length) for c in idx]


def channel_topics(mcap: Path) -> dict[int, str]:
    from mcap.reader import make_reader

    with open(mcap, "rb") as f:
        return {i: c.topic for i, c in make_reader(f).get_summary().channels.items()}


def chunk_keys(mcap: Path, span: tuple[int, int]) -> set[tuple[str, int]]:
    """(topic, log time) of the messages in one chunk record, read by the mcap library alone."""
    from mcap.exceptions import EndOfFile
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    data = mcap.read_bytes()[span[0]:span[1]]
    topics, keys = channel_topics(mcap), set()
    try:
        for r in StreamReader(BytesIO(data), skip_magic=True).records:
            if isinstance(r, Message):
                keys.add((topics[r.channel_id], r.log_time))
    except EndOfFile:
        pass
    return keys


def truncated_copy(bag: Path, dst: Path, size: int) -> Path:
    shutil.copytree(bag, dst)
    m = mcap_of(dst)
    m.write_bytes(mcap_of(bag).read_bytes()[:size])
    return dst


def as_tuples(messages) -> list[tuple[str, int, bytes]]:
    return [(m.topic, m.stamp_ns, m.data) for m in messages]


def recovery_warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if "complete chunks" in r.getMessage()]


def test_bag_is_chunked_so_a_cut_lands_mid_file(bag):
    spans = chunk_spans(mcap_of(bag))
    assert len(spans) >= 3
    assert spans[-1][1] < mcap_of(bag).stat().st_size  # index, summary and footer follow the last chunk


def test_truncated_bag_replays_every_complete_chunk(bag, tmp_path, warnings_):
    full = as_tuples(bagio.iter_bag(bag))
    assert len(full) == 3 * N
    mcap = mcap_of(bag)
    spans = chunk_spans(mcap)
    rng = np.random.default_rng(7)
    cuts = sorted(int(c) for c in rng.integers(spans[0][1] + 1, spans[-1][1], 4)) + [spans[-1][1] + 5]
    recovered_counts = []
    for k, cut in enumerate(cuts):
        complete = [s for s in spans if s[1] <= cut]
        keys = set().union(*(chunk_keys(mcap, s) for s in complete))
        expected = [m for m in full if m[:2] in keys]
        assert len(expected) == len(keys) and 0 < len(keys) <= len(full)
        warnings_.clear()
        cut_bag = truncated_copy(bag, tmp_path / f"cut{k}", cut)
        got = as_tuples(bagio.iter_bag(cut_bag))
        assert got == expected, cut
        # one warning, naming the file and how much came back
        msgs = recovery_warnings(warnings_)
        assert len(msgs) == 1, msgs
        assert str(mcap_of(cut_bag)) in msgs[0]
        assert f"{len(expected)} of {3 * N} messages" in msgs[0] and f"of {cut} bytes" in msgs[0]
        # the other readers of the same file: same content, no further warning
        assert bagio.bag_topics(cut_bag) == bagio.bag_topics(bag)
        assert as_tuples(bagio.iter_bag(cut_bag, [bagio.topic(TRAJ, "camera/pose")])) == \
            [m for m in expected if m[0].endswith("/pose")]
        assert bagio.bag_trajectory(cut_bag) == TRAJ
        assert len(recovery_warnings(warnings_)) == 1
        recovered_counts.append(len(got))
    assert recovered_counts[0] < len(full) and recovered_counts[-1] == len(full)  # mid-file cuts and a summary cut


def test_truncated_bag_trajectory_loads_recovered_frames(bag, tmp_path):
    from icdc_ros.sfm.frames import load_trajectory

    spans = chunk_spans(mcap_of(bag))
    cut_bag = truncated_copy(bag, tmp_path / "cut", spans[1][1] + 100)
    full, part = load_trajectory(bag), load_trajectory(cut_bag)
    assert 0 < len(part) < len(full)
    assert part.names == full.names[:len(part)]
    np.testing.assert_array_equal(part.T_w_c, full.T_w_c[:len(part)])
    for a, b in zip(part.images, full.images):
        np.testing.assert_array_equal(a, b)


def test_cut_before_the_first_chunk_and_garbage_are_refused(bag, tmp_path):
    spans = chunk_spans(mcap_of(bag))
    early = truncated_copy(bag, tmp_path / "early", spans[0][1] - 10)
    with pytest.raises(InputError, match="before its first complete chunk") as e:
        list(bagio.iter_bag(early))
    assert str(mcap_of(early)) in str(e.value) and "\n" not in str(e.value)
    for name, data in [("garbage", np.random.default_rng(3).bytes(5000)), ("empty", b"")]:
        bad = tmp_path / name
        shutil.copytree(bag, bad)
        mcap_of(bad).write_bytes(data)
        with pytest.raises(InputError, match="is not an MCAP file") as e:
            bagio.bag_topics(bad)
        assert str(mcap_of(bad)) in str(e.value) and "\n" not in str(e.value)


def test_icdc_play_replays_the_recovered_messages(bag, tmp_path, capsys):
    pytest.importorskip("rclpy")
    from icdc_ros.cli import main

    spans = chunk_spans(mcap_of(bag))
    cut_bag = truncated_copy(bag, tmp_path / "cut", spans[1][1] + 1)
    recovered = as_tuples(bagio.iter_bag(cut_bag))
    capsys.readouterr()
    assert main(["play", str(cut_bag), "--dry-run", "--rate", "0"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [(ln.split()[1], int(ln.split()[3]), int(ln.split()[4])) for ln in lines] == \
        [(t, s, len(d)) for t, s, d in recovered]
    assert 0 < len(lines) < 3 * N


def test_bag_missing_a_topic_is_named(bag, tmp_path):
    from icdc_ros.sfm.frames import load_trajectory

    for drop in ("camera/pose", "camera/image_raw", "camera/camera_info"):
        path = tmp_path / drop.replace("/", "_")
        with bagio.BagWriter(path, {"icdc.trajectory": TRAJ}) as w:
            for m in bagio.iter_bag(bag):
                if not m.topic.endswith(drop):
                    w.write_cdr(m.topic, m.msgtype, m.stamp_ns, m.data)
        with pytest.raises(InputError) as e:
            load_trajectory(path)
        msg = str(e.value)
        assert str(path) in msg and bagio.topic(TRAJ, drop) in msg and "\n" not in msg
