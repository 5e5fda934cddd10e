"""Per-query localization latency (issue 4 benchmark): retrieval, extraction, matching and PnP
separately, at 400×200 and 800×400, side by side in the same run with hloc's ``localize_sfm`` on the
same map (COLMAP model), the same features.h5 / matches.h5 and the same retrieval pairs.

Per resolution: a synthetic place (``icdc synth`` generator, custom ``Preset``: one straight place,
``--domains`` trajectories (default: one, overcast; a further one, e.g. ``snow``, sees a barrier and
gives cross-domain queries) × ``--frames`` frames, mono; no sunny domain: its shadow rays make
rendering ~5× slower on CPU) in ``--workdir``; reference map = the first trajectory's even frames
triangulated with their true poses (``build_reference_map``, SIFT 2048 kp, the project's default
extractor); queries = the odd frames of every trajectory.

* ours: ``Localizer.localize`` (global ``thumbnail`` retrieval, k map images), whose ``timings_s``
  already holds extraction / retrieval / matching (k × mutual-NN + 2D–3D gathering) / pnp
  (pycolmap LO-RANSAC PnP + refinement + our covariance); one warm-up query is not counted.
* hloc: the map is saved as a COLMAP model + features.h5; the query features, our matcher's
  matches (query ↔ the map keypoints with a 3D point, written with indices into all the image's
  keypoints) and our retrieved images (pairs file) are written in hloc's layout; then
  ``hloc.localize_sfm.main`` runs on them (wall time / query), and, for the per-query split,
  its own ``pose_from_cluster`` per query with ``QueryLocalizer.localize`` timed (PnP) — the rest is
  hloc's 2D–3D gathering (h5 reads of keypoints and matches + lookup). hloc has no extraction,
  retrieval or matching stage in ``localize_sfm`` (they are precomputed files), so the like-with-like
  comparison is our pnp vs hloc's PnP, and our matching vs hloc's gathering + the matching it read.

hloc is imported from a checkout outside the tree (``--hloc``, default /tmp/hloc: a copy of
github.com/cvg/Hierarchical-Localization's ``hloc/`` package), never from the repository.

Run: .venv/bin/python bench/bench_localization.py [--frames 24] [--k 10] [--hloc /tmp/hloc]
Appends a section to bench/RESULTS_localization.md (``--no-write``: print only).
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import shutil
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pycolmap

from icdc_ros.data.synth import generate
from icdc_ros.data.synth.domains import PlaceSpec, Preset, TrajectorySpec
from icdc_ros.features.h5io import write_features, write_matches
from icdc_ros.features.matching import match_numpy
from icdc_ros.features.registry import DEFAULT_EXTRACTOR, build_extractor
from icdc_ros.localization.localize import Localizer, read_hloc_results
from icdc_ros.localization.pose import PoseConfig, matches_2d3d
from icdc_ros.localization.reference_map import build_reference_map, network_id, save_map
from icdc_ros.localization.retrieval import GlobalRetrieval
from icdc_ros.sfm.frames import load_trajectory
from icdc_ros.sfm.refine import MapConfig
from icdc_ros.sfm.report import pose_errors
from icdc_ros.utils import cpu_model, display_paths, logger

HERE = Path(__file__).resolve().parent
STAGES = ("retrieval", "extraction", "matching", "pnp", "total")



def loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def stats(ms: list[float]) -> str:
    """``median / p90`` in ms."""
    return f"{np.median(ms):.1f} / {np.percentile(ms, 90):.1f}" if ms else "–"


def place(workdir: Path, w: int, h: int, frames: int, domains: list[str]) -> Path:
    """The synthetic place at w×h (generated once; reused if present). Returns its bags/P1 dir."""
    out = workdir / f"synth_{w}x{h}_{frames}_{'-'.join(domains)}"
    if not (out / "bags" / "P1").is_dir():
        specs = tuple(TrajectorySpec(d, ("barrier",) if i else ()) for i, d in enumerate(domains))
        pre = Preset(f"bench{w}", w, h, frames, length_m=2.2 * frames, rate_hz=5.0, stereo=False,
                     places=(PlaceSpec("P1", "straight", specs),))
        t0 = time.perf_counter()
        generate(out, pre, seed=0, overwrite=True)
        logger.info("synth %dx%d: %.1f s", w, h, time.perf_counter() - t0)
    return out / "bags" / "P1"


def import_hloc(hloc_dir: Path):
    """The ``hloc`` package of a checkout outside the tree (``hloc_dir/hloc``), loaded with importlib
    (sys.path is left alone); its submodules then import as ``hloc.*``."""
    if "hloc" not in sys.modules:
        pkg = Path(hloc_dir) / "hloc"
        if not (pkg / "__init__.py").is_file():
            raise SystemExit(f"no hloc package at {pkg} (see this file's docstring)")
        spec = importlib.util.spec_from_file_location("hloc", pkg / "__init__.py",
                                                      submodule_search_locations=[str(pkg)])
        module = importlib.util.module_from_spec(spec)
        sys.modules["hloc"] = module
        spec.loader.exec_module(module)
    return importlib.import_module("hloc")


def export_for_hloc(d: Path, map_dir: Path, m, ex, queries, retrieved: dict[str, list[int]], ratio) -> dict[str, set]:
    """features.h5 (map + queries), matches.h5 (our matcher), pairs.txt (our retrieval), queries.txt.
    Returns each query's set of distinct 2D–3D correspondences of ``pose.matches_2d3d`` (u v X Y Z)."""
    d.mkdir(parents=True, exist_ok=True)
    feats_path, matches_path = d / "features.h5", d / "matches.h5"
    for p in (feats_path, matches_path):
        p.unlink(missing_ok=True)
    with h5py.File(map_dir / "features.h5", "r") as src, h5py.File(feats_path, "w") as dst:
        for n in m.names:
            src.copy(src[n], dst, name=n)
    pairs, qlines, corr = [], [], {}
    with h5py.File(feats_path, "a") as ff, h5py.File(matches_path, "w") as fm:
        for name, img, cam in queries:
            f = ex.extract(img)  # deterministic: the features Localizer.localize used
            write_features(ff, name, {"keypoints": f["keypoints"], "descriptors": f["descriptors"],
                                      "image_size": np.array([img.shape[1], img.shape[0]], np.int32)})
            uv, X = matches_2d3d(f["descriptors"], f["keypoints"], m, retrieved[name], ratio)
            corr[name] = {tuple(np.round(np.r_[a, b], 3)) for a, b in zip(uv, X)}
            qlines.append(f"{name} PINHOLE {cam.width} {cam.height} {cam.fx} {cam.fy} {cam.cx + 0.5} {cam.cy + 0.5}\n")
            for i in retrieved[name]:
                pairs.append(f"{name} {m.names[i]}\n")
                has3d = np.flatnonzero(m.point_ids[i] >= 0)
                m0 = np.full(len(f["keypoints"]), -1, np.int32)
                s0 = np.zeros(len(f["keypoints"]), np.float32)
                if len(has3d) and len(f["keypoints"]):  # as pose.matches_2d3d
                    mm, ss = match_numpy(f["descriptors"], m.descriptors[i][:, has3d], ratio=ratio)
                    ok = mm >= 0
                    m0[ok], s0 = has3d[mm[ok]], ss
                write_matches(fm, name, m.names[i], m0, s0)
    (d / "pairs.txt").write_text("".join(pairs))
    (d / "queries.txt").write_text("".join(qlines))
    return corr


