"""Every node under bad messages, in process: a stream of good frames with one bad message (wrong
encoding, size or step mismatch, empty data, undecodable compressed image, NaN/inf or non-unit pose,
unusable or mismatched camera_info, camera_info missing, repeated or out-of-order stamps) gives the
good frames' outputs exactly as a clean run does, no output for the bad frame, the fault counter of its
kind up by one (by the messages dropped, for a missing partner), one log line, and the count on
/diagnostics. Plus bad checkpoints (localizer), bad announcements (extractor_trainer), bad bags
(bag_player) and invalid parameters (every node).

Messages go straight into the nodes' subscription callbacks and ``Publisher.publish`` is recorded, so
no DDS round trip is needed; the heavy calls (NeRF rendering, the generator's pair search,
localization, training) are stubbed: what is tested is the node around them."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.publisher import Publisher  # noqa: E402
from sensor_msgs.msg import CompressedImage  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from icdc_ros.data.compressed import encode_image  # noqa: E402
from icdc_ros.geometry.camera import PinholeCamera  # noqa: E402
from icdc_ros.localization.pose import PoseResult  # noqa: E402
from icdc_ros.nodes import (bag_player, correspondence_generator, depth_renderer, extractor_trainer,  # noqa: E402
                            live_view, localizer)
from icdc_ros.ros import convert  # noqa: E402
from icdc_ros.ros.node_base import Diagnostics  # noqa: E402

W, H = 8, 6
CAM = PinholeCamera(W, H, 10.0, 10.0, 3.5, 2.5)
STAMP = 1_700_000_000_000_000_000
pytestmark = pytest.mark.timeout(60, method="thread")


@pytest.fixture(scope="module")
def ros(ros_module):
    return None


@pytest.fixture
def sent(monkeypatch) -> list:
    """Every message any node publishes: (topic, msg)."""
    out: list = []
    monkeypatch.setattr(Publisher, "publish", lambda self, msg: out.append((self.topic_name, msg)))
    return out


class LogRecorder:
    def __init__(self):
        self.lines: list[str] = []

    def warning(self, text, **_):
        self.lines.append(text)

    error = info = warning


def frame(i: int) -> dict:
    """Frame ``i``'s messages (trajectory A): image, camera_info, pose (x = i), z-depth (5 + i m)."""
    stamp = STAMP + i * 100_000_000
    T = np.eye(4)
    T[0, 3] = float(i)
    img = ((np.arange(W * H) * 7 + i) % 251).astype(np.uint8).reshape(H, W)
    return {"image": convert.image_to_ros(img, stamp, "A_cam0"), "info": convert.camera_info_to_ros(CAM, stamp, "A_cam0"),
            "pose": convert.pose_to_ros(T, stamp),
            "depth": convert.image_to_ros(np.full((H, W), 5.0 + i, np.float32), stamp, "A_cam0"),
            "depth_info": convert.camera_info_to_ros(CAM, stamp, "A_cam0")}


def stamp_of(i: int) -> int:
    return STAMP + i * 100_000_000


def bad(slot: str, i: int = 1, **fields):
    """Frame ``i``'s ``slot`` message with ``fields`` changed (dotted names reach into the pose)."""
    m = frame(i)[slot]
    for name, value in fields.items():
        obj = m
        *path, last = name.split(".")
        for part in path:
            obj = getattr(obj, part)
        setattr(obj, last, value)
    return m


def zeros_k(m):
    m.k = [0.0] * 9
    return m


def k_outside(m):
    k = list(m.k)
    k[2] = 1000.0  # principal point far outside an 8-pixel-wide image
    m.k = k
    return m


