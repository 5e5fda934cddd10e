"""The online graph's reports: the localized queries against the test place's truth, and the rendered
depth against the synthetic bags' true depth (numbers and a picture per training trajectory)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from icdc_ros.data import bagio
from icdc_ros.pipeline.config import OnlineConfig
from icdc_ros.pipeline.metrics import median
from icdc_ros.utils import atomic_path, atomic_write_text


def write_localization(query_bag: Path, result: dict, tmp: Path) -> None:
    """queries.jsonl (one record per localized query) and per-network summaries, errors vs ground_truth/pose."""
    from icdc_ros.geometry.poses import pose_to_tq
    from icdc_ros.sfm.frames import load_trajectory
    from icdc_ros.sfm.report import pose_errors

    L = result["localization"]
    results = L.pop("_results")
    q = load_trajectory(query_bag, images=False)
    gt = dict(zip(q.stamps_ns.tolist(), q.T_gt)) if q.T_gt is not None else {}
    step_of = {r["network"]: r["step"] for r in L["rounds"]}
    records, per_net = [], {}
    for name, res, net in results:
        stamp = int(name.split("/")[-1])
        r = {"stamp_ns": stamp, "network": net, "step": step_of.get(net), "ok": bool(res.ok), "reason": res.reason,
             "inliers": int(res.num_inliers), "matches": int(res.num_matches)}
        if res.ok:
            t, qv = pose_to_tq(res.T_w_c)
            r.update(t=t.tolist(), q_xyzw=qv.tolist())
            if stamp in gt:
                dp, dr = pose_errors(res.T_w_c[None], gt[stamp][None])
                r.update(position_error_m=float(dp[0]), rotation_error_deg=float(dr[0]))
        records.append(r)
        per_net.setdefault(net, []).append(r)
    summary = []
    for net, rs in per_net.items():
        ok = [r for r in rs if r["ok"]]
        dp = [r["position_error_m"] for r in ok if "position_error_m" in r]
        dr = [r["rotation_error_deg"] for r in ok if "rotation_error_deg" in r]
        summary.append({"network": net, "step": step_of.get(net), "queries": len(rs), "localized": len(ok),
                        "success_rate": len(ok) / len(rs), "median_inliers": median([r["inliers"] for r in rs]),
                        "median_position_error_m": median(dp), "median_rotation_error_deg": median(dr),
                        "within_0.5m_5deg": (sum(a <= 0.5 and b <= 5 for a, b in zip(dp, dr)) / len(rs)) if gt else None})
    L["per_network"] = summary
    L["records"] = str(tmp / "localization" / "queries.jsonl")
    atomic_write_text(tmp / "localization" / "queries.jsonl", "".join(json.dumps(r) + "\n" for r in records))
    atomic_write_text(tmp / "localization" / "summary.json", json.dumps(summary, indent=1) + "\n")


def _true_depth_at(bag: Path, traj: str, stamps: set[int]) -> dict[int, np.ndarray]:
    t = bagio.topic(traj, "ground_truth/depth")
    out = {}
    for m in bagio.iter_bag(bag, [t]):
        msg = m.decode()
        s = bagio.stamp_ns_of(msg.header)
        if s in stamps:
            out[s] = bagio.image_from_msg(msg)
    return out


def write_depth_reports(trajs: dict[str, Path], result: dict, tmp: Path, cfg: OnlineConfig) -> None:
    """Per trajectory: the rendered depth's median abs error against ground_truth/depth (synthetic bags)
    over every rendered frame, and ``depth_<traj>.png`` of its middle frame: image | rendered | true."""
    depth = result.pop("_depth")
    per = {}
    for traj, bag in trajs.items():
        frames = depth.get(traj, {})
        if not frames:
            per[traj] = {"frames": 0}
            continue
        truth = _true_depth_at(bag, traj, set(frames))
        errs, valid = [], []
        for s, d in frames.items():
            valid.append(float(np.isfinite(d).mean()))
            if s in truth:
                T = truth[s]
                h, w = d.shape
                ys = np.clip(np.rint((np.arange(h) + 0.5) * T.shape[0] / h - 0.5).astype(int), 0, T.shape[0] - 1)
                xs = np.clip(np.rint((np.arange(w) + 0.5) * T.shape[1] / w - 0.5).astype(int), 0, T.shape[1] - 1)
                Ts = T[np.ix_(ys, xs)]
                ok = np.isfinite(d) & np.isfinite(Ts)
                errs.append(np.abs(d[ok] - Ts[ok]))
        e = np.concatenate(errs) if errs else np.zeros(0)
        per[traj] = {"frames": len(frames), "valid_fraction": float(np.mean(valid)),
                     "median_abs_error_m": median(e) if len(e) else None}
        stamps = sorted(frames)
        s = stamps[len(stamps) // 2]
        img = next((bagio.image_from_msg(m.decode()) for m in bagio.iter_bag(bag, [bagio.topic(traj, "camera/image_raw")])
                    if bagio.stamp_ns_of(m.decode().header) == s), None)
        err = per[traj]["median_abs_error_m"]
        title = (f"{traj}/cam0/{s}: render scale {cfg.render_scale}, median |error| "
                 + (f"{err:.2f} m over {len(frames)} frames" if err is not None else "n/a (no ground_truth/depth)"))
        png = tmp / f"depth_{traj}.png"
        plot_depth_frame(png, img, frames[s], truth.get(s), title)
        per[traj]["picture"] = str(png)
    result["depth"]["per_trajectory"] = per


def plot_depth_frame(path: Path, image: np.ndarray | None, rendered: np.ndarray, true: np.ndarray | None,
                     title: str) -> None:
    """One frame as image | rendered depth | true depth (when given), the depths on one colour scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("image", image, "gray"), ("rendered depth (m)", rendered, "turbo")]
    if true is not None:
        panels.append(("true depth (m)", true, "turbo"))
    finite = np.concatenate([a[np.isfinite(a)] for _, a, c in panels[1:]])
    vmax = float(np.percentile(finite, 98)) if finite.size else 1.0
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 2.6))
    for ax, (name, arr, cmap) in zip(axes, panels):
        if arr is None:
            continue
        im = ax.imshow(arr, cmap=cmap, **({} if cmap == "gray" else {"vmin": 0, "vmax": vmax}),
                       interpolation="nearest", aspect="auto")
        ax.set_title(name, fontsize=9)
        ax.axis("off")
        if cmap != "gray":
            fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as p:
        fig.savefig(p, format="png", dpi=110)
    plt.close(fig)
