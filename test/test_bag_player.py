"""bag_player node + its twin ``icdc play`` + the replay scheduler, on small bags built here.

The node and a recording subscriber share one executor (in-process; SingleThreadedExecutor unless a
test names ``events``, the EventsExecutor): the recorder must see every message, with the bag's
content and stamps, in order.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from icdc_ros.data import bagio
from icdc_ros.data.player import Pacer, Player, PlayerConfig, find_bags, parse_remaps, read_poses_txt
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import make_pose, pose_to_tq
from icdc_ros.utils import InputError

rclpy = pytest.importorskip("rclpy")
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from icdc_ros.nodes.bag_player import BagPlayerNode, play  # noqa: E402
from icdc_ros.ros import convert  # noqa: E402
from icdc_ros.ros.node_base import EXECUTORS, load_parameter_file, make_executor, spin_until  # noqa: E402
from icdc_ros.ros.qos import latched_qos, reliable_qos  # noqa: E402
from icdc_ros.ros.types import msg_class  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
N = 11                      # frames per trajectory, 10 Hz → a 1.0 s bag
PERIOD_NS = 100_000_000
TRAJS = {"A": 1_700_000_000_000_000_000, "B": 1_700_000_050_000_000_000}  # B starts 50 s later
KINDS = ("camera/image_raw", "camera/camera_info", "camera/pose")
pytestmark = pytest.mark.timeout(120, method="thread")


def stamp(traj: str, i: int) -> int:
    return TRAJS[traj] + i * PERIOD_NS


def pixels(traj: str, i: int) -> np.ndarray:
    ti = list(TRAJS).index(traj)
    return ((np.arange(200)[None, :] + 3 * np.arange(100)[:, None] + 7 * i + 100 * ti) % 256).astype(np.uint8)


def camera(traj: str) -> PinholeCamera:
    return PinholeCamera(200, 100, 100.0 + list(TRAJS).index(traj), 101.0, 99.5, 49.5)


def pose(traj: str, i: int, refined: bool = False) -> np.ndarray:
    a = 0.1 * i + (0.05 if refined else 0.0)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return make_pose(R, [i * 1.0, list(TRAJS).index(traj) * 2.0, 0.5 * i + (1.0 if refined else 0.0)])


def write_bag(path: Path, traj: str) -> Path:
    with bagio.BagWriter(path, {"icdc.trajectory": traj}) as w:
        w.write(bagio.topic(traj, "domain"), bagio.STRING, stamp(traj, 0), bagio.string_msg(f'{{"name": "{traj}"}}'),
                latched=True)
        for i in range(N):
            s = stamp(traj, i)
            fid = bagio.frame_id(traj, "cam0")
            w.write(bagio.topic(traj, "camera/image_raw"), bagio.IMAGE, s, bagio.image_msg(pixels(traj, i), s, fid))
            w.write(bagio.topic(traj, "camera/camera_info"), bagio.CAMERA_INFO, s,
                    bagio.camera_info_msg(camera(traj), s, fid))
            w.write(bagio.topic(traj, "camera/pose"), bagio.POSE_STAMPED, s, bagio.pose_msg(pose(traj, i), s))
            w.write(bagio.topic(traj, "ground_truth/pose"), bagio.POSE_STAMPED, s, bagio.pose_msg(pose(traj, i), s))
    return path


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bags")
    return {t: write_bag(root / "bags" / t, t) for t in TRAJS}


class Recorder(Node):
    """Records (topic, message) in arrival order for the given topics (+ /clock, /diagnostics)."""

    def __init__(self, topics: dict[str, str]):
        super().__init__("recorder")
        self.got: list[tuple[str, object]] = []
        self.arrival: list[float] = []
        self.clock: list[int] = []
        self.diag: list = []
        for t, msgtype in topics.items():
            qos = latched_qos() if t.endswith("/domain") else reliable_qos(10)
            self.create_subscription(msg_class(msgtype), t, lambda m, t=t: self._add(t, m), qos)
        self.create_subscription(msg_class("rosgraph_msgs/msg/Clock"), "/clock",
                                 lambda m: self.clock.append(convert.stamp_from_ros(m.clock)), reliable_qos(10))
        self.create_subscription(msg_class("diagnostic_msgs/msg/DiagnosticArray"), "/diagnostics",
                                 self.diag.append, reliable_qos(10))

    def _add(self, topic: str, msg) -> None:
        self.got.append((topic, msg))
        self.arrival.append(time.monotonic())

    def of(self, kind: str) -> list[tuple[str, object]]:
        return [(t, m) for t, m in self.got if t.endswith("/" + kind)]


def all_topics(prefixes=("/A", "/B"), kinds=KINDS + ("domain", "ground_truth/pose")) -> dict[str, str]:
    types = {"camera/image_raw": bagio.IMAGE, "camera/camera_info": bagio.CAMERA_INFO, "camera/pose": bagio.POSE_STAMPED,
             "domain": bagio.STRING, "ground_truth/pose": bagio.POSE_STAMPED}
    return {f"{p}/{k}": types[k] for p in prefixes for k in kinds}


def replay(bags_: list, params: dict, topics: dict[str, str] | None = None, until=None, timeout_s: float = 60.0,
           executor: str = "single"):
    """Run the player node with ``params`` and a Recorder in one executor (``single`` | ``events``)."""
    topics = all_topics() if topics is None else topics
    rec = Recorder(topics)
    overrides = [Parameter("bags", value=[str(b) for b in bags_]),
                 Parameter("wait_for_subscribers", value=len(topics))]
    overrides += [Parameter(k, value=v) for k, v in params.items()]
    node = BagPlayerNode(parameter_overrides=overrides)
    ex = make_executor(executor)
    ex.add_node(rec)
    ex.add_node(node)
    t0 = time.monotonic()
    if until is None:
        play(ex, node)
    else:
        assert spin_until(ex, lambda: until(rec), timeout_s)
    elapsed = time.monotonic() - t0
    ex.shutdown()
    return rec, node, elapsed


def check_frame(topic_msg, traj: str, i: int, kind: str, prefix: str | None = None):
    t, m = topic_msg
    assert t == f"{prefix or '/' + traj}/{kind}"
    assert convert.header_stamp_ns(m.header) == stamp(traj, i)
    if kind == "camera/image_raw":
        assert m.encoding == "mono8" and m.header.frame_id == f"{traj}_cam0"
        np.testing.assert_array_equal(convert.image_from_ros(m), pixels(traj, i))
    elif kind == "camera/camera_info":
        assert convert.camera_from_ros(m) == camera(traj)
    else:
        np.testing.assert_allclose(convert.pose_from_ros(m), pose(traj, i), atol=1e-12)


# --- the node --------------------------------------------------------------------------------------

@pytest.mark.parametrize("executor", EXECUTORS)
def test_every_message_in_order_sequential(ros, bags, executor):
    rec, node, _ = replay([bags["A"], bags["B"]], {"rate": 0.0}, executor=executor)
    assert node.sent == 2 * (1 + 4 * N) and not node.errors
    assert node.sent_by_topic["/A/camera/image_raw"] == N == node.sent_by_topic["/B/camera/pose"]
    assert sum(node.sent_by_topic.values()) == node.sent
    for kind in KINDS:
        got = rec.of(kind)
        assert len(got) == 2 * N, kind
        for k, (traj, i) in enumerate([(t, i) for t in TRAJS for i in range(N)]):  # all of A, then all of B
            check_frame(got[k], traj, i, kind)
    # latched domain of each bag, in order (FastDDS may deliver a transient-local sample twice to a
    # reader that has just matched: collapse repeats)
    assert list(dict.fromkeys(m.data for _, m in rec.of("domain"))) == ['{"name": "A"}', '{"name": "B"}']
    assert len(rec.of("ground_truth/pose")) == 2 * N
    # /clock (once per publishing turn) follows the bag stamps: monotone within each bag, to B's end
    assert rec.clock[0] == stamp("A", 0) and rec.clock[-1] == stamp("B", N - 1)
    a = [c for c in rec.clock if c < TRAJS["B"]]
    assert a == sorted(a) and len(set(a)) >= N - 1 and set(rec.clock) <= {stamp(t, i) for t in TRAJS for i in range(N)}
    status = rec.diag[-1].status[0]
    values = {kv.key: kv.value for kv in status.values}
    assert values["messages_sent"] == str(node.sent) and values["finished"] == "True" and status.level == b"\x00"


def test_start_aligned_merges_by_time_since_start(ros, bags):
    rec, _, _ = replay([bags["A"], bags["B"]], {"rate": 0.0, "align": "start"}, all_topics(kinds=KINDS[:1]))
    got = rec.of("camera/image_raw")
    expected = [(t, i) for i in range(N) for t in TRAJS]  # A0 B0 A1 B1 …
    assert len(got) == len(expected)
    for g, (traj, i) in zip(got, expected):
        check_frame(g, traj, i, "camera/image_raw")
    # /clock runs on the first bag's timeline
    assert max(rec.clock) == stamp("A", N - 1) and min(rec.clock) >= TRAJS["A"]


def test_topic_filter_and_remap(ros, bags):
    topics = {"/query/camera/image_raw": bagio.IMAGE, "/B/camera/image_raw": bagio.IMAGE,
              "/B/camera/pose": bagio.POSE_STAMPED}
    rec, node, _ = replay([bags["A"], bags["B"]], {"rate": 0.0, "topics": ["camera/image_raw", "/B/camera/pose"],
                                                   "namespace_remap": ["/A=/query"]}, topics)
    assert set(node._pubs) == set(topics)
    assert node.sent == 3 * N
    imgs = rec.of("camera/image_raw")
    for k in range(N):
        check_frame(imgs[k], "A", k, "camera/image_raw", prefix="/query")
        check_frame(imgs[N + k], "B", k, "camera/image_raw")
    assert len(rec.of("camera/pose")) == N


def test_start_offset_keeps_latched_domain(ros, bags):
    rec, _, _ = replay([bags["A"]], {"rate": 0.0, "start_offset_s": 0.45}, all_topics(("/A",)))
    imgs = rec.of("camera/image_raw")
    assert [convert.header_stamp_ns(m.header) for _, m in imgs] == [stamp("A", i) for i in range(5, N)]
    # latched: delivered (FastDDS may hand a transient-local sample to a just-matched reader twice)
    assert {m.data for _, m in rec.of("domain")} == {'{"name": "A"}'}


def test_poses_file_replaces_camera_pose(ros, bags, tmp_path):
    lines = []
    for i in range(N):
        if i == 3:
            continue  # frame missing from the refined map: no pose published for it
        t, q = pose_to_tq(pose("A", i, refined=True))
        lines.append(" ".join([bagio.frame_identity("A", "cam0", stamp("A", i)), *(repr(float(v)) for v in [*t, *q])]))
    (tmp_path / "poses.txt").write_text("# refined\n" + "\n".join(lines) + "\n")
    rec, node, _ = replay([bags["A"]], {"rate": 0.0, "poses_file": str(tmp_path / "poses.txt")}, all_topics(("/A",)))
    poses = rec.of("camera/pose")
    assert [convert.header_stamp_ns(m.header) for _, m in poses] == [stamp("A", i) for i in range(N) if i != 3]
    for _, m in poses:
        i = (convert.header_stamp_ns(m.header) - TRAJS["A"]) // PERIOD_NS
        np.testing.assert_allclose(convert.pose_from_ros(m), pose("A", i, refined=True), atol=1e-9)
        assert m.header.frame_id == "map"
    gt = rec.of("ground_truth/pose")  # the truth is never replaced
    np.testing.assert_allclose(convert.pose_from_ros(gt[3][1]), pose("A", 3), atol=1e-12)
    assert node.player.poses_missing == 1 and len(rec.of("camera/image_raw")) == N


def test_loop_repeats_until_stopped(ros, bags):
    rec, node, _ = replay([bags["A"]], {"rate": 0.0, "loop": True}, all_topics(("/A",), KINDS[:1]),
                          until=lambda r: len(r.got) >= 2 * N + 3)
    assert not node.done.done()
    stamps = [convert.header_stamp_ns(m.header) for _, m in rec.got]
    assert stamps[:2 * N] == [stamp("A", i) for i in range(N)] * 2
    assert stamps[2 * N:2 * N + 3] == [stamp("A", i) for i in range(3)]


def test_loop_with_shifted_stamps_publishes_new_frames(ros, bags):
    """max_loops passes, then done; pass k's header stamps (and /clock) are k × (duration + 1 s) later,
    the rest of each message as in the bag; the latched domain (no header) plays as it is."""
    from icdc_ros.data.player import LOOP_GAP_NS

    rec, node, _ = replay([bags["A"]], {"rate": 0.0, "loop": True, "max_loops": 3, "shift_stamps": True,
                                        "topics": [*KINDS, "domain"]},
                          all_topics(("/A",), KINDS))
    assert node.done.done() and node.sent == 3 * (1 + 3 * N) and not node.errors
    shift = (N - 1) * PERIOD_NS + LOOP_GAP_NS
    for kind in KINDS:
        got = rec.of(kind)
        assert len(got) == 3 * N
        for k in range(3):
            for i in range(N):
                t, m = got[k * N + i]
                assert convert.header_stamp_ns(m.header) == stamp("A", i) + k * shift
                m.header.stamp = convert.stamp_to_ros(stamp("A", i))  # the rest is the bag's message
                check_frame((t, m), "A", i, kind)
    assert rec.clock[-1] == stamp("A", N - 1) + 2 * shift
    seq = list(Player(PlayerConfig([bags["A"]], topics=["camera/image_raw"], loop=True, max_loops=2)))
    assert [it.stamp_ns for it in seq] == [stamp("A", i) for i in range(N)] * 2  # without the shift: repeated


@pytest.mark.parametrize("rate,executor", [(1.0, "single"), (2.0, "single"), (2.0, "events")])
def test_rate_paces_real_time(ros, bags, rate, executor):
    rec, node, _ = replay([bags["A"]], {"rate": rate}, all_topics(("/A",), KINDS[:1]), executor=executor)
    assert len(rec.got) == N
    span = rec.arrival[-1] - node.pacer.start_ns / 1e9  # from the start of the replay; the bag spans 1.0 s
    assert 1.0 / rate - 0.02 < span < 1.0 / rate + 0.2, span
    gaps = np.diff(rec.arrival)
    assert abs(np.median(gaps) - 0.1 / rate) < 0.01 and gaps.min() > 0.03 / rate, gaps  # spread, not bunched


@pytest.mark.timeout(90, method="thread")
def test_events_executor_many_runs_lose_nothing(bags):
    """EventsExecutor at rate 0, 8 fresh graphs in a row: every message each time, no hang, and one
    timer callback per published turn (a reset of the 0-period timer would double them each turn)."""
    topics = all_topics()
    for _ in range(8):
        rclpy.init()
        try:
            rec, node, elapsed = replay([bags["A"], bags["B"]], {"rate": 0.0, "start_delay_s": 0.05}, topics,
                                        executor="events")
            assert node.sent == 2 * (1 + 4 * N) and not node.errors
            assert sorted(len(rec.of(k)) for k in KINDS + ("ground_truth/pose",)) == [2 * N] * 4
            assert [convert.header_stamp_ns(m.header) for _, m in rec.of("camera/image_raw")] == \
                [stamp(t, i) for t in TRAJS for i in range(N)]
            assert node.ticks < 2 * N + 40, node.ticks  # ≈ one turn per frame (4 topics per turn), plus waits
            assert elapsed < 10
        finally:
            rclpy.shutdown()


def test_bad_executor_is_refused(ros):
    with pytest.raises(InputError, match="executor must be one of"):
        make_executor("multi")


def test_truncated_and_missing_bags_are_skipped(ros, bags, tmp_path):
    import shutil

    bad = tmp_path / "truncated"
    shutil.copytree(bags["B"], bad)
    mcap = next(bad.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[:200])  # cut inside its first chunk: nothing complete to replay
    (tmp_path / "notabag").mkdir()
    rec, node, _ = replay([bags["A"], bad, tmp_path / "missing", tmp_path / "notabag", bags["B"]], {"rate": 0.0},
                          all_topics(kinds=KINDS[:1]))
    imgs = rec.of("camera/image_raw")
    assert len(imgs) == 2 * N
    check_frame(imgs[N], "B", 0, "camera/image_raw")
    assert len(node.errors) == 3
    assert any("truncated" in e and "cannot open bag" in e for e in node.errors)
    assert any("missing" in e for e in node.errors) and any("notabag" in e for e in node.errors)
    assert rec.diag and rec.diag[-1].status[0].level == b"\x01"  # WARN: played, with errors


def test_bad_configuration_logs_and_finishes(ros, bags):
    rec, node, _ = replay([bags["A"]], {"rate": 0.0, "align": "sideways"}, {})
    assert node.player is None and node.sent == 0 and node.done.done()
    assert "align" in node.errors[0]
    assert rec.diag and rec.diag[-1].status[0].level == b"\x02"


def test_config_yaml_loads_into_node(ros):
    path = REPO / "config" / "bag_player.yaml"
    expected = yaml.safe_load(path.read_text())["/**"]["ros__parameters"]  # any node name, any namespace
    node = BagPlayerNode(parameter_overrides=load_parameter_file(path, "bag_player"))
    try:
        for name, value in expected.items():
            got = node.get_parameter(name).value
            assert (list(got or []) if isinstance(value, list) else got) == value, name
        assert node.p["bags"] == ["bags"] and node.p["rate"] == 1.0 and node.p["align"] == "sequential"
        assert set(expected) == set(node.p)  # every parameter has its value in the YAML
        desc = node.describe_parameter("rate").description
        assert "speed factor" in desc
    finally:
        node.destroy_node()


def test_node_and_twin_publish_the_same_sequence(ros, bags):
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    args = [str(bags["A"]), str(bags["B"]), "--align", "start", "--topics", "camera/image_raw", "camera/pose",
            "--start", "0.25"]
    out = subprocess.run([sys.executable, "-m", "icdc_ros", "play", *args, "--dry-run"], capture_output=True,
                         text=True, timeout=60, env=env)
    assert out.returncode == 0, out.stderr
    twin = [(line.split()[1], int(line.split()[3])) for line in out.stdout.splitlines()]
    topics = all_topics(kinds=("camera/image_raw", "camera/pose"))
    rec, _, _ = replay([bags["A"], bags["B"]], {"rate": 0.0, "align": "start", "start_offset_s": 0.25,
                                                "topics": ["camera/image_raw", "camera/pose"]}, topics)
    node_seq = [(t, convert.header_stamp_ns(m.header)) for t, m in rec.got]
    assert len(twin) == 2 * 2 * (N - 3) and node_seq == twin
    # and the twin's real run (the node in its own process) ends cleanly
    out = subprocess.run([sys.executable, "-m", "icdc_ros", "play", *args, "--rate", "0"], capture_output=True,
                         text=True, timeout=60, env=env)
    assert out.returncode == 0, out.stderr
    assert f"sent {len(twin)}/" in out.stderr


# --- the scheduler (no ROS) ------------------------------------------------------------------------

def test_scheduler_timeline_and_clock(bags):
    seq = list(Player(PlayerConfig([bags["A"], bags["B"]], topics=["camera/image_raw"])))
    assert [it.play_ns for it in seq] == [i * PERIOD_NS for i in range(N)] + [(N - 1 + i) * PERIOD_NS for i in range(N)]
    assert [it.clock_ns for it in seq] == [it.stamp_ns for it in seq]
    al = list(Player(PlayerConfig([bags["A"], bags["B"]], topics=["camera/image_raw"], align="start")))
    assert [it.clock_ns for it in al[:4]] == [stamp("A", 0)] * 2 + [stamp("A", 1)] * 2
    looped = list(Player(PlayerConfig([bags["A"]], topics=["/A/camera/pose"], loop=True, max_loops=3,
                                      start_offset_s=0.5)))
    assert [it.loop for it in looped] == [0] * 6 + [1] * 6 + [2] * 6
    assert [it.play_ns for it in looped[5:8]] == [5 * PERIOD_NS, 5 * PERIOD_NS, 6 * PERIOD_NS]


def test_pacer_and_inputs(tmp_path, bags):
    now = [1_000]
    p = Pacer(2.0, now_ns=lambda: now[0])
    p.start()
    assert p.wait_ns(1_000_000_000) == 500_000_000
    now[0] += 600_000_000
    assert p.wait_ns(1_000_000_000) < 0 and Pacer(0.0).wait_ns(10**12) == 0
    assert find_bags([bags["A"].parent])[0] == [bags["A"], bags["B"]]
    assert find_bags([next(bags["A"].glob("*.mcap"))])[0] == [bags["A"]]
    with pytest.raises(InputError, match="OLD=NEW"):
        parse_remaps(["A=B"])
    (tmp_path / "p.txt").write_text("A/cam0/1 0 0 0 0 0 0 0\n")
    with pytest.raises(InputError, match=r"p.txt:1"):
        read_poses_txt(tmp_path / "p.txt")
    with pytest.raises(InputError, match="past the end"):
        Player(PlayerConfig([bags["A"]], start_offset_s=5.0))


def test_qos_per_topic_kind(ros, bags):
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    for profile, reliability in (("reliable", ReliabilityPolicy.RELIABLE), ("sensor_data", ReliabilityPolicy.BEST_EFFORT)):
        node = BagPlayerNode(parameter_overrides=[Parameter("bags", value=[str(bags["A"])]),
                                                  Parameter("qos_profile", value=profile)])
        try:
            img, dom = node._pubs["/A/camera/image_raw"].qos_profile, node._pubs["/A/domain"].qos_profile
            assert img.reliability == reliability and img.depth == 10 and img.durability == DurabilityPolicy.VOLATILE
            assert dom.durability == DurabilityPolicy.TRANSIENT_LOCAL and dom.depth == 1
        finally:
            node.destroy_node()
