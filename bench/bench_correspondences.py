"""Benchmark of the dense correspondence core (800×400) and of the correspondence pipeline throughput.

Side by side in one run: ``icdc_ros.correspondence.dense_correspondences`` (its default CPU pass compiled
by numba, and its torch form — float32 planes, one grid_sample — that CUDA runs) and a straightforward torch implementation of the same maths (N×3 points: unproject,
transform, project, grid_sample of J's depth, back-project, both tests), float32 and float64; the
float64 reference also measures the precision lost by float32. Then the generator's throughput
(pair selection + correspondences + atomic dataset writes) in pairs/s on a synthetic street at
200×100 and 400×200.

    .venv/bin/python bench/bench_correspondences.py [--repeat 30] [--out bench/RESULTS_correspondences.md]

With ``--nerf NERF_DIR`` (block NeRFs from ``icdc train-nerf``, rendered on the fly) or ``--nerf-depth DIR``
(the same NeRFs' depth pre-rendered by ``icdc render-depth``, DESIGN §5 files) and/or ``--map MAP_DIR``
(``icdc refine-map`` output, the sparse baseline), only the quality of those sources on the same P1 pairs is
measured, beside true depth, and the section is appended to ``--out``:

    .venv/bin/python bench/bench_correspondences.py --nerf-depth DIR --map MAP_DIR --out bench/RESULTS_correspondences.md

``--ab`` adds the α/β variants; with ``--nerf``, ``--spread TAU...`` adds NeRF depth kept only where the ray's
0.25–0.75 opacity spread is ≤ TAU · depth (the NeRF's confidence); ``--first N`` keeps the pairs among the
first N frames of each trajectory.
"""
from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from icdc_ros.correspondence import dense_correspondences
from icdc_ros.evaluation.correspondence_quality import street_depth, street_poses
from icdc_ros.geometry import PinholeCamera
from icdc_ros.utils import cpu_model, median_ms


def reference_dense(depth_i, depth_j, K_i, K_j, T_w_i, T_w_j, alpha_px=2.0, beta_m=0.15, dtype=torch.float32):
    """The straightforward torch version (what one writes first): N×3 points, matrix products, grid_sample."""
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=dtype)  # noqa: E731
    Di, Dj, Ki, Kj, Twi, Twj = map(t, (depth_i, depth_j, K_i, K_j, T_w_i, T_w_j))
    H, W = Di.shape
    T_j_i = torch.linalg.inv(Twj) @ Twi
    T_i_j = torch.linalg.inv(T_j_i)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    pix = torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones(H * W, dtype=dtype)], -1)
    d = Di.reshape(-1)
    X_i = (pix @ torch.linalg.inv(Ki).T) * d[:, None]
    X_j = X_i @ T_j_i[:3, :3].T + T_j_i[:3, 3]
    p_j = X_j @ Kj.T
    uv = p_j[:, :2] / p_j[:, 2:]
    valid = torch.isfinite(Dj)
    src = torch.stack([torch.nan_to_num(Dj, nan=0.0), valid.to(dtype)])[None]
    grid = torch.stack([uv[:, 0] / (W - 1) * 2 - 1, uv[:, 1] / (H - 1) * 2 - 1], -1).reshape(1, 1, -1, 2)
    s = F.grid_sample(src, grid, mode="bilinear", align_corners=True)[0, :, 0]
    dj = torch.where(s[1] > 0.9999, s[0], torch.full_like(s[0], float("nan")))
    X_jb = (torch.cat([uv, torch.ones_like(dj)[:, None]], -1) @ torch.linalg.inv(Kj).T) * dj[:, None]
    X_ib = X_jb @ T_i_j[:3, :3].T + T_i_j[:3, 3]
    p_ib = X_ib @ Ki.T
    uv_b = p_ib[:, :2] / p_ib[:, 2:]
    inside = (X_j[:, 2] > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= H - 0.5)
    loop = torch.linalg.norm(uv_b - pix[:, :2], dim=-1)
    keep = inside & torch.isfinite(d) & torch.isfinite(dj) & (loop <= alpha_px) & ((X_j[:, 2] - dj).abs() <= beta_m)
    aflow = torch.where(keep[:, None], uv, torch.full_like(uv, float("nan"))).reshape(H, W, 2)
    return aflow, keep.reshape(H, W)


