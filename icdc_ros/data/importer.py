"""``icdc import-4seasons``: one 4Seasons-layout recording (real or synthetic) → one rosbag2 MCAP bag.

Topics (docs/design.md §4, full names, log time = header stamp), for trajectory ``<traj>``:

* ``/<traj>/camera/image_raw`` (mono8/rgb8, frame ``<traj>_cam0``), ``camera/camera_info``,
  ``camera/pose`` (PoseStamped in ``map``: GNSS anchor or VIO-placed, see ``fourseasons``);
* stereo: ``camera1/image_raw``, ``camera1/camera_info`` (P[0,3] = −fx·B, REP 104), ``camera1/pose``
  (T_w_c0 · T_c0_c1), frame ``<traj>_cam1``;
* synthetic truth when the recording has ``ground_truth/``: ``ground_truth/pose`` (cam0) and
  ``ground_truth/depth`` (32FC1 z-depth, NaN invalid, frame ``<traj>_cam0``);
* ``/<traj>/domain``: std_msgs/String JSON of the domain labels, latched, at the first stamp.

With ``compressed`` ('png' or 'jpeg'; ``--compressed``) the camera images go to
``<image topic>/compressed`` as sensor_msgs/CompressedImage instead (image_transport's naming and
``format`` field; bagio reads them back as raw images); truth depth stays a 32FC1 Image. The bag
metadata then names the codec in ``icdc.image_format``.

Bag metadata ``custom_data``: ``icdc.trajectory``, ``icdc.domain`` (JSON), ``icdc.source`` (the
recording path, or what the caller names: the synthetic generator its command, so that its bags do not
depend on where they were written), ``icdc.frame_count``, ``icdc.anchor_count`` and ``icdc.anchor_stamps`` — the JSON
list of the stamps (ns) whose ``camera/pose`` is a GNSS anchor; every other pose was placed from
VIO (``anchor_stamps()`` reads it back). Anchors are the minority (about a quarter of 4Seasons
frames), and the list lives next to the domain labels, where ``ros2 bag info``-style tools and
``bagio.bag_metadata`` see it, while the pose topic stays a plain PoseStamped.
"""
from __future__ import annotations

import argparse
import json
import re
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Iterator, TypeVar

import cv2
import numpy as np
from tqdm import tqdm

from icdc_ros.data import bagio
from icdc_ros.data.compressed import DEFAULT_JPEG_QUALITY, FORMATS as COMPRESSED_FORMATS, add_compressed_argument
from icdc_ros.data.fourseasons import Recording, read_recording
from icdc_ros.utils import InputError, check_output_path, logger

T = TypeVar("T")
NAME_RE = re.compile(r"[A-Za-z][A-Za-z0-9_]*")


def trajectory_name(recording_dir: Path, name: str | None = None) -> str:
    """``name`` checked as a ROS name token, or one derived from the folder:
    ``recording_2020-10-08_09-57-28`` → ``rec_2020_10_08_09_57_28``."""
    if name is not None:
        if not NAME_RE.fullmatch(name):
            raise InputError(f"--name {name!r} is not a valid ROS name token [A-Za-z][A-Za-z0-9_]*")
        return name
    base = Path(recording_dir).resolve().name
    base = re.sub(r"^recording_", "rec_", base)
    base = re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_]", "_", base)).strip("_")
    return base if NAME_RE.fullmatch(base) else f"t_{base}"


