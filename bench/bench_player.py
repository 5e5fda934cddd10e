"""Player throughput vs reading the same bag with rosbags alone (issue 2 benchmark).

A 800×400 mono8 bag (default 600 frames at 30 Hz, textured, zstd-chunked like the sample bags) is
generated in /tmp. Measured side by side in one run, runs interleaved, best of ``--repeats``:

- reference: ``bagio.iter_bag`` (open + chunk decompression) + rosbags ``deserialize`` of every
  message + the pixels as an H×W uint8 array (``bagio.image_from_msg``) — "fully deserialised";
  the same without the array step is shown too (the previous reference);
- player: the ``bag_player`` node at ``rate: 0`` (as fast as the subscriber keeps up) with an
  in-process subscriber in the same executor, for each executor (``single`` =
  SingleThreadedExecutor, ``events`` = rclpy.experimental.EventsExecutor) and each subscriber kind:
  ``raw=True`` (CDR bytes) and typed (rclpy deserialises each Image; the callback makes the H×W
  array as the reference does). Timed from the start of playing (before the bag is opened, as the
  reference) to the last arrival; every frame must arrive (asserted).

Usage: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python bench/bench_player.py [--frames 600] [--repeats 3]
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from icdc_ros.data import bagio  # noqa: E402

W, H, HZ = 800, 400, 30.0
TOPIC = "/bench/camera/image_raw"


def make_bag(path: Path, frames: int) -> None:
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 256, (H, 2 * W), dtype=np.uint8)
    texture = (texture // 4 + np.tile(np.arange(2 * W, dtype=np.uint8), (H, 1)) // 2).astype(np.uint8)
    with bagio.BagWriter(path, {"icdc.trajectory": "bench"}) as w:
        for i in range(frames):
            s = 1_700_000_000_000_000_000 + int(i * 1e9 / HZ)
            img = np.roll(texture, -3 * i, axis=1)[:, :W]
            w.write(TOPIC, bagio.IMAGE, s, bagio.image_msg(img, s, "bench_cam0"))


def bench_rosbags(path: Path, array: bool) -> tuple[float, int]:
    t0 = time.perf_counter()
    n = 0
    for m in bagio.iter_bag(path):
        msg = bagio.deserialize(m.data, m.msgtype)
        if array:
            assert bagio.image_from_msg(msg).shape == (H, W)
        else:
            assert msg.width == W
        n += 1
    return time.perf_counter() - t0, n


def bench_player(path: Path, executor: str, raw: bool) -> tuple[float, int]:
    import rclpy
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image

    from icdc_ros.nodes.bag_player import BagPlayerNode, play
    from icdc_ros.ros.node_base import make_executor
    from icdc_ros.ros.qos import reliable_qos

    rclpy.init()
    try:
        sub_node = rclpy.create_node("bench_sub")
        arrivals: list[int] = []

        def cb(m):
            assert len(m) > W * H if raw else bagio.image_from_msg(m).shape == (H, W)
            arrivals.append(time.monotonic_ns())

        sub_node.create_subscription(Image, TOPIC, cb, reliable_qos(10), raw=raw)
        node = BagPlayerNode(parameter_overrides=[
            Parameter("bags", value=[str(path)]), Parameter("rate", value=0.0),
            Parameter("wait_for_subscribers", value=[TOPIC]), Parameter("progress_period_s", value=60.0)])
        ex = make_executor(executor)
        ex.add_node(sub_node)
        ex.add_node(node)
        play(ex, node, drain_s=0.2)
        elapsed = (arrivals[-1] - node.started_ns) / 1e9
        ex.shutdown()
        node.destroy_node()
        sub_node.destroy_node()
        return elapsed, len(arrivals)
    finally:
        rclpy.shutdown()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_player_"))
    try:
        bag = tmp / "bench"
        make_bag(bag, args.frames)
        mb = W * H / 1e6
        size = sum(f.stat().st_size for f in bag.iterdir()) / 1e6
        print(f"bag: {args.frames} frames {W}x{H} mono8 at {HZ:.0f} Hz, {size:.1f} MB on disk (zstd chunks)")
        runs: dict[str, list[tuple[float, int]]] = {}
        ref = "rosbags iter_bag + deserialize + H×W array (reference)"
        for _ in range(args.repeats):  # interleaved so that machine load hits all paths alike
            runs.setdefault(ref, []).append(bench_rosbags(bag, array=True))
            runs.setdefault("rosbags iter_bag + deserialize (no array; previous reference)", []).append(
                bench_rosbags(bag, array=False))
            for executor in ("single", "events"):
                for raw in (True, False):
                    name = f"bag_player rate 0, {executor} executor -> subscriber ({'raw=True' if raw else 'typed + H×W array'})"
                    runs.setdefault(name, []).append(bench_player(bag, executor, raw))
        rows = [(name, *min(r)) for name, r in runs.items()]
        ref_fps = rows[0][2] / rows[0][1]
        print("| path | frames | s | frames/s | MB/s | × real time (30 Hz) | ratio to reference |")
        print("|---|---|---|---|---|---|---|")
        for name, t, n in rows:
            fps = n / t
            print(f"| {name} | {n} | {t:.3f} | {fps:.0f} | {fps * mb:.0f} | {fps / HZ:.1f} | {fps / ref_fps:.2f} |")
        print("all runs (s):", {name: [round(t, 3) for t, _ in r] for name, r in runs.items()})
        assert all(n == args.frames for r in runs.values() for _, n in r), "a subscriber missed frames"
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
