"""Per-bag summaries and pictures for reports (no rclpy): frames, duration, distance, GNSS-anchor
share, domain labels, and (for synthetic bags) the error of ``camera/pose`` against the truth."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from icdc_ros.data import bagio
from icdc_ros.geometry.poses import camera_center


@dataclass
class BagSummary:
    bag: str
    trajectory: str
    domain: dict
    frames: int
    stereo: bool
    duration_s: float
    distance_m: float
    anchor_fraction: float | None
    pose_error_median_m: float | None = None
    pose_error_max_m: float | None = None
    image_size: tuple[int, int] | None = None
    topics: dict[str, int] = field(default_factory=dict)


def summarize_bag(path: Path) -> tuple[BagSummary, dict[str, np.ndarray]]:
    """Summary of one trajectory bag, plus arrays for plots (``positions``, ``truth``, ``first_image``)."""
    meta = bagio.bag_metadata(path)
    traj = meta.get("icdc.trajectory") or Path(path).name
    pose_t = bagio.topic(traj, "camera/pose")
    truth_t = bagio.topic(traj, "ground_truth/pose")
    img_t = bagio.topic(traj, "camera/image_raw")
    counts: dict[str, int] = {}
    poses: dict[int, np.ndarray] = {}
    truth: dict[int, np.ndarray] = {}
    first_image = None
    for m in bagio.iter_bag(path):
        counts[m.topic] = counts.get(m.topic, 0) + 1
        if m.topic == pose_t:
            poses[m.stamp_ns] = bagio.pose_from_msg(m.decode())
        elif m.topic == truth_t:
            truth[m.stamp_ns] = bagio.pose_from_msg(m.decode())
        elif m.topic == img_t and first_image is None:
            first_image = bagio.image_from_msg(m.decode())
    stamps = np.array(sorted(poses), dtype=np.int64)
    pos = camera_center(np.stack([poses[s] for s in stamps])) if len(stamps) else np.zeros((0, 3))
    anchors = meta.get("icdc.anchor_count")
    frames = counts.get(img_t, 0)
    summary = BagSummary(
        bag=str(path), trajectory=traj, domain=json.loads(meta.get("icdc.domain", "{}")), frames=frames,
        stereo=bagio.topic(traj, "camera1/image_raw") in counts,
        duration_s=float((stamps[-1] - stamps[0]) / 1e9) if len(stamps) > 1 else 0.0,
        distance_m=float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()) if len(pos) > 1 else 0.0,
        anchor_fraction=(int(anchors) / frames) if anchors is not None and frames else None,
        image_size=(int(first_image.shape[1]), int(first_image.shape[0])) if first_image is not None else None,
        topics=counts,
    )
    arrays = {"positions": pos, "first_image": first_image}
    common = [s for s in stamps if s in truth]
    if common:
        gt = camera_center(np.stack([truth[s] for s in common]))
        est = camera_center(np.stack([poses[s] for s in common]))
        err = np.linalg.norm(gt - est, axis=1)
        summary.pose_error_median_m = float(np.median(err))
        summary.pose_error_max_m = float(err.max())
        arrays["truth"] = gt
    return summary, arrays


def plot_overview(summaries: list[BagSummary], arrays: list[dict], out_png: Path) -> None:
    """One PNG: top-view trajectories per place (camera/pose solid, truth dotted) and a first frame of
    every trajectory."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    places = sorted({s.domain.get("place", s.trajectory) for s in summaries})
    n = len(summaries)
    fig = plt.figure(figsize=(4 * max(len(places), 1) + 0.5, 3.2 + 1.6 * ((n + 3) // 4)))
    gs = fig.add_gridspec(1 + (n + 3) // 4, max(len(places), 4))
    for k, place in enumerate(places):
        ax = fig.add_subplot(gs[0, k] if len(places) >= 4 else gs[0, k * 4 // len(places): (k + 1) * 4 // len(places)])
        for s, a in zip(summaries, arrays):
            if s.domain.get("place", s.trajectory) != place or len(a["positions"]) == 0:
                continue
            line, = ax.plot(a["positions"][:, 0], a["positions"][:, 1], "-", lw=1.2, label=s.trajectory)
            if "truth" in a:
                ax.plot(a["truth"][:, 0], a["truth"][:, 1], ":", color=line.get_color(), lw=1.0)
        ax.set_title(f"{place} (pose solid, truth dotted)", fontsize=8)
        ax.set_aspect("equal", "datalim")
        ax.legend(fontsize=6)
        ax.tick_params(labelsize=6)
    for i, (s, a) in enumerate(zip(summaries, arrays)):
        ax = fig.add_subplot(gs[1 + i // 4, i % 4])
        if a["first_image"] is not None:
            ax.imshow(a["first_image"], cmap="gray", vmin=0, vmax=255)
        ax.set_title(f"{s.trajectory}: {s.domain.get('domain', '')}", fontsize=7)
        ax.axis("off")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def summaries_to_json(summaries: list[BagSummary]) -> list[dict]:
    return [asdict(s) for s in summaries]
