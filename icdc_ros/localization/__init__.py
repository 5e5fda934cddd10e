"""Localization against a prior map (paper §IV-B): per-trajectory reference maps, image retrieval
(ground-truth pose or a pluggable global descriptor), 2D–3D matching + PnP/RANSAC/refinement with the
pose covariance, and the ``Localizer`` that the ``localizer`` node and ``icdc localize`` share."""
