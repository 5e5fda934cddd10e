"""Correspondence precision and density on the training pairs the main job generates (issue 19), with the
depth and correspondence pictures of the committed sample.

The pairs are the main job's: the training places' cam0 frames that the refined map holds, paired by the
streaming 6 m rule on the map's poses (``launch_scripts/main_job.py``: the player publishes
``MAP_DIR/joint/poses.txt`` as ``camera/pose``, the generator runs ``TrainingStream`` per place on it;
``sample_pairs(place, poses=...)``). Each source sees the pair as it would be generated:

* **NeRF depth** — the committed blocks' depth at the map's poses and the main job's render scale
  (``OnlineConfig.render_scale``), pre-rendered by ``icdc render-depth --scale S --poses MAP_DIR/joint`` into
  ``--depth`` (``depth:DIR``), upsampled to the image for the tests (α in full-resolution pixels), no edge
  filter (the generator's default), matches reprojected with the map's poses;
* **oracle** — true depth at full resolution, true poses;
* **sparse map** — ``sparse:MAP_DIR`` (the map keypoints of I reprojected into J with the map's poses).

Every match is scored against the true target of its pixel (true depth, true poses;
``icdc_ros.evaluation.correspondence_quality.quality_table``): within 1 / 2 full-resolution pixels, density =
kept ÷ full-resolution pixels of I, and × the oracle's density on the same pairs; split into all / cross / intra
pairs, per place and for the places together. Writes a markdown section (``--out``) and, unless
``--no-pictures``, PNGs into ``--png-dir``: ``depth_<traj>.png`` (a held-out frame of each trajectory: image,
the NeRF depth as the main job renders it, true depth, |error|; ``icdc eval-depth``'s picture) and
``pair_<place>_<a>-<b>.png`` (NeRF-depth matches of one cross pair per domain pair, coloured by their true error).

    for p in P1 P2; do for b in bags/$p/*; do .venv/bin/icdc render-depth --nerf bags/nerf/$p --bag $b \\
        --out .cache/sample_depth --scale 0.125 --poses .cache/sample_maps/$p/joint --overwrite; done; done
    for p in P1 P2; do .venv/bin/icdc correspondences --bags bags/$p/* --source depth:.cache/sample_depth \\
        --out .cache/sample_twin/$p --poses .cache/sample_maps/$p/joint --overwrite; done
    .venv/bin/python bench/bench_sample_correspondences.py --places bags/P1 bags/P2 --maps .cache/sample_maps \\
        --depth .cache/sample_depth --nerf bags/nerf --twin .cache/sample_twin --out bench/sample/correspondence_quality.md
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from bench_correspondences import sample_pairs
from icdc_ros.correspondence.sources import EDGE_RATIO, DenseDepthSource, FileDepth, PairResult, SparseMapSource
from icdc_ros.data.poses_io import read_map_poses
from icdc_ros.evaluation.correspondence_quality import full_resolution_truth, quality_table, true_targets
from icdc_ros.nerf.config import threads_from_env
from icdc_ros.pipeline.config import OnlineConfig
from icdc_ros.utils import cpu_model, logger, setup_logging

TARGET_WITHIN_2PX, TARGET_REL_DENSITY = 0.90, 0.30   # issue 19, on every training pair; cross pairs alone too
TRUTH_REL_DEPTH = 0.01   # 2.5 × the 7-bit truth's rounding bound 2^-8 (two depths + bilinear sampling)


class AtMapPoses:
    """A pair source seen as the main job feeds it: both frames at the refined map's poses (the frames' own
    poses stay the truth, for scoring); ``by_place`` picks the source of the frame's place (one map each)."""

    def __init__(self, by_place: dict, poses: dict[str, np.ndarray]):
        self.by_place, self.poses = by_place, poses
        self.name = next(iter(by_place.values())).name

    def correspond(self, fi, fj) -> PairResult:
        at = lambda f: dataclasses.replace(f, T_w_c=self.poses[f.name])  # noqa: E731
        return self.by_place[fi.place].correspond(at(fi), at(fj))


@dataclasses.dataclass
class Place:
    """A training place: its training pairs (frames with true poses and depth), the map's poses and map."""
    name: str
    pairs: list
    poses: dict
    map_dir: Path


def load_place(bags: Path, maps: Path) -> Place:
    map_dir = maps / bags.name
    poses = read_map_poses(map_dir / "joint")
    return Place(bags.name, sample_pairs(bags, poses=poses), poses, map_dir)


