#!/usr/bin/env python3
"""The online graph of the main job: the paper's pipeline as ROS 2 nodes in ONE process, ONE executor.

    bag_player (training places, refined poses) → depth_renderer (NeRF blocks) →
    correspondence_generator (dataset + /correspondences/pairs) → extractor_trainer (R2D2 from the
    official weights, /extractor/checkpoint) ;  query_player_<k> (the test place's query trajectory,
    remapped to /query) → localizer (follows the checkpoints).

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python launch_scripts/pipeline.py \\
        --train-bags bags/P1/* bags/P2/* --nerf bags/nerf/P1 bags/nerf/P2 \\
        --poses .cache/sample_maps/P1/joint/poses.txt .cache/sample_maps/P2/joint/poses.txt \\
        --query-bag bags/P3/P3_snow --map-bags bags/P3/P3_sunny \\
        --r2d2-weights ../shared/data/r2d2/r2d2_WASF_N16.pt --out runs/online

Timeline (one executor = one callback at a time; the extractor_trainer blocks it for a whole step):

1. setup, before any node: inputs checked (InputError), the poses files merged into one (the player
   takes one ``poses_file``; frame identities are unique across places), the localizer's reference
   map of the test place built with the official R2D2 (``map_every``-th frame of ``map_bags``,
   ``map_poses`` held fixed) and saved under ``localization/map``;
2. stream: the training player plays every training bag as fast as the renderer keeps up; each
   frame is rendered, goes to the generator, pairs are written; meanwhile query round 0 (official
   weights) is replayed and localized, interleaved in the same executor. Ends when the player is
   done, every posed frame was rendered and reached the generator (the generator is then flushed),
   and round 0 is localized;
3. train: the trainer is created now (it reads the finished dataset) and steps; at each checkpoint
   it is paused, the localizer re-describes its map with the checkpoint (worker thread) and swaps,
   then query round k is replayed and localized with that network, then training resumes. A final
   checkpoint at ``train_steps`` and its round end the graph. Serialising the CPU work this way
   costs nothing on 2 cores (every stage uses both) and keeps each round on one network.

Everything is bounded by ``timeout_s`` (the executor is spun in short slices; a running training
step, ≤ ~10 s, is not interrupted). Outputs under ``out_dir`` (built in a temporary sibling and
renamed into place when the graph ends): ``correspondences/`` (dataset), ``checkpoints/latest.pt``,
``localization/`` (``map/``, ``queries.jsonl``, ``summary.json``), ``depth_<traj>.png``, ``poses_train.txt``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from icdc_ros.data import bagio  # noqa: E402
from icdc_ros.data.poses_io import read_poses_txt, write_poses_txt  # noqa: E402
from icdc_ros.utils import InputError, atomic_path, atomic_write_text, check_output_path, logger  # noqa: E402

TRAIN_TOPICS = ["camera/image_raw", "camera/camera_info", "camera/pose", "domain"]
QUERY_TOPICS = ["camera/image_raw", "camera/camera_info"]
QUERY_NS = "query"


@dataclass
class OnlineConfig:
    """Every knob of the graph. CPU defaults chosen by measurement on 2 cores (bench/RESULTS_pipeline.md:
    the sample's graph in about half the main job's 9 minutes); GPU users scale up steps, batch, crop,
    query_every → 1, map_every → 1."""

    render_scale: float = 0.25             # 0.125 left a median 11 matches per pair (most dropped by the crop)
    train_steps: int = 24                  # extractor_trainer max_steps
    batch: int = 2
    crop: int = 128
    checkpoint_every_steps: int = 24       # also the held-out loss period; one checkpoint (each costs the localizer a map re-description)
    r2d2_options: dict = field(default_factory=lambda: {"min_size": 64})  # R2D2 pyramid for 200x100 images
    max_keypoints: int = 1024
    timeout_s: float = 540.0               # hard bound on the whole graph (the main job's 9 minutes)
    lr: float = 1e-4
    seed: int = 0
    device: str = ""                       # cpu | cuda ('' = cuda when present)
    held_out_fraction: float = 0.1
    query_every: int = 5                   # localize every N-th query frame per network
    map_every: int = 2                     # every N-th frame of map_bags in the localizer's map ...
    max_map_images: int = 20               # ... raised so the map holds at most this many (each is re-described per checkpoint)
    map_poses: str = "truth"               # poses of the map frames: truth (ground_truth/pose) | poses.txt | MAP_DIR
    k: int = 5                             # map images retrieved per query
    min_inliers: int = 12
    ref_spacing_m: float = 6.0             # generator's reference keyframe spacing (paper: 6 m)
    executor: str = "single"               # single | events (never multi-threaded)
    torch_threads: int = 0                 # 0 = leave torch's count as the process set it
    idle_s: float = 10.0                   # a stage with no progress for this long after its input ended is over


# --------------------------------------------------------------------------------------- inputs
def _check_inputs(train_bags, query_bag, map_bags, nerf_dir_for, poses_files, r2d2_weights, cfg) -> dict:
    """Every bad input as one InputError before any node exists; returns {traj: bag} of the training bags."""
    if not Path(r2d2_weights).is_file():
        raise InputError(f"R2D2 weights {r2d2_weights} not found (download r2d2_WASF_N16.pt from naver/r2d2; "
                         "they are CC BY-NC-SA and do not ship with the code)")
    if not train_bags:
        raise InputError("no training bags")
    trajs: dict[str, Path] = {}
    for b in [*train_bags, query_bag, *map_bags]:
        if not (Path(b) / "metadata.yaml").is_file():
            raise InputError(f"bag {b} does not exist (no metadata.yaml)")
    for b in train_bags:
        t = bagio.bag_trajectory(b)
        if t in trajs:
            raise InputError(f"trajectory {t} appears twice in the training bags ({trajs[t]}, {b})")
        trajs[t] = Path(b)
    if not map_bags:
        raise InputError("no map bags for the localizer's reference map")
    from icdc_ros.nerf.render import load_renderer

    for t, b in trajs.items():
        nd = nerf_dir_for.get(t)
        if nd is None or not (Path(nd) / t / "blocks.json").is_file():
            raise InputError(f"no NeRF for training trajectory {t}: {nd or 'no NERF_DIR given'}/{t}/blocks.json missing "
                             "(icdc train-nerf)")
        r = load_renderer(nd, t)  # stale blocks are refused here
        r.check_bag(b)
        if not r.models:
            raise InputError(f"NeRF of {t} in {nd}: no trained block ({r.abandoned})")
    if not poses_files:
        raise InputError("no refined poses files (the player publishes them as camera/pose)")
    for f in poses_files:
        if not Path(f).is_file():
            raise InputError(f"poses file {f} not found")
    if cfg.executor not in ("single", "events"):
        raise InputError(f"executor must be single or events, got {cfg.executor!r}")
    if cfg.train_steps < 1 or cfg.checkpoint_every_steps < 1:
        raise InputError("train_steps and checkpoint_every_steps must be >= 1")
    return trajs


def merge_poses(files: list[Path], out: Path) -> int:
    """One poses.txt of every frame of ``files`` (frame identities carry the trajectory, so places never clash)."""
    poses: dict[str, np.ndarray] = {}
    for f in files:
        for name, T in read_poses_txt(Path(f)).items():
            if name in poses and not np.allclose(poses[name], T):
                raise InputError(f"frame {name} has two different poses in {files}")
            poses[name] = T
    write_poses_txt(out, poses, "merged by launch_scripts/pipeline.py from " + " ".join(map(str, files)))
    return len(poses)


def build_query_map(map_bags: list[Path], weights: Path, cfg: OnlineConfig, out: Path) -> dict:
    """The localizer's reference map of the test place, triangulated with the official R2D2 (as the
    absolute benchmark builds its maps); saved at ``out``."""
    from icdc_ros.benchmark.relative import load_benchmark_trajectories
    from icdc_ros.features.registry import make_extractor
    from icdc_ros.localization.reference_map import build_reference_map, network_id, save_map
    from icdc_ros.sfm.refine import MapConfig
    from icdc_ros.sfm.triangulate import build_reconstruction

    trajs, skipped = load_benchmark_trajectories(map_bags, cfg.map_poses)
    if not trajs:
        raise InputError(f"map bags {map_bags}: no frame with a pose ({skipped})")
    ex = make_extractor("r2d2", weights, cfg.max_keypoints, cfg.r2d2_options)
    nid = network_id("r2d2", weights)
    mcfg = MapConfig(extractor="r2d2", ratio=None, min_inliers=8, threshold_px=2.0, max_keypoints=cfg.max_keypoints)
    every = max(cfg.map_every, 1, -(-sum(len(t) for t in trajs) // max(cfg.max_map_images, 1)))
    maps = []
    for t in trajs:
        mt = t.subset(np.arange(0, len(t), every))
        maps.append(build_reference_map(mt, mt.T_w_c, ex, nid, mcfg))
    m, rec = maps[0]
    if len(maps) > 1:  # several map trajectories: one map of all (keypoints/points concatenated)
        from dataclasses import replace

        off, pts, ids = 0, [], []
        for mi, _ in maps:
            pts.append(mi.points)
            ids += [np.where(p >= 0, p + off, -1) for p in mi.point_ids]
            off += len(mi.points)
        cat = lambda attr: [x for mi, _ in maps for x in getattr(mi, attr)]  # noqa: E731
        m = replace(m, names=cat("names"), cameras=cat("cameras"), T_w_c=np.concatenate([mi.T_w_c for mi, _ in maps]),
                    keypoints=cat("keypoints"), descriptors=cat("descriptors"), point_ids=ids,
                    points=np.concatenate(pts), scales=cat("scales"), images=cat("images"))
        tracks: dict[int, list] = {}
        for i, p in enumerate(m.point_ids):
            for k in np.flatnonzero(p >= 0):
                tracks.setdefault(int(p[k]), []).append((i, int(k)))
        cam_ids = [k + 1 for k, (mi, _) in enumerate(maps) for _ in range(len(mi))]
        rec = build_reconstruction(m.names, m.cameras, cam_ids, m.T_w_c, [k.astype(np.float64) for k in m.keypoints],
                                   m.points, [np.array(tracks.get(j, []), np.int64).reshape(-1, 2) for j in range(len(m.points))])
    m.check_usable(f"reference map of {[t.traj for t in trajs]}")
    save_map(out, m, rec, bags=map_bags, report={"map_every": every, "map_poses": cfg.map_poses})
    return {"dir": str(out), "images": len(m), "every": every, "points3D": len(m.points), "observations": m.num_observations,
            "network": nid, "trajectories": [t.traj for t in trajs]}


# --------------------------------------------------------------------------------------- the graph
def run_online_graph(train_bags: list[Path], query_bag: Path, map_bags: list[Path], nerf_dir_for: dict[str, Path],
                     poses_files: list[Path], out_dir: Path, r2d2_weights: Path, cfg: OnlineConfig,
                     overwrite: bool = False) -> dict:
    """Run the online graph (module docstring) and return a JSON-able dict of per-stage counts and times."""
    t_start = time.monotonic()
    out_dir, r2d2_weights = Path(out_dir), Path(r2d2_weights).resolve()
    train_bags, map_bags = [Path(b) for b in train_bags], [Path(b) for b in map_bags]
    check_output_path(out_dir, overwrite)
    trajs = _check_inputs(train_bags, Path(query_bag), map_bags, {k: Path(v) for k, v in nerf_dir_for.items()},
                          poses_files, r2d2_weights, cfg)
    _torch_threads(cfg)
    with atomic_path(out_dir) as tmp:
        tmp.mkdir()
        (tmp / "localization").mkdir()
        n_poses = merge_poses(poses_files, tmp / "poses_train.txt")
        t0 = time.monotonic()
        map_info = build_query_map(map_bags, r2d2_weights, cfg, tmp / "localization" / "map")
        map_info["build_s"] = time.monotonic() - t0
        logger.info("query map: %d images, %d points in %.1f s", map_info["images"], map_info["points3D"],
                    map_info["build_s"])
        deadline = t_start + cfg.timeout_s
        result = _spin_graph(trajs, Path(query_bag), map_bags, nerf_dir_for, tmp, r2d2_weights, cfg, deadline)
        result["localization"]["map"] = {**map_info, "dir": str(out_dir / "localization" / "map")}
        result["setup"] = {"poses_merged": n_poses, "map_build_s": map_info["build_s"]}
        _write_depth_reports(trajs, result, tmp, cfg)
        _write_localization(Path(query_bag), result, tmp)
        result["dataset"] = str(out_dir / "correspondences")
        ck = tmp / "checkpoints" / "latest.pt"
        result["checkpoint"] = str(out_dir / "checkpoints" / "latest.pt") if ck.is_file() else None
        result["total_s"] = time.monotonic() - t_start
        result["config"] = asdict(cfg)
        result["inputs"] = {"train_bags": list(map(str, train_bags)), "query_bag": str(query_bag),
                            "map_bags": list(map(str, map_bags)), "poses_files": list(map(str, poses_files)),
                            "nerf_dir_for": {k: str(v) for k, v in nerf_dir_for.items()}, "r2d2_weights": str(r2d2_weights)}
        result = json.loads(json.dumps(result, default=_jsonable).replace(str(tmp), str(out_dir)))
    return result


def _torch_threads(cfg: OnlineConfig) -> None:
    """torch's intra-op threads for the whole graph (``cfg.torch_threads``; 0 leaves them)."""
    if cfg.torch_threads:
        import torch

        torch.set_num_threads(cfg.torch_threads)


