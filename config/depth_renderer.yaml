# depth_renderer parameters (ros2 run icdc_ros depth_renderer --ros-args --params-file config/depth_renderer.yaml)
# Descriptions: icdc_ros/nodes/depth_renderer.py (PARAMS) or `ros2 param describe /depth_renderer <name>`.
/**:  # any node name and namespace this file is given to (--ros-args -r __ns:=/robot ...)
  ros__parameters:
    nerf_dir: "runs/latest/nerf"   # NERF_DIR written by icdc train-nerf
    trajectories: []               # empty = every trajectory with NERF_DIR/<traj>/blocks.json
    render_scale: 0.5              # depth image scale (0.5 or 0.25 on CPU); camera/depth/camera_info scaled alike
    slop_s: 0.005                  # approximate sync tolerance (s) between image, camera_info and pose
    queue_size: 10
    qos_profile: "sensor_data"     # sensor_data (best-effort: matches any publisher) | reliable
    image_transport: "raw"         # raw | compressed (<image topic>/compressed, png or jpeg)
