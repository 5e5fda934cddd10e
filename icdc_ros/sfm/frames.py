"""Trajectories read from bags for maps and benchmarks: per frame its identity, image, camera,
pose T_w_c (the importer's ``camera/pose``: GNSS anchor or VIO-placed), anchor flag and, for
synthetic bags, the truth ``ground_truth/pose``. Frames are in stamp order."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from icdc_ros.data import bagio
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.pairs import FrameSet
from icdc_ros.utils import InputError, logger


@dataclass
class Trajectory:
    traj: str
    bag: Path
    names: list[str]
    stamps_ns: np.ndarray
    camera: PinholeCamera
    T_w_c: np.ndarray                 # N×4×4, the bag's camera/pose
    is_anchor: np.ndarray             # N bool: GNSS anchor
    T_gt: np.ndarray | None = None    # N×4×4 truth (synthetic bags), else None
    images: list[np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.names)

    def frameset(self, T_w_c: np.ndarray | None = None) -> FrameSet:
        return FrameSet(self.traj, self.names, self.T_w_c if T_w_c is None else T_w_c)

    def subset(self, keep: np.ndarray) -> "Trajectory":
        keep = np.asarray(keep)
        idx = np.flatnonzero(keep) if keep.dtype == bool else keep
        return Trajectory(self.traj, self.bag, [self.names[i] for i in idx], self.stamps_ns[idx], self.camera,
                          self.T_w_c[idx], self.is_anchor[idx], None if self.T_gt is None else self.T_gt[idx],
                          None if self.images is None else [self.images[i] for i in idx])


def load_trajectory(bag: Path, cam: str = "cam0", images: bool = True, anchors_only: bool = False) -> Trajectory:
    """Read one trajectory bag. Frames without a pose are dropped (with a warning); a bag with no
    posed image raises InputError naming it."""
    bag = Path(bag)
    meta = bagio.bag_metadata(bag)
    traj = meta.get("icdc.trajectory")
    if not traj:
        raise InputError(f"bag {bag} has no icdc.trajectory in its metadata")
    anchors = set(json.loads(meta.get("icdc.anchor_stamps", "[]")))
    ns = bagio.cam_ns(cam)
    t_img, t_info, t_pose = (bagio.topic(traj, f"{ns}/{x}") for x in ("image_raw", "camera_info", "pose"))
    t_gt = bagio.topic(traj, "ground_truth/pose" if cam == "cam0" else f"ground_truth/{ns}/pose")
    imgs: dict[int, np.ndarray] = {}
    poses: dict[int, np.ndarray] = {}
    gts: dict[int, np.ndarray] = {}
    camera = None
    wanted = [t_pose, t_gt, t_info] + ([t_img] if images else [])
    seen: set[str] = set()
    for m in bagio.iter_bag(bag, wanted):
        seen.add(m.topic)
        if m.topic == t_info and camera is not None:
            continue
        msg = m.decode()
        s = bagio.stamp_ns_of(msg.header)
        if anchors_only and s not in anchors:
            continue
        if m.topic == t_img:
            imgs[s] = bagio.image_from_msg(msg)
        elif m.topic == t_pose:
            poses[s] = bagio.pose_from_msg(msg)
        elif m.topic == t_gt:
            gts[s] = bagio.pose_from_msg(msg)
        else:
            camera = bagio.camera_from_info(msg)
    stamps = sorted(s for s in poses if not images or s in imgs)
    if images and len(stamps) < len(imgs):
        logger.warning("%s: %d images have no pose and are skipped", bag, len(imgs) - len(stamps))
    missing = [t for t in [t_pose, t_info] + ([t_img] if images else []) if t not in seen]
    if missing:
        raise InputError(f"bag {bag} has no messages on {', '.join(missing)} (needed for the {cam} trajectory)")
    if not stamps:
        raise InputError(f"bag {bag} has no {'posed images' if images else 'poses'} of {cam}"
                         f"{' at its GNSS anchor stamps' if anchors_only else ''} (topics {t_img}, {t_pose})")
    gt = np.stack([gts[s] for s in stamps]) if all(s in gts for s in stamps) else None
    return Trajectory(traj, bag, [bagio.frame_identity(traj, cam, s) for s in stamps], np.asarray(stamps, np.int64),
                      camera, np.stack([poses[s] for s in stamps]), np.array([s in anchors for s in stamps]), gt,
                      [imgs[s] for s in stamps] if images else None)