def _jsonable(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON-able: {type(x)}")


class Coordinator:
    """The graph's state machine, run from a timer in the executor (so it publishes and adds nodes
    only from the executor thread): stream → train ⇄ (swap → round) → done."""

    def __init__(self, node, ex, make_query_player, make_trainer, player, renderers, gen, loc, recorder,
                 n_query: int, cfg: OnlineConfig):
        self.node, self.ex, self.cfg = node, ex, cfg
        self.make_query_player, self.make_trainer = make_query_player, make_trainer
        self.player, self.renderers, self.gen, self.loc, self.rec = player, renderers, gen, loc, recorder
        self.per_round = -(-n_query // max(cfg.query_every, 1))
        self.trainer = None
        self.state, self.reason = "stream", ""
        self.t0 = time.monotonic()
        self.events: list[dict] = []
        self.rounds: list[dict] = []
        self.query_players: list = []
        self.seen_ckpts = 0
        self.target: dict | None = None
        self.train_s = 0.0
        self._train_since: float | None = None
        self._progress = (None, time.monotonic())
        self._start_round()
        node.create_timer(0.05, self._tick)

    @property
    def done(self) -> bool:
        return self.state == "done"

    def event(self, what: str, **kw) -> None:
        self.events.append({"t_s": round(time.monotonic() - self.t0, 2), "event": what, **kw})
        logger.info("pipeline %.1f s: %s %s", time.monotonic() - self.t0, what, kw or "")

    def _stalled(self, key) -> bool:
        """True once ``key`` (a progress signature) has not changed for ``idle_s``."""
        if key != self._progress[0]:
            self._progress = (key, time.monotonic())
        return time.monotonic() - self._progress[1] > self.cfg.idle_s

    def _start_round(self) -> None:
        k = len(self.rounds)
        qp = self.make_query_player(k)
        self.query_players.append(qp)
        self.ex.add_node(qp)
        step = self.target["step"] if self.target else 0
        self.rounds.append({"round": k, "network": self.loc.network, "step": step, "start_results": len(self.loc.results),
                            "t_start": time.monotonic()})
        self.event("query round start", round=k, network=self.loc.network, step=step)

    def _round_done(self) -> bool:
        r, qp = self.rounds[-1], self.query_players[-1]
        got = len(self.loc.results) - r["start_results"]
        if not qp.done.done():
            return False
        if got >= self.per_round or self._stalled(("round", r["round"], got)):
            r.update(localized_frames=got, wall_s=time.monotonic() - r.pop("t_start"))
            self.ex.remove_node(qp)
            self.event("query round done", round=r["round"], frames=got, wall_s=round(r["wall_s"], 1))
            return True
        return False

    def _finish(self, reason: str) -> None:
        self.reason, self.state = reason, "done"
        self.event("done", reason=reason)

    def _tick(self) -> None:
        try:
            getattr(self, f"_tick_{self.state}")()
        except Exception as exc:  # noqa: BLE001 — the graph ends with a reason instead of hanging
            logger.exception("pipeline coordinator")
            self._finish(f"error: {type(exc).__name__}: {exc}")

    def _tick_done(self) -> None:
        pass

    def _tick_stream(self) -> None:
        rendered = sum(r.rendered for r in self.renderers)
        posed = self.rec.frames - self.player.player.poses_missing if self.player.player else 0
        if not self.player.done.done():
            return
        if "player done" not in [e["event"] for e in self.events]:
            self.event("player done", frames=self.rec.frames, messages=self.player.sent)
        key = ("stream", rendered, self.gen.frames_in, len(self.loc.results))
        if (rendered < posed or self.gen.frames_in < rendered) and not self._stalled(key):
            return
        if "wall_s" not in self.rounds[0] and not self._round_done():
            return
        if not self.gen.flushed:
            self.gen.flush()
            self.event("stream done", rendered=rendered, generator_frames=self.gen.frames_in, pairs=self.gen.gen.pairs)
        if self.gen.gen.pairs == 0:
            return self._finish("no correspondence pairs were written: nothing to train on")
        self.trainer = self.make_trainer()
        self.ex.add_node(self.trainer)
        if self.trainer.trainer is None:
            return self._finish(f"extractor_trainer failed: {self.trainer.errors}")
        self.event("trainer start", pool=len(self.trainer.trainer.pool), held_out=len(self.trainer.trainer.val_indices))
        self.state, self._train_since = "train", time.monotonic()

    def _tick_train(self) -> None:
        tr = self.trainer
        t = tr.trainer
        if len(tr.announced) > self.seen_ckpts:  # the trainer paused itself (pause_after_checkpoint)
            self.train_s += time.monotonic() - self._train_since
            self.seen_ckpts = len(tr.announced)
            self.target = tr.announced[-1]
            self.event("checkpoint", step=self.target["step"], val_loss=tr.val_loss)
            self.state = "swap"
            return
        if t.step >= self.cfg.train_steps and (not tr.announced or tr.announced[-1]["step"] != t.step):
            tr.checkpoint()  # the final checkpoint (train_steps not a multiple of checkpoint_every_steps)
            return
        if len(t.pool) < int(tr.p["min_pairs"]) and self._stalled(("pool", len(t.pool))):
            self._finish(f"trainer has {len(t.pool)} training pairs (< min_pairs)")

    def _tick_swap(self) -> None:
        sha = str(self.target["sha256"])[:16]
        if self.loc.network and self.loc.network.endswith("@" + sha) and not self.loc.busy:
            self.event("localizer switched", network=self.loc.network)
            self._start_round()
            self.state = "round"
            return
        failed = [c for c in self.loc.checkpoints if not c["ok"] and str(c.get("sha256", ""))[:16] == sha]
        if failed or (not self.loc.busy and self._stalled(("swap", sha))):  # re-describing may take a while
            self.event("localizer did not switch", reason=failed[-1]["message"] if failed else "timeout")
            self._after_round()

    def _tick_round(self) -> None:
        if self._round_done():
            self._after_round()

    def _after_round(self) -> None:
        if self.trainer.trainer.step >= self.cfg.train_steps:
            return self._finish("trained train_steps and localized with the final checkpoint")
        self.trainer.paused = False
        self.state, self._train_since = "train", time.monotonic()


def _spin_graph(trajs: dict[str, Path], query_bag: Path, map_bags: list[Path], nerf_dir_for: dict, tmp: Path,
                weights: Path, cfg: OnlineConfig, deadline: float) -> dict:
    import rclpy
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image

    from icdc_ros.nodes.bag_player import BagPlayerNode
    from icdc_ros.nodes.correspondence_generator import CorrespondenceGeneratorNode
    from icdc_ros.nodes.depth_renderer import DepthRendererNode
    from icdc_ros.nodes.extractor_trainer import ExtractorTrainerNode
    from icdc_ros.nodes.localizer import LocalizerNode
    from icdc_ros.ros import convert
    from icdc_ros.ros.node_base import make_executor, spin_until
    from icdc_ros.ros.qos import reliable_qos
    from icdc_ros.sfm.frames import load_trajectory

    def params(**kw) -> list:
        return [Parameter(k, value=v) for k, v in kw.items()]

    class Recorder(Node):
        """Counts the replayed frames and keeps every rendered depth (for the error and the pictures)."""

        def __init__(self):
            super().__init__("pipeline_recorder")
            self.frames = 0
            self.depth: dict[str, dict[int, np.ndarray]] = {t: {} for t in trajs}
            for t in trajs:
                self.create_subscription(Image, bagio.topic(t, "camera/image_raw"), self._count, reliable_qos(30), raw=True)
                self.create_subscription(Image, bagio.topic(t, "camera/depth"), lambda m, t=t: self.depth[t].__setitem__(
                    convert.header_stamp_ns(m.header), convert.image_from_ros(m)), reliable_qos(30))

        def _count(self, _data) -> None:
            self.frames += 1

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
            nerf_dir=nd, trajectories=ts, render_scale=float(cfg.render_scale), queue_size=30))
            for i, (nd, ts) in enumerate(by_nerf.items())]
        gen = CorrespondenceGeneratorNode(parameter_overrides=params(
            trajectories=list(trajs), output_dir=str(tmp / "correspondences"), ref_spacing_m=float(cfg.ref_spacing_m),
            flush_idle_s=0.0, qos_depth=30))
        loc = LocalizerNode(parameter_overrides=params(
            map_dir=str(tmp / "localization" / "map"), map_bags=[str(b) for b in map_bags], trajectory=QUERY_NS,
            extractor="r2d2", weights=str(weights), extractor_options=json.dumps(cfg.r2d2_options),
            max_keypoints=int(cfg.max_keypoints), k=int(cfg.k), min_inliers=int(cfg.min_inliers),
            every=int(cfg.query_every), qos_depth=30, swap_in_executor=True))
        rec = Recorder()
        player = BagPlayerNode(node_name="train_player", parameter_overrides=params(
            bags=[str(b) for b in trajs.values()], rate=0.0, topics=TRAIN_TOPICS, poses_file=str(tmp / "poses_train.txt"),
            qos_depth=30, wait_for_subscribers=8 * len(trajs), progress_period_s=10.0))
        nodes += [*renderers, gen, loc, rec, player]
        errors = [e for r in renderers for e in r.errors] + loc.errors + player.errors
        if errors:
            raise InputError("; ".join(errors))
        coord_node = Node("pipeline_coordinator")
        nodes.insert(0, coord_node)  # first in the executor: its tick runs before the trainer's step in a turn

        def make_query_player(k: int):
            qp = BagPlayerNode(node_name=f"query_player_{k}", parameter_overrides=params(
                bags=[str(query_bag)], rate=0.0, topics=QUERY_TOPICS, namespace_remap=[f"/{q_traj}=/{QUERY_NS}"],
                publish_clock=False, qos_depth=30, wait_for_subscribers=2, progress_period_s=10.0))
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

        _torch_threads(cfg)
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
        return _collect(coord, finished, wall, trajs, rec, renderers, gen, loc, player, q_traj, n_query)
    finally:
        for n in nodes:
            n.destroy_node()
        if own_init and rclpy.ok():
            rclpy.shutdown()