def read_image(path: Path, expect_wh: tuple[int, int]) -> np.ndarray:
    """8-bit grey (H×W) or RGB (H×W×3) image; 16-bit grey kept; size checked against calibration."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot decode image {path}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    if (img.shape[1], img.shape[0]) != expect_wh:
        raise InputError(f"{path}: image is {img.shape[1]}×{img.shape[0]}, calibration says {expect_wh[0]}×{expect_wh[1]}")
    return img


def anchor_stamps(bag: Path) -> set[int]:
    """Stamps (ns) whose ``camera/pose`` in this bag is a GNSS anchor (from the bag metadata)."""
    meta = bagio.bag_metadata(bag)
    if "icdc.anchor_stamps" not in meta:
        raise InputError(f"bag {bag} has no icdc.anchor_stamps in its metadata")
    return set(json.loads(meta["icdc.anchor_stamps"]))


def _prefetch(fn: Callable[[int], T], n: int, depth: int = 8, workers: int = 2) -> Iterator[T]:
    """``fn(0) … fn(n−1)`` in order, computed up to ``depth`` ahead by ``workers`` threads (PNG decoding
    releases the GIL, so it overlaps serialisation and compression); memory stays bounded."""
    with ThreadPoolExecutor(max_workers=workers) as pool:
        pending: deque = deque()
        for i in range(n):
            pending.append(pool.submit(fn, i))
            if len(pending) > depth:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def _write_frames(w: bagio.BagWriter, rec: Recording, traj: str, compressed: str | None = None,
                  jpeg_quality: int = DEFAULT_JPEG_QUALITY) -> None:
    cams = ["cam0"] + (["cam1"] if rec.stereo else [])
    calib = rec.calibration
    cam_model = {"cam0": calib.cam0, "cam1": calib.cam1}
    gt = rec.ground_truth

    def load(i: int) -> tuple[dict, np.ndarray | None]:
        imgs = {cam: read_image(rec.image_paths[cam][i], (cam_model[cam].width, cam_model[cam].height))
                for cam in cams if rec.image_paths[cam][i] is not None}
        if compressed:  # encode here, in the prefetch threads (OpenCV releases the GIL)
            stamp = int(rec.stamps_ns[i])
            imgs = {cam: bagio.compressed_image_msg(img, stamp, bagio.frame_id(traj, cam), compressed, jpeg_quality)
                    for cam, img in imgs.items()}
        depth = None
        if gt is not None and gt.depth_paths is not None:
            depth = _read_depth(gt.depth_paths[i], (calib.cam0.width, calib.cam0.height))
        return imgs, depth

    baseline = {"cam0": 0.0, "cam1": calib.baseline_m}
    poses = {"cam0": rec.T_w_c, "cam1": rec.T_w_c1 if rec.stereo else None}
    w.write(bagio.topic(traj, "domain"), bagio.STRING, int(rec.stamps_ns[0]),
            bagio.string_msg(json.dumps(rec.domain, sort_keys=True)), latched=True)
    frames = _prefetch(load, len(rec))
    for i, stamp in enumerate(tqdm(rec.stamps_ns.tolist(), desc=f"import {traj}", unit="frame")):
        imgs, depth = next(frames)
        for cam, img in imgs.items():
            ns, fid, model = bagio.cam_ns(cam), bagio.frame_id(traj, cam), cam_model[cam]
            if compressed:
                w.write(bagio.topic(traj, f"{ns}/image_raw") + bagio.COMPRESSED_SUFFIX, bagio.COMPRESSED_IMAGE,
                        stamp, img)
            else:
                w.write(bagio.topic(traj, f"{ns}/image_raw"), bagio.IMAGE, stamp, bagio.image_msg(img, stamp, fid))
            w.write(bagio.topic(traj, f"{ns}/camera_info"), bagio.CAMERA_INFO, stamp,
                    bagio.camera_info_msg(model, stamp, fid, baseline_m=baseline[cam]))
            w.write(bagio.topic(traj, f"{ns}/pose"), bagio.POSE_STAMPED, stamp, bagio.pose_msg(poses[cam][i], stamp))
        if gt is not None:
            w.write(bagio.topic(traj, "ground_truth/pose"), bagio.POSE_STAMPED, stamp, bagio.pose_msg(gt.T_w_c[i], stamp))
            if depth is not None:
                w.write(bagio.topic(traj, "ground_truth/depth"), bagio.IMAGE, stamp,
                        bagio.image_msg(depth, stamp, bagio.frame_id(traj, "cam0")))


def _read_depth(path: Path, expect_wh: tuple[int, int]) -> np.ndarray:
    try:
        d = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read truth depth {path}: {exc}") from exc
    if d.shape != (expect_wh[1], expect_wh[0]):
        raise InputError(f"{path}: depth shape {d.shape}, expected {(expect_wh[1], expect_wh[0])}")
    return d.astype(np.float32, copy=False)


def import_recording(recording_dir: Path, calibration_dir: Path, out_bag: Path, name: str | None = None,
                     overwrite: bool = False, domain: dict | None = None, compressed: str | None = None,
                     jpeg_quality: int = DEFAULT_JPEG_QUALITY, source: str | None = None) -> Path:
    """Import one recording into the bag directory ``out_bag``; returns it.

    ``domain`` updates the labels (``domain.json`` for synthetic recordings, else derived from the
    folder name). The whole recording is read and checked before anything is written; the bag is
    written to a hidden staging folder and renamed into place only on success, so on any failure
    ``out_bag`` is untouched (absent, or the old bag when ``overwrite``). ``compressed`` ('png' or
    'jpeg') writes the camera images as CompressedImage on ``<image topic>/compressed``.
    """
    recording_dir, out_bag = Path(recording_dir), Path(out_bag)
    if compressed is not None and compressed not in COMPRESSED_FORMATS:
        raise InputError(f"--compressed must be one of {COMPRESSED_FORMATS}, got {compressed!r}")
    traj = trajectory_name(recording_dir, name)
    check_output_path(out_bag, overwrite, "import-4seasons")
    if out_bag.exists() and not (out_bag / "metadata.yaml").is_file():
        raise InputError(f"--overwrite refuses to replace {out_bag}: it is not a bag directory")
    rec = read_recording(recording_dir, calibration_dir)
    if domain:
        rec.domain = {**rec.domain, **domain}
    anchors = rec.stamps_ns[rec.is_anchor].tolist()
    metadata = {
        "icdc.trajectory": traj,
        "icdc.domain": json.dumps(rec.domain, sort_keys=True),
        "icdc.source": source or str(recording_dir.resolve()),
        "icdc.frame_count": str(len(rec)),
        "icdc.anchor_count": str(len(anchors)),
        "icdc.anchor_stamps": json.dumps(anchors),
    }
    if compressed:
        metadata["icdc.image_format"] = compressed
    with bagio.BagWriter(out_bag, metadata) as w:
        _write_frames(w, rec, traj, compressed, jpeg_quality)
    logger.info("wrote %s: %d frames (%d anchors, stereo=%s, truth=%s)", out_bag, len(rec), len(anchors),
                rec.stereo, rec.ground_truth is not None)
    return out_bag


# --- CLI ------------------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording_dir", type=Path, help="4Seasons recording folder (undistorted_images/, times.txt, …)")
    parser.add_argument("--calibration", type=Path, required=True, help="calibration folder (undistorted_calib_0.txt, …)")
    parser.add_argument("--out", type=Path, required=True, help="output bag directory")
    parser.add_argument("--name", default=None, help="trajectory name (ROS name token); default from the folder name")
    parser.add_argument("--domain", default=None, help='extra domain labels as JSON, e.g. \'{"season": "autumn"}\'')
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output bag")
    add_compressed_argument(parser)


def run(args: argparse.Namespace) -> int:
    domain = None
    if args.domain:
        try:
            domain = json.loads(args.domain)
        except json.JSONDecodeError as exc:
            raise InputError(f"--domain is not valid JSON: {exc}") from exc
        if not isinstance(domain, dict):
            raise InputError("--domain must be a JSON object")
    import_recording(args.recording_dir, args.calibration, args.out, args.name, args.overwrite, domain,
                     args.compressed, args.jpeg_quality)
    return 0
