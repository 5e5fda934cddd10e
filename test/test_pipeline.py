"""The online graph (icdc_ros.pipeline with the nodes of icdc_ros.nodes.online_graph) on the synthetic
test preset: player → renderer → generator → trainer, with the localizer following the trainer's
checkpoints, all in one executor. Tiny NeRF (seconds of training on a truth-derived TEST map), 2 R2D2
steps from the official weights."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from icdc_ros.data.player import find_bags
from icdc_ros.pipeline import OnlineConfig
from icdc_ros.utils import InputError

pytest.importorskip("rclpy")
from icdc_ros.nodes.online_graph import run_online_graph  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def setup(synth_test_dir, tmp_path_factory) -> dict:
    """Bags of the test preset, a tiny NeRF of both trajectories and the truth-derived map's poses.txt."""
    from icdc_ros.data import bagio
    from icdc_ros.evaluation.truth_map import write_truth_map
    from icdc_ros.nerf.config import NerfConfig
    from icdc_ros.nerf.train import train

    bags, _ = find_bags([synth_test_dir / "bags"])
    by_traj = {bagio.bag_trajectory(b): b for b in bags}
    assert sorted(by_traj) == ["P1_snow", "P1_sunny"]
    root = tmp_path_factory.mktemp("pipeline")
    model = write_truth_map(list(by_traj.values()), root / "map", per_frame=100)
    tiny = NerfConfig(hash_levels=4, hash_log2_size=9, hidden=16, grid_resolution=16, rays_per_step=128,
                      depth_rays_per_step=64, n_candidates=16, n_fine=8, max_tries=1, keypoint_error_threshold_m=1e3)
    mans = train(list(by_traj.values()), root / "map", root / "nerf", tiny, 0.03, steps=150)  # not load-dependent
    assert mans and all(m["status"] == "trained" for m in mans)
    return {"bags": by_traj, "nerf": root / "nerf", "poses": model / "poses.txt", "root": root}


def _cfg(**kw) -> OnlineConfig:
    return OnlineConfig(**{**dict(train_steps=2, checkpoint_every_steps=2, batch=1, crop=64, query_every=1, map_every=1,
                                  ref_spacing_m=4.0, min_inliers=8, k=3, max_keypoints=256, timeout_s=150.0,
                                  idle_s=5.0), **kw})


@pytest.mark.timeout(240, method="thread")
def test_online_graph_trains_and_localizes_with_both_networks(setup, r2d2_weights, tmp_path):
    import torch

    from icdc_ros.features.r2d2 import load_r2d2

    weights = r2d2_weights
    b = setup["bags"]
    out = tmp_path / "online"
    res = run_online_graph([b["P1_sunny"], b["P1_snow"]], b["P1_snow"], [b["P1_sunny"]],
                           {"P1_sunny": setup["nerf"], "P1_snow": setup["nerf"]}, [setup["poses"]], out, weights,
                           _cfg(view_record=str(tmp_path / "view.mcap")))
    assert res["finished"] and not res["timed_out"], res["timeline"]
    # stream: every frame played was rendered and reached the generator; pairs written to the dataset
    assert res["player"]["frames_played"] == 16 == res["depth"]["rendered"] == res["correspondences"]["frames_in"]
    assert res["depth"]["latency_ms_median"] > 0
    c = res["correspondences"]
    assert c["pairs"] == c["intra"] + c["cross"] > 0
    lines = (out / "correspondences" / "manifest.jsonl").read_text().splitlines()
    assert len(lines) == c["pairs"] and Path(res["dataset"]) == out / "correspondences"
    # training: 2 steps from the official weights, a checkpoint that differs from them
    t = res["training"]
    assert t["steps"] == 2 and t["checkpoints_published"] == 1 and t["announced"][-1]["step"] == 2
    assert t["held_out_loss_first"] is not None and np.isfinite(t["held_out_loss_last"])
    ckpt = torch.load(res["checkpoint"], weights_only=True)
    assert Path(res["checkpoint"]) == out / "checkpoints" / "latest.pt" and ckpt["step"] == 2
    init = load_r2d2(weights, "cpu").state_dict()
    diff = max(float((ckpt["state_dict"][k].float() - v.float()).abs().max()) for k, v in init.items() if v.is_floating_point())
    assert diff > 0
    # localization: every query frame with the official network, then again with the trained checkpoint
    L = res["localization"]
    nets = [(s["network"], s["step"], s["queries"]) for s in L["per_network"]]
    assert len(nets) == 2 and nets[0][1] == 0 and nets[1][1] == 2 and nets[0][0] != nets[1][0]
    assert all(q == 8 for _, _, q in nets)
    assert nets[1][0].endswith(t["announced"][-1]["sha256"][:16])
    recs = [json.loads(x) for x in (out / "localization" / "queries.jsonl").read_text().splitlines()]
    assert len(recs) == 16 and {r["network"] for r in recs} == {n for n, _, _ in nets}
    assert sum(r["ok"] for r in recs) > 0
    ok = [r for r in recs if r["ok"]]
    assert all("position_error_m" in r and r["position_error_m"] >= 0 for r in ok)
    # pictures: image | rendered | true depth per training trajectory, with the error
    for traj in ("P1_sunny", "P1_snow"):
        per = res["depth"]["per_trajectory"][traj]
        assert per["frames"] == 8 and per["median_abs_error_m"] is not None
        assert (out / f"depth_{traj}.png").stat().st_size > 5_000
    assert [e["event"] for e in res["timeline"]][-1] == "done"
    json.dumps(res)  # JSON-able
    # the live view watched the graph: its recording holds the camera, depth, pairs, trainer and localizer channels
    from mcap.reader import make_reader

    with open(tmp_path / "view.mcap", "rb") as f:
        seen = {ch.topic for _, ch, _ in make_reader(f).iter_messages()}
    assert {"/P1_sunny/camera/image_raw", "/P1_snow/camera/depth", "/query/camera/image_raw",
            "/localization/pose", "/extractor/checkpoint"} <= seen, sorted(seen)