# Single-message faults: (slot, message of frame 1, kind). The frame's other messages are not sent.
SINGLE = {
    "wrong_encoding": ("image", lambda: bad("image", encoding="yuv422"), "image_encoding"),
    "step_mismatch": ("image", lambda: bad("image", step=W + 3), "image_size"),
    "height_mismatch": ("image", lambda: bad("image", height=H + 1), "image_size"),
    "empty_data": ("image", lambda: bad("image", data=b""), "image_empty"),
    "pose_nan": ("pose", lambda: bad("pose", **{"pose.position.x": float("nan")}), "pose_not_finite"),
    "pose_inf": ("pose", lambda: bad("pose", **{"pose.orientation.w": float("inf")}), "pose_not_finite"),
    "pose_not_unit": ("pose", lambda: bad("pose", **{"pose.orientation.w": 2.0}), "pose_not_unit"),
    "info_zeros": ("info", lambda: zeros_k(frame(1)["info"]), "camera_info_invalid"),
    "info_k_outside_image": ("info", lambda: k_outside(frame(1)["info"]), "camera_info_invalid"),
    "depth_wrong_encoding": ("depth", lambda: convert.image_to_ros(np.zeros((H, W), np.uint8), stamp_of(1), "A_cam0"),
                             "image_encoding"),
}


def good(slots, i):
    f = frame(i)
    return [(s, f[s]) for s in slots]


def streams(slots: tuple[str, ...], case: str, ordered: bool = True) -> tuple[list, str, int, set[int]]:
    """(messages, fault kind, expected count, frames whose output must be absent) of one case; the
    clean run is frames 0, 2, 3."""
    g0, g2, g3 = good(slots, 0), good(slots, 2), good(slots, 3)
    if case in SINGLE:
        slot, make, kind = SINGLE[case]
        return g0 + [(slot, make())] + g2 + g3, kind, 1, {1}
    if case == "info_size_mismatch":  # a whole frame whose camera_info is not its image's size
        f = frame(1)
        f["info"].width = 2 * W
        return g0 + [(s, f[s]) for s in slots] + g2 + g3, "camera_info_mismatch", 1, {1}
    if case == "depth_info_mismatch":
        f = frame(1)
        f["depth_info"].width = 2 * W
        return g0 + [(s, f[s]) for s in slots] + g2 + g3, "camera_info_mismatch", 1, {1}
    if case == "info_missing":  # frame 1 without camera_info: its other messages are dropped unmatched
        partial = [(s, m) for s, m in good(slots, 1) if s != "info"]
        return g0 + partial + g2 + g3, "unmatched_dropped", len(partial), {1}
    if case == "stamp_repeated":
        if ordered:  # the image of frame 0 once more: dropped on arrival
            return g0 + [("image", frame(0)["image"])] + g2 + g3, "stamp_repeated", 1, set()
        return g0 + good(slots, 0) + g2 + g3, "stamp_repeated", 1, set()  # a whole repeated frame
    if case == "stamp_out_of_order":  # frame 1's image after frame 2
        return g0 + g2 + [("image", frame(1)["image"])] + g3, "stamp_out_of_order", 1, {1}
    raise KeyError(case)


def feed(node, callbacks: dict, msgs: list) -> None:
    for slot, m in msgs:
        callbacks[slot](m)


def callbacks_of(node, topics: dict[str, str]) -> dict:
    """slot → the subscription callback of ``topics[slot]`` (a resolved name)."""
    subs = {s.topic_name: s.callback for s in node.subscriptions}
    return {slot: subs[t] for slot, t in topics.items()}


def check_fault_reported(node, kind: str, count: int, log: LogRecorder, sent: list) -> None:
    faults = node.diagnostics.faults
    assert faults.get(kind) == count, faults
    assert node.diagnostics.logged[kind] == 1
    assert sum(kind in line for line in log.lines) == 1, log.lines
    statuses = [s for topic, m in sent if topic == "/diagnostics" for s in m.status]
    assert {kv.key: kv.value for kv in statuses[-1].values}[f"fault_{kind}"] == str(count)


# --- depth_renderer ------------------------------------------------------------------------------

