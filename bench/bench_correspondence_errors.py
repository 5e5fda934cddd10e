"""Where the wrong NeRF-depth correspondences of the main job's training pairs are, and which cheap filter on top
of the generator's output would lift their precision (issue 19: ≥ 90 % within 2 px at ≥ 0.3× the oracle's density).

The pairs, sources and truth are ``bench/bench_sample_correspondences.py``'s (``load_place``, ``sources``,
``TRUTH_REL_DEPTH``): NeRF depth pre-rendered at the map's poses and the main job's render scale, upsampled to the
image, α = 2 px, β = 0.15 m, no edge filter; each kept match p → q is scored against the true target of p
(``true_targets(rel_depth=TRUTH_REL_DEPTH)``; wrong = more than 2 px from it, or no true target). Per kept match
this records the features the breakdown and the filters need, then reports:

1. the wrong matches broken down by: distance of p to the nearest true depth discontinuity of I (true depth
   at full resolution, 3×3 max/min ratio > 1.1 or an invalid neighbour: ``drop_depth_edges(D, 1.1)``; Euclidean
   distance transform); true depth at p; domains of I and J (night/dusk: dark); |NeRF − true depth| at p;
   whether p is truly visible in J, truly occluded (projects into J, no true target) or out of J's view;
2. precision (all / cross / intra) and density (× the oracle's: true depth, true poses, α = 2 px, β = 0.15 m)
   of candidate filters on the kept matches. Every filter is a per-match test, so a row equals re-running the
   source with that filter (checked on the first pairs against the re-run, ``--check``): a tighter α / β
   (the tests are thresholds on ``loop_err_px`` / ``depth_err_m``); an edge ratio on the upsampled NeRF depth
   (p dropped when it or a J pixel that the bilinear sample of q weighs is an edge of ``drop_depth_edges``) or,
   as ``DenseDepthSource(edge_ratio=…)`` does it, on the render-scale depth before upsampling; a relative NeRF
   depth gradient |∇ log d| (per full-resolution px, central differences on the upsampled depth) at p; a
   planarity test at render scale (|∇²(1/d)| · d, ``drop_nonplanar``); a NeRF-depth range at p; a few
   combinations; and, as upper bounds, selections that need the truth.
3. with ``--agree DIR`` (each training frame rendered by the other trajectories' blocks of its place at the map's
   poses, ``icdc render-depth --nerf-traj T --out DIR/T``): precision by the agreement of the frame's NeRF depth
   with the others' at p, and the agreement test (``DenseDepthSource(agree=…)``, ``icdc correspondences
   --agree depth-by:DIR``) at a few tolerances, on I and J (the library's rule) and on I only.

    nice -n 10 .venv/bin/python bench/bench_correspondence_errors.py --max-pairs 0 \\
        --depth .cache/sample_depth .cache/sample_depth_s025 --out bench/sample/correspondence_errors.md
    for p in P1 P2; do for b in bags/$p/*; do for n in bags/nerf/$p/*; do [ $(basename $n) = $(basename $b) ] || \
        .venv/bin/icdc render-depth --nerf bags/nerf/$p --bag $b --nerf-traj $(basename $n) --scale 0.125 \
        --out .cache/sample_depth_by/$(basename $n) --poses .cache/sample_maps/$p/joint --overwrite; done; done; done
    .venv/bin/python bench/bench_correspondence_errors.py --max-pairs 0 --depth .cache/sample_depth \
        --agree .cache/sample_depth_by --out bench/sample/correspondence_agreement.md

(``--depth``: one section per pre-rendered depth folder, here render scales 0.125 and 0.25.)

``--max-pairs N``: about 2/3 cross and 1/3 intra pairs, spread evenly over each place's domain pairs (cross) and
trajectories (intra); 0: all training pairs.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections import defaultdict
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.ndimage import distance_transform_edt

from bench_sample_correspondences import TARGET_REL_DENSITY, TARGET_WITHIN_2PX, TRUTH_REL_DEPTH, load_place, \
    match_errors, render_scales, sources
from icdc_ros.correspondence.dense import dense_correspondences
from icdc_ros.correspondence.sources import EDGE_RATIO, DenseDepthSource, FileAgree, agreeing, drop_depth_edges, \
    upsample_depth
from icdc_ros.evaluation.correspondence_quality import full_resolution_truth, true_targets
from icdc_ros.geometry.poses import invert, relative_pose, rotation_angle_deg
from icdc_ros.nerf.config import threads_from_env
from icdc_ros.utils import cpu_model, logger, setup_logging

DARK = ("night", "dusk")
TRUE_EDGE_RATIO = 1.1
FULL_RES_RATIOS = (1.02, 1.05, 1.1, 1.2)       # edge ratios on the upsampled NeRF depth
RENDER_RATIOS = (EDGE_RATIO, 1.5, 2.0)         # on the render-scale depth, as DenseDepthSource applies edge_ratio
GRADIENTS = (0.005, 0.01, 0.02, 0.05)          # |∇ log d| per full-resolution px
PLANARITY = (0.1, 0.2, 0.5, 1.0)               # |∇²(1/d)| · d at render scale (0 on any plane)
# agreement with the other trajectories' NeRFs: (tolerance m, relative tolerance, how many others must agree)
AGREEMENT = ((0.1, 0.0, 1), (0.15, 0.0, 1), (0.3, 0.0, 1), (0.5, 0.0, 1), (0.15, 0.02, 1), (0.15, 0.05, 1),
             (0.15, 0.0, 2), (0.3, 0.0, 2))


NEAR_M = 2.0   # a shorter pairing distance than the main job's 6 m rule (section 3's pair subset)


def agreement_name(tol: float, rel: float, need: int) -> str:
    return (f"within {tol:g} m" + (f" or {100 * rel:g} % of d" if rel else "")
            + (" of both others" if need == 2 else " of another NeRF"))


def domain(traj: str) -> str:
    return traj.split("_", 1)[1]


def light(traj: str) -> str:
    return "dark" if domain(traj) in DARK else "bright"


def edges(depth: np.ndarray, ratio: float) -> np.ndarray:
    """Pixels that ``drop_depth_edges(depth, ratio)`` removes, or that were invalid already."""
    return ~np.isfinite(drop_depth_edges(depth, ratio))


def drop_nonplanar(depth: np.ndarray, limit: float) -> np.ndarray:
    """``depth`` with NaN where the 3×3 Laplacian of the inverse depth, relative to it (|∇²(1/d)| · d), exceeds
    ``limit`` or touches an invalid pixel. On any plane 1/d is affine in the pixel coordinates (pinhole), so unlike
    the edge ratio this does not grow with the ground's foreshortening; at a step from d₁ to d₂ it is ≈ |d/d₂ − d/d₁|."""
    from scipy.ndimage import laplace

    inv = np.where(np.isfinite(depth) & (depth > 0), 1.0 / np.where(depth > 0, depth, 1.0), np.nan)
    lap = np.abs(laplace(np.nan_to_num(inv, nan=np.inf), mode="nearest")) * np.asarray(depth, np.float64)
    return np.where(np.nan_to_num(lap, nan=np.inf) <= limit, depth, np.nan).astype(depth.dtype)


