"""``icdc refine-map``: joint map of a place from its trajectory bags (paper §III, docs/design.md §5).

    icdc refine-map --bags B1 B2 ... --out MAP_DIR [--pairs-too] [--gnss-only]

Pipeline (hloc's shape, our parts): poses from the importer (GNSS anchors + VIO placement) →
features (``--extractor``, SIFT by default; R2D2 by name) → covisible pairs from the poses
(``geometry.pairs.nearest_pairs``: n nearest intra and inter, distance and viewing-angle limits) →
mutual-NN matching (``features.matching``) + a robust essential-matrix check → tracks →
triangulation with the poses fixed → bundle adjustment (reprojection error, Cauchy loss).

GNSS anchoring (``--anchors``, measured in bench/RESULTS_refine.md):

* ``priors``: every pose free, tied by Gaussian priors to what the importer knows — each GNSS anchor's
  pose (σ ``gnss_sigma_m`` per axis on the centre, ``gnss_sigma_deg`` on the orientation), and the
  importer's motion between consecutive frames of a trajectory (the VIO, σ ``vio_rel_sigma`` of the
  step length per axis on the translation, ``vio_rel_sigma_deg_per_m`` on the rotation; none between
  two anchors, whose relative pose is GNSS noise), the reprojection residuals weighed by
  ``keypoint_sigma_px`` — COLMAP's absolute and relative pose-prior costs in pycolmap's Ceres problem.
  The anchors' independent GNSS noise averages out through the visual shape and the VIO chain.
  The VIO σ are the importer's step errors on the synthetic drives (bench/bench_refine.py). Optionally
  (``vio_sigma_m``) the VIO-placed frames' positions are priors too (off by default: they are functions
  of the anchors and the VIO).
* ``fixed`` holds the GNSS anchor frames constant and refines the VIO-placed frames and the points
  (anchors keep their GNSS noise and pass it on to the frames placed from them).
* ``aligned``: free BA (gauge held), then one similarity fitted to all anchor positions.
* ``auto`` (default): ``priors`` with ≥ 3 anchors, else ``fixed``.

``upsample`` 2 (SIFT on ×2 resized images: more keypoints for more extraction and matching time) helps
some small places and not others (bench/RESULTS_refine.md); off by default.

The paper matched with SuperPoint + SuperGlue and refined featuremetrically (PixSfM); neither is
available offline, so this is SIFT (or R2D2) + reprojection-error BA.

Writes ``MAP_DIR/joint/`` and, with ``--pairs-too``, ``MAP_DIR/pairs/<A>__<B>/`` (each: ``model/``
COLMAP binary model, ``poses.txt`` T_w_c, ``features.h5``, ``matches.h5`` (verified matches),
``pairs.txt`` (hloc), ``report.json`` + ``report.md``). ``--gnss-only`` builds the maps of the GNSS
frames only (the paper's benchmark maps).
"""
from __future__ import annotations

import argparse
import itertools
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np
import pycolmap
from tqdm import tqdm

from icdc_ros.data.poses_io import write_poses_txt
from icdc_ros.features.h5io import write_features, write_matches
from icdc_ros.features.matching import match_numpy
from icdc_ros.features.registry import DEFAULT_EXTRACTOR, REGISTRY, build_extractor
from icdc_ros.geometry.pairs import nearest_pairs, write_pairs_txt
from icdc_ros.geometry.poses import invert, umeyama_alignment
from icdc_ros.sfm import triangulate as tri
from icdc_ros.sfm.frames import Trajectory, load_trajectory
from icdc_ros.sfm.report import map_report, report_markdown
from icdc_ros.sfm.two_view import estimate_relative_pose
from icdc_ros.utils import InputError, atomic_path, atomic_write_text, check_output_path, logger


