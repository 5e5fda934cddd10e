"""Soak: the online graph's nodes, each in its own process, under the sample replayed in a loop at the
fastest rate (issue 24 "Load and memory").

``bag_player`` replays bags/P1 and bags/P2 (image, camera_info, pose, domain) ``--loops`` times at
``rate 0`` with ``shift_stamps`` (every pass is new frames downstream); ``depth_renderer`` (one
process per place, the sample NeRFs in bags/nerf), ``correspondence_generator``, ``extractor_trainer``
(following the dataset; it trains only with ``--train``, which would take the CPU from the others),
``localizer`` (a SIFT reference map of P1_sunny's even frames, built first; query = P1_sunny) and
``live_view`` (a server on a free port, no client) run as console scripts with ``--ros-args``.
Every process has a kill timeout (SIGINT, then SIGTERM, then SIGKILL).

Measured: each process's RSS (``/proc/PID/status`` VmRSS, every 0.5 s) at warm-up (the player's
first pass done) and at the end — growth target ≤ max(5 %, 50 MB) —, and per node what it was sent
against what it processed (from its /diagnostics), so frames dropped under load are reported, never
silent. The table goes to stdout and ``--out`` (JSON).

Usage: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python bench/bench_soak.py [--loops 10] [--out soak.json]
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
PLACES = ("P1", "P2")
QUERY = "P1_sunny"
TOPICS = ["camera/image_raw", "camera/camera_info", "camera/pose", "domain"]


def rss_mb(pid: int) -> float | None:
    """Resident set size of ``pid`` in MB (None once it exited)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


def write_params(path: Path, params: dict) -> Path:
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}))
    return path


def build_query_map(out: Path) -> Path:
    """SIFT reference map of the query trajectory's even frames (truth poses), as the node tests do."""
    from icdc_ros.features.registry import build_extractor
    from icdc_ros.localization.reference_map import build_reference_map, save_map
    from icdc_ros.sfm.frames import load_trajectory

    bag = REPO / "bags" / QUERY[:2] / QUERY
    t = load_trajectory(bag)
    mt = t.subset(np.arange(0, len(t), 2))
    m, rec = build_reference_map(mt, mt.T_gt, build_extractor("sift", max_keypoints=1024), "sift")
    return save_map(out, m, rec, bags=[bag])


