"""Benchmarks: relative pose on trajectory bags (paper §IV-A), SuperGlue-format pairs files, and
the shared metrics (AUC, aggregation) that the absolute-pose benchmark reuses."""