def sources(places: list[Place], depth_dir: Path) -> dict:
    """name → factory(α, β) of the sources, each as the main job (or the baseline) would run it; and NeRF depth
    with the depth-edge filter (``icdc correspondences --edge-ratio``), which the main job does not use."""
    poses = {k: v for p in places for k, v in p.poses.items()}
    nerf = FileDepth(depth_dir)
    sparse = {p.name: SparseMapSource(p.map_dir) for p in places}
    dense = lambda edges: lambda a, b: AtMapPoses(  # noqa: E731
        {p.name: DenseDepthSource("nerf", nerf, a, b, edge_ratio=edges) for p in places}, poses)
    return {"NeRF depth": dense(None), "oracle": lambda a, b: DenseDepthSource("truth", None, a, b),
            "sparse map": lambda a, b: AtMapPoses(sparse, poses),
            f"NeRF depth, edge filter {EDGE_RATIO:g} (not the main job's)": dense(EDGE_RATIO)}


def merge_rows(parts: list[tuple[dict, int]], **label) -> dict:
    """quality_table rows of disjoint pair sets (row, full-resolution pixels of their I images) as one row."""
    kept = sum(r["kept"] for r, _ in parts)
    pixels = sum(n for _, n in parts)
    oracle = sum(r["oracle_density"] * n for r, n in parts)
    w = lambda key: sum(r[key] * r["kept"] for r, _ in parts) / max(kept, 1)  # noqa: E731
    return dict(parts[0][0], **label, pairs=sum(r["pairs"] for r, _ in parts), kept=kept, within_1px=w("within_1px"),
                within_2px=w("within_2px"), precision=w("within_2px"), density=kept / max(pixels, 1),
                oracle_density=oracle / max(pixels, 1), rel_density=kept / max(oracle, 1))


def measure(places: list[Place], srcs: dict, truth_rel_depth: float = 0.0) -> list[dict]:
    """quality_table rows for every (scope: each place and, with several, all together) × (all / cross / intra
    pairs), scored against ``true_targets(rel_depth=truth_rel_depth)``; each pair is scored once (cross and
    intra per place), the other rows are merged from those."""
    parts: dict = {}   # (place, kind, source) → (row, pixels)
    for p in places:
        for kind, keep in (("cross", lambda a, b: a.traj != b.traj), ("intra", lambda a, b: a.traj == b.traj)):
            sub = [(a, b) for a, b in p.pairs if keep(a, b)]
            t0 = time.perf_counter()
            pixels = sum(a.camera.width * a.camera.height for a, _ in sub)
            for r in quality_table(sub, srcs, truth_rel_depth=truth_rel_depth):
                parts[(p.name, kind, r["source"])] = (dict(r, scope=p.name, kind=kind), pixels)
            logger.info("%s, %s pairs (%d), truth rel_depth %g: %.0f s", p.name, kind, len(sub), truth_rel_depth,
                        time.perf_counter() - t0)
    scopes = [[p.name] for p in places] + ([[p.name for p in places]] if len(places) > 1 else [])
    rows = []
    for names in scopes:
        for kinds in (("cross", "intra"), ("cross",), ("intra",)):
            for src in srcs:
                rows.append(merge_rows([parts[(n, k, src)] for n in names for k in kinds], scope=" + ".join(names),
                                       kind="all" if len(kinds) > 1 else kinds[0], source=src))
    return rows


def table(rows: list[dict]) -> list[str]:
    out = ["| place | pairs | kind | source | within 1 px | within 2 px | density | × oracle density |",
           "|---|---:|---|---|---:|---:|---:|---:|"]
    for r in rows:
        out.append(f"| {r['scope']} | {r['pairs']} | {r['kind']} | {r['source']} | {100 * r['within_1px']:.1f} % | "
                   f"{100 * r['within_2px']:.1f} % | {100 * r['density']:.2f} % | {r['rel_density']:.3f} |")
    return out


