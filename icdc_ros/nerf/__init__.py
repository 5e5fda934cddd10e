"""Per-domain block NeRFs (paper §V-B): blocks, scene normalisation, hash-grid field, occupancy-grid
sampler, training with sparse depth supervision, z-depth rendering and export (depth quality against
the truth: ``icdc_ros.evaluation.nerf_depth``).

Conventions: poses T_w_c (camera-to-world), pixel centres at integer coordinates, depth = z-depth in
metres (float32, NaN = not absorbed). Rays are parameterised by z-depth: X_w = o + t · R_w_c · d_c with
d_c = (x, y, 1), so the sample parameter t *is* the z-depth. No rclpy here.
"""
