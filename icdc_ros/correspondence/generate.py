"""The correspondence generator (library object of the ``correspondence_generator`` node) and its
offline twin ``icdc correspondences``.

    icdc correspondences --bags BAG... --source nerf:DIR|depth:DIR|sparse:MAP_DIR|sparse-both:MAP_DIR|truth|homography \
        --out DATA_DIR [--poses MAP_DIR/joint]

:class:`CorrespondenceGenerator` takes frames in stamp order (per trajectory), selects training pairs
with the streaming rule (:mod:`icdc_ros.geometry.training_stream`, one stream per place: trajectories
of different places live in different world frames), computes each pair's matches with the source
and writes the pair to the dataset (docs/design.md §5: frames once, pair file atomically, manifest line
last). The homography source pairs each reference keyframe with itself. The twin reads frames from
bags with the same synchroniser the node uses (exact stamps of image + camera_info + pose [+ depth]),
feeds them bag after bag, and writes ``DATA_DIR/report.json`` (intra / cross counts, drops by reason).
"""
from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from icdc_ros.correspondence.dataset import write_frame, write_pair
from icdc_ros.correspondence.dense import ALPHA_PX, BETA_M, dense_correspondences
from icdc_ros.correspondence.sources import (AGREE_M, AGREE_SOURCES, SOURCES, DenseDepthSource, Frame,
                                             HomographySource, PairResult, PairSource, make_source)
from icdc_ros.data import bagio
from icdc_ros.data.poses_io import read_map_poses
from icdc_ros.data.sync import TimeSynchronizer
from icdc_ros.geometry.training_stream import StreamFrame, TrainingRule, TrainingStream
from icdc_ros.utils import InputError, atomic_path, atomic_write_text, check_output_path, logger


@dataclass
class GeneratedPair:
    """A pair written to the dataset: its manifest entry, the matches, and both frames."""
    entry: dict
    result: PairResult
    frame_i: Frame
    frame_j: Frame


class CorrespondenceGenerator:
    """Frames in → pairs written (see module docstring). Never raises on a bad pair: it is counted."""

    def __init__(self, data_dir: Path, source: PairSource, rule: TrainingRule | None = None):
        self.data_dir, self.source, self.rule = Path(data_dir), source, rule or TrainingRule()
        self.streams: dict[str, TrainingStream] = {}
        self.counts: Counter = Counter()
        self.drops: Counter = Counter()
        self.valid_ratio_sum = 0.0
        self.t0 = time.monotonic()

    def warm_up(self) -> None:
        """Compile the dense correspondence kernel now (numba, ~100 MB of code, once per process) so that a
        node reaches its working memory and speed before frames arrive, not at its first pair."""
        if isinstance(self.source, DenseDepthSource):
            d, K = np.full((4, 4), 5.0, np.float32), np.array([[4.0, 0.0, 1.5], [0.0, 4.0, 1.5], [0.0, 0.0, 1.0]])
            dense_correspondences(d, d, K, K, np.eye(4), np.eye(4), self.source.alpha_px, self.source.beta_m)

    def add(self, frame: Frame) -> list[GeneratedPair]:
        stream = self.streams.setdefault(frame.place, TrainingStream(self.rule))
        pairs = stream.add(StreamFrame(frame.name, frame.traj, frame.stamp_ns, frame.T_w_c, frame))
        if isinstance(self.source, HomographySource):  # R2D2's baseline: each reference with itself
            pairs = [(s, s) for s in ([StreamFrame(frame.name, frame.traj, frame.stamp_ns, frame.T_w_c, frame)]
                                      if stream.last_was_reference else [])]
        return self._write(pairs)

    def flush(self) -> list[GeneratedPair]:
        if isinstance(self.source, HomographySource):
            return []
        return self._write([p for place in sorted(self.streams) for p in self.streams[place].flush()])

    def _write(self, pairs) -> list[GeneratedPair]:
        out = []
        for a, b in pairs:
            fi, fj = a.payload, b.payload
            try:
                r = self.source.correspond(fi, fj)
                if not len(r.matches):
                    self.drops[r.reason or "empty"] += 1
                    continue
                intra = fi.traj == fj.traj
                for f in (fi, fj):
                    write_frame(self.data_dir, f.name, f.image, f.camera.K, f.T_w_c)
                entry = write_pair(self.data_dir, fi.name, fj.name, r.matches, intra, self.source.name,
                                   r.loop_err_px, r.depth_err_m, extra={"valid_ratio": round(r.valid_ratio, 5)})
            except (ValueError, OSError) as exc:  # InputError is a ValueError
                self.drops[f"error: {type(exc).__name__}"] += 1
                logger.warning("pair %s – %s dropped: %s", fi.name, fj.name, exc)
                continue
            self.counts["intra" if intra else "cross"] += 1
            self.valid_ratio_sum += r.valid_ratio
            out.append(GeneratedPair(entry, r, fi, fj))
        return out

    @property
    def pairs(self) -> int:
        return self.counts["intra"] + self.counts["cross"]

    def report(self) -> dict:
        stream_stats: Counter = Counter()
        for s in self.streams.values():
            stream_stats.update(s.stats)
        dt = max(time.monotonic() - self.t0, 1e-9)
        return {"source": self.source.name, "pairs": self.pairs, "intra": self.counts["intra"],
                "cross": self.counts["cross"], "pairs_per_s": self.pairs / dt,
                "mean_valid_ratio": self.valid_ratio_sum / max(self.pairs, 1), "drops": dict(self.drops),
                "stream": dict(stream_stats), "frames_held": sum(len(s.held()) for s in self.streams.values()),
                "rule": vars(self.rule)}


