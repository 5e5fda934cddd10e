"""Correspondence sources, pluggable: every source the paper compares feeds
the same dataset writer and training code.

A source turns a pair of frames into matches (:meth:`PairSource.correspond` → :class:`PairResult`):

* :class:`DenseDepthSource` wraps a depth source (``depth(frame) -> (H×W float32 z-depth, NaN
  invalid, PinholeCamera of that depth)``) and runs the loop + depth tests
  (:func:`~icdc_ros.correspondence.dense.dense_correspondences`):
  ``truth`` (the bag's ``ground_truth/depth``: the synthetic oracle; also the node's ``camera/depth``),
  ``depth:DIR`` (docs/design.md §5 files ``DIR/<traj>/<cam>/<stamp_ns>.npy`` + ``intrinsics.json``, rendered
  elsewhere), ``nerf:NERF_DIR`` (``icdc_ros.nerf.render.load_renderer(nerf_dir, traj).render_depth``);
* :class:`SparseMapSource` (``sparse:MAP_DIR``): the paper's sparse-SfM baseline — the keypoints of I
  that ``MAP_DIR/joint/`` (COLMAP model, images named by frame identity) triangulated, with their map
  depth reprojected into J with the frames' poses (kept in J's view, in front of J);
  ``sparse-both:MAP_DIR``: the variant the paper rejected as too sparse, only the points observed in both
  images, projected into both;
* :class:`HomographySource` (``homography``): R2D2's default — a frame paired with itself with
  identity matches; the trainer warps one copy by a random homography and augments both
  (``icdc_ros.features.augment``).

Matches are in the pixels of the frames' images (docs/design.md §3), and α counts those full-resolution pixels: a
depth rendered at another scale is upsampled to the image's resolution before the loop and depth tests
(:func:`upsample_depth`; ``docs/correspondences.md`` says why this rule and not α scaled by the render scale).

Optionally (``edge_ratio``, off by default; beyond the paper's two tests) rendered depth first loses its
depth edges (:func:`drop_depth_edges`): at an occlusion boundary a NeRF's depth mixes foreground and
background, and one NeRF agrees with itself there, so both tests pass such pixels in intra-domain pairs.
On full-resolution NeRF depth ``EDGE_RATIO`` raises the precision for some density; on quarter-scale
renders it removes most pixels and the trained network gets worse (``bench/RESULTS_correspondences.md``),
hence off by default.

Optionally (``agree``, off by default; beyond the paper) each frame's depth must agree with another
trajectory's NeRF of the same place rendered at the same pose (:func:`agreeing`, ``icdc correspondences
--agree``): the NeRFs of different domains are trained on different images, so their depth errors are
largely independent, while an intra-domain pair's loop and depth tests compare one NeRF with itself.
``bench/sample/correspondence_agreement.md`` measures it (and why it stays off: ``bench/experiment/variants.md``).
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

SOURCES = ("nerf:DIR", "depth:DIR", "sparse:MAP_DIR", "sparse-both:MAP_DIR", "truth", "homography")
AGREE_SOURCES = ("nerf:NERF_DIR", "depth-by:DIR")
AGREE_M = 0.15   # default agreement tolerance (metres) between a frame's depth and another NeRF's at the same pixel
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
    """``depth:DIR`` — docs/design.md §5 ``DIR/<traj>/<cam>/<stamp_ns>.npy`` (z-depth m, NaN invalid) + ``intrinsics.json``."""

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


AgreeFn = Callable[[Frame], "list[tuple[np.ndarray, PinholeCamera]]"]


class NerfAgree:
    """``--agree nerf:NERF_DIR`` — the frame rendered by every other trajectory's blocks in ``NERF_DIR`` (one
    place's NeRF folder: its subfolders with a ``blocks.json`` are trajectories) at the frame's pose, at the
    camera of the frame's own depth."""

    def __init__(self, nerf_dir: Path, loader: Callable | None = None):
        self.nerf_dir = Path(nerf_dir)
        if not self.nerf_dir.is_dir():
            raise InputError(f"--agree nerf:{nerf_dir}: not a directory")
        self.trajs = sorted(d.name for d in self.nerf_dir.iterdir() if (d / "blocks.json").is_file())
        if not self.trajs:
            raise InputError(f"--agree nerf:{nerf_dir}: no trajectory's blocks in it (no */blocks.json)")
        self.inner = NerfDepth(self.nerf_dir, loader)   # one renderer per trajectory, loaded when first used

    def __call__(self, frame: Frame, camera: PinholeCamera | None = None) -> list[tuple[np.ndarray, PinholeCamera]]:
        import dataclasses

        out = []
        for t in self.trajs:
            if t == frame.traj:
                continue   # render with t's blocks: the frame under t's name, its pose and the depth's camera
            as_t = dataclasses.replace(frame, name=f"{t}/{frame.name.split('/', 1)[1]}", camera=camera or frame.camera)
            d = self.inner(as_t)
            if d[0] is not None:
                out.append(d)
        return out


