"""The online graph's node wiring (``icdc_ros.pipeline`` holds the rest): the five nodes, the query
players and the coordinator's timer node in one executor, spun until the state machine is done or the
deadline passes. Not a node itself (no ``main``): ``launch_scripts/pipeline.py`` and the main job run it.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image

from icdc_ros.data import bagio
from icdc_ros.nodes.bag_player import BagPlayerNode
from icdc_ros.nodes.correspondence_generator import CorrespondenceGeneratorNode
from icdc_ros.nodes.depth_renderer import DepthRendererNode
from icdc_ros.nodes.extractor_trainer import ExtractorTrainerNode
from icdc_ros.nodes.localizer import LocalizerNode
from icdc_ros.pipeline import online
from icdc_ros.pipeline.config import QUERY_NS, QUERY_TOPICS, TRAIN_TOPICS, OnlineConfig, set_torch_threads
from icdc_ros.pipeline.coordinator import Coordinator
from icdc_ros.pipeline.metrics import collect
from icdc_ros.ros import convert
from icdc_ros.ros.node_base import make_executor, spin_until
from icdc_ros.ros.qos import reliable_qos
from icdc_ros.sfm.frames import load_trajectory
from icdc_ros.utils import InputError


def _params(**kw) -> list:
    return [Parameter(k, value=v) for k, v in kw.items()]


class Recorder(Node):
    """Counts the replayed frames and keeps every rendered depth (for the error and the pictures)."""

    def __init__(self, trajs: dict[str, Path]):
        super().__init__("pipeline_recorder")
        self.frames = 0
        self.depth: dict[str, dict[int, np.ndarray]] = {t: {} for t in trajs}
        for t in trajs:
            self.create_subscription(Image, bagio.topic(t, "camera/image_raw"), self._count, reliable_qos(30), raw=True)
            self.create_subscription(Image, bagio.topic(t, "camera/depth"), lambda m, t=t: self.depth[t].__setitem__(
                convert.header_stamp_ns(m.header), convert.image_from_ros(m)), reliable_qos(30))

    def _count(self, _data) -> None:
        self.frames += 1


def spin_graph(trajs: dict[str, Path], query_bag: Path, map_bags: list[Path], nerf_dir_for: dict, tmp: Path,
               weights: Path, cfg: OnlineConfig, deadline: float) -> dict:
    """Create the nodes, spin them in one executor until the coordinator is done (or ``deadline``), and
    return ``pipeline.metrics.collect``'s result; the nodes are destroyed whatever happens."""
    params = _params
    q_traj = bagio.bag_trajectory(query_bag)
    n_query = len(load_trajectory(query_bag, images=False))
    own_init = not rclpy.ok()
    if own_init:
        rclpy.init()
    nodes: list = []
    try:
        by_nerf: dict[str, list[str]] = {}
        for t in trajs:
            by_nerf.setdefault(str(nerf_dir_for[t]), []).append(t)
        renderers = [DepthRendererNode(node_name=f"depth_renderer_{i}", parameter_overrides=params(
            nerf_dir=nd, trajectories=ts, render_scale=float(cfg.render_scale), queue_size=30,
            qos_profile="reliable"))
            for i, (nd, ts) in enumerate(by_nerf.items())]
        gen = CorrespondenceGeneratorNode(parameter_overrides=params(
            trajectories=list(trajs), output_dir=str(tmp / "correspondences"), ref_spacing_m=float(cfg.ref_spacing_m),
            flush_idle_s=0.0, qos_depth=30, qos_profile="reliable"))
        loc = LocalizerNode(parameter_overrides=params(
            map_dir=str(tmp / "localization" / "map"), map_bags=[str(b) for b in map_bags], trajectory=QUERY_NS,
            extractor="r2d2", weights=str(weights), extractor_options=json.dumps(cfg.r2d2_options),
            max_keypoints=int(cfg.max_keypoints), k=int(cfg.k), min_inliers=int(cfg.min_inliers),
            every=int(cfg.query_every), qos_depth=30, swap_in_executor=True, qos_profile="reliable"))
        rec = Recorder(trajs)
        player = BagPlayerNode(node_name="train_player", parameter_overrides=params(
            bags=[str(b) for b in trajs.values()], rate=0.0, topics=TRAIN_TOPICS, poses_file=str(tmp / "poses_train.txt"),
            qos_depth=30, wait_for_subscribers=8 * len(trajs), progress_period_s=10.0, decompress=True))
        nodes += [*renderers, gen, loc, rec, player]
        errors = [e for r in renderers for e in r.errors] + loc.errors + player.errors
        if cfg.view or cfg.view_record:  # watching only: it subscribes, never publishes into the graph
            from icdc_ros.nodes.live_view import LiveViewNode

            view = LiveViewNode(parameter_overrides=params(
                port=int(cfg.view_port) if cfg.view else -1, record=cfg.view_record, trajectories=[*trajs, QUERY_NS],
                qos_profile="reliable"))
            nodes.append(view)
            errors += view.errors
        if errors:
            raise InputError("; ".join(errors))
        coord_node = Node("pipeline_coordinator")
        nodes.insert(0, coord_node)  # first in the executor: its tick runs before the trainer's step in a turn

        def make_query_player(k: int):
            qp = BagPlayerNode(node_name=f"query_player_{k}", parameter_overrides=params(
                bags=[str(query_bag)], rate=0.0, topics=QUERY_TOPICS, namespace_remap=[f"/{q_traj}=/{QUERY_NS}"],
                publish_clock=False, qos_depth=30, wait_for_subscribers=2, progress_period_s=10.0, decompress=True))
            nodes.append(qp)
            return qp

        def make_trainer():
            tr = ExtractorTrainerNode(parameter_overrides=params(
                data_dirs=[str(tmp / "correspondences")], out_dir=str(tmp / "checkpoints"), extractor="r2d2",
                init=str(weights), resume=False, min_pairs=1, max_steps=int(cfg.train_steps),
                checkpoint_every_steps=int(cfg.checkpoint_every_steps), val_every_steps=int(cfg.checkpoint_every_steps),
                batch=int(cfg.batch), crop=int(cfg.crop), lr=float(cfg.lr), seed=int(cfg.seed), device=cfg.device,
                held_out_fraction=float(cfg.held_out_fraction), poll_period_s=5.0, pause_after_checkpoint=True))
            nodes.append(tr)
            return tr

        set_torch_threads(cfg)
        ex = make_executor(cfg.executor)
        for n in nodes:
            ex.add_node(n)
        coord = Coordinator(coord_node, ex, make_query_player, make_trainer, player, renderers, gen, loc, rec,
                            n_query, cfg)
        t0 = time.monotonic()
        finished = spin_until(ex, lambda: coord.done, max(deadline - time.monotonic(), 1.0), step_s=0.05)
        wall = time.monotonic() - t0
        if not finished:
            coord.event("timeout", timeout_s=cfg.timeout_s, state=coord.state)
            if not gen.flushed:
                gen.flush()
            tr = coord.trainer
            if tr is not None and tr.trainer is not None and tr.trainer.step and (
                    not tr.announced or tr.announced[-1]["step"] != tr.trainer.step):
                tr.checkpoint()  # the newest weights for what follows (not localized by this graph)
        # a checkpoint still being loaded: let its worker thread end (torch in a thread at exit aborts)
        spin_until(ex, lambda: not loc.busy, 60.0, step_s=0.05)
        ex.shutdown()
        return collect(coord, finished, wall, trajs, rec, renderers, gen, loc, player, q_traj, n_query)
    finally:
        for n in nodes:
            n.destroy_node()
        if own_init and rclpy.ok():
            rclpy.shutdown()


def run_online_graph(train_bags: list[Path], query_bag: Path, map_bags: list[Path], nerf_dir_for: dict[str, Path],
                     poses_files: list[Path], out_dir: Path, r2d2_weights: Path, cfg: OnlineConfig,
                     overwrite: bool = False) -> dict:
    """The online graph (``icdc_ros.pipeline``) with these nodes: ``pipeline.online.run_online_graph``
    with ``spin_graph``."""
    return online.run_online_graph(train_bags, query_bag, map_bags, nerf_dir_for, poses_files, out_dir, r2d2_weights,
                                   cfg, overwrite, spin=spin_graph)
