"""Map quality report: reprojection error, track lengths, pose corrections, cross-trajectory
consistency and, when the bags carry the truth, the pose error against it before and after."""
from __future__ import annotations

import numpy as np

from icdc_ros.geometry.poses import invert, rotation_angle_deg


def _stats(x) -> dict:
    x = np.asarray(x, np.float64)
    if x.size == 0:
        return {"n": 0}
    return {"n": int(x.size), "median": float(np.median(x)), "mean": float(x.mean()),
            "p90": float(np.percentile(x, 90)), "max": float(x.max())}


def pose_errors(T: np.ndarray, T_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position error m, rotation error deg) per frame."""
    return (np.linalg.norm(T[:, :3, 3] - T_ref[:, :3, 3], axis=1),
            rotation_angle_deg(np.einsum("nij,njk->nik", invert(T_ref), T)[:, :3, :3]))


def map_report(fr, rec, T: np.ndarray, log: dict, matching: dict, config: dict) -> dict:
    trajs = np.array(fr.traj)
    errs, lengths, cross = [], [], 0
    for _, p in rec.points3D.items():
        lengths.append(p.track.length())
        errs.append(p.error)
        cross += len({trajs[e.image_id - 1] for e in p.track.elements}) > 1
    obs = np.zeros(len(fr.names), int)
    for iid, im in rec.images.items():
        obs[iid - 1] = im.num_points3D
    dpos, drot = pose_errors(T, fr.T_init)
    rep = {"frames": len(fr.names), "anchors": int(fr.is_anchor.sum()), "trajectories": sorted(set(fr.traj)),
           "matching": matching, "points3D": rec.num_points3D(), "reprojection_error_px": _stats(errs),
           "track_length": _stats(lengths), "observations_per_frame": _stats(obs),
           "frames_without_points": [n for n, o in zip(fr.names, obs) if o == 0],
           "pose_correction": {"position_m": _stats(dpos), "rotation_deg": _stats(drot)},
           "cross_trajectory": {"points": int(cross), "fraction": float(cross / max(1, len(lengths)))},
           "refinement": log, "config": config}
    if fr.T_gt is not None:
        truth = {}
        for label, T_x in (("before", fr.T_init), ("after", T)):
            p, r = pose_errors(T_x, fr.T_gt)
            truth[label] = {"position_m": _stats(p), "rotation_deg": _stats(r),
                            "position_m_vio_frames": _stats(p[~fr.is_anchor]),
                            "position_m_anchor_frames": _stats(p[fr.is_anchor])}
        truth["median_position_ratio"] = truth["after"]["position_m"]["median"] / max(truth["before"]["position_m"]["median"], 1e-12)
        rep["truth"] = truth
    s = (f"{rep['points3D']} points, reproj {rep['reprojection_error_px'].get('median', float('nan')):.2f} px median, "
         f"track {rep['track_length'].get('mean', 0):.1f}, cross {rep['cross_trajectory']['fraction']:.0%}")
    if "truth" in rep:
        s += (f"; truth position error median {rep['truth']['before']['position_m']['median']:.3f} → "
              f"{rep['truth']['after']['position_m']['median']:.3f} m")
    rep["summary"] = s
    return rep


def report_markdown(rep: dict) -> str:
    lines = [f"# Map report ({', '.join(rep['trajectories'])})", "", rep["summary"], "",
             "| quantity | median | mean | p90 |", "|---|---|---|---|"]
    rows = [("reprojection error (px)", rep["reprojection_error_px"]), ("track length", rep["track_length"]),
            ("pose correction (m)", rep["pose_correction"]["position_m"]),
            ("pose correction (deg)", rep["pose_correction"]["rotation_deg"])]
    if "truth" in rep:
        for k in ("before", "after"):
            rows += [(f"position error vs truth, {k} (m)", rep["truth"][k]["position_m"]),
                     (f"rotation error vs truth, {k} (deg)", rep["truth"][k]["rotation_deg"])]
    for name, s in rows:
        if s.get("n"):
            lines.append(f"| {name} | {s['median']:.4g} | {s['mean']:.4g} | {s['p90']:.4g} |")
    return "\n".join(lines) + "\n"
