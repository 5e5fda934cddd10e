"""``icdc eval-depth``: depth quality of block NeRFs on held-out frames of a synthetic bag (truth from
``ground_truth/depth``, evaluation only). For true depth ≤ 20 m and ≤ 40 m: median absolute error, share
within 15 cm, median relative error, coverage — a NaN where the truth is valid counts as a miss (it is in
the denominator of "within 15 cm" and of coverage, never excluded); errors are over covered pixels.
Both the 0.5-opacity crossing depth and the expected depth are reported; PSNR/SSIM of the rendered
image. Writes report.json, report.md and depth.png (rendered vs true depth and the error map).

Frames are rendered at ``--poses``: ``map`` (default: the pose the map that trained the NeRF gives the
frame — the NeRF's own frame of reference), ``bag`` (the recording's ``camera/pose``) or ``truth``
(``ground_truth/pose``). The true depth belongs to the true pose, so a render pose's error shows up as
depth error (≈ z²/h per radian of pitch on the road); the report gives the render poses' error against
the truth so that the NeRF's share can be told from the map's."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from icdc_ros.data import bagio
from icdc_ros.evaluation.truth_map import truth_depths
from icdc_ros.nerf.config import threads_from_env
from icdc_ros.nerf.render import bag_frames, load_renderer
from icdc_ros.utils import InputError, atomic_path, atomic_write_text, check_output_path, logger

RANGES_M = (10.0, 20.0, 40.0)
WITHIN_M = 0.15


def depth_metrics(pred: np.ndarray, truth: np.ndarray, max_m: float) -> dict:
    valid = np.isfinite(truth) & (truth > 0) & (truth <= max_m)
    n = int(valid.sum())
    p, t = pred[valid], truth[valid]
    cov = np.isfinite(p)
    err = np.abs(p[cov] - t[cov])
    nan = float("nan")
    return {"pixels": n, "coverage": float(cov.mean()) if n else nan,
            "median_abs_m": float(np.median(err)) if len(err) else nan,
            "within_15cm": float((err <= WITHIN_M).sum() / n) if n else nan,
            "median_rel": float(np.median(err / t[cov])) if len(err) else nan}


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a - b) ** 2))
    return float(10 * np.log10(1.0 / max(mse, 1e-12)))


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Mean SSIM (Gaussian window σ = 1.5, images in [0, 1], channels averaged)."""
    import cv2

    a = a.reshape(*a.shape[:2], -1).astype(np.float64)
    b = b.reshape(*b.shape[:2], -1).astype(np.float64)
    C1, C2 = 0.01 ** 2, 0.03 ** 2
    vals = []
    for c in range(a.shape[2]):
        x, y = a[..., c], b[..., c]
        g = lambda z: cv2.GaussianBlur(z, (11, 11), 1.5)  # noqa: E731
        mx, my = g(x), g(y)
        sxx, syy, sxy = g(x * x) - mx * mx, g(y * y) - my * my, g(x * y) - mx * my
        vals.append(np.mean(((2 * mx * my + C1) * (2 * sxy + C2)) / ((mx * mx + my * my + C1) * (sxx + syy + C2))))
    return float(np.mean(vals))


POSES = ("map", "bag", "truth")


def render_poses(tr, renderer, poses: str) -> dict[str, np.ndarray]:
    """{frame identity: T_w_c} of a bag's cam0 trajectory ``tr`` from the map, the bag or the truth."""
    if poses not in POSES:
        raise InputError(f"--poses must be one of {', '.join(POSES)}, got {poses!r}")
    if poses == "bag":
        return dict(zip(tr.names, tr.T_w_c))
    if poses == "truth":
        if tr.T_gt is None:
            raise InputError(f"bag {tr.bag} has no ground_truth/pose (the truth poses need a synthetic bag)")
        return dict(zip(tr.names, tr.T_gt))
    from icdc_ros.nerf.inputs import read_map_observations

    model = Path(renderer.partition.get("map", ""))
    if not (model / "images.bin").is_file() and not (model / "images.txt").is_file():
        raise InputError(f"{renderer.nerf_dir}: the map the blocks of {renderer.traj} were trained on ({model}) is not "
                         f"here; pass --poses bag or --poses truth")
    obs = read_map_observations(model)
    return {n: (obs[n][2] if n in obs else T) for n, T in zip(tr.names, tr.T_w_c)}