class Proc:
    """One node process: console script + --ros-args, log file, RSS samples."""

    def __init__(self, name: str, script: str, params: Path, logs: Path, env: dict):
        self.name = name
        self.log = open(logs / f"{name}.log", "w")
        self.p = subprocess.Popen([str(BIN / script), "--ros-args", "--params-file", str(params), "-r",
                                   f"__node:={name}"], stdout=self.log, stderr=subprocess.STDOUT, env=env)
        self.samples: list[tuple[float, float]] = []

    def sample(self, t: float) -> None:
        r = rss_mb(self.p.pid)
        if r is not None:
            self.samples.append((t, r))

    def stop(self, timeout_s: float = 15.0) -> int:
        """SIGINT (clean shutdown), then SIGTERM, then SIGKILL; returns the exit code."""
        for sig, wait in ((signal.SIGINT, timeout_s), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            if self.p.poll() is not None:
                break
            self.p.send_signal(sig)
            try:
                self.p.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        self.log.close()
        return self.p.returncode

    def rss_at(self, t: float) -> float | None:
        """Median RSS of the samples within 1.5 s after ``t`` (the first after it when none)."""
        near = [r for s, r in self.samples if t <= s <= t + 1.5] or [r for s, r in self.samples if s >= t][:1]
        return float(np.median(near)) if near else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--loops", type=int, default=10, help="passes over the sample (>= 10 for the soak)")
    ap.add_argument("--rate", type=float, default=0.0, help="player rate factor (0 = as fast as it can)")
    ap.add_argument("--render-scale", type=float, default=0.25)
    ap.add_argument("--train", action="store_true", help="let extractor_trainer train (takes the CPU)")
    ap.add_argument("--drain-s", type=float, default=10.0, help="time after the player ended before stopping")
    ap.add_argument("--timeout-s", type=float, default=600.0, help="kill everything after this long")
    ap.add_argument("--work", type=Path, default=None, help="working directory (default: a temporary one)")
    ap.add_argument("--out", type=Path, default=None, help="JSON result")
    args = ap.parse_args()

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    from icdc_ros.data.player import Player, PlayerConfig
    from icdc_ros.ros.qos import reliable_qos

    work = args.work or Path(tempfile.mkdtemp(prefix="icdc_soak_"))
    logs = work / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    domain = str(60 + os.getpid() % 40)  # a domain of its own: other ROS work on the machine is not disturbed
    env = {**os.environ, "ROS_DOMAIN_ID": domain, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "ICDC_TORCH_THREADS": "1", "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    os.environ["ROS_DOMAIN_ID"] = domain
    bags = [str(REPO / "bags" / p) for p in PLACES]
    plan = Player(PlayerConfig(bags=bags, topics=TOPICS))
    per_pass = plan.messages_per_pass
    trajs = sorted({b.path.name for b in plan.bags})
    frames_per_pass = {t: sum(c for topic, c in b.counts.items() if topic.endswith("/camera/pose"))
                       for b in plan.bags for t in [b.path.name]}
    print(f"{len(trajs)} trajectories, {per_pass} messages per pass, {args.loops} passes; work dir {work}", flush=True)
    t0 = time.monotonic()
    map_dir = build_query_map(work / "map")
    print(f"query map built in {time.monotonic() - t0:.1f} s", flush=True)

    P = {}
    for place in PLACES:
        P[f"depth_renderer_{place}"] = ("depth_renderer", {"nerf_dir": str(REPO / "bags" / "nerf" / place),
                                                            "render_scale": args.render_scale})
    P["correspondence_generator"] = ("correspondence_generator", {
        "trajectories": trajs, "output_dir": str(work / "pairs"), "flush_idle_s": 2.0, "diagnostics_period_s": 1.0})
    P["extractor_trainer"] = ("extractor_trainer", {
        "data_dirs": [str(work / "pairs")], "out_dir": str(work / "ckpt"), "init": "none", "device": "cpu",
        "min_pairs": 4 if args.train else 10 ** 9, "diagnostics_period_s": 1.0, "poll_period_s": 1.0})
    P["localizer"] = ("localizer", {"map_dir": str(map_dir), "trajectory": QUERY, "extractor": "sift",
                                    "max_keypoints": 1024, "k": 5, "follow_checkpoints": False})
    P["live_view"] = ("live_view", {"port": 0, "trajectories": trajs, "diagnostics_period_s": 1.0})
    # matched subscriptions to wait for: image, camera_info, pose (renderer, generator, live_view), domain
    # (generator), and the localizer's image + camera_info
    want_matched = len(trajs) * (3 * 3 + 1) + 2
    player_params = {"bags": bags, "rate": args.rate, "loop": True, "max_loops": args.loops, "shift_stamps": True,
                     "topics": TOPICS, "progress_period_s": 1.0, "start_delay_s": 1.0, "publish_clock": False,
                     "wait_for_subscribers": want_matched, "wait_timeout_s": 60.0}

    rclpy.init()
    mon = rclpy.create_node("soak_monitor")
    last: dict[str, dict] = {}  # node name → values of its newest status
    counts: dict[str, int] = {}  # node name → statuses received

    def on_diag(msg):
        for s in msg.status:
            name = s.name.lstrip("/")
            counts[name] = counts.get(name, 0) + 1
            last[name] = {**last.get(name, {}), **{kv.key: kv.value for kv in s.values}, "_message": s.message}
    mon.create_subscription(DiagnosticArray, "/diagnostics", on_diag, reliable_qos(500))
    ex = SingleThreadedExecutor()
    ex.add_node(mon)

    procs: dict[str, Proc] = {}
    stop = threading.Event()
    t_start = time.monotonic()

    def sampler():
        while not stop.is_set():
            t = time.monotonic() - t_start
            for p in list(procs.values()):
                p.sample(t)
            time.sleep(0.5)
    threading.Thread(target=sampler, daemon=True).start()
    deadline = t_start + args.timeout_s
    result: dict = {}
    try:
        for name, (script, params) in P.items():
            procs[name] = Proc(name, script, write_params(work / f"{name}.yaml", params), logs, env)
        image_topic = f"/{QUERY}/camera/image_raw"
        want_subs = 4  # renderer, generator, localizer, live_view
        while mon.count_subscribers(image_topic) < want_subs and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.2)
            if any(p.p.poll() is not None for p in procs.values()):
                raise RuntimeError(f"a node exited at start-up: see {logs}")
        t_ready = time.monotonic() - t_start
        print(f"nodes up in {t_ready:.1f} s; playing", flush=True)
        procs["bag_player"] = Proc("bag_player", "bag_player", write_params(work / "bag_player.yaml", player_params),
                                   logs, env)
        t_warm = None
        while procs["bag_player"].p.poll() is None and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.1)
            sent = int(last.get("bag_player", {}).get("messages_sent", 0))
            if t_warm is None and sent >= per_pass:
                t_warm = time.monotonic() - t_start
                print(f"warm-up (first pass) done at {t_warm:.1f} s", flush=True)
        t_played = time.monotonic() - t_start
        print(f"player ended at {t_played:.1f} s", flush=True)
        drain_end = time.monotonic() + args.drain_s
        while time.monotonic() < min(drain_end, deadline):
            ex.spin_once(timeout_sec=0.1)
        t_end = time.monotonic() - t_start
        codes = {}
        for name, p in procs.items():
            codes[name] = p.stop()
        for _ in range(20):
            ex.spin_once(timeout_sec=0.05)
        result = summarise(procs, last, counts, codes, t_warm or t_ready, t_end, args, per_pass, frames_per_pass,
                           trajs, t_played - t_ready)
    finally:
        stop.set()
        for p in procs.values():
            if p.p.poll() is None:
                p.stop(5.0)
        mon.destroy_node()
        rclpy.shutdown()
    print_table(result)
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))
    return 0 if result.get("all_within_target") else 1


