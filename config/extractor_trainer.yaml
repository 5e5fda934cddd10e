# extractor_trainer parameters (ros2 run icdc_ros extractor_trainer --ros-args --params-file config/extractor_trainer.yaml)
# Descriptions: icdc_ros/nodes/extractor_trainer.py (PARAMS) or `ros2 param describe /extractor_trainer <name>`.
/**:  # any node name and namespace this file is given to (--ros-args -r __ns:=/robot ...)
  ros__parameters:
    data_dirs: ["data/correspondences"]
    out_dir: "checkpoints/extractor"
    extractor: "r2d2"
    init: ""
    resume: true
    replay_size: 2000
    min_pairs: 4
    max_steps: 0
    checkpoint_every_steps: 50
    pause_after_checkpoint: false
    train_period_s: 0.0
    poll_period_s: 2.0
    diagnostics_period_s: 5.0
    batch: 0
    crop: 0
    lr: 0.0001
    seed: 0
    held_out_fraction: 0.1
    val_every_steps: 50
    precision: "auto"
    device: ""
    mchan: 4
    silk_width: 0.0
    freeze_layers: 0
    cross_peaky: false
    cross_reliability_grad: false
    pairs_topic: "correspondences/pairs"
    checkpoint_topic: "extractor/checkpoint"
