"""Reference maps for localization: keypoints, descriptors and the 3D point of each keypoint.

A ``ReferenceMap`` is what the localizer matches against. It is built either

* from a trajectory and fixed poses (``build_reference_map``: the paper's benchmark maps, one per
  trajectory triangulated from its ground-truth poses with the extractor under test, as hloc's
  ``triangulation.py`` does), reusing ``sfm.refine``'s pair selection and verified matching and
  ``sfm.triangulate``'s tracks and fixed-pose triangulation; or
* read from a map directory (``load_map``): ``MAP_DIR``, ``MAP_DIR/joint`` or any directory with
  ``model/`` (COLMAP binary), ``features.h5`` and ``report.json`` (``icdc refine-map``'s layout, or
  ``save_map``'s).

Keypoints are ours (pixel centres at integers); COLMAP's +0.5 stays inside ``sfm.triangulate``.
``extractor`` names the network that made the descriptors (``report.json`` config.extractor) and
``network_id`` which weights (checkpoint sha256, or the extractor name): a query may only be matched
against a map with the same ``network_id``.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
import pycolmap
from tqdm import tqdm

from icdc_ros.data.poses_io import write_poses_txt
from icdc_ros.features.h5io import read_features, write_features
from icdc_ros.features.registry import Extractor
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.pairs import nearest_pairs
from icdc_ros.geometry.poses import invert, make_pose
from icdc_ros.sfm import triangulate as tri
from icdc_ros.sfm.frames import Trajectory
from icdc_ros.sfm.refine import MapConfig, match_and_verify
from icdc_ros.utils import InputError, atomic_path, atomic_write_text, logger


_CANONICAL = {"r2d2_default": "r2d2"}


def canonical_extractor(name: str) -> str:
    """Registry name → the name of the network it builds (``r2d2_default`` is ``r2d2``)."""
    return _CANONICAL.get(name, name)


def network_id(extractor: str, weights: str | Path | None = None, sha256: str | None = None) -> str:
    """Which network made descriptors: ``name`` (default weights) or ``name@<sha256[:16]>`` of the weights file."""
    if sha256 is None and weights:
        p = Path(weights)
        if not p.is_file():
            raise InputError(f"weights {p} not found")
        sha256 = hashlib.sha256(p.read_bytes()).hexdigest()
    return f"{canonical_extractor(extractor)}@{sha256[:16]}" if sha256 else canonical_extractor(extractor)


@dataclass
class ReferenceMap:
    names: list[str]
    cameras: list[PinholeCamera]
    T_w_c: np.ndarray                   # N×4×4
    keypoints: list[np.ndarray]         # per image K×2 float32 (ours)
    descriptors: list[np.ndarray]       # per image D×K
    point_ids: list[np.ndarray]         # per image K int64: index into points, −1 = no 3D point
    points: np.ndarray                  # P×3 world
    extractor: str
    network_id: str
    scales: list[np.ndarray | None] = field(default_factory=list)
    images: list[np.ndarray] | None = None  # needed to re-describe with another network

    def __len__(self) -> int:
        return len(self.names)

    @property
    def num_observations(self) -> int:
        return int(sum((p >= 0).sum() for p in self.point_ids))

    def check_usable(self, where: str = "map") -> None:
        """InputError unless the map has images with 3D points (an empty map cannot localize)."""
        if len(self) == 0 or len(self.points) == 0 or self.num_observations == 0:
            raise InputError(f"{where} is empty: {len(self)} images, {len(self.points)} 3D points")

    def redescribed(self, extractor: Extractor, network_id: str, progress: bool = False) -> "ReferenceMap":
        """A copy with every keypoint re-described by ``extractor`` (same keypoints and 3D points)."""
        if self.images is None:
            raise InputError("the map holds no images, so it cannot be re-described (give the map's bags)")
        it = zip(self.images, self.keypoints, self.scales or [None] * len(self))
        desc = [extractor.describe(img, kp, sc) if len(kp) else np.zeros((extractor.descriptor_dim, 0), np.float32)
                for img, kp, sc in (tqdm(list(it), desc="re-describe map", leave=False) if progress else it)]
        return replace(self, descriptors=desc, extractor=extractor.name, network_id=network_id)


def _reconstruction_arrays(rec: pycolmap.Reconstruction, names: Sequence[str], num_kps: Sequence[int]
                           ) -> tuple[np.ndarray, list[np.ndarray]]:
    """(P×3 points, per image keypoint → point index) of a model whose images are named ``names``."""
    pid_of = {pid: i for i, pid in enumerate(rec.point3D_ids())}
    points = np.array([rec.point3D(pid).xyz for pid in rec.point3D_ids()]).reshape(-1, 3)
    by_name = {im.name: im for im in rec.images.values()}
    ids = []
    for name, n in zip(names, num_kps):
        arr = np.full(n, -1, np.int64)
        im = by_name.get(name)
        if im is not None:
            for k, p2 in enumerate(im.points2D):
                if k < n and p2.has_point3D():
                    arr[k] = pid_of[p2.point3D_id]
        ids.append(arr)
    return points, ids


def build_reference_map(traj: Trajectory, T_w_c: np.ndarray, extractor: Extractor, network_id: str,
                        cfg: MapConfig | None = None, max_reproj_px: float = 2.0) -> tuple[ReferenceMap, pycolmap.Reconstruction]:
    """Triangulate ``traj``'s frames with the fixed poses ``T_w_c`` (N×4×4): extract, covisible
    pairs from the poses, mutual-NN matches verified by an essential matrix, tracks, DLT with the
    poses held fixed (observations over ``max_reproj_px`` dropped). No bundle adjustment: the
    reference poses are the truth."""
    cfg = cfg or MapConfig(extractor=extractor.name)
    if traj.images is None or len(traj) == 0:
        raise InputError(f"trajectory {traj.traj}: no images to build a reference map from")
    feats = {}
    for name, img in tqdm(list(zip(traj.names, traj.images)), desc=f"map {traj.traj}", unit="img", leave=False):
        feats[name] = extractor.extract(img)
        feats[name]["image_size"] = np.array([img.shape[1], img.shape[0]], np.int32)
    pairs = nearest_pairs([traj.frameset(T_w_c)], cfg.k_intra, 0, cfg.max_distance_m, cfg.max_angle_deg)
    verified, rejected = match_and_verify(pairs, feats, {n: traj.camera.K for n in traj.names}, cfg)
    kps = [feats[n]["keypoints"].astype(np.float64) for n in traj.names]
    index = {n: i for i, n in enumerate(traj.names)}
    tracks = tri.build_tracks([len(k) for k in kps], {(index[a], index[b]): m for (a, b), m in verified.items()})
    X, kept = tri.triangulate_tracks(tracks, kps, [traj.camera] * len(traj), T_w_c, max_reproj_px=max_reproj_px)
    rec = tri.build_reconstruction(traj.names, [traj.camera] * len(traj), [1] * len(traj), T_w_c, kps, X, kept)
    points, ids = _reconstruction_arrays(rec, traj.names, [len(k) for k in kps])
    logger.info("reference map %s: %d images, %d pairs verified of %d, %d points", traj.traj, len(traj),
                len(verified), len(pairs), len(points))
    return ReferenceMap(list(traj.names), [traj.camera] * len(traj), np.asarray(T_w_c, np.float64),
                     [feats[n]["keypoints"] for n in traj.names], [feats[n]["descriptors"] for n in traj.names],
                     ids, points, extractor.name, network_id, [feats[n].get("scales") for n in traj.names],
                     list(traj.images)), rec


def save_map(out: Path, m: ReferenceMap, rec: pycolmap.Reconstruction, bags: Sequence[Path] = (),
             report: dict | None = None) -> Path:
    """Write a map directory (``model/``, ``poses.txt``, ``features.h5``, ``report.json``) atomically."""
    out = Path(out)
    with atomic_path(out) as tmp:
        (tmp / "model").mkdir(parents=True)
        rec.write(str(tmp / "model"))
        write_poses_txt(tmp / "poses.txt", dict(zip(m.names, m.T_w_c)))
        with h5py.File(tmp / "features.h5", "w") as f:
            for i, n in enumerate(m.names):
                feats = {"keypoints": m.keypoints[i], "descriptors": m.descriptors[i],
                         "image_size": np.array([m.cameras[i].width, m.cameras[i].height], np.int32)}
                if m.scales and m.scales[i] is not None:
                    feats["scales"] = m.scales[i]
                write_features(f, n, feats)
        atomic_write_text(tmp / "report.json", json.dumps({"config": {"extractor": m.extractor, "network_id": m.network_id,
                                                                       "bags": [str(b) for b in bags]},
                                                            "points3D": len(m.points), **(report or {})}, indent=1) + "\n")
    return out


def resolve_map_dir(path: Path) -> Path:
    """MAP_DIR, MAP_DIR/joint or a model directory → the directory holding model/ and features.h5."""
    path = Path(path)
    for d in (path, path / "joint"):
        if (d / "model").is_dir() and (d / "features.h5").is_file():
            return d
    raise InputError(f"map {path}: no model/ and features.h5 there or in {path / 'joint'} (an empty or incomplete map?)")


def load_map(path: Path, images: dict[str, np.ndarray] | None = None, trajectories: Sequence[str] | None = None
             ) -> ReferenceMap:
    """Read a map directory (see the module docstring); ``images`` (frame identity → image) lets the
    map be re-described; ``trajectories`` keeps only those trajectories' images."""
    d = resolve_map_dir(path)
    try:
        rec = pycolmap.Reconstruction(str(d / "model"))
    except Exception as exc:  # noqa: BLE001 — pycolmap raises plain RuntimeErrors
        raise InputError(f"map {d}: cannot read model/ ({exc})") from exc
    try:
        report = json.loads((d / "report.json").read_text()) if (d / "report.json").is_file() else {}
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"map {d}: report.json is not valid JSON ({exc})") from exc
    if not isinstance(report, dict):
        raise InputError(f"map {d}: report.json is not a JSON object")
    extractor = (report.get("config") or {}).get("extractor")
    if not extractor:
        raise InputError(f"map {d}: report.json names no extractor (config.extractor)")
    conf = report.get("config") or {}
    nid = conf.get("network_id") or network_id(extractor, conf.get("weights"))
    imgs = sorted(rec.images.values(), key=lambda im: im.name)
    if trajectories is not None:
        imgs = [im for im in imgs if im.name.split("/")[0] in set(trajectories)]
    names, cams, T, kps, desc, scales = [], [], [], [], [], []
    for im in imgs:
        f = read_features(d / "features.h5", im.name)
        if missing := [k for k in ("keypoints", "descriptors") if k not in f]:
            raise InputError(f"map {d}: features.h5 has no {' and '.join(missing)} for image {im.name!r}")
        c = rec.camera(im.camera_id)
        fx, fy, cx, cy = c.params[:4] if c.model.name == "PINHOLE" else (c.params[0], c.params[0], *c.params[1:3])
        cams.append(PinholeCamera(c.width, c.height, fx, fy, cx - 0.5, cy - 0.5))
        cfw = im.cam_from_world()
        T.append(invert(make_pose(cfw.rotation.matrix(), cfw.translation)))
        names.append(im.name)
        kps.append(f["keypoints"])
        desc.append(f["descriptors"])
        scales.append(f.get("scales"))
    points, ids = _reconstruction_arrays(rec, names, [len(k) for k in kps])
    missing = [n for n in names if images is not None and n not in images]
    if images is not None and missing:
        raise InputError(f"map {d}: no image for {len(missing)} map frames (e.g. {missing[0]}) in the given bags")
    return ReferenceMap(names, cams, np.stack(T) if T else np.zeros((0, 4, 4)), kps, desc, ids, points, extractor,
                        str(nid), scales, [images[n] for n in names] if images is not None else None)