def summarise(procs, last, counts, codes, t_warm, t_end, args, per_pass, frames_per_pass, trajs, play_s) -> dict:
    loops = args.loops
    frames = {t: n * loops for t, n in frames_per_pass.items()}
    v = {name: last.get(name, {}) for name in procs}
    p_sent = int(v["bag_player"].get("messages_sent", 0))
    rendered = {n: int(v[n].get("frames_rendered", 0)) for n in procs if n.startswith("depth_renderer")}
    served = {n: sorted(t for t in trajs if t.startswith(n.rsplit("_", 1)[1])) for n in rendered}
    gen_in = int(v["correspondence_generator"].get("frames", 0))
    loc_n = int(v["localizer"].get("localized", 0))
    rows = []
    for name, p in procs.items():
        warm, end = p.rss_at(t_warm), (p.samples[-1][1] if p.samples else None)
        peak = max((r for _, r in p.samples), default=None)
        growth = None if warm is None or end is None else end - warm
        target = None if warm is None else max(0.05 * warm, 50.0)
        if name == "bag_player":
            sent_to, processed = per_pass * loops, p_sent
        elif name in rendered:
            sent_to, processed = sum(frames[t] for t in served[name]), rendered[name]
        elif name == "correspondence_generator":
            sent_to, processed = sum(rendered.values()), gen_in
        elif name == "localizer":
            sent_to, processed = frames.get(QUERY, 0), loc_n
        elif name == "live_view":
            sent_to, processed = None, int(v[name].get("sent", 0)) + int(v[name].get("skipped", 0))
        else:
            sent_to, processed = None, int(v[name].get("pairs_known", 0))
        faults = {k[6:]: int(x) for k, x in v[name].items() if k.startswith("fault_")}
        rows.append({"node": name, "rss_warm_mb": warm, "rss_end_mb": end, "rss_peak_mb": peak, "growth_mb": growth,
                     "target_mb": target, "within": growth is not None and growth <= target,
                     "sent_to_it": sent_to, "processed": processed,
                     "dropped": None if sent_to is None else sent_to - processed, "faults": faults,
                     "statuses": counts.get(name, 0), "exit_code": codes.get(name)})
    return {"loops": loops, "rate": args.rate, "render_scale": args.render_scale, "messages_per_pass": per_pass,
            "play_s": play_s, "t_warm_s": t_warm, "t_end_s": t_end, "rows": rows,
            "all_within_target": all(r["within"] for r in rows)}


def print_table(result: dict) -> None:
    if not result:
        return
    print(f"\n{result['loops']} passes, {result['messages_per_pass']} messages per pass, played in "
          f"{result['play_s']:.1f} s; warm-up at {result['t_warm_s']:.1f} s, end at {result['t_end_s']:.1f} s")
    print("| node | RSS warm-up MB | RSS end MB | peak MB | growth MB | target MB | ok | sent to it | processed | "
          "dropped | faults |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    f = lambda x: "—" if x is None else (f"{x:.1f}" if isinstance(x, float) else str(x))  # noqa: E731
    for r in result["rows"]:
        print(f"| {r['node']} | {f(r['rss_warm_mb'])} | {f(r['rss_end_mb'])} | {f(r['rss_peak_mb'])} | "
              f"{f(r['growth_mb'])} | {f(r['target_mb'])} | {'yes' if r['within'] else 'NO'} | {f(r['sent_to_it'])} | "
              f"{f(r['processed'])} | {f(r['dropped'])} | {json.dumps(r['faults']) if r['faults'] else '—'} |")


if __name__ == "__main__":
    sys.exit(main())