class FileAgree:
    """``--agree depth-by:DIR`` — pre-rendered views of the frame by other trajectories' blocks:
    ``DIR/<nerf traj>/<traj>/<cam>/<stamp_ns>.npy`` (``icdc render-depth --nerf-traj NERF_TRAJ --out DIR/NERF_TRAJ``);
    every ``<nerf traj>`` other than the frame's own that holds the frame counts."""

    def __init__(self, root: Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"--agree depth-by:{root}: not a directory")
        self.by = {d.name: FileDepth(d) for d in sorted(self.root.iterdir()) if d.is_dir()}

    def __call__(self, frame: Frame, camera: PinholeCamera | None = None) -> list[tuple[np.ndarray, PinholeCamera]]:
        return [d for t, fn in self.by.items() if t != frame.traj and (d := fn(frame)) is not None]


def make_agree(spec: str) -> AgreeFn:
    kind, _, arg = spec.partition(":")
    if kind == "nerf" and arg:
        return NerfAgree(Path(arg))
    if kind == "depth-by" and arg:
        return FileAgree(Path(arg))
    raise InputError(f"--agree {spec!r}: expected one of {' | '.join(AGREE_SOURCES)}")


def agreeing(depth: np.ndarray, others: list[np.ndarray], tol_m: float = AGREE_M, rel: float = 0.0,
             need: int = 1) -> np.ndarray:
    """``depth`` (H×W, NaN invalid) with NaN where fewer than ``need`` of ``others`` (the same pixel grid) hold
    a depth within ``max(tol_m, rel × depth)`` of it; no others (no other trajectory covers the frame): all
    NaN, so an unchecked depth never passes as checked."""
    d = np.asarray(depth, np.float64)
    tol = np.maximum(tol_m, rel * np.nan_to_num(d, nan=0.0))
    votes = np.zeros(d.shape, np.int32)
    for o in others:
        if o.shape != d.shape:
            raise InputError(f"agreement depth {o.shape} does not match the frame's depth {d.shape}")
        votes += np.nan_to_num(np.abs(d - np.asarray(o, np.float64)), nan=np.inf) <= tol
    return np.where(votes >= need, depth, np.nan).astype(np.asarray(depth).dtype)


def upsample_depth(depth: np.ndarray, depth_cam: PinholeCamera, cam: PinholeCamera) -> np.ndarray:
    """``depth`` (at ``depth_cam``, a scaled copy of ``cam``) sampled at every pixel of ``cam``: bilinear,
    NaN-aware (a pixel next to a hole stays NaN, so no depth is blended across invalid pixels), border
    pixels clamped to the nearest render pixel. Same size: unchanged."""
    if (depth_cam.width, depth_cam.height) == (cam.width, cam.height):
        return depth
    import torch

    from icdc_ros.correspondence.dense import sample_bilinear_nan

    Hs, Ws = depth.shape
    if (Ws, Hs) != (depth_cam.width, depth_cam.height):
        raise InputError(f"depth {Hs}×{Ws} does not match its camera ({depth_cam.height}×{depth_cam.width})")
    # the same ray in both cameras: x_s = (x − cx)·fx_s / fx + cx_s (for cam.scaled(s): (x + 0.5)·s − 0.5)
    x = ((np.arange(cam.width) - cam.cx) * depth_cam.fx / cam.fx + depth_cam.cx).clip(0, Ws - 1)
    y = ((np.arange(cam.height) - cam.cy) * depth_cam.fy / cam.fy + depth_cam.cy).clip(0, Hs - 1)
    gy, gx = np.meshgrid(y, x, indexing="ij")
    d = torch.from_numpy(np.where(np.asarray(depth) > 0, depth, np.nan).astype(np.float64))
    out = sample_bilinear_nan(d, torch.from_numpy(gx), torch.from_numpy(gy))
    return out.numpy().astype(np.float32)


