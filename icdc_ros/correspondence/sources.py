"""Correspondence sources, pluggable: every source the paper compares feeds
the same dataset writer and training code.

A source turns a pair of frames into matches (:meth:`PairSource.correspond` → :class:`PairResult`):

* :class:`DenseDepthSource` wraps a depth source (``depth(frame) -> (H×W float32 z-depth, NaN
  invalid, PinholeCamera of that depth)``) and runs the loop + depth tests
  (:func:`~icdc_ros.correspondence.dense.dense_correspondences`):
  ``truth`` (the bag's ``ground_truth/depth``: the synthetic oracle; also the node's ``camera/depth``),
  ``depth:DIR`` (DESIGN §5 files ``DIR/<traj>/<cam>/<stamp_ns>.npy`` + ``intrinsics.json``, rendered
  elsewhere), ``nerf:NERF_DIR`` (``icdc_ros.nerf.render.load_renderer(nerf_dir, traj).render_depth``);
* :class:`SparseMapSource` (``sparse:MAP_DIR``): the paper's sparse-SfM baseline — the 3-D points of
  ``MAP_DIR/joint/`` (COLMAP model, images named by frame identity) observed in both images,
  projected into both with the frames' poses;
* :class:`HomographySource` (``homography``): R2D2's default — a frame paired with itself with
  identity matches; the trainer warps one copy by a random homography and augments both
  (``icdc_ros.features.augment``).

Matches are in the pixels of the frames' images (DESIGN §3); a depth rendered at another scale is
mapped with ``x_img = (x + 0.5)·s − 0.5``.

Optionally (``edge_ratio``, off by default; beyond the paper's two tests) rendered depth first loses its
depth edges (:func:`drop_depth_edges`): at an occlusion boundary a NeRF's depth mixes foreground and
background, and one NeRF agrees with itself there, so both tests pass such pixels in intra-domain pairs.
On full-resolution NeRF depth ``EDGE_RATIO`` raises the precision for some density; on quarter-scale
renders it removes most pixels and the trained network gets worse (``bench/RESULTS_correspondences.md``),
hence off by default.
"""
from __future__ import annotations

import json
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from icdc_ros.correspondence.dense import ALPHA_PX, BETA_M, dense_correspondences
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import invert
from icdc_ros.utils import InputError, logger

SOURCES = ("nerf:DIR", "depth:DIR", "sparse:MAP_DIR", "truth", "homography")
EDGE_RATIO = 1.2   # the tuned edge_ratio: drop a pixel when its 3×3 neighbourhood's max / min depth exceeds it


def drop_depth_edges(depth: np.ndarray, ratio: float | None) -> np.ndarray:
    """``depth`` (H×W z-depth, NaN invalid) with NaN where the 3×3 neighbourhood's largest depth exceeds
    ``ratio`` × its smallest — depth discontinuities, including next to invalid pixels (sky); ``ratio``
    None or ≤ 1: unchanged."""
    if ratio is None or ratio <= 1:
        return depth
    from scipy.ndimage import maximum_filter, minimum_filter

    z = np.where(np.isfinite(depth) & (depth > 0), depth, np.inf).astype(np.float64)
    lo = minimum_filter(z, size=3, mode="nearest")
    hi = maximum_filter(z, size=3, mode="nearest")
    return np.where(hi <= ratio * lo, depth, np.nan).astype(depth.dtype)


@dataclass
class Frame:
    """One frame as the generator sees it: identity ``<traj>/<cam>/<stamp_ns>``, pose T_w_c, the image's
    camera, the image (uint8), optional depth (H′×W′ float32 z-depth, NaN invalid) with its camera, place."""
    name: str
    T_w_c: np.ndarray
    camera: PinholeCamera
    image: np.ndarray
    depth: np.ndarray | None = None
    depth_camera: PinholeCamera | None = None
    place: str = ""

    @property
    def traj(self) -> str:
        return self.name.split("/")[0]

    @property
    def stamp_ns(self) -> int:
        return int(self.name.split("/")[2])


@dataclass
class PairResult:
    """Matches N×4 float32 ``x_i y_i x_j y_j`` (image pixels), their loop/depth errors, stats, reason."""
    matches: np.ndarray
    loop_err_px: np.ndarray
    depth_err_m: np.ndarray
    stats: dict
    reason: str = ""

    @property
    def valid_ratio(self) -> float:
        return len(self.matches) / max(int(self.stats.get("pixels", 1)), 1)


class PairSource(Protocol):
    name: str

    def correspond(self, fi: Frame, fj: Frame) -> PairResult: ...


# --- depth sources ---------------------------------------------------------------------------------

DepthFn = Callable[[Frame], "tuple[np.ndarray, PinholeCamera] | None"]