class FakeRenderer:
    """A NeRF block's stand-in: depth = 1 + the pose's x (a pose at x = 99 fails to render)."""

    last_status, last_block = "", "b0"

    def render_depth(self, T_w_c, cam, frame):
        if T_w_c[0, 3] == 99:
            raise RuntimeError("CUDA out of memory (stub)")
        return np.full((cam.height, cam.width), 1.0 + T_w_c[0, 3], np.float32)


def make_renderer(monkeypatch, tmp_path, **params):
    monkeypatch.setattr(depth_renderer, "load_renderer", lambda nerf, traj: FakeRenderer())
    overrides = dict(nerf_dir=str(tmp_path), trajectories=["A"], render_scale=1.0, **params)
    return depth_renderer.DepthRendererNode(parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])


RENDERER_SLOTS = ("image", "info", "pose")
RENDERER_TOPICS = {"image": "/A/camera/image_raw", "info": "/A/camera/camera_info", "pose": "/A/camera/pose"}
RENDERER_CASES = [c for c in SINGLE if c != "depth_wrong_encoding"] + [
    "info_size_mismatch", "info_missing", "stamp_repeated", "stamp_out_of_order", "render_failed"]


def rendered(sent) -> dict[int, bytes]:
    return {convert.header_stamp_ns(m.header): bytes(m.data) for t, m in sent if t == "/A/camera/depth"}


def run_renderer(monkeypatch, tmp_path, msgs, sent):
    node = make_renderer(monkeypatch, tmp_path)
    log = node.diagnostics.logger = LogRecorder()
    feed(node, callbacks_of(node, RENDERER_TOPICS), msgs)
    return node, log


@pytest.mark.parametrize("case", RENDERER_CASES)
def test_depth_renderer_drops_bad_message_and_goes_on(ros, monkeypatch, tmp_path, sent, case):
    clean = good(RENDERER_SLOTS, 0) + good(RENDERER_SLOTS, 2) + good(RENDERER_SLOTS, 3)
    run_renderer(monkeypatch, tmp_path, clean, sent)
    want = rendered(sent)
    assert sorted(want) == [stamp_of(0), stamp_of(2), stamp_of(3)]
    sent.clear()
    if case == "render_failed":
        f = frame(1)
        f["pose"] = bad("pose", **{"pose.position.x": 99.0})
        msgs, kind, count = clean[:3] + [(s, f[s]) for s in RENDERER_SLOTS] + clean[3:], "render_failed", 1
    else:
        msgs, kind, count, _ = streams(RENDERER_SLOTS, case)
    node, log = run_renderer(monkeypatch, tmp_path, msgs, sent)
    assert rendered(sent) == want  # the good frames exactly, nothing for the bad one
    assert node.rendered == 3
    check_fault_reported(node, kind, count, log, sent)
    node.destroy_node()


def test_depth_renderer_undecodable_compressed_image(ros, monkeypatch, tmp_path, sent):
    node = make_renderer(monkeypatch, tmp_path, image_transport="compressed")
    log = node.diagnostics.logger = LogRecorder()
    cbs = callbacks_of(node, {"image": "/A/camera/image_raw/compressed", "info": "/A/camera/camera_info",
                              "pose": "/A/camera/pose"})

    def png(i):
        m = frame(i)["image"]
        fmt, data = encode_image(convert.image_from_ros(m), "png")
        return CompressedImage(header=m.header, format=fmt, data=data)
    broken = CompressedImage(header=frame(1)["image"].header, format="png", data=b"not a png")
    msgs = [("image", png(0)), *good(("info", "pose"), 0), ("image", broken),
            ("image", png(2)), *good(("info", "pose"), 2)]
    feed(node, cbs, msgs)
    assert sorted(rendered(sent)) == [stamp_of(0), stamp_of(2)] and node.undecodable == 1
    check_fault_reported(node, "undecodable_compressed", 1, log, sent)
    node.destroy_node()


