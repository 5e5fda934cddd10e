#!/usr/bin/env python3
"""What the live view costs the main job: `make demo` without and with `--view`, back to back on one machine,
the second with a Foxglove WebSocket client connected for the whole online graph and subscribed to every
channel as it is advertised (someone watching), each run in its own ROS domain.

    .venv/bin/python bench/bench_view_main_job.py [--bags bags] [--runs /tmp/view_bench] [--out bench/RESULTS_view.md]

Appends a section to ``--out`` (the main job's wall time and its online-graph stage, both runs, the ratio, the
messages the client received per channel kind). Needs the official R2D2 weights ($ICDC_R2D2_WEIGHTS).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

from icdc_ros.utils import cpu_model
from icdc_ros.view.client import FoxgloveClient

REPO = Path(__file__).resolve().parents[1]


def watch(url: str, stop: threading.Event, counts: dict) -> None:
    """Connect as soon as the server is up, subscribe to every channel as it appears, count messages."""
    client = None
    while not stop.is_set() and client is None:
        try:
            client = FoxgloveClient(url, timeout_s=2.0)
        except Exception:  # not up yet (refused, or the handshake timed out)
            time.sleep(0.5)
    if client is None:
        return
    client.subscribe_all()  # and every channel advertised later
    try:
        while not stop.is_set():
            try:
                client.poll(0.5)
            except Exception:  # the server closed when the graph ended
                break
    finally:
        counts.update({t: len(v) for t, v in client.received.items()})
        client.close()


def run_job(bags: Path, runs: Path, name: str, domain: int, view: bool, port: int) -> dict:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    cmd = [sys.executable, str(REPO / "launch_scripts" / "main_job.py"), "--bags", str(bags), "--runs", str(runs),
           "--name", name] + (["--view", "--view-port", str(port)] if view else [])
    stop, counts = threading.Event(), {}
    watcher = threading.Thread(target=watch, args=(f"ws://127.0.0.1:{port}", stop, counts), daemon=True)
    if view:
        watcher.start()
    t0 = time.monotonic()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=3600)
    wall = time.monotonic() - t0
    stop.set()
    if view:
        watcher.join(10)
    if proc.returncode != 0:
        raise SystemExit(f"{name}: exit {proc.returncode}\n{proc.stderr[-3000:]}")
    rep = json.loads((runs / name / "report.json").read_text())
    return {"wall_s": wall, "elapsed_s": rep["elapsed_s"], "online_graph_s": rep["timings_s"]["online_graph_s"],
            "received": counts}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bags", type=Path, default=REPO / "bags")
    ap.add_argument("--runs", type=Path, default=Path("/tmp/icdc_view_bench"))
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "RESULTS_view.md")
    ap.add_argument("--port", type=int, default=8765)
    args = ap.parse_args()
    args.runs.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d_%H%M%S")
    off = run_job(args.bags, args.runs, f"noview_{stamp}", 103, False, args.port)
    on = run_job(args.bags, args.runs, f"view_{stamp}", 104, True, args.port)
    kinds: dict[str, int] = {}
    for topic, n in on["received"].items():
        kind = topic.rsplit("/", 1)[-1] if topic.count("/") > 1 else topic
        kinds[kind] = kinds.get(kind, 0) + n
    lines = [
        "", "## The live view's cost on the main job (bench/bench_view_main_job.py)", "",
        f"Command: `.venv/bin/python bench/bench_view_main_job.py`; {cpu_model()}, {os.cpu_count()} cores, idle; "
        f"{datetime.now(timezone.utc).date()}. `make demo` without, then with `--view` and a Foxglove WebSocket client "
        "(icdc_ros/view/client.py) subscribed to every channel for the whole run, back to back, each in its own ROS domain.",
        "", "| run | main job (s) | online graph (s) |", "|---|---|---|",
        f"| without the view | {off['elapsed_s']:.0f} | {off['online_graph_s']:.0f} |",
        f"| with the view and a client | {on['elapsed_s']:.0f} | {on['online_graph_s']:.0f} |",
        f"| ratio | {on['elapsed_s'] / off['elapsed_s']:.3f} | {on['online_graph_s'] / off['online_graph_s']:.3f} |", "",
        f"The client received {sum(on['received'].values())} messages on {len(on['received'])} channels "
        f"({', '.join(f'{k}: {v}' for k, v in sorted(kinds.items()))}).", ""]
    with open(args.out, "a", encoding="utf-8") as f:
        f.write("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
