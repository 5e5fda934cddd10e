"""Every node's per-frame state is bounded: 10 000 frames (messages, announcements) driven through each
node's callbacks, with its heavy library call stubbed, leave every container at or below its bound,
and Python allocations grow by less than a small limit after warm-up (tracemalloc)."""
from __future__ import annotations

import gc
import itertools
import json
import tracemalloc

import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.publisher import Publisher  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from icdc_ros.data.player import PlayItem  # noqa: E402
from icdc_ros.localization.pose import PoseResult  # noqa: E402
from icdc_ros.nodes import (bag_player, correspondence_generator, depth_renderer, extractor_trainer,  # noqa: E402
                            live_view, localizer)
from icdc_ros.ros import convert  # noqa: E402
from test_node_faults import (GEN_TOPICS, LOC_TOPICS, RENDERER_TOPICS, VIEW_TOPICS, FakeLocalizer,  # noqa: E402
                              FakeRenderer, FakeTrainer, callbacks_of, frame)

FRAMES = 10_000
CYCLE = 1_500  # traced frames before the baseline: every bounded container is refilled with traced objects
MEASURED = 2_500  # traced frames between the baseline and the end
GROWTH_LIMIT = 200 * 1024  # bytes of Python allocations allowed to grow over the measured frames (80 B/frame)
pytestmark = pytest.mark.timeout(120, method="thread")


@pytest.fixture(scope="module")
def ros(ros_module):
    return None


@pytest.fixture
def quiet(monkeypatch):
    """Publishing costs nothing (the node's behaviour, not DDS, is measured); counts what was sent."""
    n = [0]

    def publish(self, msg):
        n[0] += 1
    monkeypatch.setattr(Publisher, "publish", publish)
    return n


def restamp(msgs: dict, stamp: int) -> None:
    for m in msgs.values():
        m.header.stamp.sec, m.header.stamp.nanosec = stamp // 1_000_000_000, stamp % 1_000_000_000


def drive(step, frames: int = FRAMES) -> int:
    """Run ``step(i)`` for ``frames`` frames; returns the growth (bytes) of the Python allocations over
    the last ``MEASURED`` of them. Tracing starts ``CYCLE`` frames before the baseline, so that what
    the bounded containers hold at the baseline was allocated under tracing too (a container that
    replaces its items is no growth; one that keeps them is)."""
    untraced = frames - CYCLE - MEASURED
    for i in range(untraced):
        step(i)
    tracemalloc.start()
    try:
        for i in range(untraced, untraced + CYCLE):
            step(i)
        gc.collect()
        base = tracemalloc.take_snapshot()
        for i in range(untraced + CYCLE, frames):
            step(i)
        gc.collect()
        end = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    return sum(s.size_diff for s in end.compare_to(base, "filename"))


def frame_stepper(node, topics: dict, slots: tuple[str, ...], bad_every: int = 10):
    """A step that sends frame i's messages (stamps 10 ms apart); every ``bad_every``-th frame has an
    empty image instead (a fault: counted, nothing kept)."""
    cbs = callbacks_of(node, topics)
    msgs = {k: v for k, v in frame(0).items() if k in slots}
    empty = frame(0)["image"]
    empty.data = b""

    def step(i):
        stamp = 1_700_000_000_000_000_000 + i * 10_000_000
        restamp(msgs, stamp)
        for s in slots:
            if s == "image" and i % bad_every == 0:
                restamp({"image": empty}, stamp)
                cbs[s](empty)
            else:
                cbs[s](msgs[s])
    return step


def sync_sizes(syncs) -> list[int]:
    return [len(q) for s in syncs for q in s._queues.values()]


def test_depth_renderer_memory_is_bounded(ros, monkeypatch, tmp_path, quiet):
    monkeypatch.setattr(depth_renderer, "load_renderer", lambda nerf, traj: FakeRenderer())
    node = depth_renderer.DepthRendererNode(parameter_overrides=[
        Parameter("nerf_dir", value=str(tmp_path)), Parameter("trajectories", value=["A"]),
        Parameter("render_scale", value=1.0)])
    growth = drive(frame_stepper(node, RENDERER_TOPICS, ("image", "info", "pose")))
    assert node.rendered == FRAMES - FRAMES // 10
    assert len(node.latencies_ms) == depth_renderer.LATENCY_WINDOW and len(node.errors) <= depth_renderer.MAX_ERRORS
    assert max(sync_sizes(node.syncs.values())) <= int(node.p["queue_size"])
    assert node.diagnostics.faults["image_empty"] == FRAMES // 10
    assert growth < GROWTH_LIMIT, growth
    node.destroy_node()


