# live_view parameters (ros2 run icdc_ros live_view --ros-args --params-file config/live_view.yaml)
# Descriptions: icdc_ros/nodes/live_view.py (PARAMS) or `ros2 param describe /live_view <name>`.
# Open the view in Foxglove: Open connection → Foxglove WebSocket → ws://localhost:8765 (docs/live_view.md).
/**:  # any node name and namespace this file is given to (--ros-args -r __ns:=/robot ...)
  ros__parameters:
    host: "127.0.0.1"              # bind address; another one exposes the view to the network
    port: 8765                     # 0 = any free port; -1 = no server (record only)
    record: ""                     # MCAP file of the view's channels (empty = none); opens in Foxglove
    overwrite: false               # replace an existing record file
    trajectories: []               # trajectories to show: <traj>/camera/image_raw, depth, camera_info, pose, ground_truth/pose
    depth_near_m: 1.0              # depth colour range (fixed, so colours compare across frames)
    depth_far_m: 50.0
    max_lines: 200                 # matches drawn per correspondence pair
    covariance_sigma: 3.0          # localization ellipsoid: k-sigma
    image_cache: 300               # images kept to draw correspondence pairs on
    cache_width: 320               # ... shrunk to at most this width (px)
    queue_size: 10
    diagnostics_period_s: 2.0
    qos_profile: "sensor_data"     # sensor_data (best-effort: matches any publisher) | reliable
    image_transport: "raw"         # raw | compressed (<image topic>/compressed, png or jpeg)
    executor: "single"              # single | events (EventsExecutor ignores Ctrl-C in this rclpy)
