"""Tracks from pairwise matches, triangulation with known poses, and bundle adjustment (pycolmap).

Images are indexed 0…N−1 in the caller's order; pycolmap image ids are index + 1. Keypoints are in
our convention (pixel centres at integers) and get +0.5 at the pycolmap boundary only (docs/design.md §3).
Poses are T_w_c; pycolmap's ``cam_from_world`` is their inverse.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import pycolmap

from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import invert, make_pose


def build_tracks(num_keypoints: Sequence[int], matches: Mapping[tuple[int, int], np.ndarray]) -> list[np.ndarray]:
    """Union-find over (image, keypoint) nodes linked by matches → tracks as K×2 arrays (image, kp).
    A track holding two keypoints of one image is inconsistent and dropped."""
    offs = np.r_[0, np.cumsum(num_keypoints)].astype(np.int64)
    parent = np.arange(offs[-1])

    def find(a: int) -> int:
        root = a
        while parent[root] != root:
            root = parent[root]
        while parent[a] != root:
            parent[a], a = root, parent[a]
        return root

    for (ia, ib), m in matches.items():
        for ka, kb in np.asarray(m, np.int64).reshape(-1, 2):
            ra, rb = find(offs[ia] + ka), find(offs[ib] + kb)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    used = np.unique(np.concatenate([np.asarray(m, np.int64).reshape(-1, 2)[:, k] + offs[idx[k]]
                                     for idx, m in matches.items() for k in (0, 1)] or [np.zeros(0, np.int64)]))
    roots = np.array([find(int(u)) for u in used], np.int64)
    img = np.searchsorted(offs, used, side="right") - 1
    tracks = []
    order = np.argsort(roots, kind="stable")
    for grp in np.split(order, np.flatnonzero(np.diff(roots[order])) + 1):
        if len(grp) < 2:
            continue
        t = np.stack([img[grp], used[grp] - offs[img[grp]]], -1)
        if len(np.unique(t[:, 0])) == len(t):
            tracks.append(t)
    return tracks


def _projection(cam: PinholeCamera, T_w_c: np.ndarray) -> np.ndarray:
    return cam.K @ invert(T_w_c)[:3]


def triangulate_tracks(tracks: Sequence[np.ndarray], keypoints: Sequence[np.ndarray], cameras: Sequence[PinholeCamera],
                       T_w_c: np.ndarray, max_reproj_px: float = 4.0, min_angle_deg: float = 1.0,
                       max_depth_m: float = 200.0) -> tuple[np.ndarray, list[np.ndarray]]:
    """DLT per track with fixed poses; observations over ``max_reproj_px`` are dropped and the point
    re-triangulated; points behind a camera, beyond ``max_depth_m`` or with a ray angle under
    ``min_angle_deg`` are dropped. Returns (P×3 points, P tracks of kept observations)."""
    P = np.stack([_projection(c, T) for c, T in zip(cameras, T_w_c)])
    centres = T_w_c[:, :3, 3]
    pts, kept = [], []
    for tr in tracks:
        for _ in range(2):
            if len(tr) < 2:
                break
            uv = np.stack([keypoints[i][k] for i, k in tr])
            Ps = P[tr[:, 0]]
            A = np.concatenate([uv[:, :1] * Ps[:, 2] - Ps[:, 0], uv[:, 1:] * Ps[:, 2] - Ps[:, 1]])
            Xh = np.linalg.svd(A)[2][-1]
            if abs(Xh[3]) < 1e-12:
                tr = tr[:0]
                break
            X = Xh[:3] / Xh[3]
            proj = np.einsum("nij,j->ni", Ps, np.r_[X, 1.0])
            depth = proj[:, 2]
            err = np.linalg.norm(proj[:, :2] / np.where(np.abs(depth) > 1e-9, depth, 1e-9)[:, None] - uv, axis=1)
            good = (err <= max_reproj_px) & (depth > 0) & (depth < max_depth_m)
            if good.all():
                break
            tr = tr[good]
        else:
            continue
        if len(tr) < 2:
            continue
        rays = X - centres[tr[:, 0]]
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        cosmin = np.clip((rays @ rays.T).min(), -1, 1)
        if np.degrees(np.arccos(cosmin)) < min_angle_deg:
            continue
        pts.append(X)
        kept.append(tr)
    return (np.array(pts).reshape(-1, 3), kept)


def _rigid(T_c_w: np.ndarray) -> pycolmap.Rigid3d:
    """pycolmap's cam_from_world of a 4×4 camera-from-world matrix."""
    return pycolmap.Rigid3d(pycolmap.Rotation3d(T_c_w[:3, :3]), T_c_w[:3, 3])