def test_correspondence_generator_memory_is_bounded(ros, tmp_path, quiet):
    node = correspondence_generator.CorrespondenceGeneratorNode(parameter_overrides=[
        Parameter("trajectories", value=["A"]), Parameter("places", value=["A=X"]),
        Parameter("output_dir", value=str(tmp_path / "pairs"))])
    added = [0]

    def add(f):  # the library's pair search, stubbed
        added[0] += 1
        return []
    node.gen.add = add
    growth = drive(frame_stepper(node, GEN_TOPICS, tuple(GEN_TOPICS)))
    assert node.frames_in == added[0] == FRAMES - FRAMES // 10
    assert max(sync_sizes(node.syncs.values())) <= int(node.p["qos_depth"])
    assert node.errors.keys() <= {"image_empty", "unmatched_dropped"} and node.errors["image_empty"] == FRAMES // 10
    assert growth < GROWTH_LIMIT, growth
    node.destroy_node()


class SometimesLost(FakeLocalizer):
    """Localizes one frame in five (a failure status for the others: both paths of the node, faster)."""

    n = 0

    def localize(self, image, cam):
        self.n += 1
        return super().localize(image, cam) if self.n % 5 == 0 else PoseResult(False, "too few inliers", None, None, 3, 1)


def test_localizer_memory_is_bounded(ros, tmp_path, quiet):
    kept = 1000
    node = localizer.LocalizerNode(parameter_overrides=[
        Parameter("map_dir", value=str(tmp_path / "no_map")), Parameter("trajectory", value="A"),
        Parameter("results_kept", value=kept)])
    node.loc = SometimesLost()
    growth = drive(frame_stepper(node, LOC_TOPICS, ("image", "info")))
    assert node.localized == FRAMES - FRAMES // 10
    assert len(node.results) == kept and len(node._done) <= node._done.maxlen
    assert len(node.errors) <= localizer.MAX_ERRORS and len(node.checkpoints) <= localizer.MAX_CHECKPOINTS
    assert max(sync_sizes([node.sync])) <= int(node.p["qos_depth"])
    assert growth < GROWTH_LIMIT, growth
    node.destroy_node()


def test_live_view_memory_is_bounded(ros, tmp_path, quiet):
    node = live_view.LiveViewNode(parameter_overrides=[
        Parameter("port", value=-1), Parameter("record", value=str(tmp_path / "view.mcap")),
        Parameter("trajectories", value=["A"]), Parameter("image_cache", value=50)])
    growth = drive(frame_stepper(node, VIEW_TOPICS, tuple(VIEW_TOPICS), bad_every=7))
    assert len(node.errors) <= live_view.MAX_ERRORS and node.diagnostics.faults == {"image_empty": -(-FRAMES // 7)}
    assert len(node.feed.images) <= 50
    node.close()
    assert growth < GROWTH_LIMIT, growth
    node.destroy_node()


def test_extractor_trainer_memory_is_bounded(ros, monkeypatch, tmp_path, quiet):
    class Trainer(FakeTrainer):
        def set_pool(self, pool):
            self.pool = list(pool)

    monkeypatch.setattr(extractor_trainer, "Trainer", Trainer)
    node = extractor_trainer.ExtractorTrainerNode(parameter_overrides=[
        Parameter("out_dir", value=str(tmp_path / "ckpt")), Parameter("replay_size", value=500),
        Parameter("poll_period_s", value=100.0)])
    counter = itertools.count()
    node.dataset.refresh = lambda: [next(counter)]  # one new pair per announcement (the manifest, stubbed)
    on_pairs = callbacks_of(node, {"pairs": "/correspondences/pairs"})["pairs"]
    good, bad = String(data=json.dumps({"pair_id": 1})), String(data="not json")

    def step(i):
        on_pairs(bad if i % 10 == 0 else good)
    growth = drive(step)
    assert len(node.replay) == 500 and len(node.trainer.pool) == 500
    assert len(node.errors) <= extractor_trainer.MAX_ERRORS and node.diagnostics.faults["bad_announcement"] == FRAMES // 10
    assert growth < GROWTH_LIMIT, growth
    node.destroy_node()


def test_bag_player_memory_is_bounded(ros, quiet, repo_root):
    """The node's publishing loop over a long stream (the scheduler's items, synthetic)."""
    from icdc_ros.data import bagio

    node = bag_player.BagPlayerNode(parameter_overrides=[
        Parameter("bags", value=[str(repo_root / "bags" / "P1" / "P1_sunny")]), Parameter("rate", value=0.0),
        Parameter("start_delay_s", value=0.0)])
    node._pubs = {"/A/t": node.create_publisher(String, "A/t", 10)}
    data = bagio.serialize(bagio.string_msg("x"), "std_msgs/msg/String")
    node._iter = (PlayItem("/A/t", "std_msgs/msg/String", i, 0, i, data, False, 0, 0) for i in range(FRAMES))
    growth = drive(lambda i: node._tick())  # one message per topic per tick
    assert node.sent == FRAMES and node.done.done() and not node.errors
    assert growth < GROWTH_LIMIT, growth
    node.destroy_node()