# --- correspondence_generator --------------------------------------------------------------------

GEN_SLOTS = ("image", "info", "pose", "depth", "depth_info")
GEN_TOPICS = {"image": "/A/camera/image_raw", "info": "/A/camera/camera_info", "pose": "/A/camera/pose",
              "depth": "/A/camera/depth", "depth_info": "/A/camera/depth/camera_info"}
GEN_CASES = list(SINGLE) + ["info_size_mismatch", "depth_info_mismatch", "info_missing", "stamp_repeated",
                            "stamp_out_of_order"]


def run_generator(tmp_path, msgs):
    node = correspondence_generator.CorrespondenceGeneratorNode(parameter_overrides=[
        Parameter("trajectories", value=["A"]), Parameter("places", value=["A=X"]),
        Parameter("output_dir", value=str(tmp_path / "pairs"))])
    log = node.diagnostics.logger = LogRecorder()
    got = []
    node.gen.add = lambda f: got.append((f.name, f.T_w_c.tobytes(), f.image.tobytes(), f.depth.tobytes())) or []
    feed(node, callbacks_of(node, GEN_TOPICS), msgs)
    return node, log, got


@pytest.mark.parametrize("case", GEN_CASES)
def test_correspondence_generator_drops_bad_message_and_goes_on(ros, tmp_path, sent, case):
    clean = [m for i in (0, 2, 3) for m in good(GEN_SLOTS, i)]
    node, _, want = run_generator(tmp_path, clean)
    assert len(want) == 3 and not node.errors
    node.destroy_node()
    sent.clear()
    msgs, kind, count, _ = streams(GEN_SLOTS, case)
    node, log, got = run_generator(tmp_path, msgs)
    assert got == want and node.frames_in == 3
    assert node.errors == {kind: count}  # errors = the node's fault counts
    check_fault_reported(node, kind, count, log, sent)
    node.destroy_node()


# --- localizer -----------------------------------------------------------------------------------

class FakeExtractor:
    name = "r2d2"


class FakeLocalizer:
    """Localizes every image at x = its mean intensity (the test is about the node around it)."""

    network_id = "fake"
    extractor = FakeExtractor()

    class map:  # noqa: N801 — what result_record reads
        names: list = []

    def localize(self, image, cam):
        T = np.eye(4)
        T[0, 3] = float(image.mean())
        return PoseResult(True, "", T, np.eye(6), 50, 40, [], {"total": 0.001})


LOC_SLOTS = ("image", "info")
LOC_TOPICS = {"image": "/A/camera/image_raw", "info": "/A/camera/camera_info"}
LOC_CASES = ["wrong_encoding", "step_mismatch", "height_mismatch", "empty_data", "info_zeros", "info_k_outside_image",
             "info_size_mismatch", "info_missing", "stamp_repeated"]


