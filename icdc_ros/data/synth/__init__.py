"""``icdc synth``: synthetic multi-place street scenes in the 4Seasons layout, plus truth and bags.

Writes ``DIR/recordings/<place>/<traj>/`` (4Seasons layout: ``undistorted_images/cam0|cam1/<ns>.png``,
``times.txt``, ``GNSSPoses.txt`` (anchor frames only, T_w_c of cam0 in the place's world frame),
``result.txt`` (VIO T_vio_c of every frame), ``Transformations.txt``; truth:
``ground_truth/poses.txt`` (+ ``poses_cam1.txt``), ``ground_truth/depth/cam0/<ns>.npy`` (float32
z-depth in metres, NaN = sky) and ``domain.json``), the shared calibration
``DIR/recordings/calibration/`` and one bag per trajectory ``DIR/bags/<place>/<traj>/`` through
the 4Seasons importer. Everything is deterministic from ``--seed`` (same seed and device → identical
bytes).
"""
from __future__ import annotations

import argparse
import calendar
import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from icdc_ros.data.compressed import add_compressed_argument
from icdc_ros.data.synth.domains import DOMAINS, PRESETS, Domain, Preset
from icdc_ros.data.synth.render import Renderer
from icdc_ros.data.synth.scene import Place, build_place
from icdc_ros.data.synth.trajectories import Drive, drive, gnss_anchors, simulate_vio
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import invert, make_pose, pose_to_tq
from icdc_ros.utils import InputError, atomic_path, check_output_path, logger

__all__ = ["add_arguments", "run", "generate", "camera_of", "PRESETS", "DOMAINS", "Renderer", "build_place"]

# 4Seasons' rectified cam0 (undistorted_calib_0.txt) at 800×400; presets scale it.
FOURSEASONS_CAM = PinholeCamera(800, 400, 501.4757919305817, 501.4757919305817, 421.7953735163109, 167.65799492501083)
GNSS_HEADER = "# timestamp_ns, tran_x, tran_y, tran_z, quat_x, quat_y, quat_z, quat_w, scale, fusion_quality, v3"


def camera_of(preset: Preset) -> PinholeCamera:
    """The preset's pinhole camera: 4Seasons' rectified intrinsics scaled to the preset's size."""
    return FOURSEASONS_CAM.scaled(preset.width / 800.0, preset.height / 400.0)


def T_cam1_cam0(baseline_m: float) -> np.ndarray:
    """Rectified stereo: cam1 sits ``baseline_m`` to the right of cam0 (x_c1 = x_c0 − B)."""
    return make_pose(np.eye(3), [-baseline_m, 0.0, 0.0])


@dataclass
class TrajectoryTruth:
    name: str
    place: str
    domain: Domain
    labels: dict
    drive: Drive
    T_vio_c: np.ndarray
    gnss_idx: np.ndarray
    T_w_c_gnss: np.ndarray


def plan_trajectory(preset: Preset, place: Place, pidx: int, tidx: int, domain: Domain, extras: tuple[str, ...],
                    seed: int, name: str | None = None) -> TrajectoryTruth:
    """Poses, stamps, VIO and GNSS of one trajectory (no rendering)."""
    rng = np.random.default_rng([seed, pidx, tidx, 1])
    start = calendar.timegm(time.strptime(domain.date, "%Y-%m-%dT%H:%M:%S")) + pidx * 86400 + 3 * 3600 * (pidx % 2)
    factor = rng.uniform(0.9, 1.15)
    dr = drive(place.route, place.route_closed, place.lane_m, preset.length_m * factor, preset.frames,
               preset.rate_hz, int(start) * 10**9 + int(rng.integers(0, 10**9)), rng)
    vio = simulate_vio(dr.T_w_c, rng)
    idx, gnss = gnss_anchors(dr.T_w_c, rng, preset.gnss_fraction)
    name = f"{place.name}_{name or domain.name}"
    return TrajectoryTruth(name, place.name, domain, domain.labels(place.name, extras), dr, vio, idx, gnss)


def round_mantissa(depth: np.ndarray, bits: int) -> np.ndarray:
    """float32 ``depth`` rounded to ``bits`` mantissa bits (relative error ≤ 2^−(bits+1)); NaN stays NaN."""
    if bits >= 23:
        return depth
    v = np.ascontiguousarray(depth, np.float32).view(np.uint32)
    drop = 23 - bits
    r = ((v + np.uint32(1 << (drop - 1))) & np.uint32((0xFFFFFFFF << drop) & 0xFFFFFFFF)).view(np.float32)
    return np.where(np.isfinite(depth), r, np.float32(np.nan)).astype(np.float32)


