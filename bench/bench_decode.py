"""Cost of compressed camera images: decode time per frame and bag size (issue 21 benchmark).

Per image size (200×100, 400×200, 800×400) and kind (mono8, rgb8), three small bags of the same
``--frames`` frames are written to a temporary folder: raw sensor_msgs/Image, png and jpeg
(sensor_msgs/CompressedImage on ``<image topic>/compressed``). Each bag is then read the way every
stage reads images — ``bagio.iter_bag`` on the image topic, ``decode()``, ``bagio.image_from_msg``
— so the compressed columns include the transparent decoding, side by side with reading the raw
Image. Reported per frame: the read time from the first frame to the last over the frames between
(the bag's open and first chunk are per bag, not per frame), median over ``--repeats`` reads after
one warm-up read, the codecs' repeats interleaved; the codec alone (``compressed.decode_image``,
median over the frames); and the bytes of one record.

Frames: the first cam0 image of the 4Seasons sample (800×400 grey, real street content) when
../shared/data is present, else the first image of ``bags/P1/P1_sunny``; resized to each size
(INTER_AREA) and shifted 3 px per frame; rgb8 frames are the grey frame through OpenCV's TURBO
colour map (colour content with the grey image's structure). jpeg quality 95 and png level 3 are
image_transport's defaults.

Bag size: the sample place ``bags/P1`` (every trajectory) re-encoded into a temporary folder with
its camera images png, then jpeg; every other message is copied as it is. The image records'
bytes are shown apart, since the truth depth (32FC1) holds most of a synthetic bag.

Usage: .venv/bin/python bench/bench_decode.py [--frames 20] [--repeats 5] [--place bags/P1] [--out bench/RESULTS_decode.md]
"""
from __future__ import annotations

import argparse
import datetime
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from icdc_ros.data import bagio
from icdc_ros.data.compressed import decode_image
from icdc_ros.utils import atomic_write_text, cpu_model

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO.parent / "shared" / "data" / "fourseasons_sample"
SIZES = ((200, 100), (400, 200), (800, 400))
KINDS = ("mono8", "rgb8")
CODECS = ("raw", "png", "jpeg")
TOPIC = "/bench/camera/image_raw"
T0 = 1_700_000_000_000_000_000


def base_image() -> tuple[np.ndarray, str]:
    pngs = sorted(SAMPLE.glob("recording_*/undistorted_images/cam0/*.png"))
    if pngs:
        return cv2.imread(str(pngs[0]), cv2.IMREAD_GRAYSCALE), str(pngs[0].relative_to(SAMPLE.parent))
    bag = REPO / "bags" / "P1" / "P1_sunny"
    msg = next(iter(bagio.iter_bag(bag, [bagio.topic("P1_sunny", "camera/image_raw")]))).decode()
    img = bagio.image_from_msg(msg)
    return (img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)), str(bag.relative_to(REPO))