def _median(x) -> float | None:
    return float(np.median(x)) if len(x) else None


def _collect(coord: Coordinator, finished: bool, wall: float, trajs, rec, renderers, gen, loc, player, q_traj, n_query) -> dict:
    lat = [v for r in renderers for v in r.latencies_ms]
    g = gen.gen.report()
    tr = coord.trainer
    hist = tr.trainer.history if tr is not None and tr.trainer is not None else []
    steps = tr.trainer.step if tr is not None and tr.trainer is not None else 0
    t_events = {e["event"]: e["t_s"] for e in coord.events}
    stages = {"stream_s": t_events.get("stream done"), "train_steps_s": coord.train_s,
              "redescribe_map_s": sum(c.get("seconds") or 0.0 for c in loc.checkpoints),
              "query_rounds_s": sum(r.get("wall_s", 0.0) for r in coord.rounds[1:]),
              "query_round0_s": coord.rounds[0].get("wall_s") if coord.rounds else None, "graph_s": wall}
    return {"stages": stages,
        "finished": finished, "timed_out": not finished, "end_reason": coord.reason or "timeout", "graph_wall_s": wall,
        "timeline": coord.events,
        "player": {"frames_played": rec.frames, "messages": player.sent, "poses_missing": player.player.poses_missing
                   if player.player else None, "wall_s": t_events.get("player done"), "trajectories": list(trajs)},
        "depth": {"rendered": len(lat), "latency_ms_median": _median(lat),
                  "latency_ms_p90": float(np.percentile(lat, 90)) if lat else None, "render_scale": coord.cfg.render_scale},
        "correspondences": {"frames_in": gen.frames_in, "pairs": g["pairs"], "intra": g["intra"], "cross": g["cross"],
                            "drops": g["drops"], "mean_valid_ratio": g["mean_valid_ratio"],
                            "errors": dict(gen.errors), "stream_done_s": t_events.get("stream done")},
        "training": {"steps": steps, "train_wall_s": coord.train_s,
                     "s_per_step": coord.train_s / steps if steps else None,
                     "held_out_loss_first": hist[0][1] if hist else None, "held_out_loss_last": hist[-1][1] if hist else None,
                     "held_out_history": hist, "checkpoints_published": len(tr.announced) if tr else 0,
                     "announced": [{k: c[k] for k in ("step", "sha256")} for c in (tr.announced if tr else [])],
                     "pool": len(tr.trainer.pool) if tr and tr.trainer else 0,
                     "held_out_pairs": len(tr.trainer.val_indices) if tr and tr.trainer else 0,
                     "counters": dict(tr.trainer.counters) if tr and tr.trainer else {}},
        "localization": {"query_trajectory": q_traj, "query_frames": n_query, "every": coord.cfg.query_every,
                         "rounds": coord.rounds, "swaps": [{k: c.get(k) for k in ("step", "ok", "message", "seconds")}
                                                           for c in loc.checkpoints],
                         "_results": loc.results, "errors": loc.errors[:5]},
        "_depth": rec.depth,
    }