class DenseDepthSource:
    """Dense iCDC correspondences from a depth source (loop test α px, depth test β m). Each frame's depth on its
    image's grid is cached (the ``cache`` most recent frames): a frame is rendered and upsampled once for all
    the pairs it is in; the render-scale depth (:meth:`depth`) is not kept.

    The α rule: a depth at another scale than the image (a render at ``render_scale``) is first upsampled to
    the image's resolution (:func:`upsample_depth`), so both tests run on the image's pixel grid, α counts
    full-resolution image pixels whatever the render scale, every image pixel can get a match, and
    ``stats["pixels"]`` (the density's denominator) is the image's pixel count.

    ``agree`` (optional): the frame's views by other trajectories' NeRFs (:class:`NerfAgree`, :class:`FileAgree`);
    each frame's upsampled depth keeps only the pixels where at least ``agree_need`` of them, upsampled alike,
    lie within ``max(agree_m, agree_rel × depth)`` (:func:`agreeing`), in I and in J."""

    def __init__(self, kind: str, depth: DepthFn | None = None, alpha_px: float = ALPHA_PX, beta_m: float = BETA_M,
                 cache: int = 64, edge_ratio: float | None = None, agree: AgreeFn | None = None,
                 agree_m: float = AGREE_M, agree_rel: float = 0.0, agree_need: int = 1):
        self.name, self.depth_fn = kind, depth or truth_depth
        self.alpha_px, self.beta_m, self.edge_ratio = alpha_px, beta_m, edge_ratio
        self.agree, self.agree_m, self.agree_rel, self.agree_need = agree, agree_m, agree_rel, agree_need
        if agree is not None and (agree_m < 0 or agree_rel < 0 or agree_need < 1):
            raise InputError(f"agreement: tolerance must be ≥ 0 and need ≥ 1 (got {agree_m} m, {agree_rel}, {agree_need})")
        self._image_cache: OrderedDict[str, np.ndarray | None] = OrderedDict()
        self._cache_size = cache

    def depth(self, frame: Frame):
        """(depth, its camera) as the depth function gives it (render scale, after the edge filter), or None;
        computed anew on every call."""
        d = self.depth_fn(frame)
        if d is not None and d[0] is not None and self.edge_ratio:
            d = (drop_depth_edges(np.asarray(d[0]), self.edge_ratio), d[1])
        return d

    def image_depth(self, frame: Frame) -> np.ndarray | None:
        """The frame's depth on its image's pixel grid (upsampled, after the agreement test when ``agree``);
        None where the depth function has none (remembered too)."""
        if frame.name not in self._image_cache:
            d = self.depth(frame)
            D = None
            if d is not None and d[0] is not None:
                D = upsample_depth(np.asarray(d[0]), d[1], frame.camera)
                if self.agree is not None:
                    others = [upsample_depth(np.asarray(o), c, frame.camera) for o, c in self.agree(frame, d[1])]
                    D = agreeing(D, others, self.agree_m, self.agree_rel, self.agree_need)
            self._image_cache[frame.name] = D
            if len(self._image_cache) > self._cache_size:
                self._image_cache.popitem(last=False)
        else:
            self._image_cache.move_to_end(frame.name)
        return self._image_cache[frame.name]

    def correspond(self, fi: Frame, fj: Frame) -> PairResult:
        Di, Dj = self.image_depth(fi), self.image_depth(fj)
        if Di is None or Dj is None:
            missing = fi.name if Di is None else fj.name
            return PairResult(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32),
                              {"pixels": 1}, f"no depth for {missing}")
        r = dense_correspondences(Di, Dj, fi.camera.K, fj.camera.K, fi.T_w_c, fj.T_w_c, self.alpha_px, self.beta_m)
        return PairResult(r.matches, r.loop_err_px, r.depth_err_m, r.stats, r.reason)