class HlocSide:
    """hloc's ``localize_sfm`` on exported files: ``main`` once (wall time, results file), then
    ``query(name)``: its own ``pose_from_cluster`` with ``QueryLocalizer.localize`` timed (PnP)."""

    def __init__(self, hloc_dir: Path, d: Path, model: Path, cfg: PoseConfig, names: list[str]):
        import logging

        import_hloc(hloc_dir)
        from hloc import localize_sfm
        from hloc.utils.parsers import parse_image_lists, parse_retrieval
        logging.getLogger("hloc").setLevel(logging.WARNING)
        self.d, self.cfg, self.lsfm = d, cfg, localize_sfm
        t0 = time.perf_counter()
        localize_sfm.main(model, d / "queries.txt", d / "pairs.txt", d / "features.h5", d / "matches.h5",
                          d / "results.txt", ransac_thresh=cfg.max_error_px)
        self.main_wall_s = time.perf_counter() - t0
        full = {n.split("/")[-1]: n for n in names}  # hloc's results name = the last path component
        self.poses = {full[n]: T for n, T in read_hloc_results(d / "results.txt").items()}
        self.rec = pycolmap.Reconstruction(str(model))
        timed = {"pnp": 0.0}

        class Timed(localize_sfm.QueryLocalizer):
            def localize(self, *a, **kw):
                t = time.perf_counter()
                ret = super().localize(*a, **kw)
                timed["pnp"] = time.perf_counter() - t
                return ret

        self.timed, self.loc = timed, Timed(self.rec, {"estimation": {"ransac": {"max_error": cfg.max_error_px}}})
        self.ids = {im.name: i for i, im in self.rec.images.items()}
        self.qcams = dict(parse_image_lists(d / "queries.txt", with_intrinsics=True))
        self.retr = parse_retrieval(d / "pairs.txt")

    def query(self, q: str) -> dict:
        """Timings (s), ok (≥ min_inliers) and the distinct 2D–3D correspondence set of one query."""
        t = time.perf_counter()
        ret, log = self.lsfm.pose_from_cluster(self.loc, q, self.qcams[q], [self.ids[n] for n in self.retr[q]],
                                               self.d / "features.h5", self.d / "matches.h5")
        tot = time.perf_counter() - t
        X = [self.rec.points3D[i].xyz for i in log["points3D_ids"]]
        return {"gathering": tot - self.timed["pnp"], "pnp": self.timed["pnp"], "total": tot,
                "correspondences": len(X), "ok": ret is not None and ret["num_inliers"] >= self.cfg.min_inliers,
                "corr": {tuple(np.round(np.r_[a, b], 3)) for a, b in zip(log["keypoints_query"] - 0.5, X)}}