def _fmt_s(ns: int) -> str:
    return f"{ns // 10**9}.{ns % 10**9:09d}"


def _pose_rows(stamps, T, sep: str, stamp_fmt) -> str:
    t, q = pose_to_tq(T)
    return "".join(sep.join([stamp_fmt(int(s))] + [f"{x:.9f}" for x in (*ti, *qi)]) + "\n"
                   for s, ti, qi in zip(stamps, t, q))


def write_calibration(calib_dir: Path, cam: PinholeCamera, baseline_m: float) -> None:
    """The 4Seasons calibration files for the synthetic rig (rectified, no distortion)."""
    calib_dir.mkdir(parents=True, exist_ok=True)
    pin = f"Pinhole {cam.fx!r} {cam.fy!r} {cam.cx!r} {cam.cy!r} 0.0 0.0 0.0 0.0\n{cam.width} {cam.height}\n"
    (calib_dir / "undistorted_calib_0.txt").write_text(pin + f"crop\n{cam.width} {cam.height}\n")
    T = T_cam1_cam0(baseline_m)
    (calib_dir / "undistorted_calib_stereo.txt").write_text("".join(" ".join(repr(float(x)) for x in row) + "\n" for row in T))
    def mat(M, ind):
        return "".join(f"{ind}- [{', '.join(repr(float(x)) for x in row)}]\n" for row in M)
    cams = ""
    for i, Tci in enumerate((np.eye(4), T)):  # the "IMU" is cam0
        cams += (f"cam{i}:\n  cam_overlaps: [{1 - i}]\n  T_cam_imu:\n{mat(Tci, '    ')}"
                 f"  intrinsics: [{cam.fx!r}, {cam.fy!r}, {cam.cx!r}, {cam.cy!r}]\n"
                 f"  resolution: [{cam.width}, {cam.height}]\n  distortion_coeffs: [0.0, 0.0, 0.0, 0.0]\n"
                 f"  camera_model: pinhole\n  timeshift_cam_imu: 0.0\n  distortion_model: equidistant\n")
    (calib_dir / "camchain.yaml").write_text(cams + "T_cam1_cam0:\n" + mat(T, "  "))