def bench_core(repeat: int) -> tuple[list[str], dict]:
    cam = PinholeCamera(800, 400, 400.0, 400.0, 399.5, 199.5)
    T_i, T_j = street_poses([0.0, 2.0])
    Di, Dj = street_depth(cam, T_i).astype(np.float32), street_depth(cam, T_j).astype(np.float32)
    args = (Di, Dj, cam.K, cam.K, T_i, T_j)
    dense_correspondences(*args)  # numba compiles (or loads its cache) outside the timing
    ms_fast = median_ms(lambda: dense_correspondences(*args), repeat)
    ms_ref32 = median_ms(lambda: reference_dense(*args), repeat)
    ms_torch32 = median_ms(lambda: dense_correspondences(*args, backend="torch"), repeat)
    ms_ref64 = median_ms(lambda: reference_dense(*args, dtype=torch.float64), repeat)
    ms_torch64 = median_ms(lambda: dense_correspondences(*args, dtype=torch.float64, backend="torch"), repeat)
    fast = dense_correspondences(*args)
    r32 = dense_correspondences(*args, backend="torch")
    r64 = dense_correspondences(*args, dtype=torch.float64, backend="torch")
    a_ref, keep_ref = reference_dense(*args, dtype=torch.float64)
    kf, k32, k64 = (np.isfinite(r.aflow[..., 0]) for r in (fast, r32, r64))
    prec = dict(max_px=float(np.abs(r32.aflow[k32 & k64] - r64.aflow[k32 & k64]).max()),
                flips=int((k32 != k64).sum()), kept=int(k64.sum()),
                fast_max_px=float(np.abs(fast.aflow[kf & k64] - r64.aflow[kf & k64]).max()),
                fast_flips=int((kf != k64).sum()),
                ref_agree=int((keep_ref.numpy() == k64).sum()), pixels=k64.size)
    rows = [
        "| implementation (800×400, one pair) | ms / pair | × straightforward float32 |",
        "|---|---:|---:|",
        f"| `dense_correspondences` (default on the CPU: the compiled numba pass, float64 per pixel) | "
        f"{ms_fast:.1f} | {ms_fast / ms_ref32:.2f} |",
        f"| `dense_correspondences` `backend=\"torch\"` float32 (the CUDA path: H×W planes, one grid_sample) | "
        f"{ms_torch32:.1f} | {ms_torch32 / ms_ref32:.2f} |",
        f"| `dense_correspondences` `backend=\"torch\"` float64 | {ms_torch64:.1f} | {ms_torch64 / ms_ref32:.2f} |",
        f"| straightforward torch float32 (N×3 points, grid_sample) | {ms_ref32:.1f} | 1.00 |",
        f"| straightforward torch float64 | {ms_ref64:.1f} | {ms_ref64 / ms_ref32:.2f} |",
        "",
        f"Precision against the torch planes in float64: the compiled pass max |Δ aflow| = {prec['fast_max_px']:.2e} px, "
        f"{prec['fast_flips']} keep decisions differ; the torch planes in float32 {prec['max_px']:.2e} px over "
        f"{prec['kept']} kept pixels, {prec['flips']} decisions differ (threshold ties); float64 planes vs the "
        f"float64 straightforward reference: {prec['ref_agree']}/{prec['pixels']} identical keep decisions.",
    ]
    return rows, dict(fast_ms=ms_fast, ref32_ms=ms_ref32, ref64_ms=ms_ref64, torch32_ms=ms_torch32,
                      torch64_ms=ms_torch64, **prec)