def bench_resolution(args, w: int, h: int) -> dict:
    """Map, one untimed pass of ours (retrieval for the pairs file, warm-up), export, then ours and
    hloc interleaved query by query (``--repeats`` rounds), so that both see the same machine load."""
    bags = place(args.workdir, w, h, args.frames, args.domains)
    trajs = [load_trajectory(next(bags.glob(f"P1_{dom}*"))) for dom in args.domains]
    ref = trajs[0]
    ex = build_extractor(DEFAULT_EXTRACTOR, max_keypoints=args.max_keypoints)
    nid = network_id(DEFAULT_EXTRACTOR)
    mt = ref.subset(np.arange(0, len(ref), 2))
    t0 = time.perf_counter()
    m, rec = build_reference_map(mt, mt.T_gt, ex, nid, MapConfig(extractor=DEFAULT_EXTRACTOR, max_keypoints=args.max_keypoints))
    map_s = time.perf_counter() - t0
    map_dir = args.workdir / f"map_{w}x{h}"
    if map_dir.exists():
        shutil.rmtree(map_dir)
    save_map(map_dir, m, rec)
    cfg = PoseConfig()
    loc = Localizer(m, ex, nid, cfg, args.k, GlobalRetrieval(m.images, "thumbnail"))
    queries = [(t.names[i], t.images[i], t.camera, t.T_gt[i], t.traj) for t in trajs for i in range(1, len(t), 2)]
    retrieved, ok, poses = {}, {}, {}
    for name, img, cam, _, _ in queries:  # untimed first pass
        res = loc.localize(img, cam)
        retrieved[name], ok[name] = res.retrieved, res.ok
        if res.ok:
            poses[name] = res.T_w_c
    out = {"resolution": f"{w}×{h}", "map_images": len(m), "points3D": len(m.points), "map_build_s": map_s,
           "queries": len(queries), "ours": [], "ours_ok": ok, "hloc": None, "hloc_error": None}
    gt = {q[0]: q[3] for q in queries}
    intra = {q[0]: q[4] == ref.traj for q in queries}

    def acc(p: dict, okd: dict) -> str:
        res = []
        for part in (True, False):
            names = [n for n in okd if intra[n] == part]
            good = 0
            for n in names:
                if okd[n] and n in p:
                    dp, dr = pose_errors(p[n][None], gt[n][None])
                    good += bool(dp[0] <= 0.5 and dr[0] <= 5)
            res.append(f"{100 * good / len(names):.0f} %" if names else "–")
        return " / ".join(res)

    out["ours_acc"] = acc(poses, ok)
    hl = corr = None
    try:
        hd = args.workdir / f"hloc_{w}x{h}"
        corr = export_for_hloc(hd, map_dir, m, ex, [(q[0], q[1], q[2]) for q in queries], retrieved, cfg.ratio)
        hl = HlocSide(args.hloc, hd, map_dir / "model", cfg, [q[0] for q in queries])
        hl.query(queries[0][0])  # warm-up
    except Exception as exc:  # noqa: BLE001 — report ours alone, and why
        logger.exception("hloc side failed")
        out["hloc_error"], hl = f"{type(exc).__name__}: {exc}", None
    per, hok, same = [], {}, {}
    for name, img, cam, _, _ in queries * args.repeats:
        res = loc.localize(img, cam)
        out["ours"].append({s: 1e3 * res.timings_s.get(s, 0.0) for s in STAGES} | {"correspondences": res.num_matches})
        if hl is not None:
            r = hl.query(name)
            hok[name], same[name] = r["ok"], r.pop("corr") == corr[name]
            per.append(r)
    if hl is not None:
        h = {"main_wall_s": hl.main_wall_s, "per_query": per, "ok": hok, "acc": acc(hl.poses, hok),
             "same_corr": sum(same.values())}
        both = [n for n in poses if hok.get(n)]
        if both:
            dp, dr = pose_errors(np.stack([poses[n] for n in both]), np.stack([hl.poses[n] for n in both]))
            h["agreement"] = f"{len(both)} both localized; ours vs hloc median {1e3 * np.median(dp):.1f} mm, {np.median(dr):.3f}°"
        out["hloc"] = h
    return out


