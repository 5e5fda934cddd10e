# bag_player parameters (ros2 run icdc_ros bag_player --ros-args --params-file config/bag_player.yaml)
# Descriptions: icdc_ros/nodes/bag_player.py (PARAMS) or `ros2 param describe /bag_player <name>`.
/**:  # any node name and namespace this file is given to (--ros-args -r __ns:=/robot ...)
  ros__parameters:
    bags: ["bags"]              # bag dirs, .mcap files, or folders searched recursively (relative to the cwd)
    rate: 1.0                   # speed factor; <= 0 = as fast as in-process subscribers keep up
    loop: false
    max_loops: 0                # with loop: passes (0 = until stopped)
    shift_stamps: false         # with loop: pass k's stamps k x (duration + 1 s) later (new frames each pass)
    start_offset_s: 0.0
    topics: []                  # empty = all; full names (/BC1/camera/image_raw) or suffixes (camera/pose)
    poses_file: ""              # refined poses.txt for camera/pose; "" = the bag's poses
    align: "sequential"         # sequential | start
    namespace_remap: []         # OLD=NEW name prefixes, e.g. ["/BC1=/query"]
    qos_profile: "reliable"     # reliable | sensor_data
    qos_depth: 10
    decompress: false           # true: compressed camera images replay decoded, as Image on the image topic
    publish_clock: true
    wait_for_subscribers: 0     # count of matched subscriptions, or a list of topic names
    wait_timeout_s: 10.0
    start_delay_s: 0.2
    progress_period_s: 5.0
    executor: "events"          # events (rclpy.experimental.EventsExecutor, faster) | single (SingleThreadedExecutor)