def verdict(rows: list[dict], together: str) -> list[str]:
    """The issue's correspondence targets on the places together (and per place, for the record)."""
    get = {(r["scope"], r["kind"], r["source"]): r for r in rows}
    lines = []
    for scope in dict.fromkeys(r["scope"] for r in rows):
        a, c = get[(scope, "all", "NeRF depth")], get[(scope, "cross", "NeRF depth")]
        checks = [(f"all pairs within 2 px {100 * a['within_2px']:.1f} % (≥ 90 %)", a["within_2px"] >= TARGET_WITHIN_2PX),
                  (f"density {a['rel_density']:.2f} × the oracle's (≥ 0.3)", a["rel_density"] >= TARGET_REL_DENSITY),
                  (f"cross pairs within 2 px {100 * c['within_2px']:.1f} % (≥ 90 %)", c["within_2px"] >= TARGET_WITHIN_2PX)]
        head = "**the issue's targets**" if scope == together else "per place"
        lines.append(f"- {scope} ({head}): " + "; ".join(f"{t} — {'met' if ok else 'NOT met'}" for t, ok in checks))
    return lines


def small_png(src: Path, dst: Path, colours: int = 128) -> int:
    """``src`` re-saved as a palette PNG (adaptive ``colours``) at ``dst``; returns its size in bytes."""
    from PIL import Image

    dst.parent.mkdir(parents=True, exist_ok=True)
    Image.open(src).convert("RGB").quantize(colours, method=Image.Quantize.MEDIANCUT).save(dst, optimize=True)
    return dst.stat().st_size


def depth_pictures(places: list[Place], nerf_root: Path, depth_dir: Path, png_dir: Path, work: Path) -> list[str]:
    """Per trajectory: its first held-out frame (``blocks.json``) that a training pair uses — image, the
    NeRF depth as the main job renders it (map pose, render scale; upsampled to the image as the tests see
    it), true depth on the same colour scale and |error| (``icdc eval-depth``'s picture)."""
    from icdc_ros.correspondence.sources import upsample_depth
    from icdc_ros.evaluation.nerf_depth import depth_metrics, plot

    depth = FileDepth(depth_dir)
    lines = []
    for p in places:
        frames = {f.name: f for pair in p.pairs for f in pair}
        for traj in sorted({f.traj for f in frames.values()}):
            held = json.loads((nerf_root / p.name / traj / "blocks.json").read_text())["held_out"]
            f = next((frames[n] for n in held if n in frames), None)
            if f is None:
                lines.append(f"- {traj}: no held-out frame in a training pair")
                continue
            d, cam = depth(f)
            pred, D = upsample_depth(d, cam, f.camera), full_resolution_truth(f)
            raw = work / "depth" / f"depth_{traj}.png"
            raw.parent.mkdir(parents=True, exist_ok=True)
            plot([(f"{f.name} (held out)",
                   f.image, pred, D)], raw)
            size = small_png(raw, png_dir / raw.name)
            m = depth_metrics(pred, D, 20.0)
            lines.append(f"- `{raw.name}` ({size // 1024} KB): {f.name}, ≤ 20 m median |error| "
                         f"{m['median_abs_m']:.2f} m, coverage {100 * m['coverage']:.1f} % (this frame; NeRF at "
                         f"render scale {cam.width / f.camera.width:g}, map pose)")
    return lines


def match_errors(matches: np.ndarray, truth_aflow: np.ndarray) -> np.ndarray:
    """Per match: distance (px) from its target to the true target of its (integer) pixel in I; inf: none."""
    xi, yi = np.rint(matches[:, 0]).astype(int), np.rint(matches[:, 1]).astype(int)
    err = np.linalg.norm(truth_aflow[yi, xi] - matches[:, 2:], axis=1)
    return np.where(np.isfinite(err), err, np.inf)