def bench_throughput(sizes=((200, 100), (400, 200)), frames: int = 40) -> list[str]:
    from icdc_ros.correspondence.generate import CorrespondenceGenerator, Frame
    from icdc_ros.correspondence.sources import DenseDepthSource

    rows = ["| frames W×H | frames | pairs | pairs/s (select + correspond + write) |", "|---|---:|---:|---:|"]
    for W, H in sizes:
        cam = PinholeCamera(W, H, W / 2, W / 2, (W - 1) / 2, (H - 1) / 2)
        trajs = {"A": street_poses(np.arange(frames) * 2.5), "B": street_poses(np.arange(frames) * 2.5 + 1.0)}
        seq = []
        for traj, poses in trajs.items():
            for k, T in enumerate(poses):
                seq.append(Frame(f"{traj}/cam0/{1_000_000_000 * (k + 1)}", T, cam,
                                 np.zeros((H, W), np.uint8), street_depth(cam, T).astype(np.float32)))
        with tempfile.TemporaryDirectory() as tmp:
            gen = CorrespondenceGenerator(Path(tmp), DenseDepthSource("truth"))
            t0 = time.perf_counter()
            n = sum(len(gen.add(f)) for f in seq) + len(gen.flush())
            dt = time.perf_counter() - t0
        rows.append(f"| {W}×{H} | {len(seq)} | {n} | {n / dt:.1f} |")
    return rows


AB_TABLE = [(2.0, 0.15), (1.0, 0.15), (4.0, 0.15), (2.0, 0.05), (2.0, 0.5), (2.0, float("inf")), (float("inf"), 0.15)]


def sample_pairs(place: Path = Path("bags/P1"), first: int | None = None, poses: dict | None = None) -> list:
    """(frame_i, frame_j) of the committed sample place by the streaming 6 m rule; true poses and depth.
    ``first``: keep only the pairs between the first ``first`` frames of each trajectory (a street segment).
    ``poses`` ({frame identity: T_w_c}, e.g. a refined map's ``read_map_poses``): the rule runs on these poses
    instead of the true ones and frames without one are left out, as the main job's player and generator do
    (the frames keep their true poses, for scoring)."""
    from icdc_ros.correspondence.generate import bag_frames
    from icdc_ros.geometry.training_stream import StreamFrame, TrainingStream

    frames = [f for b in sorted(place.iterdir()) for f in bag_frames(b, "ground_truth/pose", "ground_truth/depth")
              if poses is None or f.name in poses]
    pose = (lambda f: f.T_w_c) if poses is None else (lambda f: poses[f.name])  # noqa: E731
    ts = TrainingStream()
    pairs = [(a.payload, b.payload) for f in frames for a, b in ts.add(StreamFrame(f.name, f.traj, f.stamp_ns, pose(f), f))]
    pairs += [(a.payload, b.payload) for a, b in ts.flush()]
    if first is not None:
        rank = {f.name: k for b in {f.traj for f in frames} for k, f in enumerate(x for x in frames if x.traj == b)}
        pairs = [(a, b) for a, b in pairs if rank[a.name] < first and rank[b.name] < first]
    return pairs


def memo_depth(fn):
    """A depth function (frame → (depth, camera) | None) evaluated once per frame (NeRF rendering is slow)."""
    done: dict = {}
    return lambda f: done[f.name] if f.name in done else done.setdefault(f.name, fn(f))


def table_rows(rows: list[dict]) -> list[str]:
    head = ["| source | α px | β m | within 1 px | within 2 px | density | × oracle density |",
            "|---|---:|---:|---:|---:|---:|---:|"]
    fmt = lambda x: "–" if x is None else f"{x:g}"  # noqa: E731
    return head + [f"| {r['source']} | {fmt(r['alpha_px'])} | {fmt(r['beta_m'])} | {100 * r['within_1px']:.1f} % | "
                   f"{100 * r['within_2px']:.1f} % | {100 * r['density']:.2f} % | {r['rel_density']:.3f} |" for r in rows]


def plot_dense_pair(path: Path, fi, fj, Di, Dj, title: str) -> int:
    """Picture of the dense correspondences of (fi, fj) from depths Di, Dj (at the images' cameras); kept count."""
    from icdc_ros.correspondence.plots import plot_pair

    r = dense_correspondences(Di, Dj, fi.camera.K, fj.camera.K, fi.T_w_c, fj.T_w_c)
    plot_pair(path, fi.image, fj.image, r.matches, r.loop_err_px, r.aflow, title)
    return len(r.matches)


