"""``extractor_trainer`` node: trains an extractor online as the correspondence generator fills its
dataset; twin of ``icdc train-extractor`` (the same ``icdc_ros.features.train.Trainer``).

* follows ``data_dirs``' manifests (docs/design.md §5): polled every ``poll_period_s`` and at once on each
  ``correspondences/pairs`` announcement (std_msgs/String JSON; a ``data_dir`` key adds that dataset);
* trains on a bounded replay buffer: the newest ``replay_size`` training pairs (held-out pairs never
  train; they give the held-out loss);
* one training step per timer callback (``train_period_s``), once ``min_pairs`` pairs are known;
* every ``checkpoint_every_steps`` steps writes ``out_dir/latest.pt`` atomically and announces it on
  ``extractor/checkpoint`` (std_msgs/String JSON ``{path, step, sha256}``, latched) so the localizer
  can switch; progress and skip counters on ``/diagnostics``. Topic names are relative to the node's
  namespace (``/correspondences/pairs``, ``/extractor/checkpoint`` at the root); announcements are
  reliable both ways (not a sensor stream: a lost one would lose a ``data_dir``).
* the schedule (``min_pairs``, ``max_steps``, checkpoint / validation / timer periods, pausing) can be
  changed at run time; what shapes the network, the optimiser or the data is read-only.
* an announcement that is no JSON object, or names a ``data_dir`` that cannot be read, is a
  ``bad_announcement`` fault (counted on /diagnostics, logged rate-limited); training goes on.
"""
from __future__ import annotations

import json
from collections import deque
from pathlib import Path

from rclpy.node import Node
from std_msgs.msg import String

from icdc_ros.features.dataset import CorrespondenceDataset
from icdc_ros.features.train import EXTRACTORS, PRECISIONS, TrainConfig, Trainer
from icdc_ros.ros.node_base import (ERROR, OK, WARN, Diagnostics, Param, Recent, above, at_least, declare_parameters,
                                    one_of, run_node, set_timer_period)
from icdc_ros.ros.qos import latched_qos, reliable_qos
from icdc_ros.utils import InputError

NODE_NAME = "extractor_trainer"
PARAMS = {
    "data_dirs": Param([], "correspondence dataset directories (docs/design.md §5) to follow", read_only=True),
    "out_dir": Param("checkpoints/extractor", "checkpoint directory (latest.pt = newest complete checkpoint)", read_only=True),
    "extractor": Param("r2d2", f"network to train: {' | '.join(EXTRACTORS)}", read_only=True, check=one_of(*EXTRACTORS)),
    "init": Param("", "initial weights; empty = R2D2's official weights / SiLK from scratch; 'none' = random", read_only=True),
    "resume": Param(True, "continue from out_dir/latest.pt when it exists (else start afresh, replacing it)", read_only=True),
    "replay_size": Param(2000, "replay buffer: the newest this many training pairs are sampled", read_only=True, check=at_least(1)),
    "min_pairs": Param(4, "start training once this many training pairs are known", check=at_least(0)),
    "max_steps": Param(0, "stop training after this many steps (0 = never)", check=at_least(0)),
    "checkpoint_every_steps": Param(50, "write and announce a checkpoint every this many steps", check=at_least(1)),
    "pause_after_checkpoint": Param(False, "stop stepping after each checkpoint until ``paused`` is set False again "
                                           "(a launch script localizes with the checkpoint first)"),
    "train_period_s": Param(0.0, "pause between training steps (one step per timer callback)", check=at_least(0.0)),
    "poll_period_s": Param(2.0, "period of re-reading the manifests", check=above(0.0)),
    "diagnostics_period_s": Param(5.0, "period of the /diagnostics status", check=above(0.0)),
    "batch": Param(0, "pairs per step (0 = the device default, train.DEVICE_DEFAULTS)", read_only=True),
    "crop": Param(0, "crop side in pixels (0 = the device default)", read_only=True),
    "lr": Param(1e-4, "Adam learning rate (naver/r2d2)", read_only=True),
    "seed": Param(0, "seed of sampling, augmentation and random initialisation", read_only=True),
    "held_out_fraction": Param(0.1, "fraction of pairs held out (by pair id hash) for the held-out loss", read_only=True),
    "val_every_steps": Param(50, "held-out loss every this many steps", check=at_least(1)),
    "precision": Param("auto", f"{' | '.join(PRECISIONS)} (auto = bf16 only where native)", read_only=True, check=one_of(*PRECISIONS)),
    "device": Param("", "cpu | cuda (empty = cuda when present)", read_only=True),
    "mchan": Param(4, "R2D2 width without init weights (official 4)", read_only=True),
    "silk_width": Param(0.0, "SiLK width multiplier (0 = the device default: CPU 0.5, CUDA 1)", read_only=True),
    "freeze_layers": Param(0, "R2D2: freeze the first K trunk convs", read_only=True),
    "cross_peaky": Param(False, "keep L_peaky on cross-domain pairs (main-text reading)", read_only=True),
    "cross_reliability_grad": Param(False, "let the reliability learn from cross-domain pairs", read_only=True),
    "pairs_topic": Param("correspondences/pairs", "announcements of new dataset entries (std_msgs/String JSON)", read_only=True),
    "checkpoint_topic": Param("extractor/checkpoint", "checkpoint announcements (latched std_msgs/String JSON)", read_only=True),
}
MAX_ERRORS = 100  # error texts kept (the newest)
BAD_ANNOUNCEMENT = "bad_announcement"