# --- sparse map baseline -------------------------------------------------------------------------------

SPARSE_MODES = ("reproject", "both")


class SparseMapSource:
    """The sparse-SfM baseline from the COLMAP model of ``MAP_DIR/joint`` (images named by frame identity).

    ``mode="reproject"`` (``sparse:MAP_DIR``, the paper's): every keypoint of I that the map triangulated,
    lifted with its map depth (the z of its 3-D point in I's camera, at I's pose) and projected into J with
    J's pose, kept where it lands in J's image in front of J. No occlusion test: the paper accepts the
    occlusion that reprojection across arbitrary views brings for more varied supervision. ``loop_err_px``
    holds the keypoint's reprojection residual in I (map point projected at I's pose vs the observation),
    a measure of the map's consistency at that keypoint.

    ``mode="both"`` (``sparse-both:MAP_DIR``, the direct use of the map's matches that the paper found too
    sparse): only points observed in both images, each projected into both; ``loop_err_px`` is the distance
    in J between the projection and the observed keypoint.

    Either way ``depth_err_m`` is NaN (no depth test for sparse points), keypoints are converted from
    COLMAP's +0.5 pixel centres, and the poses are the frames' (``T_w_c``, e.g. the map's own with
    ``--poses``)."""

    def __init__(self, map_dir: Path, mode: str = "reproject"):
        import pycolmap

        if mode not in SPARSE_MODES:
            raise InputError(f"sparse source: mode must be one of {SPARSE_MODES}, got {mode!r}")
        self.mode = mode
        self.name = "sparse" if mode == "reproject" else "sparse-both"
        path = Path(map_dir) / "joint"
        if (path / "model").is_dir():  # icdc refine-map writes the COLMAP model to MAP_DIR/joint/model/
            path = path / "model"
        if not path.is_dir():
            raise InputError(f"sparse source: {path} does not exist (expected a COLMAP model from icdc refine-map)")
        try:
            rec = pycolmap.Reconstruction(str(path))
        except Exception as exc:  # pycolmap raises RuntimeError / ValueError on broken models
            raise InputError(f"sparse source: cannot read the COLMAP model {path}: {exc}") from exc
        xyz = {pid: np.asarray(p.xyz, np.float64) for pid, p in rec.points3D.items()}
        # per image: (point ids, N×2 keypoints in docs/design.md §3 pixels, N×3 world points)
        self.obs: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        for img in rec.images.values():
            pts = [(p.point3D_id, p.xy) for p in img.points2D if p.has_point3D()]
            ids = np.array([k for k, _ in pts], np.int64)
            xy = np.array([v for _, v in pts], np.float64).reshape(-1, 2) - 0.5
            X = np.stack([xyz[k] for k in ids]) if len(ids) else np.zeros((0, 3))
            self.obs[img.name] = (ids, xy, X)
        logger.info("sparse map %s (%s): %d images, %d points", path, mode, len(self.obs), len(xyz))

    def correspond(self, fi: Frame, fj: Frame) -> PairResult:
        oi, oj = self.obs.get(fi.name), self.obs.get(fj.name)
        pixels = fi.camera.width * fi.camera.height
        if oi is None or oj is None:
            return _empty(pixels, f"frame {fi.name if oi is None else fj.name} is not in the sparse map")
        return self._reproject(fi, fj, oi) if self.mode == "reproject" else self._both(fi, fj, oi, oj)

    @staticmethod
    def _reproject(fi: Frame, fj: Frame, oi) -> PairResult:
        ids, kp_i, X = oi
        pixels = fi.camera.width * fi.camera.height
        if not len(ids):
            return _empty(pixels, f"frame {fi.name} has no triangulated keypoint")
        Ti = invert(fi.T_w_c)
        uv_i, z_i = fi.camera.project(X @ Ti[:3, :3].T + Ti[:3, 3])   # map depth of each keypoint in I
        front = z_i > 0
        Xw = fi.camera.unproject(kp_i[front], z_i[front]) @ fi.T_w_c[:3, :3].T + fi.T_w_c[:3, 3]
        Tj = invert(fj.T_w_c)
        uv_j, z_j = fj.camera.project(Xw @ Tj[:3, :3].T + Tj[:3, 3])
        ok = (z_j > 0) & fj.camera.in_image(np.nan_to_num(uv_j, nan=-1e9))
        m = np.concatenate([kp_i[front], uv_j], 1)[ok].astype(np.float32)
        err = np.linalg.norm(uv_i[front][ok] - kp_i[front][ok], axis=1).astype(np.float32)
        stats = {"pixels": pixels, "map_keypoints": len(ids), "in_front_of_i": int(front.sum()), "kept": len(m)}
        return PairResult(m, err, np.full(len(m), np.nan, np.float32), stats,
                          "" if len(m) else "no map keypoint of I reprojects into J")

    @staticmethod
    def _both(fi: Frame, fj: Frame, oi, oj) -> PairResult:
        pixels = fi.camera.width * fi.camera.height
        ids, ia, ja = np.intersect1d(oi[0], oj[0], return_indices=True)
        if not len(ids):
            return _empty(pixels, "no map point seen in both frames")
        X = oi[2][ia]
        uv = []
        ok = np.ones(len(ids), bool)
        for f in (fi, fj):
            T = invert(f.T_w_c)
            p, z = f.camera.project(X @ T[:3, :3].T + T[:3, 3])
            ok &= (z > 0) & f.camera.in_image(np.nan_to_num(p, nan=-1e9))
            uv.append(p)
        m = np.concatenate(uv, 1)[ok].astype(np.float32)
        err = np.linalg.norm(m[:, 2:] - oj[1][ja][ok], axis=1).astype(np.float32)
        stats = {"pixels": pixels, "shared_points": len(ids), "kept": len(m)}
        return PairResult(m, err, np.full(len(m), np.nan, np.float32), stats,
                          "" if len(m) else "shared points out of view")