def truth_depth(frame: Frame) -> tuple[np.ndarray, PinholeCamera] | None:
    """The frame's own depth (bag ``ground_truth/depth`` or a ``camera/depth`` message)."""
    if frame.depth is None:
        return None
    return frame.depth, frame.depth_camera or frame.camera


def _camera_json(path: Path) -> PinholeCamera:
    try:
        d = json.loads(path.read_text())
        if "K" in d:
            return PinholeCamera.from_K(np.asarray(d["K"], float).reshape(3, 3), d["width"], d["height"])
        return PinholeCamera(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: not an intrinsics file (width, height, fx, fy, cx, cy or K): {exc}") from exc


class FileDepth:
    """``depth:DIR`` — DESIGN §5 ``DIR/<traj>/<cam>/<stamp_ns>.npy`` (z-depth m, NaN invalid) + ``intrinsics.json``."""

    def __init__(self, root: Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"depth directory {self.root} does not exist")
        self._cams: dict[Path, PinholeCamera] = {}

    def __call__(self, frame: Frame) -> tuple[np.ndarray, PinholeCamera] | None:
        path = self.root / f"{frame.name}.npy"
        if not path.is_file():
            return None
        folder = path.parent
        if folder not in self._cams:
            self._cams[folder] = _camera_json(folder / "intrinsics.json")
        depth = np.load(path)
        cam = self._cams[folder]
        if depth.shape != (cam.height, cam.width):
            raise InputError(f"{path}: depth {depth.shape} does not match {folder / 'intrinsics.json'} "
                             f"({cam.height}×{cam.width})")
        return depth.astype(np.float32), cam


class NerfDepth:
    """``nerf:NERF_DIR`` — one renderer per trajectory from ``icdc_ros.nerf.render.load_renderer``
    (or ``loader``, same contract), rendering z-depth at the image's camera."""

    def __init__(self, nerf_dir: Path, loader: Callable | None = None):
        self.nerf_dir = Path(nerf_dir)
        if loader is None:
            try:
                from icdc_ros.nerf.render import load_renderer as loader
            except ImportError as exc:
                raise InputError(f"nerf source needs icdc_ros.nerf.render.load_renderer ({exc})") from exc
        self.loader = loader
        self._renderers: dict[str, object] = {}

    def __call__(self, frame: Frame) -> tuple[np.ndarray, PinholeCamera] | None:
        if frame.traj not in self._renderers:
            self._renderers[frame.traj] = self.loader(self.nerf_dir, frame.traj)
        depth = self._renderers[frame.traj].render_depth(np.asarray(frame.T_w_c, np.float64), frame.camera)
        return (None if depth is None else np.asarray(depth, np.float32)), frame.camera


def _to_image_pixels(xy: np.ndarray, depth_cam: PinholeCamera, cam: PinholeCamera) -> np.ndarray:
    if (depth_cam.width, depth_cam.height) == (cam.width, cam.height):
        return xy
    s = np.array([cam.width / depth_cam.width, cam.height / depth_cam.height], np.float32)
    return (xy + 0.5) * s - 0.5


class DenseDepthSource:
    """Dense iCDC correspondences from a depth source (loop test α px, depth test β m); depth cached per frame."""

    def __init__(self, kind: str, depth: DepthFn | None = None, alpha_px: float = ALPHA_PX, beta_m: float = BETA_M,
                 cache: int = 64, edge_ratio: float | None = None):
        self.name, self.depth_fn = kind, depth or truth_depth
        self.alpha_px, self.beta_m, self.edge_ratio = alpha_px, beta_m, edge_ratio
        self._cache: OrderedDict[str, tuple | None] = OrderedDict()
        self._cache_size = cache

    def depth(self, frame: Frame):
        if frame.name not in self._cache:
            d = self.depth_fn(frame)
            if d is not None and d[0] is not None and self.edge_ratio:
                d = (drop_depth_edges(np.asarray(d[0]), self.edge_ratio), d[1])
            self._cache[frame.name] = d
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return self._cache[frame.name]

    def correspond(self, fi: Frame, fj: Frame) -> PairResult:
        di, dj = self.depth(fi), self.depth(fj)
        if di is None or dj is None or di[0] is None or dj[0] is None:
            missing = fi.name if di is None or di[0] is None else fj.name
            return PairResult(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32),
                              {"pixels": 1}, f"no depth for {missing}")
        (Di, ci), (Dj, cj) = di, dj
        r = dense_correspondences(Di, Dj, ci.K, cj.K, fi.T_w_c, fj.T_w_c, self.alpha_px, self.beta_m)
        m = r.matches.copy()
        m[:, :2] = _to_image_pixels(m[:, :2], ci, fi.camera)
        m[:, 2:] = _to_image_pixels(m[:, 2:], cj, fj.camera)
        return PairResult(m, r.loop_err_px, r.depth_err_m, r.stats, r.reason)


