"""The online graph's state machine: stream → train ⇄ (swap → round) → done.

It drives duck-typed objects handed in by the node wiring (``icdc_ros.nodes.online_graph``): a node with
``create_timer``, an executor with ``add_node``/``remove_node``, the player, renderers, generator,
localizer and recorder nodes, and factories of the query players and the trainer; it imports no ROS.
"""
from __future__ import annotations

import time

from icdc_ros.pipeline.config import OnlineConfig
from icdc_ros.utils import logger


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
        self.rounds.append({"round": k, "network": self.loc.network, "step": step, "start_results": self.loc.localized,
                            "t_start": time.monotonic()})
        self.event("query round start", round=k, network=self.loc.network, step=step)

    def _round_done(self) -> bool:
        r, qp = self.rounds[-1], self.query_players[-1]
        got = self.loc.localized - r["start_results"]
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
        if not self.player.done.done():
            return
        rendered = sum(r.rendered for r in self.renderers)
        # the frames the player published with a pose (not the recorder's count: at the player's end the last
        # frames may still wait in the subscribers' queues, and a stream ended on those counts loses them)
        published = sum(n for t, n in self.player.sent_by_topic.items() if t.endswith("/camera/image_raw"))
        posed = published - self.player.player.poses_missing if self.player.player else 0
        if "player done" not in [e["event"] for e in self.events]:
            self.event("player done", frames=self.rec.frames, messages=self.player.sent)
        key = ("stream", rendered, self.gen.frames_in, self.loc.localized)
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
