# correspondence_generator parameters
# (ros2 run icdc_ros correspondence_generator --ros-args --params-file config/correspondence_generator.yaml)
# Descriptions: icdc_ros/nodes/correspondence_generator.py (PARAMS) or `ros2 param describe`.
/**:  # any node name and namespace this file is given to (--ros-args -r __ns:=/robot ...)
  ros__parameters:
    trajectories: ["P1_dusk", "P1_snow", "P1_sunny"]   # topics <traj>/... (relative to the namespace)
    places: []                          # TRAJ=PLACE; unlisted trajectories read their latched domain topic
    output_dir: "correspondences"       # dataset directory (docs/design.md §5)
    source_name: "nerf"                 # recorded with each pair (nerf | truth | depth)
    image_topic: "camera/image_raw"
    camera_info_topic: "camera/camera_info"
    pose_topic: "camera/pose"
    depth_topic: "camera/depth"         # 32FC1 z-depth from depth_renderer (ground_truth/depth: the oracle)
    depth_info_topic: "camera/depth/camera_info"   # '' = the image's camera_info
    sync_slop_s: 0.0
    alpha_px: 2.0                       # loop consistency (paper)
    beta_m: 0.15                        # depth consistency (paper)
    edge_ratio: 0.0                     # > 0: drop depth edges (3x3 max/min > this; 1.2 measured); never for truth
    ref_spacing_m: 6.0                  # reference keyframes (paper)
    max_distance_m: 6.0                 # query frames within (paper)
    max_angle_deg: 45.0
    per_visit: 2                        # query frames per trajectory loop (paper)
    query_spacing_m: 2.0
    visit_gap_s: 5.0
    min_intra_baseline_m: 1.0
    cell_m: 2.0
    max_frames_per_cell: 4
    flush_idle_s: 2.0
    qos_depth: 30
    diagnostics_period_s: 2.0
    executor: "events"
    qos_profile: "sensor_data"          # sensor_data (best-effort: matches any publisher) | reliable
    image_transport: "raw"              # raw | compressed (<image topic>/compressed, png or jpeg)
