"""``icdc benchmark pairs``: relative pose on a SuperGlue/LoFTR pairs file.

    icdc benchmark pairs --pairs PAIRS.txt --images DIR --extractor NAME [--weights W]
                         [--resize W H] [--max-keypoints N] --out RUN_DIR

Each line: ``name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)`` (K for the image as stored, T_0to1 maps
camera-0 points into camera 1). SuperGlue's protocol: images read with their EXIF orientation
applied, resized to ``--resize W H`` (one value: the longer side; −1: keep) with the intrinsics
scaled accordingly (``PinholeCamera.scaled``, pixel centres at integers), rotated by ``rot·90°``
(``np.rot90``) before extraction — keypoints are mapped back to the unrotated image, which is the
same geometry as SuperGlue's rotated intrinsics. A malformed line, an unreadable image or an image
without features is reported in results.json with its reason (and the line number); failures count
as 180°. results.json: per pair R (3×3), t (3), matches, inliers, rotation/translation/max error (°),
and AUC at 5/10/20°.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from icdc_ros.benchmark.metrics import AUC_THRESHOLDS_DEG, FAILED_DEG, pose_auc
from icdc_ros.benchmark.relative import evaluate_pair
from icdc_ros.features.registry import DEFAULT_EXTRACTOR, REGISTRY, build_extractor
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.sfm.two_view import ESTIMATORS
from icdc_ros.utils import InputError, atomic_path, atomic_write_text, check_output_path, logger


def parse_pairs_file(path: Path) -> tuple[list[dict], list[dict]]:
    """(valid entries, malformed lines as {line, text, reason})."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"pairs file {path} does not exist")
    ok, bad = [], []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts or line.lstrip().startswith("#"):
            continue
        try:
            if len(parts) != 38:
                raise ValueError(f"expected 38 fields (name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)), got {len(parts)}")
            rot = [int(parts[2]), int(parts[3])]
            vals = np.array([float(x) for x in parts[4:]])
            if not np.all(np.isfinite(vals)):
                raise ValueError("non-finite number")
            K0, K1, T = vals[:9].reshape(3, 3), vals[9:18].reshape(3, 3), vals[18:].reshape(4, 4)
            if K0[0, 0] <= 0 or K1[0, 0] <= 0:
                raise ValueError("focal length must be positive")
            ok.append({"line": n, "name0": parts[0], "name1": parts[1], "rot": rot, "K": [K0, K1], "T_0to1": T})
        except ValueError as exc:
            bad.append({"line": n, "text": line[:200], "reason": str(exc)})
    return ok, bad