# --- frames from bags (the twin's input; the node gets the same from topics) -------------------------

def frame_from_messages(traj: str, place: str, stamp_ns: int, image, info, pose, depth=None, depth_info=None) -> Frame:
    """A generator Frame from decoded image, camera_info, pose (+ 32FC1 depth, its camera_info) messages."""
    cam = bagio.camera_from_info(info)
    depth_arr = None if depth is None else bagio.image_from_msg(depth)
    if depth_arr is not None and depth_arr.dtype != np.float32:
        raise InputError(f"{traj}: depth must be 32FC1 z-depth in metres, got encoding {depth.encoding}")
    dcam = bagio.camera_from_info(depth_info) if depth_info is not None else None
    if depth_arr is not None and dcam is None:
        dcam = cam if depth_arr.shape == (cam.height, cam.width) else cam.scaled(
            depth_arr.shape[1] / cam.width, depth_arr.shape[0] / cam.height)
    fid = getattr(image.header, "frame_id", "") or f"{traj}_cam0"
    camname = "cam1" if fid.endswith("_cam1") else "cam0"
    return Frame(bagio.frame_identity(traj, camname, stamp_ns), bagio.pose_from_msg(pose), cam,
                 bagio.image_from_msg(image), depth_arr, dcam, place)


def bag_frames(bag: Path, pose_topic: str = "camera/pose", depth_topic: str | None = None) -> Iterator[Frame]:
    """Frames of a bag's cam0 in stamp order (exact-stamp sync of image, camera_info, pose [, depth])."""
    traj = bagio.bag_trajectory(bag)
    place = str(bagio.domain_labels(bag).get("place", ""))
    slots = {"image": "camera/image_raw", "info": "camera/camera_info", "pose": pose_topic}
    if depth_topic:
        slots["depth"] = depth_topic
    by_topic = {bagio.topic(traj, t): s for s, t in slots.items()}
    ready: list[Frame] = []
    sync = TimeSynchronizer(list(slots), lambda st, msgs: ready.append(frame_from_messages(
        traj, place, st, msgs["image"], msgs["info"], msgs["pose"], msgs.get("depth"))))
    for m in bagio.iter_bag(bag, topics=list(by_topic)):
        msg = m.decode()
        sync.add(by_topic[m.topic], bagio.stamp_ns_of(msg.header), msg)
        yield from ready
        ready.clear()


# --- CLI ------------------------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bags", nargs="+", required=True, help="bag directories (or folders of bags), fed in order")
    parser.add_argument("--source", required=True, help=" | ".join(SOURCES))
    parser.add_argument("--out", type=Path, required=True, help="dataset directory DATA_DIR (docs/design.md §5)")
    parser.add_argument("--alpha-px", type=float, default=ALPHA_PX, help="loop-consistency threshold (px)")
    parser.add_argument("--beta-m", type=float, default=BETA_M, help="depth-consistency threshold (m)")
    parser.add_argument("--edge-ratio", type=float, default=0.0,
                        help="nerf/depth sources: drop depth pixels whose 3x3 max/min depth exceeds this "
                             "(0, the default: keep all; 1.2 suits full-resolution NeRF depth)")
    parser.add_argument("--agree", default=None, metavar="SPEC",
                        help="nerf/depth sources: keep only depth that another trajectory's NeRF of the place agrees "
                             "with at the same pixel (" + " | ".join(AGREE_SOURCES) + "; off by default, beyond the "
                             "paper; bench/sample/correspondence_agreement.md)")
    parser.add_argument("--agree-m", type=float, default=AGREE_M, help="agreement tolerance (m)")
    parser.add_argument("--agree-rel", type=float, default=0.0,
                        help="agreement tolerance relative to the depth (the larger of the two applies)")
    parser.add_argument("--pose-topic", default=None,
                        help="pose topic suffix (default: ground_truth/pose for --source truth, else camera/pose)")
    parser.add_argument("--poses", type=Path, default=None, metavar="MAP_DIR/joint",
                        help="the refined map's poses (poses.txt or its directory): matches are reprojected with "
                             "them instead of the pose topic's; frames without a map pose are skipped and counted")
    parser.add_argument("--ref-spacing-m", type=float, default=TrainingRule.ref_spacing_m)
    parser.add_argument("--max-distance-m", type=float, default=TrainingRule.max_distance_m)
    parser.add_argument("--overwrite", action="store_true", help="replace an existing DATA_DIR")