def in_bilinear_support(mask: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Per target q (N×2, x y): whether a pixel of ``mask`` weighs more than 1e-4 in the bilinear sample at q
    (the dense kernel's tolerance for invalid neighbours; q clamped to the image as the kernel clamps it)."""
    H, W = mask.shape
    x, y = q[:, 0].astype(np.float64).clip(0, W - 1), q[:, 1].astype(np.float64).clip(0, H - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    tx, ty = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    hit = np.zeros(len(q), bool)
    for xx, wx in ((x0, 1 - tx), (x1, tx)):
        for yy, wy in ((y0, 1 - ty), (y1, ty)):
            hit |= mask[yy, xx] & (wx * wy > 1e-4)
    return hit


def truth_status(fi, fj, xy: np.ndarray, d_true: np.ndarray, has_target: np.ndarray) -> np.ndarray:
    """Per pixel p of I: 'visible' (a true target), 'no true depth', 'out of view' (p lifted with its true depth
    and true poses lands outside J or behind it), else 'occluded' (in view, fails the truth's visibility test)."""
    ok = np.isfinite(d_true)
    Xw = fi.camera.unproject(xy, np.where(ok, d_true, 1.0)) @ fi.T_w_c[:3, :3].T + fi.T_w_c[:3, 3]
    Tj = invert(fj.T_w_c)
    uv, z = fj.camera.project(Xw @ Tj[:3, :3].T + Tj[:3, 3])
    in_view = (z > 0) & fj.camera.in_image(np.nan_to_num(uv, nan=-1e9))
    out = np.where(in_view, "occluded", "out of view").astype(object)
    out[~ok] = "no true depth"
    out[has_target] = "visible"
    return out


@dataclasses.dataclass
class PairFeatures:
    """One pair's kept NeRF matches with their per-match features (arrays of length ``kept``)."""
    place: str
    traj_i: str
    traj_j: str
    pixels: int
    oracle: int
    f: dict
    baseline_m: float = 0.0      # between the map's poses of I and J
    rotation_deg: float = 0.0
    at_map_poses: tuple = (0, 0)   # true depth at the map's poses: (kept, within 2 px of the truth)

    @property
    def kind(self) -> str:
        return "intra" if self.traj_i == self.traj_j else "cross"


def pair_features(fi, fj, nerf, dense: DenseDepthSource, agree: FileAgree | None = None) -> PairFeatures:
    """Runs the main job's NeRF source on (fi, fj) and records, per kept match, the error against the truth and
    the features of the breakdown and the filters."""
    Di, Dj = full_resolution_truth(fi), full_resolution_truth(fj)
    truth = true_targets(Di, Dj, fi.camera.K, fj.camera.K, fi.T_w_c, fj.T_w_c, TRUTH_REL_DEPTH)
    oracle = dense_correspondences(Di, Dj, fi.camera.K, fj.camera.K, fi.T_w_c, fj.T_w_c).stats["kept"]
    r = nerf.correspond(fi, fj)
    m = r.matches
    Ti, Tj = nerf.poses[fi.name], nerf.poses[fj.name]
    posed = dense_correspondences(Di, Dj, fi.camera.K, fj.camera.K, Ti, Tj).matches
    rel = relative_pose(Ti, Tj)
    xi, yi = np.rint(m[:, 0]).astype(int), np.rint(m[:, 1]).astype(int)
    (ri, ci), (rj, cj) = dense.depth(fi), dense.depth(fj)   # render scale, for the render-scale filters below
    Ui, Uj = dense.image_depth(fi), dense.image_depth(fj)     # upsampled: cached by nerf.correspond above
    d_nerf, d_true = Ui[yi, xi].astype(np.float64), Di[yi, xi].astype(np.float64)
    gy, gx = np.gradient(np.log(np.where(Ui > 0, Ui, np.nan)))
    grad = np.hypot(gx, gy)
    err = match_errors(m, truth)
    f = dict(err=err, loop=r.loop_err_px, depth_err=np.abs(r.depth_err_m), d_nerf=d_nerf, d_true=d_true,
             edge_dist=distance_transform_edt(~edges(Di, TRUE_EDGE_RATIO))[yi, xi],
             status=truth_status(fi, fj, m[:, :2], d_true, np.isfinite(truth[yi, xi, 0])),
             grad=np.nan_to_num(grad[yi, xi], nan=np.inf), row=yi / fi.camera.height)
    for ratio in FULL_RES_RATIOS:
        f[f"edge_full_{ratio:g}"] = edges(Ui, ratio)[yi, xi] | in_bilinear_support(edges(Uj, ratio), m[:, 2:])
    for ratio in RENDER_RATIOS:   # DenseDepthSource(edge_ratio=…): filter at render scale, then upsample
        up = lambda raw, c, frame: ~np.isfinite(upsample_depth(drop_depth_edges(np.asarray(raw), ratio), c, frame.camera))  # noqa: E731
        f[f"edge_render_{ratio:g}"] = up(ri, ci, fi)[yi, xi] | in_bilinear_support(up(rj, cj, fj), m[:, 2:])
    for limit in PLANARITY:
        up = lambda raw, c, frame: ~np.isfinite(upsample_depth(drop_nonplanar(np.asarray(raw), limit), c, frame.camera))  # noqa: E731
        f[f"planar_{limit:g}"] = up(ri, ci, fi)[yi, xi] | in_bilinear_support(up(rj, cj, fj), m[:, 2:])
    if agree is not None:   # the others' views of I and J (map poses are the frames' own here: nerf.poses)
        at = lambda fr: dataclasses.replace(fr, T_w_c=nerf.poses[fr.name])  # noqa: E731
        oi = [upsample_depth(np.asarray(o), c, fi.camera) for o, c in agree(at(fi))]
        oj = [upsample_depth(np.asarray(o), c, fj.camera) for o, c in agree(at(fj))]
        res = np.stack([np.abs(Ui[yi, xi] - o[yi, xi]) for o in oi]) if oi else np.full((1, len(m)), np.nan)
        f["agree_min"] = np.nan_to_num(np.nanmin(np.where(np.isfinite(res), res, np.inf), axis=0), nan=np.inf)
        f["agree_others"] = np.full(len(m), len(oi))
        for tol, rtol, need in AGREEMENT:
            ai = ~np.isfinite(agreeing(Ui, oi, tol, rtol, need))
            aj = ~np.isfinite(agreeing(Uj, oj, tol, rtol, need))
            f[f"agree_i_{tol:g}_{rtol:g}_{need}"] = ai[yi, xi]
            f[f"agree_{tol:g}_{rtol:g}_{need}"] = ai[yi, xi] | in_bilinear_support(aj, m[:, 2:])
    return PairFeatures(fi.place, fi.traj, fj.traj, fi.camera.width * fi.camera.height, oracle, f,
                        float(np.linalg.norm(rel[:3, 3])), float(rotation_angle_deg(rel[:3, :3])),
                        (len(posed), int((match_errors(posed, truth) <= 2).sum())))


def filters() -> dict[str, Callable[[dict], np.ndarray]]:
    """Row name → keep-mask of a feature dict (the kept matches that survive the filter)."""
    out: dict[str, Callable[[dict], np.ndarray]] = {"none (the generator's output)": lambda f: np.ones(len(f["err"]), bool)}
    out["α = 1 px"] = lambda f: f["loop"] <= 1.0
    for b in (0.05, 0.10):
        out[f"β = {b:.2f} m"] = lambda f, b=b: f["depth_err"] <= b
    for ratio in RENDER_RATIOS:
        out[f"edge ratio {ratio:g} at render scale (`--edge-ratio`)"] = lambda f, k=f"edge_render_{ratio:g}": ~f[k]
    for ratio in FULL_RES_RATIOS:
        out[f"edge ratio {ratio:g} on the upsampled depth"] = lambda f, k=f"edge_full_{ratio:g}": ~f[k]
    for g in GRADIENTS:
        out[f"NeRF \\|∇ log d\\| ≤ {g:g} / px"] = lambda f, g=g: f["grad"] <= g
    for limit in PLANARITY:
        out[f"\\|∇²(1/d)\\| · d ≤ {limit:g} at render scale"] = lambda f, k=f"planar_{limit:g}": ~f[k]
    for z in (10.0, 20.0):
        out[f"NeRF depth ≤ {z:g} m"] = lambda f, z=z: f["d_nerf"] <= z
    return out


def agreement_filters(i_only: bool = True) -> dict[str, Callable[[dict], np.ndarray]]:
    """The agreement test (``DenseDepthSource(agree=…)``: on I and J) at each of ``AGREEMENT``; and on I only."""
    out = {}
    for tol, rel, need in AGREEMENT:
        key = f"{tol:g}_{rel:g}_{need}"
        out[f"agreement {agreement_name(tol, rel, need)} (I and J, `--agree`)"] = lambda f, k=f"agree_{key}": ~f[k]
        if i_only:
            out[f"agreement {agreement_name(tol, rel, need)}, I only"] = lambda f, k=f"agree_i_{key}": ~f[k]
    return out


def truth_selected() -> dict[str, Callable[[dict], np.ndarray]]:
    """Upper bounds, not filters: selections that need the truth."""
    return {"(needs the truth) \\|NeRF − true depth\\| < 0.5 m at p": lambda f: np.abs(f["d_nerf"] - f["d_true"]) < 0.5,
            "(needs the truth) \\|NeRF − true depth\\| < 0.15 m at p": lambda f: np.abs(f["d_nerf"] - f["d_true"]) < 0.15,
            "(needs the truth) p truly visible in J": lambda f: f["status"] == "visible"}


def combos() -> dict[str, Callable[[dict], np.ndarray]]:
    """A few combinations of the single filters (AND of keep-masks)."""
    s = filters()
    pick = {"edge 1.05 upsampled + depth ≤ 20 m": ("edge ratio 1.05 on the upsampled depth", "NeRF depth ≤ 20 m"),
            "edge 1.05 upsampled + β = 0.10 m": ("edge ratio 1.05 on the upsampled depth", "β = 0.10 m"),
            "edge 1.1 upsampled + depth ≤ 20 m": ("edge ratio 1.1 on the upsampled depth", "NeRF depth ≤ 20 m"),
            "edge 1.1 upsampled + β = 0.10 m": ("edge ratio 1.1 on the upsampled depth", "β = 0.10 m"),
            "α = 1 px + β = 0.10 m": ("α = 1 px", "β = 0.10 m"),
            "edge 1.05 upsampled + α = 1 px": ("edge ratio 1.05 on the upsampled depth", "α = 1 px")}
    return {name: (lambda f, a=s[a], b=s[b]: a(f) & b(f)) for name, (a, b) in pick.items()}


def select_pairs(places: list, max_pairs: int) -> list:
    """(place, fi, fj) of every training pair, or ``max_pairs`` of them: 2/3 cross spread evenly over each place's
    domain pairs, 1/3 intra over each place's trajectories (evenly spaced within each group)."""
    every = [(p.name, a, b) for p in places for a, b in p.pairs]
    if max_pairs <= 0 or max_pairs >= len(every):
        return every
    groups: dict = defaultdict(list)
    for item in every:
        groups[(item[1].traj != item[2].traj, item[0], tuple(sorted((item[1].traj, item[2].traj))))].append(item)
    out = []
    for cross, quota in ((True, max_pairs - max_pairs // 3), (False, max_pairs // 3)):
        keys = sorted(k for k in groups if k[0] == cross)
        for n, k in enumerate(keys):
            g = groups[k]
            share = min(len(g), quota // len(keys) + (n < quota % len(keys)))
            out += [g[int(i)] for i in np.linspace(0, len(g) - 1, share).round().astype(int)] if share else []
    return out


def rerun_against_masks(items: list, n: int, runs: list[tuple]) -> tuple[int, int]:
    """Re-runs each (source, mask key) of ``runs`` on the first ``n`` pairs: the matches the sources keep in all,
    and by how many they differ in all from the counts the pairs' recorded masks keep."""
    total, diff = 0, 0
    for (_, fi, fj), feats in items[:n]:
        for src, key in runs:
            a, b = len(src.correspond(fi, fj).matches), int((~feats.f[key]).sum())
            total, diff = total + a, diff + abs(a - b)
            logger.info("check %s → %s, %s: re-run %d / mask %d", fi.name, fj.name, key, a, b)
    return total, diff


def check_equivalence(items: list, srcs: dict, places: list, depth_dir: Path, n: int) -> str:
    """Re-runs two filters as sources on the first ``n`` pairs and compares their match counts with the masks."""
    from icdc_ros.correspondence.sources import FileDepth

    nerf_file = FileDepth(depth_dir)
    ratio = FULL_RES_RATIOS[1]
    full = lambda frame: (lambda d: (drop_depth_edges(upsample_depth(d[0], d[1], frame.camera), ratio),  # noqa: E731
                                     frame.camera))(nerf_file(frame))
    render = srcs[next(k for k in srcs if "edge filter" in k)](2.0, 0.15)
    rerun_full = srcs["NeRF depth"](2.0, 0.15)
    rerun_full.by_place = {p.name: DenseDepthSource("nerf", full, 2.0, 0.15) for p in places}
    total, diff = rerun_against_masks(items, n, [(render, f"edge_render_{EDGE_RATIO:g}"),
                                                 (rerun_full, f"edge_full_{ratio:g}")])
    return (f"Check: on the first {n} pairs, re-running the source with edge ratio {EDGE_RATIO:g} at render scale "
            f"(`sources()`'s edge-filter row) and with edge ratio {ratio:g} on the upsampled depth keeps {total} "
            + ("matches, exactly the masks' counts." if diff == 0 else f"matches, the masks {diff} more or fewer."))


def merged(feats: list[PairFeatures]) -> dict:
    return {k: np.concatenate([p.f[k] for p in feats]) for k in feats[0].f} if feats else {}


def breakdown(name: str, labels: np.ndarray, order: list[str], wrong: np.ndarray) -> list[str]:
    out = [f"| {name} | matches | share of matches | wrong | share of the wrong | precision (within 2 px) |",
           "|---|---:|---:|---:|---:|---:|"]
    for lab in order:
        sel = labels == lab
        n, w = int(sel.sum()), int((sel & wrong).sum())
        if n:
            out.append(f"| {lab} | {n} | {100 * n / len(labels):.1f} % | {w} | {100 * w / max(wrong.sum(), 1):.1f} % | "
                       f"{100 * (1 - w / n):.1f} % |")
    return out


def bucket(x: np.ndarray, edges_: list[float], names: list[str], missing: str) -> np.ndarray:
    lab = np.asarray(names, dtype=object)[np.searchsorted(np.asarray(edges_), x, side="left").clip(0, len(names) - 1)]
    lab[~np.isfinite(x)] = missing
    return lab


def breakdowns(feats: list[PairFeatures]) -> list[str]:
    f = merged(feats)
    wrong = ~(f["err"] <= 2)
    per = lambda attr: np.concatenate([np.full(len(p.f["err"]), attr(p), object) for p in feats])  # noqa: E731
    kind = per(lambda p: p.kind)
    lights = per(lambda p: f"I {light(p.traj_i)}, J {light(p.traj_j)} ({p.kind})")
    dom = per(lambda p: f"{p.place} {domain(p.traj_i)} → {domain(p.traj_j)}" if p.kind == "cross"
              else f"{p.place} {domain(p.traj_i)} (intra)")
    err_mag = bucket(f["err"], [2, 4, 8, 1e300], ["≤ 2 px", "2–4 px", "4–8 px", "> 8 px"], "no true target")
    tables = [
        ("distance of p to the nearest true depth edge (px)",
         bucket(f["edge_dist"], [1, 3, 8], ["0–1", "1–3", "3–8", "> 8"], "?"), ["0–1", "1–3", "3–8", "> 8"]),
        ("true depth at p (m)", bucket(f["d_true"], [5, 10, 20], ["< 5", "5–10", "10–20", "> 20"], "no true depth"),
         ["< 5", "5–10", "10–20", "> 20", "no true depth"]),
        ("NeRF depth at p (m)", bucket(f["d_nerf"], [5, 10, 20], ["< 5", "5–10", "10–20", "> 20"], "?"),
         ["< 5", "5–10", "10–20", "> 20"]),
        ("\\|NeRF − true depth\\| at p (m)",
         bucket(np.abs(f["d_nerf"] - f["d_true"]), [0.15, 0.5, 1, 3], ["< 0.15", "0.15–0.5", "0.5–1", "1–3", "> 3"],
                "no true depth"), ["< 0.15", "0.15–0.5", "0.5–1", "1–3", "> 3", "no true depth"]),
        ("p in J, by the truth", f["status"], ["visible", "occluded", "out of view", "no true depth"]),
        ("loop error of the match (px)", bucket(f["loop"], [0.5, 1, 1.5, 2], ["≤ 0.5", "0.5–1", "1–1.5", "1.5–2"], "?"),
         ["≤ 0.5", "0.5–1", "1–1.5", "1.5–2"]),
        ("depth error of the match (m)", bucket(f["depth_err"], [0.05, 0.1, 0.15], ["≤ 0.05", "0.05–0.10", "0.10–0.15"], "?"),
         ["≤ 0.05", "0.05–0.10", "0.10–0.15"]),
        ("row of p in the image", bucket(f["row"], [1 / 3, 2 / 3, 1], ["top third", "middle third", "bottom third"], "?"),
         ["top third", "middle third", "bottom third"]),
        ("baseline of the pair (map poses, m)",
         bucket(per(lambda p: p.baseline_m).astype(float), [2, 4, 6, 1e300], ["< 2", "2–4", "4–6", "> 6"], "?"),
         ["< 2", "2–4", "4–6", "> 6"]),
        ("rotation of the pair (map poses, °)",
         bucket(per(lambda p: p.rotation_deg).astype(float), [5, 10, 20, 1e300], ["< 5", "5–10", "10–20", "> 20"], "?"),
         ["< 5", "5–10", "10–20", "> 20"]),
        ("pair kind", kind, ["cross", "intra"]),
        ("domains (night, dusk: dark)", lights, sorted(set(lights))),
        ("domain pair", dom, sorted(set(dom))),
        ("error of the match", err_mag, ["≤ 2 px", "2–4 px", "4–8 px", "> 8 px", "no true target"]),
    ]
    out = []
    for name, labels, order in tables:
        out += breakdown(name, labels, order, wrong) + [""]
    # the two features that dominate, crossed (share of the wrong matches)
    near = f["edge_dist"] <= 3
    bad_depth = ~(np.abs(f["d_nerf"] - f["d_true"]) < 0.5)
    out += ["Crossed (share of all wrong matches): "
            + "; ".join(f"{a} & {b} {100 * (wrong & x & y).sum() / max(wrong.sum(), 1):.1f} %"
                        for a, x in (("≤ 3 px from a true edge", near), ("> 3 px", ~near))
                        for b, y in (("|NeRF − true| ≥ 0.5 m or no truth", bad_depth), ("< 0.5 m", ~bad_depth))), ""]
    depth_err = tables[3][1]
    base = bucket(per(lambda p: p.baseline_m).astype(float), [2, 4, 1e300], ["< 2 m", "2–4 m", "> 4 m"], "?")
    for name, a, b, order_b in (
            ("pair kind · \\|NeRF − true depth\\| at p (m)", kind, depth_err, tables[3][2]),
            ("pair kind · baseline (map poses)", kind, base, ["< 2 m", "2–4 m", "> 4 m"]),
            ("p in J, by the truth · NeRF depth at p (m)", f["status"], tables[2][1], tables[2][2])):
        order_a = list(dict.fromkeys(x for x in ("cross", "intra", *tables[4][2]) if x in set(a)))
        out += breakdown(name, a + " · " + b, [f"{k} · {x}" for k in order_a for x in order_b], wrong) + [""]
    return out


def kept_shares(feats: list[PairFeatures], rules: dict[str, Callable[[dict], np.ndarray]]) -> list[str]:
    """Share of the unfiltered matches that each rule keeps, per NeRF depth at p and per row of p."""
    f = merged(feats)
    zb = bucket(f["d_nerf"], [5, 10, 20], ["< 5 m", "5–10 m", "10–20 m", "> 20 m"], "?")
    rows = bucket(f["row"], [1 / 3, 2 / 3, 1], ["top third", "middle third", "bottom third"], "?")
    cols = [("NeRF depth " + z, zb == z) for z in ("< 5 m", "5–10 m", "10–20 m", "> 20 m")] + \
        [(r, rows == r) for r in ("top third", "middle third", "bottom third")]
    out = ["| kept share of the unfiltered matches | " + " | ".join(c for c, _ in cols) + " |",
           "|---|" + "---:|" * len(cols)]
    for name, keep in rules.items():
        k = keep(f)
        out.append(f"| {name} | " + " | ".join(f"{100 * (k & sel).sum() / max(sel.sum(), 1):.1f} %" for _, sel in cols)
                   + " |")
    return out


def filter_rows(feats: list[PairFeatures], rules: dict) -> list[dict]:
    rows = []
    groups = {"all": feats, "cross": [p for p in feats if p.kind == "cross"],
              "intra": [p for p in feats if p.kind == "intra"]}
    merged_groups = {g: merged(v) for g, v in groups.items()}
    for name, keep in rules.items():
        row = dict(filter=name)
        for g, f in merged_groups.items():
            k = keep(f) if f else np.zeros(0, bool)
            row[g] = float((f["err"][k] <= 2).mean()) if k.any() else float("nan")
            row[f"kept_{g}"] = int(k.sum())
        pixels = sum(p.pixels for p in feats)
        row["density"] = row["kept_all"] / max(pixels, 1)
        row["rel_density"] = row["kept_all"] / max(sum(p.oracle for p in feats), 1)
        row["rel_cross"] = row["kept_cross"] / max(sum(p.oracle for p in groups["cross"]), 1)
        rows.append(row)
    return rows


def filter_table(rows: list[dict]) -> list[str]:
    out = ["| filter on top of the NeRF-depth output | within 2 px, all | cross | intra | density | × oracle "
           "(all) | × oracle (cross) | target |", "|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        met = r["all"] >= TARGET_WITHIN_2PX and r["cross"] >= TARGET_WITHIN_2PX and r["rel_density"] >= TARGET_REL_DENSITY
        out.append(f"| {r['filter']} | {100 * r['all']:.1f} % | {100 * r['cross']:.1f} % | {100 * r['intra']:.1f} % | "
                   f"{100 * r['density']:.2f} % | {r['rel_density']:.3f} | {r['rel_cross']:.3f} | "
                   f"{'**met**' if met else 'no'} |")
    return out


def render_edge_stats(items: list, nerf, ratio: float = EDGE_RATIO) -> str:
    """Over the frames I of the pairs: the share of valid render-scale NeRF pixels that ``drop_depth_edges`` at
    ``ratio`` removes, and the share of the image's pixels with an upsampled depth before and after it."""
    seen, flagged, valid, before, after, pixels, t_flagged, t_valid = set(), 0, 0, 0, 0, 0, 0, 0
    for (place, fi, _), _ in items:
        if fi.name in seen:
            continue
        seen.add(fi.name)
        raw, cam = nerf.by_place[place].depth(fi)
        raw = np.asarray(raw)
        cut = drop_depth_edges(raw, ratio)
        valid += int(np.isfinite(raw).sum())
        flagged += int((np.isfinite(raw) & ~np.isfinite(cut)).sum())
        before += int(np.isfinite(upsample_depth(raw, cam, fi.camera)).sum())
        after += int(np.isfinite(upsample_depth(cut, cam, fi.camera)).sum())
        pixels += fi.camera.width * fi.camera.height
        c = fi.camera   # the true depth at the render pixels' centres (nearest full-resolution pixel)
        x = np.rint((np.arange(cam.width) - cam.cx) * c.fx / cam.fx + c.cx).astype(int).clip(0, c.width - 1)
        y = np.rint((np.arange(cam.height) - cam.cy) * c.fy / cam.fy + c.cy).astype(int).clip(0, c.height - 1)
        truth = full_resolution_truth(fi)[np.ix_(y, x)]
        t_valid += int(np.isfinite(truth).sum())
        t_flagged += int((np.isfinite(truth) & ~np.isfinite(drop_depth_edges(truth, ratio))).sum())
    return (f"Edge ratio {ratio:g} at render scale, over the {len(seen)} frames I: it removes "
            f"{100 * flagged / max(valid, 1):.1f} % of the valid render pixels; the upsampled depth covers "
            f"{100 * before / max(pixels, 1):.1f} % of the image's pixels without it and {100 * after / max(pixels, 1):.1f} % "
            "with it (the NaN-aware upsampling also drops every image pixel whose bilinear support touches a "
            "removed render pixel). The true depth sampled at the same render pixels loses "
            f"{100 * t_flagged / max(t_valid, 1):.1f} % of its valid pixels to the same test.")


def agreement_breakdown(feats: list[PairFeatures]) -> list[str]:
    """Precision by the agreement of the NeRF depth at p with the closest other NeRF's, per pair kind."""
    out = []
    for kind in ("cross", "intra"):
        f = merged([p for p in feats if p.kind == kind])
        if not f:
            continue
        wrong = ~(f["err"] <= 2)
        lab = bucket(f["agree_min"], [0.1, 0.15, 0.3, 0.5, 1.0],
                     ["< 0.1", "0.1–0.15", "0.15–0.3", "0.3–0.5", "0.5–1", "≥ 1"], "no other NeRF depth")
        lab[~np.isfinite(f["agree_min"])] = "no other NeRF depth"
        out += breakdown(f"{kind} pairs: \\|NeRF − closest other NeRF\\| at p (m)", lab,
                         ["< 0.1", "0.1–0.15", "0.15–0.3", "0.3–0.5", "0.5–1", "≥ 1", "no other NeRF depth"], wrong) + [""]
    return out


def check_agreement(items: list, places: list, depth_dir: Path, agree: FileAgree, n: int) -> str:
    """Re-runs the source with the agreement test (the library's rule) on the first ``n`` pairs against the mask."""
    from icdc_ros.correspondence.sources import FileDepth

    tol, rel, need = AGREEMENT[1]
    src = sources(places, depth_dir)["NeRF depth"](2.0, 0.15)
    src.by_place = {p.name: DenseDepthSource("nerf", FileDepth(depth_dir), 2.0, 0.15, agree=agree, agree_m=tol,
                                             agree_rel=rel, agree_need=need) for p in places}
    total, diff = rerun_against_masks(items, n, [(src, f"agree_{tol:g}_{rel:g}_{need}")])
    return (f"Check: on the first {n} pairs, re-running the source with the agreement test "
            f"({agreement_name(tol, rel, need)}) keeps {total} matches, "
            + ("exactly the mask's count." if diff == 0 else f"the mask {diff} more or fewer."))


def analyse(places: list, depth_dir: Path, max_pairs: int, check: int,
            agree_dir: Path | None = None) -> tuple[list[str], dict]:
    """The report's sections for the NeRF depth in ``depth_dir``; and its headline figures."""
    t0 = time.perf_counter()
    agree = FileAgree(agree_dir) if agree_dir is not None else None
    scale = ", ".join(f"{x:g}" for x in sorted(render_scales(depth_dir, places)))
    srcs = sources(places, depth_dir)
    nerf = srcs["NeRF depth"](2.0, 0.15)
    chosen = select_pairs(places, max_pairs)
    items = []
    for n, (place, fi, fj) in enumerate(chosen):
        items.append(((place, fi, fj), pair_features(fi, fj, nerf, nerf.by_place[place], agree)))
        if n % 50 == 0:
            logger.info("scale %s: %d / %d pairs, %.0f s", scale, n + 1, len(chosen), time.perf_counter() - t0)
    note = check_equivalence(items, srcs, places, depth_dir, check) if check else ""
    if check and agree is not None:
        note += " " + check_agreement(items, places, depth_dir, agree, check)
    edge_note = render_edge_stats(items, nerf)
    feats = [p for _, p in items]
    rows = filter_rows(feats, {**filters(), **combos(), **truth_selected()})
    agree_rules = {"none (the generator's output)": filters()["none (the generator's output)"], **agreement_filters()}
    agree_rows = filter_rows(feats, agree_rules) if agree is not None else []
    near = [p for p in feats if p.baseline_m <= NEAR_M]   # the pairs a --max-distance-m NEAR_M rule would keep
    near_rows = filter_rows(near, {k: v for k, v in agree_rules.items() if ", I only" not in k}) \
        if agree is not None and near else []
    n_cross = sum(p.kind == "cross" for p in feats)
    per_place = ", ".join(f"{p.name} {sum(x.place == p.name for x in feats)} of {len(p.pairs)}" for p in places)
    f = merged(feats)
    posed = sum(p.at_map_poses[0] for p in feats), sum(p.at_map_poses[1] for p in feats)
    base = rows[0]
    lines = [
        f"## NeRF depth at render scale {scale} (`{depth_dir.name}`)", "",
        f"Pairs: {len(feats)} ({n_cross} cross, {len(feats) - n_cross} intra; {per_place} training pairs"
        + ("" if max_pairs <= 0 else ", spread over each place's domain pairs and trajectories") + f"); "
        f"{len(f['err'])} kept NeRF matches, {int((~(f['err'] <= 2)).sum())} wrong (> 2 px from the true target or "
        f"none); {time.perf_counter() - t0:.0f} s. Source: NeRF depth as the generator runs it (render scale {scale} "
        "at the map's poses, upsampled, α = 2 px, β = 0.15 m, no edge filter).", "",
        f"For scale: true depth at full resolution but at the map's poses (the pose error alone) keeps "
        f"{100 * posed[1] / max(posed[0], 1):.1f} % within 2 px at {posed[0] / max(sum(p.oracle for p in feats), 1):.3f}× "
        "the oracle's density.", "",
        "### 1. Where the wrong matches are", "",
        "Each table splits the kept matches by one feature of their pixel p in I (or of their pair); \"share of the "
        f"wrong\": of all wrong matches. True depth edges: `drop_depth_edges(true depth, {TRUE_EDGE_RATIO:g})` at full "
        "resolution (3×3 max/min > 1.1, or an invalid neighbour such as sky); distance: Euclidean distance "
        "transform. \"occluded\": p lifted with its true depth lands in J but fails the truth's visibility test "
        "(loop ≤ 0.5 px, depth ≤ max(5 cm, 1 % × z)); \"out of view\": it lands outside J or behind it.", "",
        *breakdowns(feats),
        "### 2. Filters on top of the output", "",
        "Each filter is a per-match test on the kept matches, so each row is what re-running the source with it "
        "would keep (and a filter can only lower the density: the unfiltered row is the ceiling). Edge ratio on "
        "the upsampled depth: p dropped when `drop_depth_edges(upsampled NeRF depth of I, r)` removes p or the same "
        "on J removes a pixel the bilinear sample of q weighs; at render scale: the same with the render-scale "
        "depth filtered before upsampling (`DenseDepthSource(edge_ratio=r)`, `icdc correspondences --edge-ratio`). "
        "|∇ log d|: central differences of the log of the upsampled NeRF depth of I at p, per full-resolution px. "
        "Rows marked \"needs the truth\" are upper bounds of a perfect selector, not filters. Target: within "
        "2 px ≥ 90 % on all and on cross pairs, ≥ 0.3× the oracle's density.", "",
        *filter_table(rows), "",
        "Where the edge-type filters remove matches (share of the unfiltered matches each keeps, by the NeRF depth "
        "and the image row of p):", "",
        *kept_shares(feats, {k: v for k, v in filters().items() if k.startswith(("edge", "NeRF \\|", "\\|∇²"))}), "",
        edge_note, "",
        note, ""]
    if agree is not None:
        covered = np.mean([p.f["agree_others"][0] if len(p.f["err"]) else 0 for p in feats])
        lines += [
            "### 3. Agreement with the other trajectories' NeRFs", "",
            f"Each frame rendered by the other trajectories' blocks of its place at the same (map) pose and render "
            f"scale (`{agree_dir}`, `icdc render-depth --nerf-traj`), upsampled alike; on average {covered:.2f} other "
            "NeRFs cover the frame I of a pair (a pose outside another trajectory's blocks has none from it). The "
            "test keeps a pixel where enough of the others lie within the tolerance of the frame's own NeRF depth "
            "(`agreeing`); a frame no other NeRF covers loses every pixel. \"I and J\" is the library's rule "
            "(`DenseDepthSource(agree=…)`: both frames' depths filtered, q's bilinear support included); \"I only\" "
            "filters the lifted pixel p alone.", "",
            *agreement_breakdown(feats),
            *filter_table(agree_rows), "",
            f"The same on the {len(near)} pairs whose map poses lie ≤ {NEAR_M:g} m apart (of {len(feats)}; "
            f"{sum(p.kind == 'cross' for p in near)} cross): what a training-pair rule with `--max-distance-m "
            f"{NEAR_M:g}` would keep of these pairs (× oracle on those pairs):", "",
            *filter_table(near_rows), ""]
    return lines, dict(scale=scale, pairs=len(feats), base=base)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--places", type=Path, nargs="+", default=[Path("bags/P1"), Path("bags/P2")])
    ap.add_argument("--maps", type=Path, default=Path(".cache/sample_maps"))
    ap.add_argument("--depth", type=Path, nargs="+", default=[Path(".cache/sample_depth")],
                    help="one or more pre-rendered NeRF depth folders (icdc render-depth --poses MAP_DIR/joint); "
                         "one section each")
    ap.add_argument("--agree", type=Path, default=None, metavar="DIR",
                    help="the training frames rendered by the other trajectories' blocks, DIR/<nerf traj>/... "
                         "(icdc render-depth --nerf-traj; at the render scale of --depth): adds section 3")
    ap.add_argument("--max-pairs", type=int, default=60, help="subset size (0: all training pairs)")
    ap.add_argument("--check", type=int, default=3, help="pairs on which the filter masks are checked by a re-run")
    ap.add_argument("--out", type=Path, default=Path("bench/sample/correspondence_errors.md"))
    ap.add_argument("--load", default="", help="what else ran on the machine, for the record's header")
    args = ap.parse_args()
    setup_logging()
    threads_from_env()
    t0 = time.perf_counter()
    places = [load_place(b, args.maps) for b in args.places]
    t_load = time.perf_counter() - t0
    sections = [analyse(places, d, args.max_pairs, args.check, args.agree)[0] for d in args.depth]
    cmd = " ".join(["bench/bench_correspondence_errors.py"] + sys.argv[1:])
    text = "\n".join([
        "# Where the wrong NeRF-depth correspondences are, and filters on top of them", "",
        f"Command: `.venv/bin/python {cmd}` (OMP_NUM_THREADS=1 ICDC_TORCH_THREADS=1; inputs: the refined "
        "maps and the NeRF depth pre-rendered at the map's poses, `bench/bench_sample_correspondences.py`'s "
        "docstring)  ",
        f"Machine: {cpu_model()}, {os.cpu_count()} cores{'; ' + args.load if args.load else ''}; "
        f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC; {time.perf_counter() - t0:.0f} s in all ({t_load:.0f} s "
        f"loading the places); load average {os.getloadavg()[0]:.2f} at the end.", "",
        f"Truth: `true_targets(rel_depth={TRUTH_REL_DEPTH:g})` (`bench_sample_correspondences.py`'s second scoring); "
        "wrong: more than 2 px from the true target of its pixel, or no true target. Pairs: the main job's "
        "(streaming 6 m rule on the refined maps' poses, `load_place`).", "",
        *[line for sec in sections for line in sec]])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    logger.info("wrote %s (%d sections, %.0f s)", args.out, len(sections), time.perf_counter() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
