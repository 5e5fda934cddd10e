"""Evaluation only: scoring against ground truth and timing breakdowns, for tests, benchmarks and the
``eval-depth`` verb. Nothing in the pipeline imports this package; it reads the synthetic bags' truth
(``ground_truth/depth``, ``ground_truth/pose``), which a real recording does not have.

- ``truth_map``: a stand-in map built from a synthetic bag's true depth (tests and benchmarks).
- ``nerf_depth``: ``icdc eval-depth``, block NeRF depth against the true depth.
- ``correspondence_quality``: correspondence sources against the true targets; an analytic street scene.
- ``timing``: per-stage timing of R2D2's multiscale extraction.
"""
