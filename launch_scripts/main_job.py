#!/usr/bin/env python3
"""The main job (`make demo`): replay the sample bags through the ROS 2 graph in one process and
write a report under ``runs/<name>/`` (linked as ``runs/latest``).

What runs today (it grows with the pipeline issues):
1. every bag under ``--bags`` is summarised offline (frames, distance, GNSS-anchor share, domain
   labels, error of ``camera/pose`` against the truth for synthetic bags);
2. the ``bag_player`` node replays all bags as fast as its subscribers keep up, in one
   executor with a monitor node that subscribes to every image, camera_info and pose
   topic and checks that each message arrives, in stamp order;
3. ``report.md``, ``report.json`` and ``overview.png`` (trajectories per place, a frame per domain).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from icdc_ros.data.player import find_bags
from icdc_ros.data.summary import plot_overview, summaries_to_json, summarize_bag  # noqa: E402
from icdc_ros.utils import atomic_write_text, cpu_model, logger, setup_logging  # noqa: E402


def replay(bags: list[Path]) -> dict:
    """Replay ``bags`` through the bag_player node (as fast as the subscriber keeps up) to an
    in-process monitor; returns counts and rates."""
    from launch_scripts.play_sample import play_and_monitor

    return play_and_monitor(bags, rate=0.0, params_file=REPO / "config" / "bag_player.yaml")


def git_commit() -> str:
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                              timeout=10).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def write_report(run_dir: Path, report: dict) -> None:
    s = report["bags"]
    lines = [
        f"# icdc_ros main job — {report['name']}", "",
        f"Run {report['started_utc']} on {report['machine']}, commit `{report['commit']}`, "
        f"{report['elapsed_s']:.1f} s end to end.", "",
        "## What ran", "",
        "Offline summary of every bag, then the `bag_player` node replaying all bags (as fast as the "
        "subscriber keeps up) to an in-process monitor node in one executor (the player's `executor` "
        "parameter, `config/bag_player.yaml`). The later stages "
        "of the paper's pipeline (map refinement, NeRF depth, correspondences, training, benchmarks) are "
        "not built yet; this report grows with them.", "",
        "## Trajectories", "",
        "| bag | trajectory | domain | frames | stereo | duration s | distance m | GNSS anchors | pose err median / max m |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for b in s:
        d = b["domain"]
        dom = " / ".join(str(d[k]) for k in ("domain", "season", "daytime", "weather") if k in d) or "—"
        if d.get("extra_objects"):
            dom += " (+" + ", ".join(d["extra_objects"]) + ")"
        anchors = f"{100 * b['anchor_fraction']:.0f} %" if b["anchor_fraction"] is not None else "—"
        err = (f"{b['pose_error_median_m']:.2f} / {b['pose_error_max_m']:.2f}"
               if b["pose_error_median_m"] is not None else "—")
        lines.append(f"| {Path(b['bag']).name} | {b['trajectory']} | {dom} | {b['frames']} | {b['stereo']} | "
                     f"{b['duration_s']:.1f} | {b['distance_m']:.1f} | {anchors} | {err} |")
    r = report.get("replay")
    lines += ["", "## Replay", ""]
    if r:
        lines += [
            f"{r['received']} of {r['expected']} messages received ({r['missing']} missing, "
            f"{r['out_of_order']} out of stamp order) in {r['wall_s']:.2f} s: {r['msgs_per_s']:.0f} msgs/s, "
            f"{r['images_per_s']:.0f} images/s.",
        ]
    else:
        lines.append("Replay not run: " + report.get("replay_error", "unknown reason"))
    lines += ["", "![overview](overview.png)", "",
              "The pose error column is `camera/pose` (GNSS anchors + VIO placed around them) against the "
              "synthetic truth: what map refinement will have to fix."]
    atomic_write_text(run_dir / "report.md", "\n".join(lines) + "\n")
    atomic_write_text(run_dir / "report.json", json.dumps(report, indent=2) + "\n")


def machine() -> str:
    return f"{cpu_model()}, {os.cpu_count()} cores"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bags", type=Path, default=REPO / "bags", help="bag directory (searched recursively)")
    ap.add_argument("--runs", type=Path, default=REPO / "runs", help="where run directories go")
    ap.add_argument("--name", default=None, help="run name (default main_<UTC time>)")
    args = ap.parse_args(argv)
    setup_logging()
    t0 = time.time()
    started = datetime.now(timezone.utc)
    name = args.name or f"main_{started.strftime('%Y%m%d_%H%M%S')}"
    bags, errors = find_bags([args.bags])
    for e in errors:
        logger.error("%s", e)
    if not bags:
        logger.error("no bags under %s (regenerate the sample with `make sample`)", args.bags)
        return 2
    run_dir = args.runs / name
    if run_dir.exists():
        logger.error("run directory %s exists: choose another --name (reports are never overwritten)", run_dir)
        return 2
    run_dir.mkdir(parents=True)
    logger.info("main job %s: %d bags under %s", name, len(bags), args.bags)
    summaries, arrays = zip(*(summarize_bag(b) for b in bags))
    plot_overview(list(summaries), list(arrays), run_dir / "overview.png")
    report = {"name": name, "started_utc": started.isoformat(timespec="seconds"), "commit": git_commit(),
              "machine": machine(), "bags": summaries_to_json(list(summaries))}
    try:
        report["replay"] = replay(bags)
    except Exception as exc:  # the report says why instead of dying without one
        logger.exception("replay failed")
        report["replay_error"] = f"{type(exc).__name__}: {exc}"
    report["elapsed_s"] = time.time() - t0
    write_report(run_dir, report)
    latest = args.runs / "latest"
    tmp_link = args.runs / f".latest-{os.getpid()}"
    tmp_link.symlink_to(name)
    os.replace(tmp_link, latest)
    logger.info("report: %s", run_dir / "report.md")
    ok = "replay" in report and report["replay"]["missing"] == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
