"""Geometry core (no rclpy): poses T_w_c, pinhole camera, errors, interpolation, pair selection."""
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.pairs import (
    FrameSet, benchmark_pairs, covisible_candidates, keyframes_by_distance, nearest_pairs,
    pose_arrays, read_pairs_txt, training_pairs, write_pairs_txt,
)
from icdc_ros.geometry.training_stream import SpatialIndex, StreamFrame, TrainingRule, TrainingStream
from icdc_ros.geometry.poses import (
    angle_between_deg, camera_center, camera_depths, check_quat, frame_distance_m, interpolate_poses, invert,
    make_pose, pose_from_tq, pose_to_tq, quat_wxyz_to_xyzw, quat_xyzw_to_wxyz, relative_pose,
    relative_pose_error_deg, rotation_angle_deg, rotation_error_deg, transform_points,
    translation_direction_error_deg, umeyama_alignment, viewing_angle_deg, viewing_direction,
)

__all__ = [name for name in dir() if not name.startswith("_")]
