"""The ``Localizer`` (one query image → pose + covariance + diagnostics) and its CLI twin ``icdc localize``.

    icdc localize --map MAP_DIR --bag QUERY_BAG --extractor NAME [--weights W] --out RUN_DIR
                  [--map-bags BAG...] [--retrieval global|truth] [--global-descriptor thumbnail|torchscript:PATH]

The ``localizer`` node runs the same ``Localizer.localize`` on each replayed frame. Per query:
extract (``--extractor``), retrieve ``k`` map images (global descriptor, or the query's
ground-truth pose with ``truth``), 2D–3D matches, PnP + RANSAC + refinement (``pose.py``); fewer than
``min_inliers`` inliers is a failure (reported with its reason, no pose).

RUN_DIR: ``poses.txt`` (localized frames, T_w_c, docs/design.md §5), ``results_hloc.txt`` (hloc's
``localize_sfm`` results format: ``name qw qx qy qz tx ty tz`` of cam_from_world, name = the frame
identity), ``queries.jsonl`` (one line per query: ok, reason, inliers, matches, retrieved map images,
covariance, latency per stage) and ``summary.json`` (with errors against ``ground_truth/pose`` when the
bag has it).
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Mapping

import numpy as np
from tqdm import tqdm

from icdc_ros.data.poses_io import write_poses_txt
from icdc_ros.features.registry import (DEFAULT_EXTRACTOR, REGISTRY, Extractor, make_extractor,  # noqa: F401
                                        resolve_weights)
from icdc_ros.features.weights import WEIGHTS_HELP
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import invert, quat_wxyz_to_xyzw, quat_xyzw_to_wxyz, pose_from_tq, pose_to_tq
from icdc_ros.localization.pose import PoseConfig, PoseResult, localize_features
from icdc_ros.localization.reference_map import ReferenceMap, canonical_extractor, load_map, network_id, resolve_map_dir
from icdc_ros.localization.retrieval import GlobalRetrieval, retrieve_by_pose
from icdc_ros.sfm.frames import load_trajectory
from icdc_ros.sfm.report import pose_errors
from icdc_ros.utils import InputError, atomic_path, atomic_write_text, check_output_path, logger

RETRIEVALS = ("global", "truth")


class Localizer:
    """A (map, extractor) pair that localizes query images; map and query descriptors come from one
    network (checked at construction: a map from another extractor is refused)."""

    def __init__(self, m: ReferenceMap, extractor: Extractor, extractor_id: str, cfg: PoseConfig | None = None,
                 k: int = 10, retrieval: GlobalRetrieval | str | None = "thumbnail"):
        if canonical_extractor(m.extractor) != canonical_extractor(extractor.name) or m.network_id != extractor_id:
            raise InputError(f"the map's descriptors come from {m.network_id!r} (extractor {m.extractor}) but the "
                             f"query extractor is {extractor_id!r}: build the map with the query's extractor, or "
                             "re-describe it (ReferenceMap.redescribed)")
        m.check_usable()
        self.map, self.extractor, self.network_id = m, extractor, extractor_id
        self.cfg, self.k = cfg or PoseConfig(), int(k)
        if isinstance(retrieval, str):
            if m.images is None:
                raise InputError("global retrieval needs the map's images (give the map's bags)")
            retrieval = GlobalRetrieval(m.images, retrieval)
        self.retrieval = retrieval

    def with_network(self, m: ReferenceMap, extractor: Extractor, extractor_id: str) -> "Localizer":
        """A new Localizer on a re-described map and its extractor, sharing the global retrieval."""
        return Localizer(m, extractor, extractor_id, self.cfg, self.k, self.retrieval)

    def localize(self, image: np.ndarray, cam: PinholeCamera, T_prior: np.ndarray | None = None) -> PoseResult:
        """One query. ``T_prior`` (its ground-truth pose) selects retrieval by pose instead of the descriptor."""
        t0 = time.perf_counter()
        feats = self.extractor.extract(image)
        t1 = time.perf_counter()
        if T_prior is not None:
            retrieved = retrieve_by_pose(self.map.T_w_c, T_prior[None], self.k)
        elif self.retrieval is not None:
            retrieved = self.retrieval(image, self.k)
        else:
            raise InputError("no retrieval: give T_prior or a global descriptor")
        t2 = time.perf_counter()
        if len(feats["keypoints"]) == 0:
            res = PoseResult(False, "the image has no features")
        elif len(retrieved) == 0:
            res = PoseResult(False, "the query is outside the map (no map image near its pose)")
        else:
            res = localize_features(feats, cam, self.map, retrieved, self.cfg)
        res.retrieved = [int(i) for i in retrieved]
        res.timings_s.update(extraction=t1 - t0, retrieval=t2 - t1, total=time.perf_counter() - t0)
        return res


def result_record(name: str, res: PoseResult, m: ReferenceMap, network: str) -> dict:
    """JSON-able line of ``queries.jsonl`` (and of the node's diagnostics)."""
    rec = {"name": name, "ok": res.ok, "reason": res.reason, "matches": res.num_matches, "inliers": res.num_inliers,
           "retrieved": [m.names[i] for i in res.retrieved], "network": network,
           "latency_ms": {k: round(1e3 * v, 3) for k, v in res.timings_s.items()}}
    if res.ok:
        t, q = pose_to_tq(res.T_w_c)
        rec.update(t=t.tolist(), q_xyzw=q.tolist(), covariance=np.asarray(res.covariance).ravel().tolist())
    return rec


def write_hloc_results(path: Path, poses: Mapping[str, np.ndarray]) -> None:
    """hloc's ``localize_sfm`` results: ``name qw qx qy qz tx ty tz`` of cam_from_world (= T_w_c⁻¹)."""
    lines = []
    for name, T in poses.items():
        t, q = pose_to_tq(invert(np.asarray(T)))
        lines.append(" ".join([name, *map(repr, quat_xyzw_to_wxyz(q).tolist()), *map(repr, t.tolist())]) + "\n")
    atomic_write_text(path, "".join(lines))


def read_hloc_results(path: Path) -> dict[str, np.ndarray]:
    """{name: T_w_c} from an hloc results file (cam_from_world, w x y z)."""
    out = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            vals = np.array([float(v) for v in parts[1:8]])
            if len(vals) != 7:
                raise ValueError("expected name qw qx qy qz tx ty tz")
            out[parts[0]] = invert(pose_from_tq(vals[4:], quat_wxyz_to_xyzw(vals[:4])))
        except ValueError as exc:
            raise InputError(f"{path}:{n}: bad hloc result line {line!r}: {exc}") from exc
    return out


def map_images(map_dir: Path, bags: list[Path] | None) -> dict[str, np.ndarray]:
    """Frame identity → image from the map's bags (``--map-bags``, else the bags its report.json names)."""
    if not bags:
        rep = resolve_map_dir(map_dir) / "report.json"
        bags = [Path(b) for b in (json.loads(rep.read_text()).get("config", {}).get("bags", []) if rep.is_file() else [])]
    if not bags:
        raise InputError(f"map {map_dir}: no bags to read its images from; pass --map-bags")
    out = {}
    for b in bags:
        t = load_trajectory(b)
        out.update(zip(t.names, t.images))
    return out


def main(map_dir: Path, bag: Path, out: Path, extractor: str = DEFAULT_EXTRACTOR, weights: str | None = None,
         map_bags: list[Path] | None = None, retrieval: str = "global", global_descriptor: str = "thumbnail",
         k: int = 10, max_keypoints: int = 2048, cfg: PoseConfig | None = None, every: int = 1,
         extractor_options: str | dict | None = None, overwrite: bool = False) -> dict:
    out = Path(out)
    check_output_path(out, overwrite, "localize")
    if retrieval not in RETRIEVALS:
        raise InputError(f"--retrieval must be one of {RETRIEVALS}, not {retrieval!r}")
    resolve_weights(extractor, weights)  # a missing file (or a failed download) stops before the map is read
    images = map_images(map_dir, map_bags) if retrieval == "global" else None
    m = load_map(map_dir, images)
    ex = make_extractor(extractor, weights, max_keypoints, extractor_options)
    loc = Localizer(m, ex, network_id(extractor, weights), cfg, k, global_descriptor if retrieval == "global" else None)
    q = load_trajectory(bag)
    if retrieval == "truth" and q.T_gt is None:
        raise InputError(f"--retrieval truth: bag {bag} has no ground_truth/pose")
    idx = range(0, len(q), max(1, int(every)))
    records, poses = [], {}
    for i in tqdm(idx, desc=f"localize {q.traj}", unit="img", leave=False):
        res = loc.localize(q.images[i], q.camera, q.T_gt[i] if retrieval == "truth" else None)
        records.append(result_record(q.names[i], res, m, loc.network_id))
        if res.ok:
            poses[q.names[i]] = res.T_w_c
    summary = {"queries": len(records), "localized": len(poses), "map": str(map_dir), "bag": str(bag),
               "extractor": extractor, "network": loc.network_id, "retrieval": retrieval, "k": k,
               "pose_config": asdict(loc.cfg),
               "median_latency_ms": {s: float(np.median([r["latency_ms"].get(s, 0) for r in records])) if records else None
                                     for s in ("extraction", "retrieval", "matching", "pnp", "total")},
               "failures": {r["reason"]: sum(x["reason"] == r["reason"] for x in records) for r in records if not r["ok"]}}
    if q.T_gt is not None and poses:
        gt = {n: T for n, T in zip(q.names, q.T_gt)}
        dp, dr = pose_errors(np.stack(list(poses.values())), np.stack([gt[n] for n in poses]))
        summary["error"] = {"median_position_m": float(np.median(dp)), "median_rotation_deg": float(np.median(dr)),
                            "within_0.5m_5deg": float(np.mean((dp <= 0.5) & (dr <= 5)) * len(poses) / len(records))}
    with atomic_path(out, "localize") as tmp:
        tmp.mkdir()
        write_poses_txt(tmp / "poses.txt", poses, comment=f"icdc localize {q.traj} against {map_dir}")
        write_hloc_results(tmp / "results_hloc.txt", poses)
        atomic_write_text(tmp / "queries.jsonl", "".join(json.dumps(r) + "\n" for r in records))
        atomic_write_text(tmp / "summary.json", json.dumps(summary, indent=1) + "\n")
    logger.info("localized %d / %d queries of %s", len(poses), len(records), q.traj)
    return summary


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--map", type=Path, required=True, help="map directory (MAP_DIR, MAP_DIR/joint, or a reference map)")
    p.add_argument("--bag", type=Path, required=True, help="query trajectory bag")
    p.add_argument("--extractor", default=DEFAULT_EXTRACTOR, choices=sorted(REGISTRY))
    p.add_argument("--weights", default=None,
                   help=f"extractor weights (must be those the map was built with; {WEIGHTS_HELP})")
    p.add_argument("--map-bags", nargs="+", type=Path, default=None,
                   help="bags holding the map's images (global retrieval); default: those in the map's report.json")
    p.add_argument("--retrieval", default="global", choices=RETRIEVALS,
                   help="global descriptor, or the query's ground_truth/pose (oracle)")
    p.add_argument("--global-descriptor", default="thumbnail", help="thumbnail (default) | torchscript:PATH (e.g. NetVLAD)")
    p.add_argument("--k", type=int, default=10, help="map images retrieved per query")
    p.add_argument("--max-keypoints", type=int, default=2048)
    p.add_argument("--min-inliers", type=int, default=PoseConfig.min_inliers, help="below: not localized")
    p.add_argument("--max-error-px", type=float, default=PoseConfig.max_error_px, help="RANSAC threshold (px)")
    p.add_argument("--extractor-options", default="", help='JSON, e.g. \'{"min_size": 200}\' (R2D2 pyramid)')
    p.add_argument("--every", type=int, default=1, help="localize every N-th frame")
    p.add_argument("--out", type=Path, required=True, help="run directory")
    p.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    main(args.map, args.bag, args.out, args.extractor, args.weights, args.map_bags, args.retrieval,
         args.global_descriptor, args.k, args.max_keypoints,
         PoseConfig(min_inliers=args.min_inliers, max_error_px=args.max_error_px), args.every,
         args.extractor_options, args.overwrite)
    return 0
