"""The online graph's result: per-stage counts, times and losses read off the state machine and the nodes."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from icdc_ros.pipeline.coordinator import Coordinator


def median(x) -> float | None:
    """The median of ``x`` as a float, None when empty."""
    return float(np.median(x)) if len(x) else None


def jsonable(x):
    """``json.dumps`` default for the result's numpy scalars, arrays and paths."""
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON-able: {type(x)}")


def collect(coord: Coordinator, finished: bool, wall: float, trajs, rec, renderers, gen, loc, player, q_traj, n_query) -> dict:
    """The result of a graph run (JSON-able but for ``localization._results`` and ``_depth``, which the
    reports consume)."""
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
        "depth": {"rendered": sum(r.rendered for r in renderers), "latency_ms_median": median(lat),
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