def quality(png_dir: Path) -> list[str]:
    """Quality on the synthetic sample (P1, 3 trajectories, the 6 m rule), α/β table, forward motion, pictures."""
    from icdc_ros.correspondence.plots import plot_pair
    from icdc_ros.evaluation.correspondence_quality import quality_table
    from icdc_ros.correspondence.sources import DenseDepthSource

    pairs = sample_pairs()
    rng = np.random.default_rng(0)
    noisy = {}

    def noisy_depth(f):  # stand-in for NeRF depth: 5 % multiplicative noise + 2 % floaters 3 m in front
        if f.name not in noisy:
            d = f.depth * (1 + 0.05 * rng.standard_normal(f.depth.shape)).astype(np.float32)
            fl = rng.random(f.depth.shape) < 0.02
            d[fl] = np.maximum(d[fl] - 3.0, 0.5)
            noisy[f.name] = d
        return noisy[f.name], f.camera

    srcs = {"true depth": lambda a, b: DenseDepthSource("truth", None, a, b),
            "noisy depth (simulated, not NeRF)": lambda a, b: DenseDepthSource("noisy", noisy_depth, a, b)}
    intra = sum(a.traj == b.traj for a, b in pairs)
    rows = ["Pairs: the streaming 6 m rule on bags/P1 (3 trajectories × 50 frames, 200×100): "
            f"{len(pairs)} pairs ({intra} intra, {len(pairs) - intra} cross).", "",
            "| source | α px | β m | within 1 px | within 2 px | density | × oracle density |", "|---|---:|---:|---:|---:|---:|---:|"]
    for r in quality_table(pairs, srcs, AB_TABLE):
        rows.append(f"| {r['source']} | {r['alpha_px']:g} | {r['beta_m']:g} | {100 * r['within_1px']:.1f} % | "
                    f"{100 * r['within_2px']:.1f} % | {100 * r['density']:.1f} % | {r['rel_density']:.2f} |")
    rows += ["", "Sparse-map depth: no `MAP_DIR/joint` from `icdc refine-map` on the sample yet (the test builds a "
             "model from truth: ≥ 85 % within 1 px); NeRF depth: `icdc_ros.nerf.render` not in the tree yet — rerun "
             "this script once it is, with `icdc render-depth` output as `depth:DIR`.", ""]
    # forward motion: J 2 m ahead, floaters in J's depth near the image centre
    cam = PinholeCamera(200, 100, 100.0, 100.0, 99.5, 49.5)
    Ti, Tj = street_poses([0.0, 2.0])
    Di, Dj = street_depth(cam, Ti), street_depth(cam, Tj)
    Dj_bad = Dj.copy()
    Dj_bad[30:70, 70:130] *= 0.6  # a floater: J's depth 40 % short in the centre
    from icdc_ros.evaluation.correspondence_quality import score_matches, true_targets

    gt = true_targets(Di, Dj, cam.K, cam.K, Ti, Tj)
    rows += ["Forward motion (street, J 2 m ahead of I, J's depth 40 % short in a 60×40 centre window):", "",
             "| tests | kept | within 2 px | kept in the centre window |", "|---|---:|---:|---:|"]
    for label, beta in (("loop only (β = ∞)", float("inf")), ("loop + depth (β = 0.15 m)", 0.15)):
        r = dense_correspondences(Di, Dj_bad, cam.K, cam.K, Ti, Tj, beta_m=beta)
        s = score_matches(r.matches, gt)
        m = r.matches
        centre = int(((m[:, 2] >= 70) & (m[:, 2] < 130) & (m[:, 3] >= 30) & (m[:, 3] < 70)).sum())
        rows.append(f"| {label} | {len(m)} | {100 * s['within_2px']:.1f} % | {centre} |")
    # pictures: one cross pair of the sample
    fi, fj = next((a, b) for a, b in pairs if a.traj != b.traj)
    plot_dense_pair(png_dir / "correspondences_pair.png", fi, fj, fi.depth, fj.depth, f"{fi.name} → {fj.name}")
    r = dense_correspondences(Di, Dj_bad, cam.K, cam.K, Ti, Tj, beta_m=float("inf"))
    img = lambda D: (255 * np.clip(np.nan_to_num(D, nan=80) / 40, 0, 1)).astype(np.uint8)  # noqa: E731
    plot_pair(png_dir / "correspondences_forward_loop_only.png", img(Di), img(Dj_bad), r.matches, r.loop_err_px,
              r.aflow, "forward motion, loop test only (depth images)")
    rows += ["", "Pictures: `bench/correspondences_pair.png`, `bench/correspondences_forward_loop_only.png`."]
    return rows


