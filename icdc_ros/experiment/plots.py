"""The experiment's figures (shared with the main job): the relative-pose CDF of a run's methods and its
best cross-domain training pair."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from icdc_ros.benchmark.plots import plot_methods_cdf


def plot_run_cdf(run_dir: Path, methods: list[str], title: str) -> None:
    """``run_dir/cdf.png``: the relative-pose error CDF of ``methods`` from their seed-0 benchmark results
    (``run_dir/bench/<method>/seed0/relative/results.json``)."""
    plot_methods_cdf({m: Path(run_dir) / "bench" / m / "seed0" / "relative" / "results.json" for m in methods},
                     Path(run_dir) / "cdf.png", title)


def plot_dataset_pair(data_dir: Path, path: Path) -> Path | None:
    """The cross-domain pair with the most correspondences of a dataset, drawn by ``correspondence.plots``."""
    from icdc_ros.correspondence.plots import plot_pair
    from icdc_ros.features.dataset import CorrespondenceDataset, matches_to_aflow

    ds = CorrespondenceDataset([data_dir], require=False)
    cross = [i for i, (_, e) in enumerate(ds.entries) if not e["intra"]]
    if not cross:
        return None
    best = max(cross, key=lambda i: ds.entries[i][1]["count"])
    s = ds.load(best)
    if s is None:
        return None
    h, w = s.image_i.shape[:2]
    e = ds.entries[best][1]
    return plot_pair(path, s.image_i, s.image_j, s.matches, np.zeros(len(s.matches), np.float32),
                     matches_to_aflow(s.matches, h, w), f"{e['frame_i']} ↔ {e['frame_j']}")