# --------------------------------------------------------------------------------------- reports
def _write_localization(query_bag: Path, result: dict, tmp: Path) -> None:
    """queries.jsonl (one record per localized query) and per-network summaries, errors vs ground_truth/pose."""
    from icdc_ros.geometry.poses import pose_to_tq
    from icdc_ros.sfm.frames import load_trajectory
    from icdc_ros.sfm.report import pose_errors

    L = result["localization"]
    results = L.pop("_results")
    q = load_trajectory(query_bag, images=False)
    gt = dict(zip(q.stamps_ns.tolist(), q.T_gt)) if q.T_gt is not None else {}
    step_of = {r["network"]: r["step"] for r in L["rounds"]}
    records, per_net = [], {}
    for name, res, net in results:
        stamp = int(name.split("/")[-1])
        r = {"stamp_ns": stamp, "network": net, "step": step_of.get(net), "ok": bool(res.ok), "reason": res.reason,
             "inliers": int(res.num_inliers), "matches": int(res.num_matches)}
        if res.ok:
            t, qv = pose_to_tq(res.T_w_c)
            r.update(t=t.tolist(), q_xyzw=qv.tolist())
            if stamp in gt:
                dp, dr = pose_errors(res.T_w_c[None], gt[stamp][None])
                r.update(position_error_m=float(dp[0]), rotation_error_deg=float(dr[0]))
        records.append(r)
        per_net.setdefault(net, []).append(r)
    summary = []
    for net, rs in per_net.items():
        ok = [r for r in rs if r["ok"]]
        dp = [r["position_error_m"] for r in ok if "position_error_m" in r]
        dr = [r["rotation_error_deg"] for r in ok if "rotation_error_deg" in r]
        summary.append({"network": net, "step": step_of.get(net), "queries": len(rs), "localized": len(ok),
                        "success_rate": len(ok) / len(rs), "median_inliers": _median([r["inliers"] for r in rs]),
                        "median_position_error_m": _median(dp), "median_rotation_error_deg": _median(dr),
                        "within_0.5m_5deg": (sum(a <= 0.5 and b <= 5 for a, b in zip(dp, dr)) / len(rs)) if gt else None})
    L["per_network"] = summary
    L["records"] = str(tmp / "localization" / "queries.jsonl")
    atomic_write_text(tmp / "localization" / "queries.jsonl", "".join(json.dumps(r) + "\n" for r in records))
    atomic_write_text(tmp / "localization" / "summary.json", json.dumps(summary, indent=1) + "\n")