def test_bad_inputs_are_refused_before_any_node(setup, tmp_path):
    b = setup["bags"]
    args = ([b["P1_sunny"], b["P1_snow"]], b["P1_snow"], [b["P1_sunny"]])
    weights = tmp_path / "missing.pt"
    with pytest.raises(InputError, match="R2D2 weights"):
        run_online_graph(*args, {"P1_sunny": setup["nerf"], "P1_snow": setup["nerf"]}, [setup["poses"]],
                         tmp_path / "o1", weights, _cfg())
    weights.write_bytes(b"x")
    with pytest.raises(InputError, match="no NeRF for training trajectory P1_snow"):
        run_online_graph(*args, {"P1_sunny": setup["nerf"]}, [setup["poses"]], tmp_path / "o2", weights, _cfg())
    with pytest.raises(InputError, match="poses file"):
        run_online_graph(*args, {"P1_sunny": setup["nerf"], "P1_snow": setup["nerf"]}, [tmp_path / "nope.txt"],
                         tmp_path / "o3", weights, _cfg())
    assert not any(tmp_path.glob("o*"))  # nothing written


def test_cli_help(repo_root):
    proc = subprocess.run([sys.executable, str(repo_root / "launch_scripts" / "pipeline.py"), "--help"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "--train-steps" in proc.stdout and "--r2d2-options" in proc.stdout


def test_pipeline_package_imports_no_ros():
    """The graph's library (configuration, state machine, metrics, reports, main job) loads without ROS."""
    code = ("import sys, icdc_ros.pipeline, icdc_ros.pipeline.coordinator, icdc_ros.pipeline.metrics, "
            "icdc_ros.pipeline.report, icdc_ros.pipeline.main_job; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'rclpy' or m.startswith(('icdc_ros.ros', "
            "'icdc_ros.nodes'))))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


class _Done:
    def done(self) -> bool:
        return True


class _Executor:
    def __init__(self):
        self.added, self.removed = [], []

    def add_node(self, n):
        self.added.append(n)

    def remove_node(self, n):
        self.removed.append(n)


class _TimerNode:
    def create_timer(self, period_s, callback):
        self.period_s, self.tick = period_s, callback


class _Trainer:
    """Stands in for ExtractorTrainerNode: one pair, a step counter, checkpoints announced on request."""

    def __init__(self):
        self.trainer = SimpleNamespace(step=0, pool=[0], val_indices=[])
        self.announced, self.val_loss, self.p, self.paused = [], 0.5, {"min_pairs": 1}, True
        self.errors = []

    def checkpoint(self):
        self.announced.append({"step": self.trainer.step, "sha256": "f" * 64})
        self.paused = True


def test_stream_waits_for_every_published_frame_not_the_recorders_count():
    """At the player's end the last frames may still sit in the subscribers' queues: the recorder, the renderers
    and the generator have all seen 238 of the 240 frames published. The stream is done only when every
    published frame with a pose is rendered and generated (ending on the recorder's count lost those frames)."""
    from icdc_ros.pipeline.coordinator import Coordinator

    node, ex = _TimerNode(), _Executor()
    player = SimpleNamespace(done=_Done(), player=SimpleNamespace(poses_missing=1), sent=720,
                             sent_by_topic={"/P1_a/camera/image_raw": 120, "/P1_b/camera/image_raw": 120,
                                            "/P1_a/camera/pose": 119, "/P1_b/camera/pose": 120})
    gen = SimpleNamespace(frames_in=238, flushed=False, gen=SimpleNamespace(pairs=3))
    gen.flush = lambda: setattr(gen, "flushed", True)
    loc = SimpleNamespace(network="r2d2@official", localized=0, busy=False, checkpoints=[])
    renderer = SimpleNamespace(rendered=238)
    coord = Coordinator(node, ex, lambda k: SimpleNamespace(done=_Done()), _Trainer, player, [renderer], gen, loc,
                        SimpleNamespace(frames=238), 0, OnlineConfig(idle_s=60.0))
    for _ in range(3):
        node.tick()
    assert coord.state == "stream" and not gen.flushed          # 239 frames have a pose, 238 are rendered
    renderer.rendered = 239
    node.tick()
    assert coord.state == "stream" and not gen.flushed          # rendered, not yet through the generator
    gen.frames_in = 239
    node.tick()
    assert gen.flushed and coord.state == "train"
    assert [e for e in coord.events if e["event"] == "stream done"][0]["generator_frames"] == 239


def test_coordinator_runs_its_states_through_duck_typed_parts():
    """stream → train → (checkpoint) swap → round → done with stand-ins for the nodes (no ROS)."""
    from icdc_ros.pipeline.coordinator import Coordinator

    node, ex, trainers, query_players = _TimerNode(), _Executor(), [], []
    player = SimpleNamespace(done=_Done(), player=SimpleNamespace(poses_missing=0), sent=4,
                             sent_by_topic={"/P1_a/camera/image_raw": 2, "/P1_a/camera/pose": 2})
    gen = SimpleNamespace(frames_in=2, flushed=False, gen=SimpleNamespace(pairs=3))
    gen.flush = lambda: setattr(gen, "flushed", True)
    loc = SimpleNamespace(network="r2d2@official", localized=0, busy=False, checkpoints=[])
    rec = SimpleNamespace(frames=2)

    def make_query_player(k):
        query_players.append(SimpleNamespace(done=_Done(), k=k))
        return query_players[-1]

    def make_trainer():
        trainers.append(_Trainer())
        return trainers[-1]

    coord = Coordinator(node, ex, make_query_player, make_trainer, player, [SimpleNamespace(rendered=2)], gen, loc,
                        rec, 0, OnlineConfig(train_steps=1, checkpoint_every_steps=1))
    assert coord.state == "stream" and ex.added == query_players[:1] and node.period_s > 0
    node.tick()  # the player is done, every frame rendered and generated, round 0 (no query frames) over
    assert coord.state == "train" and gen.flushed and ex.added[-1] is trainers[0] and ex.removed == query_players[:1]
    node.tick()
    assert coord.state == "train" and not trainers[0].announced  # no step yet
    trainers[0].trainer.step = 1
    node.tick()  # train_steps reached: the final checkpoint is asked for
    assert trainers[0].announced[-1]["step"] == 1 and coord.state == "train"
    node.tick()
    assert coord.state == "swap" and coord.target["step"] == 1
    node.tick()
    assert coord.state == "swap"  # the localizer still runs the official network
    loc.network = "r2d2@" + "f" * 16
    node.tick()
    assert coord.state == "round" and len(query_players) == 2 and coord.rounds[-1]["step"] == 1
    node.tick()
    assert coord.done and coord.reason == "trained train_steps and localized with the final checkpoint"
    assert [e["event"] for e in coord.events] == [
        "query round start", "player done", "query round done", "stream done", "trainer start", "checkpoint",
        "localizer switched", "query round start", "query round done", "done"]
    assert [r["network"] for r in coord.rounds] == ["r2d2@official", "r2d2@" + "f" * 16]
