"""The Foxglove layout of the live view (``config/foxglove_layout.json``), built with the SDK's layout
types so that the file is Foxglove's own layout JSON: camera, depth and correspondence images on the
left, the 3D scene (map, truth, pipeline and localized poses with the covariance ellipsoid) in the
middle, the trainer's loss, the localizer's errors and the nodes' log on the right."""
from __future__ import annotations

import json
from pathlib import Path

import foxglove.layouts as fl

from icdc_ros.data.bagio import WORLD_FRAME
from icdc_ros.utils import atomic_write_text
from icdc_ros.view.live import (CORRESPONDENCES_IMAGE_TOPIC, DIAGNOSTICS_TOPIC, LOCALIZATION_ERRORS_TOPIC,
                                LOCALIZATION_TOPIC, MAP_POSES_TOPIC, PROGRESS_TOPIC)

# the committed layout's trajectories: the sample's first training place (bags/P1)
DEFAULT_TRAJECTORIES = ("P1_sunny", "P1_snow")
_COLORS = ("#1f77b4", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf")


def _image(topic: str, title: str, calibration: str | None = None) -> fl.ImagePanel:
    return fl.ImagePanel(title=title, config=fl.ImageConfig(image_mode=fl.ImageModeConfig(
        image_topic=topic, calibration_topic=calibration)))


def _column(*panels: tuple[float, fl.BasePanel]) -> fl.SplitContainer:
    return fl.SplitContainer(direction="column", items=[fl.SplitItem(proportion=p, content=c) for p, c in panels])


def build_layout(trajectories: list[str] | tuple[str, ...] = DEFAULT_TRAJECTORIES) -> fl.Layout:
    """The layout for ``trajectories`` (the first one's camera and depth are shown as images; every
    one's path and pose in 3D)."""
    trajectories = list(trajectories)
    first = trajectories[0] if trajectories else "traj"
    topics: dict = {MAP_POSES_TOPIC: fl.BaseRendererPosesTopicSettings(visible=True, type="axis", axis_scale=0.5),
                    f"{LOCALIZATION_TOPIC}/path": fl.BaseRendererPosesTopicSettings(
                        visible=True, type="line", line_width=0.1, gradient=("#ff7f0e", "#ff7f0e")),
                    LOCALIZATION_TOPIC: fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color="#ff7f0e"),
                    f"{LOCALIZATION_TOPIC}/covariance": fl.BaseRendererSceneUpdateTopicSettings(visible=True)}
    for k, t in enumerate(trajectories):
        c = _COLORS[k % len(_COLORS)]
        topics[f"/{t}/camera/pose/path"] = fl.BaseRendererPosesTopicSettings(visible=True, type="line",
                                                                              line_width=0.05, gradient=(c, c))
        topics[f"/{t}/camera/pose"] = fl.BaseRendererPoseTopicSettings(visible=True, type="axis", axis_scale=1.0)
        topics[f"/{t}/ground_truth/pose/path"] = fl.BaseRendererPosesTopicSettings(
            visible=True, type="line", line_width=0.03, gradient=("#7f7f7f", "#7f7f7f"))
    scene = fl.ThreeDeePanel(title="poses: map (axes), trajectories, truth (grey), localized (orange, 3σ ellipsoid)",
                             config=fl.ThreeDeeConfig(follow_tf=WORLD_FRAME, fixed_frame=WORLD_FRAME, topics=topics))
    loss = fl.PlotPanel(title="trainer: loss and held-out loss per step", config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=f"{PROGRESS_TOPIC}.loss", label="loss"),
               fl.PlotSeries(value=f"{PROGRESS_TOPIC}.held_out_loss", label="held-out loss")],
        x_axis_val="custom", x_axis_path=fl.PlotXAxisPath(value=f"{PROGRESS_TOPIC}.step"), show_legend=True))
    errors = fl.PlotPanel(title="localizer: translation error (m) and rotation error (deg)", config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=f"{LOCALIZATION_ERRORS_TOPIC}.translation_error_m", label="translation (m)"),
               fl.PlotSeries(value=f"{LOCALIZATION_ERRORS_TOPIC}.rotation_error_deg", label="rotation (deg)")],
        show_legend=True))
    raw = fl.RawMessagesPanel(title="localizer: last error or failure",
                              config=fl.RawMessagesConfig(topic_path=LOCALIZATION_ERRORS_TOPIC))
    log = fl.LogPanel(title="/diagnostics", config=fl.LogConfig(topic_to_render=DIAGNOSTICS_TOPIC))
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=_column(
            (1, _image(f"/{first}/camera/image_raw", f"{first}: camera", f"/{first}/camera/camera_info")),
            (1, _image(f"/{first}/camera/depth", f"{first}: rendered depth (near red, far blue, invalid black)")),
            (1, _image(CORRESPONDENCES_IMAGE_TOPIC, "correspondences: frame i | frame j, colour = loop error")))),
        fl.SplitItem(proportion=3, content=scene),
        fl.SplitItem(proportion=2, content=_column((1, loss), (1, errors), (1, raw), (1, log))),
    ]))


def layout_json(trajectories: list[str] | tuple[str, ...] = DEFAULT_TRAJECTORIES) -> str:
    """The layout as Foxglove's layout JSON (indented, for a file that a person may read)."""
    return json.dumps(json.loads(build_layout(trajectories).to_json()), indent=2) + "\n"


def write_layout(path: Path, trajectories: list[str] | tuple[str, ...] = DEFAULT_TRAJECTORIES) -> Path:
    """Write the layout for ``trajectories`` to ``path`` (import it in Foxglove: Layouts → Import)."""
    atomic_write_text(Path(path), layout_json(trajectories))
    return Path(path)