def write_recording(rec: Path, tr: TrajectoryTruth, renderer: Renderer, cam: PinholeCamera, preset: Preset,
                    seed: int, pidx: int, tidx: int, supersample: int) -> None:
    """Render every frame and write one trajectory in the 4Seasons layout plus its truth."""
    stamps, T = tr.drive.stamps_ns, tr.drive.T_w_c
    T1 = T @ invert(T_cam1_cam0(preset.baseline_m))
    for sub in ("undistorted_images/cam0", "ground_truth/depth/cam0") + (("undistorted_images/cam1",) if preset.stereo else ()):
        (rec / sub).mkdir(parents=True, exist_ok=True)
    for i in tqdm(range(len(stamps)), desc=tr.name, leave=False, unit="frame"):
        rng = np.random.default_rng([seed, pidx, tidx, 2, i])
        img, depth, _ = renderer.render(T[i], cam, rng, supersample)
        cv2.imwrite(str(rec / f"undistorted_images/cam0/{stamps[i]}.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        np.save(rec / f"ground_truth/depth/cam0/{stamps[i]}.npy", round_mantissa(depth, preset.depth_bits))
        if preset.stereo:
            img1, _, _ = renderer.render(T1[i], cam, rng, supersample, vehicle_T_w_c=T[i])  # one car, one pair of lamps
            cv2.imwrite(str(rec / f"undistorted_images/cam1/{stamps[i]}.png"), img1, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    d = tr.domain
    (rec / "times.txt").write_text("".join(f"{s} {_fmt_s(int(s))}0 {d.exposure_s:.10f}\n" for s in stamps))
    t, q = pose_to_tq(tr.T_w_c_gnss)
    (rec / "GNSSPoses.txt").write_text(GNSS_HEADER + "\n" + "".join(
        ",".join([str(int(stamps[i]))] + [f"{x:.6f}" for x in (*ti, *qi)] + ["1.000000", "2"]) + "\n"
        for i, ti, qi in zip(tr.gnss_idx, t, q)))
    (rec / "result.txt").write_text(_pose_rows(stamps, tr.T_vio_c, " ", _fmt_s))
    ident = "0.000000,0.000000,0.000000,0.000000,0.000000,0.000000,1.000000\n"
    (rec / "Transformations.txt").write_text(
        "# transform_S_AS: translation vector, rotation quaternion\n" + ident
        + "\n# TS_cam_imu: translation vector, rotation quaternion\n" + ident)
    (rec / "ground_truth/poses.txt").write_text(_pose_rows(stamps, T, " ", str))
    if preset.stereo:
        (rec / "ground_truth/poses_cam1.txt").write_text(_pose_rows(stamps, T1, " ", str))
    (rec / "domain.json").write_text(json.dumps(tr.labels, indent=1, sort_keys=True) + "\n")


def generate(out: Path, preset: Preset, seed: int = 0, overwrite: bool = False, bags: bool = True,
             device: str = "cpu", supersample: int | None = None, compressed: str | None = None,
             jpeg_quality: int | None = None, only_places: tuple[str, ...] | None = None) -> Path:
    """Generate every place and trajectory of ``preset`` under ``out`` (atomically: the directory
    appears complete or not at all). Returns ``out``. ``compressed`` ('png' or 'jpeg') writes the
    bags' camera images as CompressedImage (the recordings and every random draw stay the same).
    ``only_places``: generate these places only (each exactly as in the whole preset)."""
    out = Path(out)
    check_output_path(out, overwrite, "synth")
    names = [spec.name for spec in preset.places]
    unknown = sorted(set(only_places or ()) - set(names))
    if unknown:
        raise InputError(f"places {unknown} are not in preset {preset.name!r} ({', '.join(names)})")
    import_recording = None
    if bags:
        try:
            from icdc_ros.data.importer import import_recording
        except ImportError as exc:
            raise InputError(f"the 4Seasons importer is not available ({exc}); pass --no-bags") from exc
    codec = {} if compressed is None else {"compressed": compressed}
    if compressed is not None and jpeg_quality is not None:
        codec["jpeg_quality"] = jpeg_quality
    ss = supersample if supersample is not None else (2 if preset.width <= 200 else 1)
    cam = camera_of(preset)
    t0 = time.perf_counter()
    with atomic_path(out, "synth") as tmp:
        calib = tmp / "recordings" / "calibration"
        write_calibration(calib, cam, preset.baseline_m)
        for pidx, spec in enumerate(preset.places):
            if only_places is not None and spec.name not in only_places:
                continue
            place = build_place(spec.name, spec.layout, preset.length_m * 1.2 + 10, np.random.SeedSequence([seed, pidx, 0]))
            logger.info("place %s (%s): %d primitives", spec.name, spec.layout, len(place.prims))
            for tidx, ts in enumerate(spec.trajectories):
                dom = preset.domain(ts.domain)
                tr = plan_trajectory(preset, place, pidx, tidx, dom, ts.extras, seed, ts.name)
                rec = tmp / "recordings" / spec.name / tr.name
                write_recording(rec, tr, Renderer(place, dom, ts.extras, device), cam, preset, seed, pidx, tidx, ss)
                logger.info("%s: %d frames, %.0f m, %d GNSS anchors", tr.name, len(tr.drive.stamps_ns),
                            tr.drive.distance_m, len(tr.gnss_idx))
                if import_recording is not None:
                    import_recording(rec, calib, tmp / "bags" / spec.name / tr.name, name=tr.name, domain=tr.labels,
                                     source=f"icdc synth --preset {preset.name} --seed {seed}: "
                                            f"recordings/{spec.name}/{tr.name}", **codec)
    logger.info("wrote %s in %.1f s", out, time.perf_counter() - t0)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="output directory (recordings/ and bags/)")
    parser.add_argument("--preset", default="default", choices=sorted(PRESETS), help="size and content preset")
    parser.add_argument("--seed", type=int, default=0, help="random seed (same seed → identical output)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output directory")
    parser.add_argument("--no-bags", action="store_true", help="write the recordings only (no importer call)")
    parser.add_argument("--device", default="cpu", help="torch device for ray casting (cpu, cuda); "
                        "byte-identical output holds per device")
    parser.add_argument("--supersample", type=int, default=None,
                        help="rays per pixel side for the images (default 2 up to 200 px width, else 1)")
    add_compressed_argument(parser)


def run(args: argparse.Namespace) -> int:
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"--device {args.device}: CUDA is not available")
    if args.compressed and args.no_bags:
        raise InputError("--compressed applies to the bags; it cannot go with --no-bags")
    generate(args.out, PRESETS[args.preset], args.seed, args.overwrite, not args.no_bags, args.device, args.supersample,
             args.compressed, args.jpeg_quality)
    return 0