def build_reconstruction(names: Sequence[str], cameras: Sequence[PinholeCamera], camera_ids: Sequence[int],
                         T_w_c: np.ndarray, keypoints: Sequence[np.ndarray], points: np.ndarray,
                         tracks: Sequence[np.ndarray]) -> pycolmap.Reconstruction:
    """A pycolmap model: one PINHOLE camera per distinct ``camera_ids`` entry, image i has id i + 1."""
    rec = pycolmap.Reconstruction()
    for cid in sorted(set(camera_ids)):
        c = cameras[list(camera_ids).index(cid)]
        rec.add_camera_with_trivial_rig(pycolmap.Camera(
            model="PINHOLE", width=c.width, height=c.height, params=[c.fx, c.fy, c.cx + 0.5, c.cy + 0.5],
            camera_id=int(cid)))
    for i, (name, T) in enumerate(zip(names, T_w_c)):
        image = pycolmap.Image(name=name, keypoints=np.asarray(keypoints[i], np.float64) + 0.5,
                               camera_id=int(camera_ids[i]), image_id=i + 1)
        rec.add_image_with_trivial_frame(image, _rigid(invert(T)))
    for X, tr in zip(points, tracks):
        track = pycolmap.Track()
        for i, k in tr:
            track.add_element(int(i) + 1, int(k))
        rec.add_point3D(np.asarray(X, np.float64), track)
    return rec


def poses_of(rec: pycolmap.Reconstruction, n: int) -> np.ndarray:
    """T_w_c of images 1…n (index order)."""
    out = []
    for i in range(n):
        cfw = rec.image(i + 1).cam_from_world()
        out.append(invert(make_pose(cfw.rotation.matrix(), cfw.translation)))
    return np.stack(out)


@dataclass
class BAStats:
    initial_cost: float
    final_cost: float
    converged: bool
    residuals: int


def _ba_options(loss: str, loss_scale_px: float, max_iterations: int) -> pycolmap.BundleAdjustmentOptions:
    opts = pycolmap.BundleAdjustmentOptions(print_summary=False, refine_focal_length=False,
                                            refine_extra_params=False, refine_principal_point=False)
    opts.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, loss.upper())
    opts.ceres.loss_function_scale = loss_scale_px
    opts.ceres.solver_options.max_num_iterations = max_iterations
    return opts


def _ba_config(rec: pycolmap.Reconstruction) -> pycolmap.BundleAdjustmentConfig:
    cfg = pycolmap.BundleAdjustmentConfig()
    for iid in rec.reg_image_ids():
        cfg.add_image(iid)
    for cid in rec.cameras:
        cfg.set_constant_cam_intrinsics(cid)
    return cfg


def _solve(adjuster: pycolmap.BundleAdjuster, rec: pycolmap.Reconstruction) -> BAStats:
    summary = adjuster.solve()
    rec.update_point_3d_errors()
    s = summary.ceres_summary
    return BAStats(float(s.initial_cost), float(s.final_cost),
                   str(summary.termination_type).endswith("CONVERGENCE"), int(summary.num_residuals))


def bundle_adjust(rec: pycolmap.Reconstruction, constant_images: Sequence[int] = (), fix_gauge: bool = False,
                  loss: str = "cauchy", loss_scale_px: float = 1.0, max_iterations: int = 100) -> BAStats:
    """Refine poses and points (intrinsics fixed); image indices in ``constant_images`` keep their pose.
    ``fix_gauge`` instead holds two cameras' gauge (for a purely visual shape)."""
    cfg = _ba_config(rec)
    for i in constant_images:
        cfg.set_constant_rig_from_world_pose(rec.image(int(i) + 1).frame_id)
    if fix_gauge:
        cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    opts = _ba_options(loss, loss_scale_px, max_iterations)
    return _solve(pycolmap.create_default_bundle_adjuster(opts, cfg, rec), rec)