@dataclass
class MapConfig:
    extractor: str = DEFAULT_EXTRACTOR
    weights: str | None = None
    max_keypoints: int = 4096
    ratio: float | None = 0.9
    k_intra: int = 5
    k_inter: int = 5
    max_distance_m: float = 15.0
    max_angle_deg: float = 45.0
    min_inliers: int = 15
    threshold_px: float = 1.5
    anchors: str = "auto"  # 'auto' | 'priors' | 'fixed' | 'aligned' (see the module docstring)
    gnss_sigma_m: float = 0.03  # GNSS position noise per axis, for --anchors priors
    gnss_sigma_deg: float = 0.15  # GNSS orientation noise per axis
    vio_rel_sigma: float = 0.0042  # VIO step translation σ per axis, as a fraction of the step (bench/bench_refine.py)
    vio_rel_sigma_deg_per_m: float = 0.0115  # VIO step rotation σ per axis per metre (bench/bench_refine.py)
    vio_sigma_m: float | None = None  # priors: the VIO-placed frames' importer positions, σ per axis (None: none)
    keypoint_sigma_px: float = 0.3  # keypoint noise per axis (SIFT at the truth, synthetic): weighs reprojection vs priors
    upsample: float = 1.0  # images resized by this before extraction
    seed: int = 0


@dataclass
class Frames:
    """All frames of a map, flattened in trajectory then stamp order."""
    names: list[str]
    traj: list[str]
    cameras: list
    camera_ids: list[int]
    T_init: np.ndarray
    is_anchor: np.ndarray
    T_gt: np.ndarray | None

    @classmethod
    def of(cls, trajs: list[Trajectory]) -> "Frames":
        gt = None if any(t.T_gt is None for t in trajs) else np.concatenate([t.T_gt for t in trajs])
        return cls([n for t in trajs for n in t.names], [t.traj for t in trajs for _ in t.names],
                   [t.camera for t in trajs for _ in t.names], [k + 1 for k, t in enumerate(trajs) for _ in t.names],
                   np.concatenate([t.T_w_c for t in trajs]), np.concatenate([t.is_anchor for t in trajs]), gt)


def extract_all(trajs: list[Trajectory], cfg: MapConfig) -> dict[str, dict[str, np.ndarray]]:
    ex = build_extractor(cfg.extractor, cfg.weights, max_keypoints=cfg.max_keypoints)
    feats = {}
    up = cfg.upsample
    for t in trajs:
        for name, img in tqdm(list(zip(t.names, t.images)), desc=f"extract {t.traj}", unit="img", leave=False):
            f = ex.extract(cv2.resize(img, None, fx=up, fy=up, interpolation=cv2.INTER_CUBIC) if up != 1 else img)
            if up != 1:  # back to the original pixels (centres at integers: x = (x' + 0.5) / s − 0.5)
                f["keypoints"] = ((f["keypoints"] + 0.5) / up - 0.5).astype(np.float32)
            f["image_size"] = np.array([img.shape[1], img.shape[0]], np.int32)
            feats[name] = f
    return feats


def match_and_verify(pairs: list[tuple[str, str]], feats: dict, K: dict[str, np.ndarray], cfg: MapConfig
                     ) -> tuple[dict[tuple[str, str], np.ndarray], dict[str, int]]:
    """Mutual-NN matches of each pair kept only when a robust essential matrix has ≥ ``min_inliers``
    inliers; returns ({pair: M×2 inlier matches}, counts of rejected pairs by reason)."""
    out, rejected = {}, {"no_features": 0, "few_matches": 0, "geometry": 0}
    for a, b in tqdm(pairs, desc="match", unit="pair", leave=False):
        fa, fb = feats[a], feats[b]
        if fa["keypoints"].shape[0] < 8 or fb["keypoints"].shape[0] < 8:
            rejected["no_features"] += 1
            continue
        m0, _ = match_numpy(fa["descriptors"], fb["descriptors"], ratio=cfg.ratio)
        idx = np.flatnonzero(m0 >= 0)
        if len(idx) < cfg.min_inliers:
            rejected["few_matches"] += 1
            continue
        m = np.stack([idx, m0[idx]], -1)
        res = estimate_relative_pose(fa["keypoints"][m[:, 0]], fb["keypoints"][m[:, 1]], K[a], K[b], "opencv",
                                     cfg.threshold_px, cfg.seed)
        if not res.ok or res.num_inliers < cfg.min_inliers:
            rejected["geometry"] += 1
            continue
        out[(a, b)] = m[res.inliers]
    return out, rejected