def pose_errors(T: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> dict:
    """Median and max position (m) and rotation (°) error of render poses against the truth."""
    from icdc_ros.geometry.poses import rotation_angle_deg

    names = [n for n in T if n in truth]
    if not names:
        return {}
    dp = np.array([np.linalg.norm(T[n][:3, 3] - truth[n][:3, 3]) for n in names])
    dr = np.array([rotation_angle_deg(T[n][:3, :3].T @ truth[n][:3, :3]) for n in names])
    return {"frames": len(names), "median_position_m": float(np.median(dp)), "max_position_m": float(dp.max()),
            "median_rotation_deg": float(np.median(dr)), "max_rotation_deg": float(dr.max())}


def evaluate(nerf_dir: Path, bag: Path, out: Path, frames: str = "held-out", max_frames: int = 0,
             poses: str = "map") -> dict:
    traj = bagio.bag_trajectory(bag)
    r = load_renderer(nerf_dir, traj)
    r.check_bag(bag)
    from icdc_ros.sfm.frames import load_trajectory

    tr = load_trajectory(bag, "cam0", images=False)
    at = render_poses(tr, r, poses)
    gt = render_poses(tr, r, "truth") if poses != "truth" else at
    truth = truth_depths(bag)
    if not truth:
        raise InputError(f"bag {bag} has no ground_truth/depth (eval-depth needs a synthetic bag)")
    images = {bagio.stamp_ns_of(m.decode().header): bagio.image_from_msg(m.decode())
              for m in bagio.iter_bag(bag, [bagio.topic(traj, "camera/image_raw")])}
    todo = [(name, at[name], cam) for name, _, cam in bag_frames(bag, frames, r, tr)]
    if max_frames:
        todo = todo[:max_frames]
    if not todo:
        raise InputError(f"{nerf_dir}: no {frames} frames of {traj} to evaluate (train with --holdout-every N)")
    pooled: dict[str, dict[str, list]] = {}
    per_frame, shown = [], []
    from tqdm import tqdm

    for name, T, cam in tqdm(todo, desc=f"eval {traj}"):
        stamp = bagio.parse_frame_identity(name)[2]
        res = r.render(T, cam, name)
        blk = r.last_block or "none"
        D = truth[stamp]
        pred = res["depth"] if res else np.full(D.shape, np.nan, np.float32)
        exp = res["depth_expected"] if res else pred
        img = images[stamp].astype(np.float32) / 255.0
        rgb = res["rgb"].reshape(img.shape) if res else np.zeros_like(img)
        row = {"frame": name, "block": blk, "psnr": psnr(rgb, img), "ssim": ssim(rgb, img)}
        for key, P in (("crossing", pred), ("expected", exp)):
            for m in RANGES_M:
                row[f"{key}_le{int(m)}m"] = depth_metrics(P, D, m)
        per_frame.append(row)
        for b in (blk, "all"):
            pb = pooled.setdefault(b, {"crossing": [], "expected": [], "truth": [], "psnr": [], "ssim": []})
            pb["crossing"].append(pred.ravel()), pb["expected"].append(exp.ravel()), pb["truth"].append(D.ravel())
            pb["psnr"].append(row["psnr"]), pb["ssim"].append(row["ssim"])
        if len(shown) < 3:
            shown.append((name, img, pred, D))
    summary = {}
    for b, pb in pooled.items():
        t = np.concatenate(pb["truth"])
        s = {"frames": len(pb["psnr"]), "psnr": float(np.mean(pb["psnr"])), "ssim": float(np.mean(pb["ssim"]))}
        for key in ("crossing", "expected"):
            P = np.concatenate(pb[key])
            for m in RANGES_M:
                s[f"{key}_le{int(m)}m"] = depth_metrics(P, t, m)
        summary[b] = s
    report = {"traj": traj, "nerf": str(nerf_dir), "bag": str(bag), "frames": frames, "poses": poses,
              "pose_error": pose_errors({n: at[n] for n, _, _ in todo}, gt), "summary": summary,
              "per_frame": per_frame, "targets": {"le20m_median_abs_m": 0.30, "le10m_within_15cm": 0.50,
                                                  "le20m_coverage": 0.95}}
    with atomic_path(out, "eval-depth") as tmp:
        tmp.mkdir(parents=True)
        atomic_write_text(tmp / "report.json", json.dumps(report, indent=1))
        atomic_write_text(tmp / "report.md", markdown(report))
        plot(shown, tmp / "depth.png")
    return report


def markdown(rep: dict) -> str:
    pe = rep.get("pose_error") or {}
    lines = [f"# Depth quality: {rep['traj']} ({rep['frames']} frames, rendered at the {rep['poses']} poses)", "",
             f"Render poses against the truth: median {pe.get('median_position_m', float('nan')):.3f} m / "
             f"{pe.get('median_rotation_deg', float('nan')):.3f}°, max {pe.get('max_position_m', float('nan')):.3f} m / "
             f"{pe.get('max_rotation_deg', float('nan')):.3f}° (a pose error shows up as depth error).", "",
             "| block | frames | depth | range | median abs (m) | within 15 cm | median rel | coverage | PSNR | SSIM |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for b, s in rep["summary"].items():
        for key in ("crossing", "expected"):
            for m in RANGES_M:
                d = s[f"{key}_le{int(m)}m"]
                lines.append(f"| {b} | {s['frames']} | {key} | ≤ {int(m)} m | {d['median_abs_m']:.3f} | "
                             f"{100 * d['within_15cm']:.1f} % | {100 * d['median_rel']:.2f} % | "
                             f"{100 * d['coverage']:.1f} % | {s['psnr']:.2f} | {s['ssim']:.3f} |")
    lines += ["", "Coverage and *within 15 cm* count a NaN where the truth is valid as a miss. Targets (the sample "
              "regime): ≤ 20 m median abs ≤ 0.30 m and coverage ≥ 95 %; ≤ 10 m ≥ 50 % within 15 cm."]
    return "\n".join(lines) + "\n"


def plot(shown, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(len(shown), 4, figsize=(14, 2.2 * len(shown)), squeeze=False)
    for k, (name, img, pred, D) in enumerate(shown):
        vmax = np.nanpercentile(D, 95) if np.isfinite(D).any() else 40
        ax[k, 0].imshow(img, cmap="gray"), ax[k, 0].set_title(name, fontsize=7)
        ax[k, 1].imshow(pred, vmin=0, vmax=vmax, cmap="turbo"), ax[k, 1].set_title("rendered depth (0.5 crossing)", fontsize=7)
        ax[k, 2].imshow(D, vmin=0, vmax=vmax, cmap="turbo"), ax[k, 2].set_title("true depth", fontsize=7)
        im = ax[k, 3].imshow(np.abs(pred - D), vmin=0, vmax=1.0, cmap="magma")
        ax[k, 3].set_title("|error| (m, clipped at 1; NaN white)", fontsize=7)
        fig.colorbar(im, ax=ax[k, 3], fraction=0.03)
        for a in ax[k]:
            a.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--nerf", required=True, type=Path, metavar="NERF_DIR")
    parser.add_argument("--bag", required=True, type=Path, metavar="BAG", help="synthetic bag with ground_truth/depth")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR")
    parser.add_argument("--frames", choices=("held-out", "all"), default="held-out")
    parser.add_argument("--poses", choices=POSES, default="map",
                        help="render at the training map's poses (default), the bag's camera/pose, or the truth")
    parser.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    threads_from_env()
    check_output_path(args.out, args.overwrite, "eval-depth")
    rep = evaluate(args.nerf, args.bag, args.out, args.frames, poses=args.poses)
    a = rep["summary"]["all"]
    logger.info("%s: ≤20 m median abs %.3f m, within 15 cm %.1f %%, coverage %.1f %%; ≤40 m median rel %.2f %% → %s",
                rep["traj"], a["crossing_le20m"]["median_abs_m"], 100 * a["crossing_le20m"]["within_15cm"],
                100 * a["crossing_le20m"]["coverage"], 100 * a["crossing_le40m"]["median_rel"], args.out)
    return 0
