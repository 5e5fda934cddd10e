"""The live view of a running pipeline: Foxglove WebSocket server + MCAP recording (no ROS here;
the ``live_view`` node feeds it from ROS topics)."""
from icdc_ros.view.feed import Feeder
from icdc_ros.view.live import DEFAULT_HOST, DEFAULT_PORT, LiveView, ViewConfig

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "Feeder", "LiveView", "ViewConfig"]
