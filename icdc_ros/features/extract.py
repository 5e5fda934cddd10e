"""``icdc extract``: local features of images into an hloc-layout ``features.h5`` (docs/design.md §5, §8).

    icdc extract --extractor r2d2_default --max-keypoints 5000 --out features.h5 IMG...

Each image is one group named after its file name (or its path relative to ``--image-root``), with
``keypoints`` N×2, ``descriptors`` D×N, ``scores`` N, ``image_size`` (W, H) and the extractor's
extras (R2D2: ``scales``). The file is written to a temporary sibling and renamed when complete.
A path given twice is extracted once (with a warning); two different files with the same name are
an error.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
from tqdm import tqdm

from icdc_ros.features.h5io import write_features
from icdc_ros.features.registry import REGISTRY, build_extractor
from icdc_ros.features.weights import WEIGHTS_HELP
from icdc_ros.utils import InputError, atomic_path, check_output_path, logger

MAX_IMAGE_SIDE = 8192  # px; larger images are refused (downscale them first)


def read_image(path: str | Path) -> np.ndarray:
    """uint8 HxW (grayscale) or HxWx3 (RGB) image; alpha is dropped. Unreadable -> InputError naming the file."""
    path = Path(path)
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if image is None:
        raise InputError(f"cannot read image {path}" + ("" if path.is_file() else " (no such file)"))
    if image.dtype != np.uint8:
        raise InputError(f"image {path} is {image.dtype}; only 8-bit images are supported")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    elif image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return image


def image_names(paths: list[Path], root: Path | None) -> list[tuple[str, Path]]:
    """(h5 name, path) per distinct image; duplicates of one path are dropped with a warning."""
    seen: dict[str, Path] = {}
    for p in paths:
        if root is not None:
            try:
                name = p.resolve().relative_to(root.resolve()).as_posix()
            except ValueError:
                raise InputError(f"image {p} is not under --image-root {root}") from None
        else:
            name = p.name
        if name in seen:
            if seen[name].resolve() == p.resolve():
                logger.warning("image %s is listed twice; extracting it once", p)
                continue
            raise InputError(f"two images have the same name {name!r}: {seen[name]} and {p} "
                             "(use --image-root to name them by their relative path)")
        seen[name] = p
    return [(n, p) for n, p in seen.items()]


def main(extractor_name: str, images: list[Path], out: Path, weights: Path | None = None, max_keypoints: int = 5000,
         device: str | None = None, image_root: Path | None = None, overwrite: bool = False) -> Path:
    out = Path(out)
    check_output_path(out, overwrite, "extract")
    named = image_names([Path(p) for p in images], image_root)
    if not named:
        raise InputError("no images given")
    extractor = build_extractor(extractor_name, weights, max_keypoints=max_keypoints, device=device)
    with atomic_path(out, "extract") as tmp, h5py.File(tmp, "w") as f:
        f.attrs["extractor"] = extractor_name
        f.attrs["weights"] = str(weights or "")
        for name, path in tqdm(named, desc="extract", unit="img", disable=len(named) < 2):
            image = read_image(path)
            h, w = image.shape[:2]
            if max(h, w) > MAX_IMAGE_SIDE:
                raise InputError(f"image {path} is {w}x{h}: larger than {MAX_IMAGE_SIDE} px, downscale it first")
            t0 = time.perf_counter()
            try:
                feats = extractor.extract(image)
            except InputError as exc:
                raise InputError(f"image {path}: {exc}") from None
            feats["image_size"] = np.array([w, h], dtype=np.int64)
            write_features(f, name, feats)
            logger.debug("%s: %d keypoints in %.2f s", name, len(feats["scores"]), time.perf_counter() - t0)
    logger.info("wrote features of %d images to %s", len(named), out)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="+", type=Path, metavar="IMAGE", help="image files (8-bit gray or RGB)")
    parser.add_argument("--extractor", required=True, choices=sorted(REGISTRY),
                        help="; ".join(f"{k}: {e.help}" for k, e in sorted(REGISTRY.items())))
    parser.add_argument("--weights", type=Path, default=None,
                        help=f"checkpoint (default: the extractor's own; {WEIGHTS_HELP})")
    parser.add_argument("--max-keypoints", type=int, default=5000, help="top-k keypoints per image by score")
    parser.add_argument("--out", type=Path, required=True, help="output features.h5 (hloc layout)")
    parser.add_argument("--image-root", type=Path, default=None,
                        help="name images by their path relative to this folder (default: file name)")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output")


def run(args: argparse.Namespace) -> int:
    if args.max_keypoints <= 0:
        raise InputError("--max-keypoints must be positive")
    main(args.extractor, args.images, args.out, args.weights, args.max_keypoints, args.device, args.image_root,
         args.overwrite)
    return 0
