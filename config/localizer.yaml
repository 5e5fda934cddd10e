# localizer parameters
# (ros2 run icdc_ros localizer --ros-args --params-file config/localizer.yaml)
# Descriptions: icdc_ros/nodes/localizer.py (PARAMS) or `ros2 param describe`.
/**:  # any node name and namespace this file is given to (--ros-args -r __ns:=/robot ...)
  ros__parameters:
    map_dir: "maps/P1/joint"            # prior map (icdc refine-map, or a reference map)
    map_bags: []                        # the map's bags (images); [] = those in the map's report.json
    trajectory: ""                      # "" = topics camera/...; "query" = query/camera/...
    image_topic: "camera/image_raw"
    camera_info_topic: "camera/camera_info"
    extractor: "sift"                   # must be the map's extractor
    weights: ""
    extractor_options: ""               # JSON, e.g. '{"min_size": 200}' for R2D2 on small images
    max_keypoints: 2048
    k: 10                               # map images retrieved per query
    global_descriptor: "thumbnail"      # thumbnail | torchscript:PATH (NetVLAD)
    min_inliers: 12                     # below: failure diagnostic, no pose
    max_error_px: 8.0
    seed: 0
    pose_topic: "localization/pose"
    checkpoint_topic: "extractor/checkpoint"
    follow_checkpoints: true
    swap_period_s: 0.05
    swap_in_executor: false             # true: re-describe in the executor thread (composed CPU graphs)
    qos_depth: 30
    every: 1                            # localize every N-th frame per network
    executor: "events"
    results_kept: 5000                  # per-frame results kept in memory (the newest)
    qos_profile: "sensor_data"          # sensor_data (best-effort: matches any publisher) | reliable
    image_transport: "raw"              # raw | compressed (<image topic>/compressed, png or jpeg)
