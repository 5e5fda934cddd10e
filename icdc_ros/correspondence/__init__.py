"""iCDC correspondences (no rclpy): dense, loop- and depth-consistent pixel matches from depth."""
from icdc_ros.correspondence.dense import ALPHA_PX, BETA_M, DenseCorrespondences, dense_correspondences

__all__ = ["ALPHA_PX", "BETA_M", "DenseCorrespondences", "dense_correspondences"]
