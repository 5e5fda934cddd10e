"""Cost per frame of the live view's image + depth publish (``LiveView.image`` + ``LiveView.depth``:
RawImage of the camera frame, depth colour-mapped to an RGB RawImage) at 200×100 and 800×400.

Cases, per size: ``no client`` (server up, nobody subscribed: the view skips the work), ``1 client``
(a Foxglove WebSocket client in another process, subscribed to every channel, draining what arrives),
and ``record`` (MCAP recording only, no server). Each case publishes ``--frames`` frames after a
warm-up; the time is the median per frame. For the client case the client reports how many messages
it received after the view closed (the server drops the oldest messages of a client that lags).

Usage: .venv/bin/python bench/bench_view.py [--frames 300] [--out bench/RESULTS_view.md]
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from icdc_ros.utils import cpu_model
from icdc_ros.view import LiveView

SIZES = ((200, 100), (800, 400))
CLIENT = """
import json, sys
from icdc_ros.view.client import FoxgloveClient
c = FoxgloveClient(sys.argv[1])
c.subscribe_all()
print("subscribed", flush=True)
try:
    while True:
        c.poll(1.0)
except Exception:
    pass
print(json.dumps({"received": sum(len(v) for v in c.received.values()),
                  "bytes": sum(len(m.payload) for v in c.received.values() for m in v)}), flush=True)
"""


def frames(w: int, h: int, n: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Camera-like frames: a textured gradient (mono8) and a smooth depth ramp with noise, sky NaN."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    images, depths = [], []
    for k in range(min(n, 8)):
        tex = rng.integers(0, 64, (h, w), dtype=np.uint8)
        images.append((tex + ((xx + 7 * k) % w / w * 190).astype(np.uint8)).astype(np.uint8))
        d = 2.0 + 45.0 * (1 - yy / h) + 3.0 * np.sin((xx + 5 * k) / 25.0) + rng.normal(0, 0.05, (h, w))
        d = d.astype(np.float32)
        d[: h // 10] = np.nan  # sky
        depths.append(d)
    return images, depths


def publish(view: LiveView, images, depths, n: int, stamp0: int) -> list[float]:
    times = []
    for k in range(n):
        t0 = time.perf_counter()
        view.image("bench", stamp0 + k, images[k % len(images)])
        view.depth("bench", stamp0 + k, depths[k % len(depths)])
        times.append(time.perf_counter() - t0)
    return times


def run_case(case: str, w: int, h: int, n: int, tmp: Path) -> dict:
    images, depths = frames(w, h, n)
    record = tmp / f"{case.replace(' ', '_')}_{w}x{h}.mcap" if case == "record" else None
    view = LiveView(port=None if case == "record" else 0, record=record, overwrite=True)
    child = None
    delivered = ""
    try:
        publish(view, images, depths, 1, 0)  # creates the channels
        if case == "1 client":
            child = subprocess.Popen([sys.executable, "-c", CLIENT, view.url], stdout=subprocess.PIPE, text=True)
            assert child.stdout.readline().strip() == "subscribed"
            deadline = time.monotonic() + 20
            while view.stats()["sent"].get("/bench/camera/image_raw", 0) < 3 and time.monotonic() < deadline:
                publish(view, images, depths, 1, 1)  # until the server applies the subscription
                time.sleep(0.05)
            assert view.stats()["sent"].get("/bench/camera/image_raw", 0) >= 3, "the client never subscribed"
        publish(view, images, depths, 10, 10)  # warm-up
        before = sum(view.stats()["sent"].values())
        times = publish(view, images, depths, n, 1000)
        sent = sum(view.stats()["sent"].values()) - before
    finally:
        if child is not None:
            time.sleep(1.0)  # let the client drain its queue before the server stops
        view.close()
        if child is not None:
            out = child.communicate(timeout=30)[0].strip().splitlines()
            got = json.loads(out[-1])
            delivered = f"{got['received']} msgs, {got['bytes'] / 1e6:.1f} MB"
    return {"case": case, "size": f"{w}×{h}", "ms": 1e3 * statistics.median(times),
            "p90": 1e3 * float(np.percentile(times, 90)), "sent": sent, "delivered": delivered,
            "mcap_mb": record.stat().st_size / 1e6 if record else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "RESULTS_view.md")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for w, h in SIZES:
            for case in ("no client", "1 client", "record"):
                r = run_case(case, w, h, args.frames, Path(tmp))
                rows.append(r)
                print(r, flush=True)
    lines = ["# Live view: cost per frame of image + depth publish", "",
             f"Command: `.venv/bin/python bench/bench_view.py --frames {args.frames}`  ",
             f"CPU: {cpu_model()} ({len([1 for l in open('/proc/cpuinfo') if l.startswith('processor')])} logical "
             f"cores, shared with other jobs)  ",
             f"Date: {datetime.date.today().isoformat()}; foxglove-sdk 0.30.3; load average at the end "
             f"{os.getloadavg()[0]:.1f} (other jobs running: absolute times are pessimistic)", "",
             "Per frame: `LiveView.image` (mono8 RawImage) + `LiveView.depth` (float32 depth → turbo RGB RawImage, "
             "NaN black) of camera-like frames (textured gradient; smooth depth ramp with noise, sky NaN). `no client`: server up, nobody subscribed (the view skips building the messages); "
             "`1 client`: a Foxglove WebSocket client in another process subscribed to every channel; `record`: "
             f"MCAP only (zstd chunks). {args.frames} frames after 10 warm-up frames; median and 90th percentile.", "",
             "| size | case | ms/frame (median) | p90 ms | messages sent | client received | MCAP MB |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        mcap_mb = "-" if r["mcap_mb"] is None else f"{r['mcap_mb']:.1f}"
        lines.append(f"| {r['size']} | {r['case']} | {r['ms']:.3f} | {r['p90']:.3f} | {r['sent']} | "
                     f"{r['delivered'] or '-'} | {mcap_mb} |")
    lines += ["", "Reading: with nobody listening the view costs one `has_sinks` check per call (the colour map and "
              "the message are never built); with a client the caller pays the colour map (OpenCV LUT), one copy "
              "of the pixels into the message and its hand-over to the SDK's sender thread; a recording adds the "
              "SDK's zstd chunk compression in the caller's thread, the largest share at 800×400."]
    args.out.write_text("\n".join(lines) + "\n")
    print(args.out.read_text())


if __name__ == "__main__":
    main()