def generate_dataset(bags: list[Path], source_spec: str, out: Path, alpha_px: float = ALPHA_PX, beta_m: float = BETA_M,
                     pose_topic: str | None = None, rule: TrainingRule | None = None, overwrite: bool = False,
                     edge_ratio: float | None = None, poses: Path | None = None, agree: str | None = None,
                     agree_m: float = AGREE_M, agree_rel: float = 0.0) -> dict:
    """The library twin of ``icdc correspondences``: frames of ``bags`` (in order) through the streaming pair
    rule and ``source_spec`` into the dataset ``out`` (written atomically); returns its report.

    ``poses`` (a map's poses.txt or its directory, :func:`~icdc_ros.data.poses_io.read_map_poses`):
    every frame takes its pose from there instead of ``pose_topic`` (pair selection and reprojection alike);
    frames without a map pose are skipped, counted in the report's ``frames_without_map_pose``.
    ``agree``: the cross-NeRF agreement test (:func:`~icdc_ros.correspondence.sources.make_agree`), recorded in
    the report."""
    from tqdm import tqdm

    out = Path(out)
    check_output_path(out, overwrite, "correspondences")
    map_poses = read_map_poses(poses) if poses is not None else None
    source = make_source(source_spec, alpha_px, beta_m, edge_ratio, agree, agree_m, agree_rel)
    truth = source_spec == "truth"
    pose_topic = pose_topic or ("ground_truth/pose" if truth else "camera/pose")
    with atomic_path(out, "correspondences") as tmp:
        tmp.mkdir(parents=True)
        gen = CorrespondenceGenerator(tmp, source, rule or TrainingRule())
        without_pose = 0
        with tqdm(desc=f"correspondences ({source.name})", unit="frame") as bar:
            for bag in bags:
                for frame in bag_frames(bag, pose_topic, "ground_truth/depth" if truth else None):
                    if map_poses is not None:
                        if frame.name not in map_poses:
                            without_pose += 1
                            continue
                        frame.T_w_c = map_poses[frame.name]
                    gen.add(frame)
                    bar.update()
                    bar.set_postfix(pairs=gen.pairs, refresh=False)
            gen.flush()
        report = gen.report()
        report["bags"] = [str(b) for b in bags]
        report["poses"] = str(poses) if poses is not None else pose_topic
        if agree:
            report["agree"] = {"spec": agree, "tol_m": agree_m, "rel": agree_rel}
        if map_poses is not None:
            report["frames_without_map_pose"] = without_pose
            if without_pose:
                logger.warning("%d frames have no pose in %s: skipped", without_pose, poses)
        atomic_write_text(tmp / "report.json", json.dumps(report, indent=1))
    logger.info("%s: %d pairs (%d intra, %d cross), drops %s", out, report["pairs"], report["intra"],
                report["cross"], report["drops"] or "none")
    return report


def run(args: argparse.Namespace) -> int:
    from icdc_ros.data.player import find_bags

    bags, errors = find_bags(args.bags)
    if errors or not bags:
        raise InputError("; ".join(errors) or f"no bags in {args.bags}")
    rule = TrainingRule(ref_spacing_m=args.ref_spacing_m, max_distance_m=args.max_distance_m)
    report = generate_dataset(bags, args.source, args.out, args.alpha_px, args.beta_m, args.pose_topic, rule,
                              args.overwrite, args.edge_ratio or None, args.poses, args.agree, args.agree_m,
                              args.agree_rel)
    print(json.dumps({k: report[k] for k in ("source", "pairs", "intra", "cross", "drops")}))
    return 0