def resolve_anchor_mode(cfg: MapConfig, n_anchors: int) -> str:
    """``cfg.anchors`` with ``auto`` resolved: priors with ≥ 3 anchors, else fixed (see the module docstring)."""
    if cfg.anchors != "auto":
        return cfg.anchors
    return "priors" if n_anchors >= 3 else "fixed"


def pose_priors(fr: Frames, cfg: MapConfig) -> tuple[list[tri.PosePrior], list[tri.RelativePosePrior]]:
    """The ``priors`` mode's priors from the importer's poses (see the module docstring). A step's σ
    scales with its length, taken as at least 0.5 m (a standing vehicle's VIO is not exact either)."""
    absolute = [tri.PosePrior(i, fr.T_init[i], cfg.gnss_sigma_m, np.radians(cfg.gnss_sigma_deg))
                for i in np.flatnonzero(fr.is_anchor)]
    if cfg.vio_sigma_m is not None:
        absolute += [tri.PosePrior(i, fr.T_init[i], cfg.vio_sigma_m) for i in np.flatnonzero(~fr.is_anchor)]
    relative = []
    for i in range(len(fr.names) - 1):
        if fr.traj[i] != fr.traj[i + 1] or (fr.is_anchor[i] and fr.is_anchor[i + 1]):
            continue
        T_i_j = invert(fr.T_init[i]) @ fr.T_init[i + 1]
        d = max(float(np.linalg.norm(T_i_j[:3, 3])), 0.5)
        relative.append(tri.RelativePosePrior(i, i + 1, T_i_j, cfg.vio_rel_sigma * d,
                                              np.radians(cfg.vio_rel_sigma_deg_per_m * d)))
    return absolute, relative


def build_map(fr: Frames, feats: dict, verified: dict, cfg: MapConfig) -> tuple[pycolmap.Reconstruction, np.ndarray, dict]:
    """Triangulate with the initial poses, then BA as ``cfg.anchors`` says. Returns (model, T_w_c, log)."""
    index = {n: i for i, n in enumerate(fr.names)}
    kps = [feats[n]["keypoints"].astype(np.float64) for n in fr.names]
    m_idx = {(index[a], index[b]): m for (a, b), m in verified.items() if a in index and b in index}
    tracks = tri.build_tracks([len(k) for k in kps], m_idx)
    anchors = np.flatnonzero(fr.is_anchor)
    if len(anchors) == 0:
        raise InputError("no GNSS anchor frame among the map's frames: nothing fixes the world frame")
    log: dict = {"tracks": len(tracks), "stages": []}
    T = fr.T_init.copy()
    rec = None
    mode = resolve_anchor_mode(cfg, len(anchors))
    priors = mode == "priors" and len(anchors) >= 3
    aligned = mode == "aligned" and len(anchors) >= 3  # both need 3 anchors, else anchors stay fixed
    log["anchors"] = "priors" if priors else ("aligned" if aligned else "fixed")
    if priors:
        absolute, relative = pose_priors(fr, cfg)
        log["priors"] = {"absolute": len(absolute), "relative": len(relative)}
    for thr in (4.0, 2.0):  # triangulate, BA, filter; again re-triangulated from the refined poses
        X, kept = tri.triangulate_tracks(tracks, kps, fr.cameras, T, max_reproj_px=thr)
        rec = tri.build_reconstruction(fr.names, fr.cameras, fr.camera_ids, T, kps, X, kept)
        if priors:
            st = tri.bundle_adjust_pose_priors(rec, absolute, relative, cfg.keypoint_sigma_px)
        else:
            st = tri.bundle_adjust(rec, anchors)
        removed = tri.filter_observations(rec, thr)
        T = tri.poses_of(rec, len(fr.names))
        log["stages"].append({"stage": f"anchors_{'priors' if priors else 'fixed'}_{thr:g}px", "points": rec.num_points3D(),
                              "removed_obs": removed, **asdict(st)})
    if aligned:
        fixed = pycolmap.Reconstruction(rec)
        st = tri.bundle_adjust(rec, fix_gauge=True)
        removed = tri.filter_observations(rec, 2.0)
        T_vis = tri.poses_of(rec, len(fr.names))
        s, R, t = umeyama_alignment(T_vis[anchors, :3, 3], fr.T_init[anchors, :3, 3])
        rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(R), t))
        T_al = tri.poses_of(rec, len(fr.names))
        resid = np.linalg.norm(T_al[anchors, :3, 3] - fr.T_init[anchors, :3, 3], axis=1)
        log["stages"].append({"stage": "free_aligned", "points": rec.num_points3D(), "removed_obs": removed,
                              "sim3_scale": s, "anchor_residual_rms_m": float(np.sqrt(np.mean(resid ** 2))), **asdict(st)})
        if not st.converged and st.final_cost > st.initial_cost or np.sqrt(np.mean(resid ** 2)) > 1.0:
            logger.warning("free BA + alignment disagrees with GNSS (rms %.2f m): keeping anchors fixed", np.sqrt(np.mean(resid ** 2)))
            rec, log["fallback"] = fixed, "anchors_fixed"
        else:
            T = T_al
    return rec, tri.poses_of(rec, len(fr.names)), log


