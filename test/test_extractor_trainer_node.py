"""extractor_trainer node in-process: follows a dataset as it fills, trains online, announces latched
checkpoints on /extractor/checkpoint and progress on /diagnostics."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
import torch

from icdc_ros.correspondence.dataset import write_frame, write_pair
from icdc_ros.features.dataset import identity_matches

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from icdc_ros.nodes.extractor_trainer import PARAMS, ExtractorTrainerNode  # noqa: E402
from icdc_ros.ros.node_base import load_parameter_file, make_executor, spin_until  # noqa: E402
from icdc_ros.ros.qos import latched_qos, reliable_qos  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.timeout(180, method="thread"), pytest.mark.usefixtures("one_torch_thread")]



def add_pairs(data: Path, start: int, n: int) -> list[dict]:
    from test_augment import smooth_image
    out = []
    for k in range(start, start + n):
        frame = f"T/cam0/{k}"
        write_frame(data, frame, smooth_image(k), torch.eye(3).numpy(), torch.eye(4).numpy())
        out.append(write_pair(data, frame, frame, identity_matches(120, 160, 4), intra=True, source="homography"))
    return out


def test_config_file_lists_every_parameter():
    params = {p.name for p in load_parameter_file(REPO / "config" / "extractor_trainer.yaml", "extractor_trainer")}
    assert params == set(PARAMS)


def test_node_trains_online_and_announces_checkpoints(tmp_path):
    data, out = tmp_path / "data", tmp_path / "ckpt"
    data.mkdir()
    rclpy.init()
    try:
        params = dict(data_dirs=[str(data)], out_dir=str(out), extractor="silk", silk_width=0.25, crop=32, batch=1,
                      min_pairs=3, checkpoint_every_steps=3, max_steps=9, held_out_fraction=0.05, poll_period_s=30.0,
                      val_every_steps=9,
                      diagnostics_period_s=0.3, replay_size=4, device="cpu")
        node = ExtractorTrainerNode(parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
        probe = rclpy.create_node("probe")
        ckpts, diags = [], []
        probe.create_subscription(String, "/extractor/checkpoint", lambda m: ckpts.append(json.loads(m.data)), latched_qos())
        probe.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diags.extend(
            s for s in m.status if s.name.endswith("extractor_trainer")), reliable_qos(50))
        pub = probe.create_publisher(String, "/correspondences/pairs", reliable_qos(10))
        ex = make_executor("single")
        ex.add_node(node)
        ex.add_node(probe)
        spin_until(ex, lambda: bool(diags), 10)
        assert node.trainer.step == 0 and "waiting" in diags[-1].message  # nothing to train on yet
        entries = add_pairs(data, 0, 2)
        for e in entries:  # the generator announces each new pair (manifest polling is slow here)
            pub.publish(String(data=json.dumps({**e, "data_dir": str(data)})))
        spin_until(ex, lambda: len(node.dataset) == 2, 10)
        assert node.trainer.pool == [1] and node.trainer.val_indices == [0]  # pair 0 is held out (id hash)
        assert node.trainer.step == 0  # min_pairs = 3 not reached
        for e in add_pairs(data, 2, 4):
            pub.publish(String(data=json.dumps(e)))
        assert spin_until(ex, lambda: len(ckpts) >= 3, 150), (node.trainer.step, node.errors)
        # bounded replay buffer: the newest 4 of 6 pairs, less the held-out pair 4
        assert node.trainer.pool == [2, 3, 5] and node.trainer.val_indices == [0, 4]
        assert [c["step"] for c in ckpts[:3]] == [3, 6, 9]
        (s0, v0), (s9, v9) = node.trainer.history
        assert (s0, s9) == (0, 9) and v9 < v0  # online training lowered the held-out loss
        last = ckpts[-1]
        assert Path(last["path"]) == (out / "latest.pt").resolve()
        assert hashlib.sha256(Path(last["path"]).read_bytes()).hexdigest() == last["sha256"]
        assert torch.load(last["path"], weights_only=True)["step"] == 9
        spin_until(ex, lambda: any(dict((kv.key, kv.value) for kv in d.values).get("step") == "9" for d in diags), 5)
        values = dict((kv.key, kv.value) for kv in diags[-1].values)
        assert values["step"] == "9" and values["steps_trained"] == "9" and values["checkpoints"] == "3"
        # a late subscriber still gets the latest checkpoint (latched)
        late = []
        probe.create_subscription(String, "/extractor/checkpoint", lambda m: late.append(json.loads(m.data)), latched_qos())
        assert spin_until(ex, lambda: bool(late), 5) and late[0]["step"] == 9
        ex.shutdown()
        node.destroy_node()
        probe.destroy_node()
    finally:
        rclpy.shutdown()