@dataclass(frozen=True)
class PosePrior:
    """A Gaussian prior on the pose of image ``index``: its T_w_c ``T`` with σ ``sigma_m`` per axis on
    the camera centre and σ ``sigma_rad`` per axis on the orientation (None: position only)."""
    index: int
    T: np.ndarray
    sigma_m: float
    sigma_rad: float | None = None


@dataclass(frozen=True)
class RelativePosePrior:
    """A Gaussian prior on the motion between images ``i`` and ``j``: ``T_i_j`` (camera j in camera i's
    frame, = inv(T_w_i) @ T_w_j) with σ ``sigma_m`` per axis on its translation, ``sigma_rad`` on its rotation."""
    i: int
    j: int
    T_i_j: np.ndarray
    sigma_m: float
    sigma_rad: float


def bundle_adjust_pose_priors(rec: pycolmap.Reconstruction, priors: Sequence[PosePrior],
                              relative: Sequence[RelativePosePrior] = (), keypoint_sigma_px: float = 1.0,
                              loss: str = "cauchy", loss_scale_px: float = 1.0, max_iterations: int = 100) -> BAStats:
    """BA with every pose free, tied to absolute pose priors (GNSS) and relative pose priors (VIO
    motion between images) — COLMAP's own ``AbsolutePosePriorCost`` / ``RelativePosePriorCost`` added
    to pycolmap's Ceres problem (through pyceres), on the same pose parameter blocks as the
    reprojection residuals. The reprojection residuals are in pixels with unit weight, so every prior
    covariance is divided by ``keypoint_sigma_px``² (the keypoint noise per axis): the whole cost is
    then the negative log-likelihood up to one factor. With rotation priors the gauge is fixed by the
    priors alone (position-only priors leave a roll about a straight drive's line free)."""
    import pyceres  # noqa: F401  (registers the cost-function type pycolmap's cost functions return)
    import pycolmap.cost_functions as cf

    adjuster = pycolmap.create_default_ceres_bundle_adjuster(_ba_options(loss, loss_scale_px, max_iterations),
                                                            _ba_config(rec), rec)
    problem = adjuster.problem
    scale = 1.0 / keypoint_sigma_px ** 2

    def block(i: int) -> np.ndarray:  # the rig_from_world (quaternion xyzw + translation) block of image i
        return rec.frame(rec.image(int(i) + 1).frame_id).rig_from_world.params

    def cov6(sigma_rad: float, sigma_m: float) -> np.ndarray:  # residual order: rotation (3), then translation (3)
        return np.diag([sigma_rad ** 2] * 3 + [sigma_m ** 2] * 3) * scale

    for p in priors:
        if p.sigma_rad is None:
            cost = cf.AbsolutePosePositionPriorCost(np.eye(3) * p.sigma_m ** 2 * scale, np.asarray(p.T[:3, 3], np.float64))
        else:
            cost = cf.AbsolutePosePriorCost(cov6(p.sigma_rad, p.sigma_m), _rigid(invert(p.T)))
        problem.add_residual_block(cost, None, [block(p.index)])
    for r in relative:
        problem.add_residual_block(cf.RelativePosePriorCost(cov6(r.sigma_rad, r.sigma_m),
                                                            _rigid(np.asarray(r.T_i_j, np.float64))),
                                   None, [block(r.i), block(r.j)])
    return _solve(adjuster, rec)


def filter_observations(rec: pycolmap.Reconstruction, max_reproj_px: float) -> int:
    """Delete observations whose reprojection error exceeds ``max_reproj_px`` (points left with one
    observation go too). Returns the number of observations removed."""
    removed = 0
    for pid in list(rec.point3D_ids()):
        p = rec.point3D(pid)
        bad = []
        for e in p.track.elements:
            im = rec.image(e.image_id)
            uv = rec.camera(im.camera_id).img_from_cam(im.cam_from_world() * p.xyz)
            if uv is None or not np.all(np.isfinite(uv)) or np.linalg.norm(np.asarray(uv) - im.points2D[e.point2D_idx].xy) > max_reproj_px:
                bad.append((e.image_id, e.point2D_idx))
        if len(p.track.elements) - len(bad) < 2:
            removed += len(p.track.elements)
            rec.delete_point3D(pid)
        else:
            for iid, k in bad:
                rec.delete_observation(iid, k)
            removed += len(bad)
    rec.update_point_3d_errors()
    return removed