def load_image(path: Path, resize: list[int] | None, gray: bool) -> tuple[np.ndarray, tuple[float, float]]:
    """Image with EXIF orientation applied (OpenCV's default for IMREAD_COLOR/GRAYSCALE), resized as
    SuperGlue does; returns (image, (sx, sy) new/old scale)."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot read image {path}")
    if not gray:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    h, w = img.shape[:2]
    if resize and not (len(resize) == 1 and resize[0] < 0):
        if len(resize) == 2:
            nw, nh = resize
        else:
            s = resize[0] / max(w, h)
            nw, nh = int(round(w * s)), int(round(h * s))
        img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
    return img, (img.shape[1] / w, img.shape[0] / h)


def unrotate_keypoints(kp: np.ndarray, k: int, shape_unrot: tuple[int, int]) -> np.ndarray:
    """Keypoints found on ``np.rot90(image, k)`` → coordinates in ``image`` (H×W = ``shape_unrot``)."""
    kp = np.asarray(kp, np.float64).copy()
    h, w = shape_unrot
    for j in range(k % 4, 0, -1):
        # undo one np.rot90 step: rot[r, c] = pre[c, w_pre − 1 − r], pre = np.rot90(image, j − 1)
        w_pre = w if (j - 1) % 2 == 0 else h
        kp = np.stack([w_pre - 1 - kp[:, 1], kp[:, 0]], -1)
    return kp


def main(pairs: Path, images: Path, out: Path, extractor: str = DEFAULT_EXTRACTOR, weights: str | None = None,
         resize: list[int] | None = None, max_keypoints: int = 2048, estimator: str = "poselib",
         threshold_px: float = 1.0, ratio: float | None = None, seed: int = 0, overwrite: bool = False) -> dict:
    out = Path(out)
    check_output_path(out, overwrite, "benchmark")
    entries, bad = parse_pairs_file(pairs)
    ex = build_extractor(extractor, weights, max_keypoints=max_keypoints)
    gray = extractor == "sift"
    rng = np.random.default_rng(seed)
    results = [{"line": b["line"], "ok": False, "error_deg": FAILED_DEG, "reason": f"malformed line {b['line']}: {b['reason']}"}
               for b in bad]
    for e in tqdm(entries, desc="pairs", unit="pair"):
        row = {"line": e["line"], "name0": e["name0"], "name1": e["name1"]}
        try:
            feats, Ks = [], []
            for name, k, K in zip((e["name0"], e["name1"]), e["rot"], e["K"]):
                img, (sx, sy) = load_image(Path(images) / name, resize, gray)
                h, w = img.shape[:2]
                cam = PinholeCamera.from_K(K, round(w / sx), round(h / sy)).scaled(sx, sy)
                f = ex.extract(np.ascontiguousarray(np.rot90(img, k)) if k % 4 else img)
                f["keypoints"] = unrotate_keypoints(f["keypoints"], k, (h, w))
                feats.append(f)
                Ks.append((cam.K, (w, h)))
            r = evaluate_pair(feats[0], feats[1], Ks[0][0], Ks[1][0], e["T_0to1"], estimator, threshold_px,
                              int(rng.integers(2**31)), ratio, (Ks[0][1], Ks[1][1]))
        except InputError as exc:
            r = {"ok": False, "error_deg": FAILED_DEG, "reason": str(exc)}
        results.append({**row, **r})
    results.sort(key=lambda r: r["line"])
    errs = [r["error_deg"] for r in results]
    auc = dict(zip([f"{t:g}" for t in AUC_THRESHOLDS_DEG], pose_auc(errs)))
    res = {"config": {"pairs": str(pairs), "images": str(images), "extractor": extractor, "weights": weights,
                      "resize": resize, "max_keypoints": max_keypoints, "estimator": estimator,
                      "threshold_px": threshold_px, "ratio": ratio, "seed": seed},
           "auc": auc, "median_error_deg": float(np.median(errs)) if errs else float("nan"),
           "num_pairs": len(results), "failed": sum(not r["ok"] for r in results), "pairs": results}
    with atomic_path(out, "benchmark") as tmp:
        tmp.mkdir()
        atomic_write_text(tmp / "results.json", json.dumps(res, indent=1) + "\n")
        atomic_write_text(tmp / "results.md", "| AUC@5 | AUC@10 | AUC@20 | median ° | pairs | failed |\n|---|---|---|---|---|---|\n"
                          + f"| {100 * auc['5']:.2f} | {100 * auc['10']:.2f} | {100 * auc['20']:.2f} | "
                          f"{res['median_error_deg']:.2f} | {res['num_pairs']} | {res['failed']} |\n")
    logger.info("pairs benchmark: AUC@5/10/20 = %.1f/%.1f/%.1f %%", *(100 * v for v in auc.values()))
    return res


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pairs", type=Path, required=True, help="SuperGlue-format pairs file with ground truth")
    p.add_argument("--images", type=Path, required=True, help="directory the names are relative to")
    p.add_argument("--extractor", default=DEFAULT_EXTRACTOR, choices=sorted(REGISTRY))
    p.add_argument("--weights", default=None)
    p.add_argument("--resize", type=int, nargs="+", default=[640, 480], help="W H, or the longer side, or -1 (keep)")
    p.add_argument("--max-keypoints", type=int, default=2048)
    p.add_argument("--estimator", default="poselib", choices=ESTIMATORS)
    p.add_argument("--threshold-px", type=float, default=1.0)
    p.add_argument("--ratio", type=float, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    if len(args.resize) > 2:
        raise InputError("--resize takes W H, one value (longer side) or -1")
    main(args.pairs, args.images, args.out, args.extractor, args.weights, args.resize, args.max_keypoints,
         args.estimator, args.threshold_px, args.ratio, args.seed, args.overwrite)
    return 0