# --- sparse map baseline -------------------------------------------------------------------------------

class SparseMapSource:
    """``sparse:MAP_DIR`` — points of ``MAP_DIR/joint`` seen in both images, projected into both.

    ``loop_err_px`` holds the distance in J between the projection and the observed keypoint (COLMAP's
    +0.5 pixel centres converted); ``depth_err_m`` is NaN (no depth test for sparse points)."""

    name = "sparse"

    def __init__(self, map_dir: Path):
        import pycolmap

        path = Path(map_dir) / "joint"
        if (path / "model").is_dir():  # icdc refine-map writes the COLMAP model to MAP_DIR/joint/model/
            path = path / "model"
        if not path.is_dir():
            raise InputError(f"sparse source: {path} does not exist (expected a COLMAP model from icdc refine-map)")
        try:
            rec = pycolmap.Reconstruction(str(path))
        except Exception as exc:  # pycolmap raises RuntimeError / ValueError on broken models
            raise InputError(f"sparse source: cannot read the COLMAP model {path}: {exc}") from exc
        self.xyz = {pid: np.asarray(p.xyz, np.float64) for pid, p in rec.points3D.items()}
        self.obs: dict[str, dict[int, np.ndarray]] = {}
        for img in rec.images.values():
            self.obs[img.name] = {p.point3D_id: np.asarray(p.xy, np.float64) - 0.5
                                  for p in img.points2D if p.has_point3D()}
        logger.info("sparse map %s: %d images, %d points", path, len(self.obs), len(self.xyz))

    def correspond(self, fi: Frame, fj: Frame) -> PairResult:
        oi, oj = self.obs.get(fi.name), self.obs.get(fj.name)
        empty = lambda why: PairResult(np.zeros((0, 4), np.float32), np.zeros(0, np.float32),  # noqa: E731
                                       np.zeros(0, np.float32), {"pixels": fi.camera.width * fi.camera.height}, why)
        if oi is None or oj is None:
            return empty(f"frame {fi.name if oi is None else fj.name} is not in the sparse map")
        ids = sorted(set(oi) & set(oj))
        if not ids:
            return empty("no map point seen in both frames")
        X = np.stack([self.xyz[k] for k in ids])
        uv = []
        ok = np.ones(len(ids), bool)
        for f in (fi, fj):
            T = invert(f.T_w_c)
            p, z = f.camera.project(X @ T[:3, :3].T + T[:3, 3])
            ok &= (z > 0) & f.camera.in_image(np.nan_to_num(p, nan=-1e9))
            uv.append(p)
        m = np.concatenate(uv, 1)[ok].astype(np.float32)
        kp_j = np.stack([oj[k] for k in ids])[ok]
        err = np.linalg.norm(m[:, 2:] - kp_j, axis=1).astype(np.float32)
        stats = {"pixels": fi.camera.width * fi.camera.height, "shared_points": len(ids), "kept": len(m)}
        return PairResult(m, err, np.full(len(m), np.nan, np.float32), stats, "" if len(m) else "shared points out of view")


# --- homography baseline ------------------------------------------------------------------------------

class HomographySource:
    """``homography`` — a frame with itself, identity matches every ``step`` pixels (the trainer adds the warp)."""

    name = "homography"

    def __init__(self, step: int = 1):
        self.step = int(step)

    def correspond(self, fi: Frame, fj: Frame) -> PairResult:
        c = fi.camera
        ys, xs = np.mgrid[0:c.height:self.step, 0:c.width:self.step]
        xy = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float32)
        n = len(xy)
        return PairResult(np.concatenate([xy, xy], 1), np.zeros(n, np.float32), np.zeros(n, np.float32),
                          {"pixels": c.width * c.height, "kept": n})


def make_source(spec: str, alpha_px: float = ALPHA_PX, beta_m: float = BETA_M,
                edge_ratio: float | None = None) -> PairSource:
    """``nerf:DIR`` | ``depth:DIR`` | ``sparse:MAP_DIR`` | ``truth`` | ``homography`` → a source; ``edge_ratio``
    applies to the rendered depth of ``nerf`` and ``depth`` (None: no edge filter, the default)."""
    kind, _, arg = spec.partition(":")
    if kind == "truth" and not arg:
        return DenseDepthSource("truth", truth_depth, alpha_px, beta_m)
    if kind == "homography" and not arg:
        return HomographySource()
    if kind in ("depth", "nerf", "sparse") and arg:
        if kind == "sparse":
            return SparseMapSource(Path(arg))
        fn = FileDepth(Path(arg)) if kind == "depth" else NerfDepth(Path(arg))
        return DenseDepthSource(kind, fn, alpha_px, beta_m, edge_ratio=edge_ratio)
    raise InputError(f"--source {spec!r}: expected one of {' | '.join(SOURCES)}")