def _empty(pixels: int, why: str) -> PairResult:
    return PairResult(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32),
                      {"pixels": pixels}, why)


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
                edge_ratio: float | None = None, agree: str | None = None, agree_m: float = AGREE_M,
                agree_rel: float = 0.0) -> PairSource:
    """``nerf:DIR`` | ``depth:DIR`` | ``sparse:MAP_DIR`` | ``sparse-both:MAP_DIR`` | ``truth`` | ``homography``
    → a source; ``edge_ratio`` and ``agree`` (``nerf:NERF_DIR`` | ``depth-by:DIR``, :func:`make_agree`) apply to
    the rendered depth of ``nerf`` and ``depth`` (None: no edge filter, no agreement test, the defaults)."""
    kind = spec.partition(":")[0]
    if agree is not None and kind not in ("nerf", "depth"):
        raise InputError(f"--agree applies to rendered depth (nerf:DIR or depth:DIR), not to --source {spec!r}")
    kind, _, arg = spec.partition(":")
    if kind == "truth" and not arg:
        return DenseDepthSource("truth", truth_depth, alpha_px, beta_m)
    if kind == "homography" and not arg:
        return HomographySource()
    if kind in ("depth", "nerf", "sparse", "sparse-both") and arg:
        if kind.startswith("sparse"):
            return SparseMapSource(Path(arg), "reproject" if kind == "sparse" else "both")
        fn = FileDepth(Path(arg)) if kind == "depth" else NerfDepth(Path(arg))
        return DenseDepthSource(kind, fn, alpha_px, beta_m, edge_ratio=edge_ratio,
                                agree=make_agree(agree) if agree else None, agree_m=agree_m, agree_rel=agree_rel)
    raise InputError(f"--source {spec!r}: expected one of {' | '.join(SOURCES)}")