def section(results: list[dict], args, cmd: str, wall: float, load0: str, load1: str, hloc_commit: str) -> str:
    L = [f"\n## Per-query latency, ours vs hloc `localize_sfm` (synthetic place, SIFT {args.max_keypoints} kp, "
         f"k = {args.k}, global `thumbnail` retrieval)\n",
         f"Command: `{cmd}` ({wall:.0f} s wall, synthesis of the places included when not cached).",
         f"Machine: {cpu_model()}, {os.cpu_count()} cores, shared with other engineers' jobs: load average "
         f"{load0} at the start, {load1} at the end (1/5/15 min) — absolute figures are inflated and noisy, "
         "ratios in one run are the comparable part. CPU only; pycolmap "
         f"{pycolmap.__version__}; hloc {hloc_commit} (checkout outside the tree, `localize_sfm` imported with importlib).",
         f"Place: straight road, trajectories {', '.join(args.domains)} × {args.frames} frames at 5 Hz (~2.2 m apart); "
         f"map = the {args.domains[0]} even frames triangulated with their true poses; queries = the odd frames of every "
         "trajectory (intra / cross; \"–\" below = no cross queries), each "
         f"localized {args.repeats}× (timing samples = queries × {args.repeats}), ours and hloc interleaved query by "
         "query so that both see the same load; an untimed first pass of ours (which also gives the pairs file) and "
         "one hloc warm-up query are not counted.\n",
         "Median / p90 ms per query:\n",
         "| resolution | side | retrieval | extraction | matching | PnP | total | 2D–3D corr. (median) | within 0.5 m, 5° intra / cross |",
         "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        o = r["ours"]
        L.append(f"| {r['resolution']} | ours (`Localizer.localize`) | " + " | ".join(stats([q[s] for q in o]) for s in STAGES)
                 + f" | {np.median([q['correspondences'] for q in o]):.0f} | {r['ours_acc']} |")
        hl = r["hloc"]
        if hl is None:
            L.append(f"| {r['resolution']} | hloc | not run: {r['hloc_error']} | | | | | | |")
            continue
        p = hl["per_query"]
        L.append(f"| {r['resolution']} | hloc `pose_from_cluster` | (pairs file) | (features.h5) | "
                 f"{stats([1e3 * q['gathering'] for q in p])} (h5 lookup + gathering) | {stats([1e3 * q['pnp'] for q in p])} | "
                 f"{stats([1e3 * q['total'] for q in p])} | {np.median([q['correspondences'] for q in p]):.0f} | {hl['acc']} |")
    L.append("")
    for r in results:
        hl = r["hloc"]
        extra = "" if hl is None else (
            f"; hloc `localize_sfm.main` end to end {1e3 * hl['main_wall_s'] / r['queries']:.1f} ms/query "
            f"({hl['main_wall_s']:.2f} s for {r['queries']} queries, including its model load "
            "and log pickling); distinct 2D–3D correspondence sets identical to "
            f"ours for {hl['same_corr']} / {r['queries']} queries; {hl.get('agreement', 'no query localized by both')}")
        L.append(f"- {r['resolution']}: map {r['map_images']} images, {r['points3D']} points, built in "
                 f"{r['map_build_s']:.1f} s; {r['queries']} queries" + extra + ".")
    L += ["",
          "Like with like: hloc's `localize_sfm` only reads precomputed features.h5 / matches.h5 / pairs and runs "
          "PnP, so its stages are 2D–3D gathering (h5 reads + lookup) and PnP; the extraction, retrieval and "
          "matching it reads were produced by our code (same SIFT features, our MNN matches against the map "
          "keypoints with a 3D point, our retrieved images). The directly comparable column is PnP (both "
          f"`pycolmap.estimate_and_refine_absolute_pose`, RANSAC threshold {PoseConfig.max_error_px} px, default "
          "refinement); ours also computes the 6×6 covariance inside its PnP stage. Our matching stage is "
          "k × mutual-NN matching (torch, CPU) + gathering, hloc's is an h5 lookup only. hloc drops a repeated "
          "(keypoint, 3D point) correspondence reached through two map images, ours keeps it, hence slightly "
          "different correspondence counts and poses. \"within 0.5 m, 5°\" counts a query localized only with ≥ "
          f"{PoseConfig.min_inliers} inliers (hloc's own file writes the top-1 retrieved pose for a failure)."]
    return "\n".join(L) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=20, help="frames per trajectory")
    ap.add_argument("--domains", nargs="+", default=["overcast"],
                    help="trajectories of the place (first = the map; e.g. overcast snow adds cross queries, ~2× slower to render)")
    ap.add_argument("--k", type=int, default=5, help="map images retrieved per query")
    ap.add_argument("--repeats", type=int, default=2, help="each query is localized this many times (timing samples)")
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--resolutions", nargs="+", default=["400x200", "800x400"])
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/icdc_bench_localization"))
    ap.add_argument("--hloc", type=Path, default=Path("/tmp/hloc"), help="directory holding the hloc package")
    ap.add_argument("--no-write", action="store_true", help="print the section, do not append it")
    args = ap.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    cmd = ".venv/bin/python bench/bench_localization.py " + " ".join(display_paths(sys.argv[1:]))
    load0, t0 = loadavg(), time.perf_counter()
    results = [bench_resolution(args, *map(int, r.split("x"))) for r in args.resolutions]
    commit_file = args.hloc / "COMMIT"
    commit = commit_file.read_text().strip()[:12] if commit_file.is_file() else "(unknown commit)"
    text = section(results, args, cmd.strip(), time.perf_counter() - t0, load0, loadavg(), commit)
    print(text)
    (args.workdir / "results.json").write_text(json.dumps(
        [{k: v for k, v in r.items() if k not in ("hloc",)} | {"hloc": None if r["hloc"] is None else
          {k: v for k, v in r["hloc"].items() if k != "poses"}} for r in results], indent=1, default=str))
    if not args.no_write:
        with open(HERE / "RESULTS_localization.md", "a") as f:
            f.write(text)


if __name__ == "__main__":
    main()