def write_map(out: Path, fr: Frames, feats: dict, verified: dict, pairs: list, rec, T: np.ndarray, report: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "model").mkdir()
    rec.write(str(out / "model"))
    write_poses_txt(out / "poses.txt", dict(zip(fr.names, T)))
    write_pairs_txt(out / "pairs.txt", pairs)
    with h5py.File(out / "features.h5", "w") as f:
        for n in fr.names:
            write_features(f, n, feats[n])
    with h5py.File(out / "matches.h5", "w") as f:
        for (a, b), m in verified.items():
            m0 = np.full(len(feats[a]["keypoints"]), -1, np.int32)
            m0[m[:, 0]] = m[:, 1]
            write_matches(f, a, b, m0, (m0 >= 0).astype(np.float32))
    atomic_write_text(out / "report.json", json.dumps(report, indent=1) + "\n")
    atomic_write_text(out / "report.md", report_markdown(report))


def main(bags: list[Path], out: Path, pairs_too: bool = False, gnss_only: bool = False, cfg: MapConfig | None = None,
         overwrite: bool = False) -> Path:
    cfg = cfg or MapConfig()
    out = Path(out)
    check_output_path(out, overwrite, "refine-map")
    if cfg.anchors not in ("auto", "aligned", "fixed", "priors"):
        raise InputError(f"--anchors must be auto, priors, fixed or aligned, not {cfg.anchors!r}")
    if not (min(cfg.gnss_sigma_m, cfg.gnss_sigma_deg, cfg.vio_rel_sigma, cfg.vio_rel_sigma_deg_per_m,
                cfg.keypoint_sigma_px, cfg.upsample) > 0
            and (cfg.vio_sigma_m is None or cfg.vio_sigma_m > 0)):
        raise InputError("--gnss-sigma-m/-deg, --vio-rel-sigma, --vio-rel-sigma-deg-per-m, --vio-sigma-m, "
                         "--keypoint-sigma-px and --upsample must be positive")
    t0 = time.perf_counter()
    trajs = [load_trajectory(b, anchors_only=gnss_only) for b in tqdm(bags, desc="read bags", unit="bag", leave=False)]
    if len({t.traj for t in trajs}) != len(trajs):
        raise InputError("two bags hold the same trajectory: " + ", ".join(t.traj for t in trajs))
    feats = extract_all(trajs, cfg)
    K = {n: t.camera.K for t in trajs for n in t.names}
    pairs = nearest_pairs([t.frameset() for t in trajs], cfg.k_intra, cfg.k_inter, cfg.max_distance_m, cfg.max_angle_deg)
    verified, rejected = match_and_verify(pairs, feats, K, cfg)
    logger.info("%d pairs, %d verified (rejected: %s)", len(pairs), len(verified), rejected)
    groups = [("joint", trajs)] + ([(f"pairs/{a.traj}__{b.traj}", [a, b]) for a, b in itertools.combinations(trajs, 2)]
                                   if pairs_too else [])
    with atomic_path(out, "refine-map") as tmp:
        for sub, group in groups:
            fr = Frames.of(group)
            names = set(fr.names)
            sub_pairs = [p for p in pairs if p[0] in names and p[1] in names]
            sub_ver = {p: m for p, m in verified.items() if p[0] in names and p[1] in names}
            rec, T, log = build_map(fr, feats, sub_ver, cfg)
            report = map_report(fr, rec, T, log, {"pairs": len(sub_pairs), "verified": len(sub_ver),
                                                  "rejected": rejected if sub == "joint" else None},
                                {**asdict(cfg), "bags": [str(b) for b in bags], "gnss_only": gnss_only})
            write_map(tmp / sub, fr, feats, sub_ver, sub_pairs, rec, T, report)
            logger.info("%s: %s", sub, report.get("summary"))
    logger.info("wrote %s in %.1f s", out, time.perf_counter() - t0)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bags", nargs="+", type=Path, required=True, help="trajectory bags of one place")
    parser.add_argument("--out", type=Path, required=True, help="map directory (joint/, pairs/)")
    parser.add_argument("--pairs-too", action="store_true", help="also the per-trajectory-pair maps pairs/<A>__<B>/")
    parser.add_argument("--gnss-only", action="store_true", help="use the GNSS anchor frames only (benchmark maps)")
    parser.add_argument("--extractor", default=DEFAULT_EXTRACTOR, choices=sorted(REGISTRY), help="local features")
    parser.add_argument("--weights", default=None, help="extractor weights (learned extractors)")
    parser.add_argument("--max-keypoints", type=int, default=4096)
    parser.add_argument("--k-intra", type=int, default=5, help="nearest frames of the same trajectory per frame")
    parser.add_argument("--k-inter", type=int, default=5, help="nearest frames of each other trajectory per frame")
    parser.add_argument("--max-distance-m", type=float, default=15.0, help="pair distance limit (camera centres)")
    parser.add_argument("--max-angle-deg", type=float, default=45.0, help="pair viewing-direction limit")
    parser.add_argument("--anchors", default="auto", choices=("auto", "priors", "fixed", "aligned"),
                        help="GNSS anchor poses and VIO steps as priors of a free BA, anchors held fixed in BA, or "
                             "free BA aligned onto them by one similarity; auto: priors with >= 3 anchors")
    d = MapConfig()
    parser.add_argument("--gnss-sigma-m", type=float, default=d.gnss_sigma_m, help="GNSS position σ per axis (priors)")
    parser.add_argument("--gnss-sigma-deg", type=float, default=d.gnss_sigma_deg, help="GNSS orientation σ per axis")
    parser.add_argument("--vio-rel-sigma", type=float, default=d.vio_rel_sigma,
                        help="σ per axis of a VIO step's translation, as a fraction of the step length")
    parser.add_argument("--vio-rel-sigma-deg-per-m", type=float, default=d.vio_rel_sigma_deg_per_m,
                        help="σ per axis of a VIO step's rotation, degrees per metre of the step")
    parser.add_argument("--vio-sigma-m", type=float, default=0.0,
                        help="σ per axis of position priors on the VIO-placed frames (0: none, the default)")
    parser.add_argument("--keypoint-sigma-px", type=float, default=d.keypoint_sigma_px,
                        help="keypoint noise per axis, weighs the reprojection residuals against the priors")
    parser.add_argument("--upsample", type=float, default=1.0, help="resize images by this before extraction")
    parser.add_argument("--seed", type=int, default=0, help="seed of the robust estimators")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing MAP_DIR")


def run(args: argparse.Namespace) -> int:
    cfg = MapConfig(extractor=args.extractor, weights=args.weights, max_keypoints=args.max_keypoints,
                    k_intra=args.k_intra, k_inter=args.k_inter, max_distance_m=args.max_distance_m,
                    max_angle_deg=args.max_angle_deg, anchors=args.anchors, gnss_sigma_m=args.gnss_sigma_m,
                    gnss_sigma_deg=args.gnss_sigma_deg, vio_rel_sigma=args.vio_rel_sigma,
                    vio_rel_sigma_deg_per_m=args.vio_rel_sigma_deg_per_m, vio_sigma_m=args.vio_sigma_m or None,
                    keypoint_sigma_px=args.keypoint_sigma_px, upsample=args.upsample, seed=args.seed)
    main(args.bags, args.out, args.pairs_too, args.gnss_only, cfg, args.overwrite)
    return 0