class NerfRenders:
    """Each frame's NeRF depth and termination spread (0.25 to 0.75 opacity), rendered once; ``depth(tau)``
    is a depth function with the pixels whose spread exceeds tau · depth set invalid (tau = None: all)."""

    def __init__(self, nerf: Path):
        self.nerf, self.renderers, self.done = nerf, {}, {}

    def render(self, f):
        from icdc_ros.nerf.render import load_renderer

        if f.name not in self.done:
            if f.traj not in self.renderers:
                self.renderers[f.traj] = load_renderer(self.nerf, f.traj)
            out = self.renderers[f.traj].render(np.asarray(f.T_w_c, np.float64), f.camera, f.name)
            if out is None:   # no trained block covers the pose
                nan = np.full((f.camera.height, f.camera.width), np.nan, np.float32)
                out = {"depth": nan, "depth_spread": nan}
            self.done[f.name] = (out["depth"], out["depth_spread"])
        return self.done[f.name]

    def depth(self, tau: float | None):
        def fn(f):
            d, spread = self.render(f)
            if tau is not None:
                d = np.where(np.nan_to_num(spread, nan=np.inf) <= tau * d, d, np.nan).astype(np.float32)
            return d, f.camera
        return fn


def quality_learned(png: Path, nerf: Path | None, nerf_depth: Path | None, map_dir: Path | None,
                    alphas_betas, first: int | None = None, spreads: tuple = (),
                    place: Path = Path("bags/P1")) -> tuple[list[str], dict]:
    """Quality of NeRF depth (α/β table; with ``spreads``, also NeRF depth kept only where its termination
    spread is ≤ tau · depth) and sparse-map depth on the sample pairs, beside true depth (the oracle)."""
    from icdc_ros.evaluation.correspondence_quality import quality_table
    from icdc_ros.correspondence.sources import (EDGE_RATIO, DenseDepthSource, FileDepth, SparseMapSource,
                                                 drop_depth_edges)

    pairs = sample_pairs(place, first=first)
    intra = sum(a.traj == b.traj for a, b in pairs)
    srcs: dict = {"true depth (oracle)": lambda a, b: DenseDepthSource("truth", None, a, b)}
    nerf_fn = None
    renders = NerfRenders(nerf) if nerf is not None and nerf_depth is None else None
    if nerf_depth is not None:
        nerf_fn = memo_depth(FileDepth(nerf_depth))
    elif renders is not None:
        nerf_fn = renders.depth(None)
    with_ab = ["true depth (oracle)"]   # the sources that get the α/β variants
    if nerf_fn is not None:   # with the depth-edge filter (icdc correspondences --edge-ratio 1.2) and without
        with_ab.append(f"NeRF depth (edge filter {EDGE_RATIO:g})")
        srcs[with_ab[-1]] = lambda a, b: DenseDepthSource("nerf", nerf_fn, a, b, edge_ratio=EDGE_RATIO)
        srcs["NeRF depth, no edge filter"] = lambda a, b: DenseDepthSource("nerf", nerf_fn, a, b)
    for tau in spreads if renders is not None else ():
        srcs[f"NeRF depth (edge filter), spread ≤ {tau:g} · depth"] = (
            lambda t: lambda a, b: DenseDepthSource("nerf", renders.depth(t), a, b, edge_ratio=EDGE_RATIO))(tau)
    t0 = time.perf_counter()
    rows = []
    for name, make in srcs.items():
        rows += quality_table(pairs, {name: make}, alphas_betas if name in with_ab else alphas_betas[:1])
    if map_dir is not None:
        sparse = SparseMapSource(map_dir)
        rows += [dict(r, alpha_px=None, beta_m=None) for r in quality_table(pairs, {"sparse-map depth": lambda a, b: sparse})]
    by_type = []
    for label, keep in (("intra", lambda a, b: a.traj == b.traj), ("cross", lambda a, b: a.traj != b.traj)):
        sub = [p for p in pairs if keep(*p)]
        for r in quality_table(sub, {k: v for k, v in srcs.items() if k != "true depth (oracle)"}):
            by_type.append(dict(r, source=f"{r['source']}, {label} pairs only"))
        if map_dir is not None:
            by_type += [dict(r, source=f"sparse-map depth, {label} pairs only", alpha_px=None, beta_m=None)
                        for r in quality_table(sub, {"s": lambda a, b: sparse})]
    which = "all the pairs above" if first is None else f"the pairs above between the first {first} frames of each trajectory"
    out = [f"Pairs: {which}: {len(pairs)} pairs ({intra} intra, {len(pairs) - intra} cross); oracle = true "
           "depth at α = 2 px, β = 0.15 m; frames at their true poses for every source.", "",
           *table_rows(rows), "", "Split by pair type (α = 2 px, β = 0.15 m):", "", *table_rows(by_type)]
    info = dict(seconds=time.perf_counter() - t0, rows=rows)
    if nerf_fn is not None:
        fi, fj = next((a, b) for a, b in pairs if a.traj != b.traj and a.traj.endswith("sunny") is not b.traj.endswith("sunny"))
        (Di, _), (Dj, _) = nerf_fn(fi), nerf_fn(fj)
        Di, Dj = drop_depth_edges(Di, EDGE_RATIO), drop_depth_edges(Dj, EDGE_RATIO)
        n = plot_dense_pair(png, fi, fj, Di, Dj, f"NeRF depth: {fi.name} → {fj.name}")
        out += ["", f"Picture: `bench/{png.name}` ({fi.name} → {fj.name}, {n} NeRF-depth correspondences, "
                f"edge filter {EDGE_RATIO:g})."]
    return out, info


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--nerf", type=Path, help="NERF_DIR of icdc train-nerf (rendered on the fly, once per frame)")
    ap.add_argument("--nerf-depth", type=Path, help="the NeRFs' depth pre-rendered by icdc render-depth (DIR/<traj>/cam0/)")
    ap.add_argument("--map", type=Path, help="MAP_DIR of icdc refine-map (sparse-map baseline: MAP_DIR/joint)")
    ap.add_argument("--nerf-minutes", default="?", help="training minutes per block, for the report only")
    ap.add_argument("--ab", action="store_true", help="also the α/β variants for NeRF depth")
    ap.add_argument("--place", type=Path, default=Path("bags/P1"),
                    help="the place's bags (one directory per trajectory; default the committed sample's P1)")
    ap.add_argument("--first", type=int, help="only pairs between the first N frames of each trajectory (NeRF rendering is slow on CPU)")
    ap.add_argument("--png", default="correspondences_nerf_pair.png", help="name of the NeRF pair picture in bench/")
    ap.add_argument("--spread", type=float, nargs="*", default=(), metavar="TAU",
                    help="with --nerf: also NeRF depth kept where its 0.25–0.75 opacity spread is <= TAU · depth")
    args = ap.parse_args()
    cpu = cpu_model()
    if args.nerf or args.nerf_depth or args.map:
        rows, info = quality_learned(Path(__file__).parent / args.png, args.nerf, args.nerf_depth, args.map,
                                     AB_TABLE if args.ab else AB_TABLE[:1], args.first, tuple(args.spread),
                                     args.place)
        cmd = " ".join(["bench/bench_correspondences.py"] + __import__("sys").argv[1:])
        text = "\n".join([
            "", f"## Quality with NeRF depth and sparse-map depth (synthetic oracle, {args.place})", "",
            f"Command: `.venv/bin/python {cmd}`  ",
            f"Machine: {cpu}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at the end, torch "
            f"{torch.__version__}{'; NeRF: ' + args.nerf_minutes + ' training minutes per block' if args.nerf or args.nerf_depth else ''}; measuring took "
            f"{info['seconds']:.0f} s.", "", *rows, ""])
        print(text)
        if args.out:
            with open(args.out, "a") as fh:
                fh.write(text)
        return
    core_rows, _ = bench_core(args.repeat)
    thr = bench_throughput()
    qual = quality(Path(__file__).parent)
    text = "\n".join([
        "# Correspondence benchmark", "",
        f"Machine: {cpu}, {torch.get_num_threads()} torch threads, torch {torch.__version__}, "
        f"Python {platform.python_version()}.",
        f"Command: `.venv/bin/python bench/bench_correspondences.py --repeat {args.repeat}` (median of the repeats).", "",
        *core_rows, "", "Generator throughput (truth depth of a synthetic street, 2 trajectories, 6 m rule):", "",
        *thr, "", "## Quality (synthetic oracle)", "", *qual, ""])
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