def config_from_params(p: dict) -> TrainConfig:
    return TrainConfig(extractor=p["extractor"], init=p["init"] or None, steps=10 ** 12, batch=int(p["batch"]) or None,
                       crop=int(p["crop"]) or None, lr=float(p["lr"]), seed=int(p["seed"]),
                       held_out_fraction=float(p["held_out_fraction"]), precision=p["precision"],
                       device=p["device"] or None, mchan=int(p["mchan"]), silk_width=float(p["silk_width"]) or None,
                       freeze_layers=int(p["freeze_layers"]), cross_peaky=bool(p["cross_peaky"]),
                       cross_reliability_grad=bool(p["cross_reliability_grad"]))


class ExtractorTrainerNode(Node):
    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self.diagnostics = Diagnostics(self)
        self.p = declare_parameters(self, PARAMS, self._on_parameters, self.diagnostics)
        self.errors: Recent = Recent(MAX_ERRORS)
        self.announced: list[dict] = []
        self.last_loss: float | None = None
        self.val_loss: float | None = None
        self.replay: deque[int] = deque(maxlen=max(int(self.p["replay_size"]), 1))
        self.trainer: Trainer | None = None
        self.paused = False  # True: no training step (a launch script serialises CPU work around checkpoints)
        try:
            self.dataset = CorrespondenceDataset(self.p["data_dirs"], require=False)
            out = Path(self.p["out_dir"])
            self.trainer = Trainer(config_from_params(self.p), out, self.dataset, resume=bool(self.p["resume"]),
                                   overwrite=not self.p["resume"])
        except InputError as exc:
            self.errors.append(str(exc))
            self.get_logger().error(str(exc))
        self.ckpt_pub = self.create_publisher(String, self.p["checkpoint_topic"], latched_qos())
        self.create_subscription(String, self.p["pairs_topic"], self._on_pairs, reliable_qos(100))
        self._poll_timer = self.create_timer(max(float(self.p["poll_period_s"]), 0.05), self._poll)
        self._train_timer = self.create_timer(max(float(self.p["train_period_s"]), 0.0), self._train)
        self._diag_timer = self.create_timer(max(float(self.p["diagnostics_period_s"]), 0.1), self._report)
        self._poll()

    def _on_parameters(self, changed: dict) -> None:
        for name, timer in (("poll_period_s", self._poll_timer), ("train_period_s", self._train_timer),
                            ("diagnostics_period_s", self._diag_timer)):
            if name in changed:
                set_timer_period(timer, float(changed[name]))
        if "max_steps" in changed and self._train_timer.is_canceled():  # a higher limit trains on
            self._train_timer.reset()

    def _on_pairs(self, msg: String) -> None:
        try:
            entry = json.loads(msg.data)
            if not isinstance(entry, dict):
                raise ValueError("not a JSON object")
            if entry.get("data_dir") and self.trainer is not None:
                self.dataset.add_dir(entry["data_dir"])
        except (ValueError, InputError, OSError) as exc:
            self.errors.append(f"unreadable {self.p['pairs_topic']} message {msg.data[:80]!r}: {exc}")
            self.diagnostics.fault(BAD_ANNOUNCEMENT, self.errors[-1])
            return
        self._poll()

    def _poll(self) -> None:
        if self.trainer is None:
            return
        new = self.dataset.refresh()
        if new:
            self.replay.extend(new)  # the trainer drops held-out pairs from the pool
            self.trainer.set_pool(list(self.replay))

    def _train(self) -> None:
        t = self.trainer
        if t is None or self.paused or len(t.pool) < int(self.p["min_pairs"]):
            return
        if int(self.p["max_steps"]) and t.step >= int(self.p["max_steps"]):
            self._train_timer.cancel()
            return
        if t.step == 0 and not t.history:  # the reference: held-out loss of the initial weights
            self.val_loss = t.validate()
        res = t.train_step(t.sample_batch(t.step + 1))
        if res:
            self.last_loss = res["loss"]
        if t.step % max(int(self.p["val_every_steps"]), 1) == 0:
            self.val_loss = t.validate()
        if t.step % max(int(self.p["checkpoint_every_steps"]), 1) == 0:
            self.checkpoint()

    def checkpoint(self) -> dict | None:
        """Write the checkpoint now and announce it on the checkpoint topic."""
        if self.trainer is None:
            return None
        info = self.trainer.save_checkpoint()
        msg = dict(path=info["path"], step=info["step"], sha256=info["sha256"], extractor=self.trainer.cfg.extractor)
        self.ckpt_pub.publish(String(data=json.dumps(msg)))
        self.announced.append(msg)
        self.paused = self.paused or bool(self.p["pause_after_checkpoint"])
        self.get_logger().info(f"checkpoint step {info['step']}: {info['path']}")
        return msg

    def _report(self) -> None:
        t = self.trainer
        values = {"pairs_known": len(self.dataset.entries) if t else 0, "train_pool": len(t.pool) if t else 0,
                  "held_out": len(t.val_indices) if t else 0, "step": t.step if t else 0,
                  "loss": self.last_loss, "held_out_loss": self.val_loss,
                  "checkpoints": len(self.announced), **(dict(t.counters) if t else {}),
                  **({f"skipped_{k}": v for k, v in self.dataset.skipped.items()} if t else {})}
        skipped = sum(values[k] for k in values if k.startswith(("skipped_", "batches_", "pairs_t", "pairs_u")))
        level = ERROR if t is None else WARN if self.errors or skipped else OK
        msg = "; ".join(self.errors[-2:]) or ("training" if t and t.pool else "waiting for correspondences")
        self.diagnostics.publish(level, msg, values)


def main(args=None) -> None:
    """``ros2 run icdc_ros extractor_trainer --ros-args --params-file config/extractor_trainer.yaml``."""
    run_node(ExtractorTrainerNode, args, default_executor="single", on_exit=_final_checkpoint)


def _final_checkpoint(node: "ExtractorTrainerNode") -> None:
    if node.trainer is not None and node.trainer.step:
        node.checkpoint()

if __name__ == "__main__":
    main()