def make_localizer(tmp_path, **params):
    overrides = dict(map_dir=str(tmp_path / "no_map"), trajectory="A", swap_in_executor=True, **params)
    node = localizer.LocalizerNode(parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
    node.loc = FakeLocalizer()
    return node


def poses_out(sent) -> dict[int, bytes]:
    return {convert.header_stamp_ns(m.header): convert.pose_cov_from_ros(m)[0].tobytes()
            for t, m in sent if t == "/localization/pose"}


@pytest.mark.parametrize("case", LOC_CASES)
def test_localizer_drops_bad_message_and_goes_on(ros, tmp_path, sent, case):
    node = make_localizer(tmp_path)
    feed(node, callbacks_of(node, LOC_TOPICS), [m for i in (0, 2, 3) for m in good(LOC_SLOTS, i)])
    want = poses_out(sent)
    assert sorted(want) == [stamp_of(0), stamp_of(2), stamp_of(3)]
    node.destroy_node()
    sent.clear()
    msgs, kind, count, _ = streams(LOC_SLOTS, case, ordered=False)
    node = make_localizer(tmp_path)
    log = node.diagnostics.logger = LogRecorder()
    feed(node, callbacks_of(node, LOC_TOPICS), msgs)
    assert poses_out(sent) == want and node.localized == 3
    check_fault_reported(node, kind, count, log, sent)
    node.destroy_node()


def test_localizer_accepts_stamps_going_back(ros, tmp_path, sent):
    """Each frame is localized on its own (a query replay after a switch starts over): an older
    stamp is localized, not a fault."""
    node = make_localizer(tmp_path)
    feed(node, callbacks_of(node, LOC_TOPICS), [m for i in (2, 0, 3) for m in good(LOC_SLOTS, i)])
    assert sorted(poses_out(sent)) == [stamp_of(0), stamp_of(2), stamp_of(3)] and not node.diagnostics.faults
    node.destroy_node()


def test_localizer_keeps_its_network_on_bad_checkpoints(ros, tmp_path, sent, shared_data):
    """A checkpoint naming a missing, truncated or foreign file: the old network stays, each is a
    ``checkpoint_rejected`` fault, and frames go on being localized with the old network."""
    import torch

    official = shared_data / "r2d2" / "r2d2_WASF_N16.pt"
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(official.read_bytes()[: official.stat().st_size // 2])
    foreign = tmp_path / "foreign.pt"
    torch.save({"extractor": "r2d2", "arch": {"mchan": 1, "dim": 8}, "state_dict": {"w": torch.zeros(3)}}, foreign)
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    node = make_localizer(tmp_path)
    log = node.diagnostics.logger = LogRecorder()
    cbs = callbacks_of(node, {**LOC_TOPICS, "checkpoint": "/extractor/checkpoint"})
    feed(node, cbs, good(LOC_SLOTS, 0))
    for i, path in enumerate((tmp_path / "missing.pt", truncated, foreign, text), 1):
        cbs["checkpoint"](String(data=json.dumps({"path": str(path), "step": i})))
        assert node.network == "fake" and not node.busy
    feed(node, cbs, good(LOC_SLOTS, 2))
    assert [c["ok"] for c in node.checkpoints] == [False] * 4
    assert sorted(poses_out(sent)) == [stamp_of(0), stamp_of(2)]
    assert node.diagnostics.faults["checkpoint_rejected"] == 4 and len(log.lines) == 1
    assert all(n == "fake" for _, _, n in node.results)
    node.destroy_node()


# --- live_view -----------------------------------------------------------------------------------

VIEW_TOPICS = {"image": "/A/camera/image_raw", "info": "/A/camera/camera_info", "pose": "/A/camera/pose",
               "depth": "/A/camera/depth"}
VIEW_SLOTS = tuple(VIEW_TOPICS)
VIEW_CASES = list(SINGLE)


class FeedRecorder:
    """Wraps the node's Feeder: records (method, stamp) of what reaches the view."""

    def __init__(self, feed):
        self._feed, self.calls = feed, []

    def __getattr__(self, kind):
        def call(*args):
            self.calls.append((kind, convert.header_stamp_ns(args[-1].header)))
            return getattr(self._feed, kind)(*args)
        return call


def run_view(tmp_path, msgs, **params):
    overrides = dict(port=-1, record=str(tmp_path / "view.mcap"), overwrite=True, trajectories=["A"], **params)
    node = live_view.LiveViewNode(parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
    log = node.diagnostics.logger = LogRecorder()
    node.feed = FeedRecorder(node.feed)
    feed(node, callbacks_of(node, VIEW_TOPICS), msgs)
    return node, log


@pytest.mark.parametrize("case", VIEW_CASES)
def test_live_view_drops_bad_message_and_goes_on(ros, tmp_path, sent, case):
    node, _ = run_view(tmp_path, [m for i in (0, 2, 3) for m in good(VIEW_SLOTS, i)])
    want = node.feed.calls
    assert len(want) == 12 and not node.errors
    node.destroy_node()
    sent.clear()
    msgs, kind, count, _ = streams(VIEW_SLOTS, case)
    node, log = run_view(tmp_path, msgs)
    assert node.feed.calls == want
    check_fault_reported(node, kind, count, log, sent)
    node.destroy_node()


# --- extractor_trainer ---------------------------------------------------------------------------

class FakeTrainer:
    """Stands in for features.train.Trainer (no network): records the pools it is given."""

    def __init__(self, cfg, out, dataset, resume=True, overwrite=False):
        self.cfg, self.pool, self.step, self.history, self.val_indices, self.counters = cfg, [], 0, [], [], {}
        self.pools = []

    def set_pool(self, pool):
        self.pool = list(pool)
        self.pools.append(self.pool)


def test_extractor_trainer_counts_bad_announcements(ros, monkeypatch, tmp_path, sent):
    monkeypatch.setattr(extractor_trainer, "Trainer", FakeTrainer)
    node = extractor_trainer.ExtractorTrainerNode(parameter_overrides=[
        Parameter("out_dir", value=str(tmp_path / "ckpt")), Parameter("poll_period_s", value=100.0)])
    log = node.diagnostics.logger = LogRecorder()
    on_pairs = callbacks_of(node, {"pairs": "/correspondences/pairs"})["pairs"]
    for text in ("not json", "[1, 2]", '"a string"'):
        on_pairs(String(data=text))
    on_pairs(String(data=json.dumps({"data_dir": str(tmp_path / "pairs")})))
    assert node.diagnostics.faults == {"bad_announcement": 3} and len(log.lines) == 1
    assert tmp_path / "pairs" in node.dataset.data_dirs  # the good one after them is followed
    node._report()
    statuses = [s for t, m in sent if t == "/diagnostics" for s in m.status]
    assert {kv.key: kv.value for kv in statuses[-1].values}["fault_bad_announcement"] == "3"
    node.destroy_node()


# --- bag_player ----------------------------------------------------------------------------------

def test_bag_player_reports_missing_and_foreign_bags(ros, tmp_path, sent):
    (tmp_path / "notabag").mkdir()
    (tmp_path / "notabag" / "metadata.yaml").write_text("not: a bag\n")
    node = bag_player.BagPlayerNode(parameter_overrides=[
        Parameter("bags", value=[str(tmp_path / "missing"), str(tmp_path / "notabag")]),
        Parameter("publish_clock", value=False)])
    assert node.player is not None and not node.player.bags and len(node.errors) == 2
    node._tick()
    assert node.done.done() and node.sent == 0
    assert {t for t, _ in sent} <= {"/diagnostics", "/parameter_events", "/rosout"}  # no replayed topic
    assert sent[-1][1].status[0].level == bag_player.ERROR
    node.destroy_node()


# --- invalid parameters: every node ----------------------------------------------------------------

def _renderer(monkeypatch, tmp_path, overrides):
    monkeypatch.setattr(depth_renderer, "load_renderer", lambda nerf, traj: FakeRenderer())
    return depth_renderer.DepthRendererNode(parameter_overrides=[
        Parameter("nerf_dir", value=str(tmp_path)), Parameter("trajectories", value=["A"]), *overrides])


def _trainer(monkeypatch, tmp_path, overrides):
    monkeypatch.setattr(extractor_trainer, "Trainer", FakeTrainer)
    return extractor_trainer.ExtractorTrainerNode(parameter_overrides=[
        Parameter("out_dir", value=str(tmp_path / "ckpt")), *overrides])


MAKERS = {
    "depth_renderer": _renderer,
    "correspondence_generator": lambda mp, tmp, o: correspondence_generator.CorrespondenceGeneratorNode(
        parameter_overrides=[Parameter("output_dir", value=str(tmp / "pairs")), *o]),
    "localizer": lambda mp, tmp, o: localizer.LocalizerNode(parameter_overrides=[
        Parameter("map_dir", value=str(tmp / "no_map")), *o]),
    "extractor_trainer": _trainer,
    "bag_player": lambda mp, tmp, o: bag_player.BagPlayerNode(parameter_overrides=[
        Parameter("bags", value=[str(tmp)]), *o]),
    "live_view": lambda mp, tmp, o: live_view.LiveViewNode(parameter_overrides=[
        Parameter("port", value=-1), Parameter("record", value=str(tmp / "view.mcap")), *o]),
}
# node → (a start-up value its check refuses, a wrong-typed one, a run-time value refused)
INVALID = {
    "depth_renderer": (("render_scale", -1.0), ("slop_s", "fast"), ("render_scale", 0.0)),
    "correspondence_generator": (("qos_depth", 0), ("sync_slop_s", "x"), ("diagnostics_period_s", -1.0)),
    "localizer": (("every", 0), ("max_keypoints", "many"), ("every", -3)),
    "extractor_trainer": (("min_pairs", -1), ("lr", "fast"), ("checkpoint_every_steps", 0)),
    "bag_player": (("align", "sideways"), ("qos_depth", "deep"), ("start_delay_s", -1.0)),
    "live_view": (("cache_width", 1), ("depth_far_m", "far"), ("diagnostics_period_s", 0.0)),
}


@pytest.mark.parametrize("name", sorted(INVALID))
def test_invalid_parameters_fall_back_to_defaults_and_are_counted(ros, monkeypatch, tmp_path, sent, name):
    module = {m.NODE_NAME: m for m in (bag_player, correspondence_generator, depth_renderer, extractor_trainer,
                                       live_view, localizer)}[name]
    (refused, wrong_type, runtime) = INVALID[name]
    node = MAKERS[name](monkeypatch, tmp_path, [Parameter(refused[0], value=refused[1]),
                                               Parameter(wrong_type[0], value=wrong_type[1])])
    assert node.p[refused[0]] == module.PARAMS[refused[0]].default
    assert node.p[wrong_type[0]] == module.PARAMS[wrong_type[0]].default
    assert node.diagnostics.faults["invalid_parameter"] == 2
    if name == "bag_player":  # a replay other than the one asked for would be wrong: it plays nothing
        assert node.player is None and node.errors[0].startswith("not playing") and "qos_depth" in node.errors[0]
    before = node.p[runtime[0]]
    result = node.set_parameters([Parameter(runtime[0], value=runtime[1])])[0]
    assert not result.successful and "refused" in result.reason and node.p[runtime[0]] == before
    statuses = [s for t, m in sent if t == "/diagnostics" for s in m.status]  # the first refusal's status
    assert {kv.key: kv.value for kv in statuses[0].values}["fault_invalid_parameter"] == "1"
    assert node.diagnostics.fault_values()["fault_invalid_parameter"] == 2  # in every later status
    node.destroy_node()


def test_fault_log_is_rate_limited_per_kind(ros, monkeypatch, sent):
    """The first fault of a kind is logged, then at most one line per period (with the count)."""
    from icdc_ros.ros import node_base

    node = rclpy.create_node("fault_probe")
    diag = Diagnostics(node, log_period_s=10.0)
    log = diag.logger = LogRecorder()
    now = [100.0]
    monkeypatch.setattr(node_base.time, "monotonic", lambda: now[0])
    for _ in range(50):
        diag.fault("image_size", "bad")
    diag.fault("pose_not_unit", "bad")
    now[0] += 10.5
    diag.fault("image_size", "bad")
    assert diag.faults == {"image_size": 51, "pose_not_unit": 1}
    assert log.lines == ["image_size: bad", "pose_not_unit: bad", "image_size: bad (51 so far)"]
    node.destroy_node()