def pair_pictures(places: list[Place], srcs: dict, png_dir: Path, work: Path, truth_rel_depth: float) -> list[str]:
    """Per domain pair of each place: the cross pair with the median NeRF match count, its NeRF-depth matches
    coloured by their true error (``plot_pair``; row 2: J warped into I through them)."""
    from icdc_ros.correspondence.plots import plot_pair

    nerf = srcs["NeRF depth"](2.0, 0.15)
    lines = []
    for p in places:
        trajs = sorted({f.traj for pair in p.pairs for f in pair})
        for ta, tb in itertools.combinations(trajs, 2):
            cand = [(a, b) for a, b in p.pairs if {a.traj, b.traj} == {ta, tb}]
            if not cand:
                lines.append(f"- {ta} – {tb}: no training pair")
                continue
            res = [nerf.correspond(a, b) for a, b in cand]
            k = int(np.argsort([len(r.matches) for r in res])[len(res) // 2])
            (fi, fj), r = cand[k], res[k]
            truth = true_targets(full_resolution_truth(fi), full_resolution_truth(fj), fi.camera.K, fj.camera.K,
                                 fi.T_w_c, fj.T_w_c, truth_rel_depth)
            err = match_errors(r.matches, truth)
            aflow = np.full((fi.camera.height, fi.camera.width, 2), np.nan, np.float32)
            xi, yi = np.rint(r.matches[:, 0]).astype(int), np.rint(r.matches[:, 1]).astype(int)
            aflow[yi, xi] = r.matches[:, 2:]
            w2 = float((err <= 2).mean()) if len(err) else float("nan")
            name = f"pair_{p.name}_{ta.split('_', 1)[1]}-{tb.split('_', 1)[1]}.png"
            raw = plot_pair(work / "pairs" / name, fi.image, fj.image, r.matches, np.minimum(err, 4.0), aflow,
                            f"NeRF depth {fi.traj} → {fj.traj}: {100 * w2:.1f} % within 2 px,", alpha_px=4.0,
                            err_label="true error (px, clipped at 4)")
            size = small_png(raw, png_dir / name)
            lines.append(f"- `{name}` ({size // 1024} KB): {fi.name} → {fj.name} (the median of {len(cand)} cross "
                         f"pairs by match count): {len(r.matches)} matches, {100 * w2:.1f} % within 2 px")
    return lines


def twin_check(places: list[Place], srcs: dict, twin_root: Path) -> str:
    """Whether the NeRF pairs and match counts are those of ``icdc correspondences --source depth:DIR --poses
    MAP_DIR/joint`` (the generator node's offline twin) in ``twin_root/<place>/manifest.jsonl``."""
    nerf = srcs["NeRF depth"](2.0, 0.15)
    ours, twin = {}, {}
    for p in places:
        ours.update({(a.name, b.name): len(nerf.correspond(a, b).matches) for a, b in p.pairs})
        lines = (twin_root / p.name / "manifest.jsonl").read_text().splitlines()
        twin.update({(e["frame_i"], e["frame_j"]): e["count"] for e in map(json.loads, lines)})
    same_pairs = {k for k, v in ours.items() if v} == set(twin)
    same_counts = same_pairs and all(ours[k] == twin[k] for k in twin)
    return (f"Cross-check against the generator's offline twin (`icdc correspondences --source depth:DIR --poses "
            f"MAP_DIR/joint`, one dataset per place): {len(twin)} pairs written there, {len(ours)} here "
            f"({sum(not v for v in ours.values())} without a match, which the generator drops); same pairs: "
            f"{'yes' if same_pairs else 'NO'}, same match count on every pair: {'yes' if same_counts else 'NO'}.")


def render_scales(depth_dir: Path, places: list[Place]) -> set:
    """The render scales recorded in the pre-rendered depth's intrinsics.json files."""
    trajs = {f.traj for p in places for pair in p.pairs for f in pair}
    return {json.loads((depth_dir / t / "cam0" / "intrinsics.json").read_text()).get("scale") for t in trajs}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--places", type=Path, nargs="+", default=[Path("bags/P1"), Path("bags/P2")],
                    help="training places' bag folders (one bag per trajectory)")
    ap.add_argument("--maps", type=Path, default=Path(".cache/sample_maps"), help="MAP_ROOT/<place> of icdc refine-map")
    ap.add_argument("--depth", type=Path, default=Path(".cache/sample_depth"),
                    help="NeRF depth pre-rendered by icdc render-depth --scale S --poses MAP_DIR/joint (DIR/<traj>/cam0/)")
    ap.add_argument("--nerf", type=Path, default=Path("bags/nerf"), help="NERF_ROOT/<place> (the held-out frames of the depth pictures)")
    ap.add_argument("--truth-rel-depth", type=float, default=TRUTH_REL_DEPTH,
                    help="second scoring: the truth's visibility test at max(5 cm, this × z) (0: only the strict truth)")
    ap.add_argument("--out", type=Path, default=Path("bench/sample/correspondence_quality.md"))
    ap.add_argument("--png-dir", type=Path, default=Path("bench/sample"))
    ap.add_argument("--work", type=Path, default=Path(".cache/sample_depth_pictures"),
                    help="scratch folder of the full-size pictures and eval-depth reports")
    ap.add_argument("--twin", type=Path, default=None, metavar="DATA_ROOT",
                    help="DATA_ROOT/<place> of icdc correspondences --source depth:DEPTH --poses MAP_DIR/joint: "
                         "check that the pairs and NeRF match counts here are the generator's")
    ap.add_argument("--no-pictures", action="store_true")
    args = ap.parse_args()
    setup_logging()
    threads_from_env()
    t0 = time.perf_counter()
    places = [load_place(b, args.maps) for b in args.places]
    scales = render_scales(args.depth, places)
    if scales != {OnlineConfig.render_scale}:
        logger.warning("depth in %s rendered at scale %s, not the main job's %s", args.depth, scales,
                       OnlineConfig.render_scale)
    srcs = sources(places, args.depth)
    rels = [0.0] + ([args.truth_rel_depth] if args.truth_rel_depth > 0 else [])
    rows = {rel: measure(places, srcs, rel) for rel in rels}
    twin = [twin_check(places, srcs, args.twin), ""] if args.twin else []
    t_measure = time.perf_counter() - t0
    together = " + ".join(p.name for p in places)
    pics: list[str] = []
    t_pics = 0.0
    if not args.no_pictures:
        t1 = time.perf_counter()
        pics = ["Pictures (`bench/sample/`; pair pictures coloured by the error against the truth at "
                f"rel_depth {rels[-1]:g}):", "",
                *depth_pictures(places, args.nerf, args.depth, args.png_dir, args.work),
                *pair_pictures(places, srcs, args.png_dir, args.work, rels[-1]), ""]
        t_pics = time.perf_counter() - t1
    n = {p.name: (len(p.pairs), sum(a.traj == b.traj for a, b in p.pairs)) for p in places}
    scale = ", ".join(map(str, sorted(scales)))
    cmd = " ".join(["bench/bench_sample_correspondences.py"] + sys.argv[1:])
    truth_names = {0.0: "strict truth (`true_targets`: loop ≤ 0.5 px, depth ≤ 5 cm)"}
    truth_names.update({r: f"truth with the depth test at max(5 cm, {100 * r:g} % × z) (`true_targets(rel_depth={r:g})`)"
                        for r in rels[1:]})
    tables = []
    for rel in rels:
        tables += [f"### Scored against the {truth_names[rel]}", "", *table(rows[rel]), "",
                   "Targets (issue 19: ≥ 90 % within 2 px at ≥ 0.3× the oracle's density, cross pairs alone ≥ 90 %):",
                   "", *verdict(rows[rel], together), ""]
    text = "\n".join([
        "## Correspondence precision and density on the main job's training pairs", "",
        f"Command: `.venv/bin/python {cmd}` after `icdc render-depth --scale {scale} --poses MAP_DIR/joint` of every "
        "training bag (`bench/bench_sample_correspondences.py`'s docstring)  ",
        f"Machine: {cpu_model()}, {os.cpu_count()} cores; {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC; measuring "
        f"took {t_measure:.0f} s" + (f", the pictures {t_pics:.0f} s" if pics else "") + f" (ICDC_TORCH_THREADS={os.environ.get('ICDC_TORCH_THREADS', '1')}; load "
        f"average {os.getloadavg()[0]:.2f} at the end: other jobs shared the cores).", "",
        "Pairs: the streaming 6 m rule (`TrainingStream`, the main job's defaults) on the refined maps' poses, per "
        "place: " + ", ".join(f"{k} {a} ({i} intra, {a - i} cross)" for k, (a, i) in n.items()) + ". NeRF depth: the "
        f"committed blocks at the map's poses, render scale {scale} ("
        + ("the main job's" if scales == {OnlineConfig.render_scale} else
           f"NOT the main job's {OnlineConfig.render_scale:g}") + " `render_scale`), upsampled to the "
        "image before the tests (α = 2 full-resolution px, β = 0.15 m), no edge filter, reprojected with the map's "
        "poses — the pairs the main job writes. Oracle: true depth at full resolution, true poses, α = 2 px, "
        "β = 0.15 m. Sparse map: `sparse:MAP_DIR` (map keypoints of I reprojected into J, map poses). Every match "
        "is scored against the true target of its pixel (true depth, true poses; a match whose pixel has no true "
        "target counts as wrong); density = kept ÷ full-resolution pixels of I.", "",
        "Two truths: the module's strict one, and one whose depth test allows for the sample's 7-bit depth truth "
        "(rounding error up to 2^−8 ≈ 0.39 % in each of I's and J's depth, so 5 cm rejects correct pixels beyond "
        "≈ 6 m; the oracle's precision is the share of its matches the truth can score).", "",
        *twin, *tables, *pics])
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