def _true_depth_at(bag: Path, traj: str, stamps: set[int]) -> dict[int, np.ndarray]:
    t = bagio.topic(traj, "ground_truth/depth")
    out = {}
    for m in bagio.iter_bag(bag, [t]):
        msg = m.decode()
        s = bagio.stamp_ns_of(msg.header)
        if s in stamps:
            out[s] = bagio.image_from_msg(msg)
    return out


def _write_depth_reports(trajs: dict[str, Path], result: dict, tmp: Path, cfg: OnlineConfig) -> None:
    """Per trajectory: the rendered depth's median abs error against ground_truth/depth (synthetic bags)
    over every rendered frame, and ``depth_<traj>.png`` of its middle frame: image | rendered | true."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    depth = result.pop("_depth")
    per = {}
    for traj, bag in trajs.items():
        frames = depth.get(traj, {})
        if not frames:
            per[traj] = {"frames": 0}
            continue
        truth = _true_depth_at(bag, traj, set(frames))
        errs, valid = [], []
        for s, d in frames.items():
            valid.append(float(np.isfinite(d).mean()))
            if s in truth:
                T = truth[s]
                h, w = d.shape
                ys = np.clip(np.rint((np.arange(h) + 0.5) * T.shape[0] / h - 0.5).astype(int), 0, T.shape[0] - 1)
                xs = np.clip(np.rint((np.arange(w) + 0.5) * T.shape[1] / w - 0.5).astype(int), 0, T.shape[1] - 1)
                Ts = T[np.ix_(ys, xs)]
                ok = np.isfinite(d) & np.isfinite(Ts)
                errs.append(np.abs(d[ok] - Ts[ok]))
        e = np.concatenate(errs) if errs else np.zeros(0)
        per[traj] = {"frames": len(frames), "valid_fraction": float(np.mean(valid)),
                     "median_abs_error_m": _median(e) if len(e) else None}
        stamps = sorted(frames)
        s = stamps[len(stamps) // 2]
        img = next((bagio.image_from_msg(m.decode()) for m in bagio.iter_bag(bag, [bagio.topic(traj, "camera/image_raw")])
                    if bagio.stamp_ns_of(m.decode().header) == s), None)
        panels = [("image", img, "gray"), ("rendered depth (m)", frames[s], "turbo")]
        if s in truth:
            panels.append(("true depth (m)", truth[s], "turbo"))
        finite = np.concatenate([a[np.isfinite(a)] for _, a, c in panels[1:]])
        vmax = float(np.percentile(finite, 98)) if finite.size else 1.0
        fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 2.6))
        for ax, (title, arr, cmap) in zip(axes, panels):
            if arr is None:
                continue
            im = ax.imshow(arr, cmap=cmap, **({} if cmap == "gray" else {"vmin": 0, "vmax": vmax}),
                           interpolation="nearest", aspect="auto")
            ax.set_title(title, fontsize=9)
            ax.axis("off")
            if cmap != "gray":
                fig.colorbar(im, ax=ax, fraction=0.046)
        err = per[traj]["median_abs_error_m"]
        fig.suptitle(f"{traj}/cam0/{s}: render scale {cfg.render_scale}, median |error| "
                     + (f"{err:.2f} m over {len(frames)} frames" if err is not None else "n/a (no ground_truth/depth)"),
                     fontsize=10)
        fig.tight_layout()
        png = tmp / f"depth_{traj}.png"
        with atomic_path(png) as p:
            fig.savefig(p, format="png", dpi=110)
        plt.close(fig)
        per[traj]["picture"] = str(png)
    result["depth"]["per_trajectory"] = per


# --------------------------------------------------------------------------------------- CLI
def _nerf_map(nerf_dirs: list[Path], trajs: list[str]) -> dict[str, Path]:
    """Trajectory → the first NERF_DIR holding <traj>/blocks.json (missing ones are left out: InputError later)."""
    return {t: next(d for d in nerf_dirs if (d / t / "blocks.json").is_file())
            for t in trajs if any((d / t / "blocks.json").is_file() for d in nerf_dirs)}


def main(argv: list[str] | None = None) -> int:
    from icdc_ros.utils import setup_logging

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train-bags", nargs="+", type=Path, required=True, help="bags of the training places")
    ap.add_argument("--nerf", nargs="+", type=Path, required=True, help="NERF_DIRs (each holding <traj>/blocks.json)")
    ap.add_argument("--poses", nargs="+", type=Path, required=True, help="refined poses.txt files of the training places")
    ap.add_argument("--query-bag", type=Path, required=True, help="query trajectory of the test place")
    ap.add_argument("--map-bags", nargs="+", type=Path, required=True, help="the test place's reference trajectory bag(s)")
    ap.add_argument("--r2d2-weights", type=Path, default=REPO.parent / "shared" / "data" / "r2d2" / "r2d2_WASF_N16.pt")
    ap.add_argument("--out", type=Path, required=True, help="output directory (refused if it exists, unless --overwrite)")
    ap.add_argument("--overwrite", action="store_true")
    d = OnlineConfig()
    for f, v in asdict(d).items():
        if isinstance(v, dict):
            ap.add_argument(f"--{f.replace('_', '-')}", type=json.loads, default=v, help=f"JSON (default {json.dumps(v)})")
        else:
            ap.add_argument(f"--{f.replace('_', '-')}", type=type(v), default=v, help=f"default {v!r}")
    args = ap.parse_args(argv)
    setup_logging()
    cfg = OnlineConfig(**{f: getattr(args, f) for f in asdict(d)})
    try:
        trajs = [bagio.bag_trajectory(b) for b in args.train_bags]
        res = run_online_graph(args.train_bags, args.query_bag, args.map_bags, _nerf_map(args.nerf, trajs), args.poses,
                               args.out, args.r2d2_weights, cfg, overwrite=args.overwrite)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    atomic_write_text(args.out / "online.json", json.dumps(res, indent=1) + "\n")
    L = res["localization"]["per_network"]
    print(json.dumps({"total_s": res["total_s"], "end": res["end_reason"], "pairs": res["correspondences"]["pairs"],
                      "steps": res["training"]["steps"], "localization": L}, indent=1))
    return 0 if res["finished"] else 1


if __name__ == "__main__":
    sys.exit(main())