def frames_of(base: np.ndarray, size: tuple[int, int], kind: str, n: int) -> list[np.ndarray]:
    grey = cv2.resize(base, size, interpolation=cv2.INTER_AREA)
    out = []
    for i in range(n):
        g = np.roll(grey, -3 * i, axis=1)
        out.append(g if kind == "mono8" else cv2.cvtColor(cv2.applyColorMap(g, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB))
    return out


def write_bag(path: Path, frames: list[np.ndarray], codec: str) -> int:
    """Bag of ``frames`` (raw or compressed); returns the bytes of one image record (the first)."""
    first = None
    with bagio.BagWriter(path, {"icdc.trajectory": "bench"}) as w:
        for i, img in enumerate(frames):
            s = T0 + i * 100_000_000
            if codec == "raw":
                msg, topic, msgtype = bagio.image_msg(img, s, "bench_cam0"), TOPIC, bagio.IMAGE
            else:
                msg = bagio.compressed_image_msg(img, s, "bench_cam0", codec)
                topic, msgtype = TOPIC + bagio.COMPRESSED_SUFFIX, bagio.COMPRESSED_IMAGE
            w.write(topic, msgtype, s, msg)
            first = first or len(bagio.serialize(msg, msgtype))
    return first


def read_all(path: Path, n: int, shape: tuple) -> float:
    """Seconds per frame of reading the bag's images, from the first frame read to the last (the
    bag's open and first chunk excluded: they are per bag, not per frame)."""
    k, t_first = 0, 0.0
    for m in bagio.iter_bag(path, [TOPIC]):
        assert bagio.image_from_msg(m.decode()).shape == shape
        if k == 0:
            t_first = time.perf_counter()
        k += 1
    assert k == n
    return (time.perf_counter() - t_first) / (n - 1)


def codec_ms(path: Path) -> float:
    """Median over the records of ``compressed.decode_image`` alone (ms)."""
    recs = [m.decode() for m in bagio.iter_bag(path, decompress=False)]
    times = []
    for r in recs:
        data = bytes(r.data)
        t0 = time.perf_counter()
        decode_image(r.format, data)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def bench_decode(tmp: Path, base: np.ndarray, n: int, repeats: int) -> list[dict]:
    rows = []
    for size in SIZES:
        for kind in KINDS:
            frames = frames_of(base, size, kind, n)
            row = {"size": f"{size[0]}×{size[1]}", "kind": kind}
            paths = {}
            for codec in CODECS:
                paths[codec] = tmp / f"{size[0]}x{size[1]}_{kind}_{codec}"
                row[f"bytes_{codec}"] = write_bag(paths[codec], frames, codec)
            # interleave the codecs' repeats so that load changes on the shared machine hit all alike
            times = {c: [] for c in CODECS}
            for c in CODECS:
                read_all(paths[c], n, frames[0].shape)  # warm-up
            for _ in range(repeats):
                for c in CODECS:
                    times[c].append(read_all(paths[c], n, frames[0].shape))
            for c in CODECS:
                row[f"read_{c}_ms"] = 1e3 * statistics.median(times[c])
            for c in ("png", "jpeg"):
                row[f"codec_{c}_ms"] = codec_ms(paths[c])
            rows.append(row)
            print(row, flush=True)
    return rows


def recode_bag(src: Path, dst: Path, codec: str) -> None:
    """Copy a bag with its camera images (raw sensor_msgs/Image on ``*image_raw``) compressed."""
    with bagio.BagWriter(dst, bagio.bag_metadata(src)) as w:
        for m in bagio.iter_bag(src, decompress=False):
            latched = m.topic.endswith("/domain")
            if m.msgtype == bagio.IMAGE and m.topic.endswith("image_raw"):
                w.write(m.topic + bagio.COMPRESSED_SUFFIX, bagio.COMPRESSED_IMAGE, m.stamp_ns,
                        bagio.compress_msg(m.decode(), codec))
            else:
                w.write_cdr(m.topic, m.msgtype, m.stamp_ns, m.data, latched)


def bag_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def bench_sizes(tmp: Path, place: Path) -> list[dict]:
    rows = []
    for bag in sorted(p.parent for p in place.glob("*/metadata.yaml")):
        row = {"bag": str(bag.relative_to(REPO)) if bag.is_relative_to(REPO) else str(bag), "raw": bag_bytes(bag)}
        images = [len(m.data) for m in bagio.iter_bag(bag, decompress=False)
                  if m.msgtype == bagio.IMAGE and m.topic.endswith("image_raw")]
        row["frames"], row["img_raw"] = len(images), sum(images)
        for codec in ("png", "jpeg"):
            out = tmp / "place" / codec / bag.name
            recode_bag(bag, out, codec)
            row[codec] = bag_bytes(out)
            row[f"img_{codec}"] = sum(len(m.data) for m in bagio.iter_bag(out, decompress=False)
                                      if m.msgtype == bagio.COMPRESSED_IMAGE)
        rows.append(row)
        print(row, flush=True)
    return rows


def report(args, rows: list[dict], sizes: list[dict], source: str, wall_s: float) -> str:
    mib = lambda b: f"{b / 2**20:.2f}"
    lines = [
        "# Compressed camera images: decode cost and bag size",
        "",
        f"Command: `.venv/bin/python bench/bench_decode.py --frames {args.frames} --repeats {args.repeats} "
        f"--place {args.place}`  ",
        f"CPU: {cpu_model()} ({os.cpu_count()} cores shared with other jobs; load average "
        f"{args.load:.1f} at the start)  ",
        f"Date: {datetime.date.today().isoformat()}; run took {wall_s:.0f} s  ",
        f"Frames: {source}, resized, 3 px shift per frame; rgb8 = the grey frame through the TURBO colour map; "
        "jpeg quality 95, png level 3 (image_transport's defaults).",
        "",
        "## Reading one camera frame from a bag (ms per frame)",
        "",
        "`read`: `bagio.iter_bag` on the image topic + `decode()` + `image_from_msg` (zstd chunks, CDR, "
        "for png/jpeg the transparent decoding), per frame from the first frame read to the last (the bag's "
        "open excluded), median over the repeats. `codec`: "
        "`compressed.decode_image` alone. `record`: bytes of one message.",
        "",
        "| size | kind | read raw | read png | read jpeg | codec png | codec jpeg | record raw | record png | record jpeg |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['size']} | {r['kind']} | {r['read_raw_ms']:.3f} | {r['read_png_ms']:.3f} | "
                     f"{r['read_jpeg_ms']:.3f} | {r['codec_png_ms']:.3f} | {r['codec_jpeg_ms']:.3f} | "
                     f"{r['bytes_raw']:,} | {r['bytes_png']:,} | {r['bytes_jpeg']:,} |")
    lines += [
        "",
        f"## Bag size of the sample place `{args.place}` (MiB on disk, zstd-chunked MCAP)",
        "",
        "Camera images re-encoded; camera_info, poses, truth depth (32FC1) and domain copied as they are. "
        "`images`: the camera image records alone (MiB of CDR, before the bag's zstd chunk compression).",
        "",
        "| bag | frames | raw | png | jpeg | png / raw | jpeg / raw | images raw | images png | images jpeg |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    keys = ("raw", "png", "jpeg", "frames", "img_raw", "img_png", "img_jpeg")
    tot = {k: sum(r[k] for r in sizes) for k in keys}
    for r in sizes + [dict(tot, bag="total")]:
        lines.append(f"| {r['bag']} | {r['frames']} | {mib(r['raw'])} | {mib(r['png'])} | {mib(r['jpeg'])} | "
                     f"{r['png'] / r['raw']:.2f} | {r['jpeg'] / r['raw']:.2f} | {mib(r['img_raw'])} | "
                     f"{mib(r['img_png'])} | {mib(r['img_jpeg'])} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--place", type=Path, default=Path("bags/P1"), help="folder of trajectory bags (relative to the repo)")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "RESULTS_decode.md")
    args = ap.parse_args(argv)
    args.load = os.getloadavg()[0]
    t0 = time.perf_counter()
    base, source = base_image()
    place = args.place if args.place.is_absolute() else REPO / args.place
    with tempfile.TemporaryDirectory(prefix="bench_decode_") as tmp:
        rows = bench_decode(Path(tmp), base, args.frames, args.repeats)
        sizes = bench_sizes(Path(tmp), place)
    text = report(args, rows, sizes, source, time.perf_counter() - t0)
    atomic_write_text(args.out, text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
