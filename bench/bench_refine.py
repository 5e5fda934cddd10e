"""Map refinement against the truth (issue 3): every ``--anchors`` mode on the same features and
matches, on synthetic places of three sizes and resolutions, and on the committed sample's P1.

Run: TQDM_DISABLE=1 .venv/bin/python bench/bench_refine.py [--skip-sample] [--upsample X]
Writes bench/RESULTS_refine.md (median / p90 over all frames of the place, and the wall time of each
``build_map``; extraction and matching are shared and timed once per place), and the calibration of
the ``priors`` mode's VIO step σ: the importer's relative motion between consecutive frames against
the truth, per axis, on the same places.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from icdc_ros.data.synth import generate
from icdc_ros.data.synth.domains import PlaceSpec, Preset, TrajectorySpec
from icdc_ros.geometry.pairs import nearest_pairs
from icdc_ros.geometry.poses import invert
from icdc_ros.sfm.frames import load_trajectory
from icdc_ros.sfm.refine import Frames, MapConfig, build_map, extract_all, match_and_verify, resolve_anchor_mode
from icdc_ros.sfm.report import pose_errors
from icdc_ros.utils import cpu_model

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
MODES = ("fixed", "priors", "aligned")


def synthetic_place(out: Path, n_traj: int, frames: int, width: int, height: int) -> list[Path]:
    domains = ("sunny", "overcast", "dusk")[:n_traj]
    p = Preset("bench", width, height, frames, 2.0 * frames, rate_hz=5.0, stereo=False,
               places=(PlaceSpec("P1", "straight", tuple(TrajectorySpec(d) for d in domains)),))
    return sorted((generate(out, p, seed=0, supersample=1) / "bags" / "P1").iterdir())


def step_errors(trajs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(step length m, translation error m, rotation error °) of the importer's motion between
    consecutive frames of each trajectory against the truth's."""
    d, et, er = [], [], []
    for t in trajs:
        for i in range(len(t.names) - 1):
            A, G = invert(t.T_w_c[i]) @ t.T_w_c[i + 1], invert(t.T_gt[i]) @ t.T_gt[i + 1]
            E = invert(G) @ A
            d.append(np.linalg.norm(G[:3, 3]))
            et.append(np.linalg.norm(E[:3, 3]))
            er.append(np.degrees(Rotation.from_matrix(E[:3, :3]).magnitude()))
    return np.array(d), np.array(et), np.array(er)


def calibration_row(label: str, trajs) -> str:
    d, et, er = step_errors(trajs)
    # rms per axis of the error relative to the step length (σ of an isotropic 3-D error = rms / √3)
    rel_t = np.sqrt(np.mean((et / d) ** 2) / 3)
    rel_r = np.sqrt(np.mean((er / d) ** 2) / 3)
    return (f"| {label} | {len(d)} | {np.median(d):.2f} | {np.sqrt(np.mean(et ** 2) / 3) * 100:.2f} | {rel_t * 100:.2f} % | "
            f"{np.sqrt(np.mean(er ** 2) / 3):.4f} | {rel_r:.4f} |")


def evaluate(label: str, bags: list[Path], cfg: MapConfig) -> tuple[list[str], str]:
    """(result rows of every mode, the VIO step calibration row) of one place."""
    trajs = [load_trajectory(b) for b in bags]
    fr = Frames.of(trajs)
    t0 = time.perf_counter()
    feats = extract_all(trajs, cfg)
    K = {n: t.camera.K for t in trajs for n in t.names}
    pairs = nearest_pairs([t.frameset() for t in trajs], cfg.k_intra, cfg.k_inter, cfg.max_distance_m, cfg.max_angle_deg)
    ver, _ = match_and_verify(pairs, feats, K, cfg)
    t_match = time.perf_counter() - t0
    p0, r0 = pose_errors(fr.T_init, fr.T_gt)
    cam = trajs[0].camera
    rows = [f"| {label} ({len(trajs)} × {len(trajs[0])}, {cam.width}×{cam.height}, {int(fr.is_anchor.sum())} anchors; "
            f"SIFT ×{cfg.upsample:g}; {len(ver)}/{len(pairs)} pairs verified, "
            f"extract + match {t_match:.0f} s) | before (importer) | "
            f"{np.median(p0):.3f} / {np.percentile(p0, 90):.3f} | — | {np.median(r0):.3f} / {np.percentile(r0, 90):.3f} | |"]
    auto = resolve_anchor_mode(cfg, int(fr.is_anchor.sum()))
    for mode in MODES:
        t0 = time.perf_counter()
        _, T, log = build_map(fr, feats, ver, replace(cfg, anchors=mode))
        dt = time.perf_counter() - t0
        p, r = pose_errors(T, fr.T_gt)
        name = mode + (" (= auto)" if mode == auto else "") + (f", fell back to {log['fallback']}" if log.get("fallback") else "")
        rows.append(f"| | {name} | {np.median(p):.3f} / {np.percentile(p, 90):.3f} | ×{np.median(p) / np.median(p0):.2f} | "
                    f"{np.median(r):.3f} / {np.percentile(r, 90):.3f} | {dt:.0f} s |")
        print(rows[-1], flush=True)
    return rows, calibration_row(label, trajs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-sample", action="store_true", help="leave out the committed sample's P1")
    ap.add_argument("--upsample", type=float, default=1.0, help="MapConfig.upsample (SIFT on resized images)")
    args = ap.parse_args()
    cfg = MapConfig(upsample=args.upsample)
    with tempfile.TemporaryDirectory() as tmp:
        results = [evaluate(label, synthetic_place(Path(tmp) / label.replace(" ", "_"), *shape), cfg)
                   for label, shape in (("test place", (2, 12, 192, 96)), ("400 px place", (3, 24, 400, 200)),
                                        ("400 px place, longer", (3, 50, 400, 200)))]
    if not args.skip_sample and (ROOT / "bags" / "P1").is_dir():
        results.append(evaluate("committed sample P1", sorted(p for p in (ROOT / "bags" / "P1").iterdir() if p.is_dir()), cfg))
    rows = [row for place_rows, _ in results for row in place_rows]
    calibration = [c for _, c in results]
    text = "\n".join([
        "# Map refinement vs the truth (bench/bench_refine.py)", "",
        f"Machine: {cpu_model()}. Default MapConfig (SIFT ×{args.upsample:g}, "
        f"GNSS σ {cfg.gnss_sigma_m * 100:g} cm / {cfg.gnss_sigma_deg:g}°, VIO step σ {cfg.vio_rel_sigma * 100:g} % / "
        f"{cfg.vio_rel_sigma_deg_per_m:g}°/m, keypoint σ {cfg.keypoint_sigma_px:g} px); every mode on the same "
        "features and matches of its place.", "",
        "| place | mode | position m median / p90 | median ratio | rotation ° median / p90 | BA time |",
        "|---|---|---|---|---|---|", *rows, "",
        "Calibration of the VIO step σ (`MapConfig.vio_rel_sigma`, `vio_rel_sigma_deg_per_m`): the importer's "
        "motion between consecutive frames against the truth's, rms per axis.", "",
        "| place | steps | median step m | translation cm | per step length | rotation ° | rotation °/m |",
        "|---|---|---|---|---|---|---|", *calibration, ""])
    (HERE / "RESULTS_refine.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
