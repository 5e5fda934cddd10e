"""Inputs of block NeRF training: a trajectory's frames from its bag (cam0, and cam1 when the bag has it),
the map's sparse points per frame (a COLMAP model read with pycolmap: image names are frame
identities, ``points2D`` with their ``point3D_id``), and the provenance hash of bags + map + config."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from icdc_ros.data import bagio
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import invert, make_pose
from icdc_ros.utils import InputError, logger


@dataclass
class Frames:
    """All frames of one trajectory (both cameras), stamp order, cam0 first per stamp."""
    traj: str
    names: list[str]
    cams: list[str]
    stamps_ns: np.ndarray
    cameras: list[PinholeCamera]
    T_w_c: np.ndarray                       # N×4×4: the map's pose when the map has the frame; a cam1 frame
                                            # whose cam0 is in the map: that pose × the bag's rig offset; else the bag's
    images: list[np.ndarray]                # H×W or H×W×3 uint8
    obs: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # i → (uv N×2, X_w N×3)

    def __len__(self) -> int:
        return len(self.names)

    def cam0_index(self) -> np.ndarray:
        return np.array([i for i, c in enumerate(self.cams) if c == "cam0"])


def find_model(map_dir: Path) -> Path:
    """The COLMAP model of MAP_DIR (``MAP_DIR/joint/`` or MAP_DIR itself)."""
    map_dir = Path(map_dir)
    for cand in (map_dir / "joint" / "model", map_dir / "joint", map_dir):  # refine-map: joint/model/
        if any((cand / f"images{ext}").is_file() for ext in (".bin", ".txt")):
            return cand
    raise InputError(f"map {map_dir}: no COLMAP model (images.bin) in {map_dir}/joint or {map_dir}")


def read_map_observations(model: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """{frame identity: (uv N×2 in our pixel convention, X_w N×3, T_w_c 4×4)} from a COLMAP model."""
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(model))
    except Exception as exc:
        raise InputError(f"map {model}: cannot read the COLMAP model ({exc})") from exc
    out = {}
    for img in rec.images.values():
        uv, X = [], []
        for p in img.points2D:
            if p.has_point3D():
                uv.append(np.asarray(p.xy) - 0.5)   # COLMAP centres at +0.5 → ours at integers
                X.append(rec.points3D[p.point3D_id].xyz)
        cfw = img.cam_from_world()
        T = invert(make_pose(cfw.rotation.matrix(), cfw.translation))
        out[img.name] = (np.array(uv, np.float64).reshape(-1, 2), np.array(X, np.float64).reshape(-1, 3), T)
    return out


def load_frames(bag: Path, observations: dict | None = None) -> Frames:
    """Frames of both cameras of a trajectory bag, with map poses and points attached."""
    from icdc_ros.sfm.frames import load_trajectory

    trajs = [load_trajectory(bag, "cam0")]
    topics = bagio.bag_topics(bag)  # compressed image topics appear under their raw names
    if bagio.topic(trajs[0].traj, f"{bagio.cam_ns('cam1')}/image_raw") in topics:   # stereo bag
        trajs.append(load_trajectory(bag, "cam1"))
    rows = sorted(((int(t.stamps_ns[i]), ci, t, i) for ci, t in enumerate(trajs) for i in range(len(t))),
                  key=lambda r: (r[0], r[1]))
    fr = Frames(trajs[0].traj, [], [], np.array([r[0] for r in rows], np.int64), [], np.zeros((len(rows), 4, 4)), [])
    for k, (_, ci, t, i) in enumerate(rows):
        name = t.names[i]
        fr.names.append(name)
        fr.cams.append("cam0" if ci == 0 else "cam1")
        fr.cameras.append(t.camera)
        fr.images.append(t.images[i])
        fr.T_w_c[k] = t.T_w_c[i]
        if observations and name in observations:
            uv, X, T = observations[name]
            fr.T_w_c[k] = T
            if len(uv):
                fr.obs[k] = (uv, X)
    if observations and len(trajs) > 1:   # the map has cam0: cam1 follows it through the bag's rig offset
        bag_pose = {(int(t.stamps_ns[i]), ci): t.T_w_c[i] for ci, t in enumerate(trajs) for i in range(len(t))}
        cam0_at = {int(fr.stamps_ns[k]): k for k in range(len(fr)) if fr.cams[k] == "cam0"}
        for k in range(len(fr)):
            s, k0 = int(fr.stamps_ns[k]), cam0_at.get(int(fr.stamps_ns[k]))
            if fr.cams[k] == "cam1" and k0 is not None and fr.names[k0] in observations and fr.names[k] not in observations:
                fr.T_w_c[k] = fr.T_w_c[k0] @ invert(bag_pose[(s, 0)]) @ bag_pose[(s, 1)]
    if observations is not None and not fr.obs:
        logger.warning("%s: the map has no points for any frame of %s", bag, fr.traj)
    return fr


def file_digest(paths: list[Path]) -> str:
    """sha256 of the files' names (relative) and bytes."""
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode())
        with open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()[:16]


def bag_digest(bag: Path) -> str:
    bag = Path(bag)
    bag = bag.parent if bag.is_file() else bag
    files = sorted(bag.glob("*.mcap")) + [bag / "metadata.yaml"]
    return file_digest([f for f in files if f.is_file()])


def model_digest(model: Path) -> str:
    files = sorted(p for p in Path(model).iterdir() if p.suffix in (".bin", ".txt") and p.is_file())
    return file_digest(files)
