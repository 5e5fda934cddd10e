"""The experiment's figures (shared with the main job): the relative-pose CDF of a run's methods, the same
per domain pair, and its best cross-domain training pair."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from icdc_ros.benchmark.plots import plot_grouped_cdf, plot_methods_cdf
from icdc_ros.experiment.report import INTRA_GROUP, domain_pair


def _seed0_results(run_dir: Path, methods: list[str]) -> dict[str, Path]:
    return {m: Path(run_dir) / "bench" / m / "seed0" / "relative" / "results.json" for m in methods}


def plot_run_cdf(run_dir: Path, methods: list[str], title: str) -> None:
    """``run_dir/cdf.png``: the relative-pose error CDF of ``methods`` from their seed-0 benchmark results
    (``run_dir/bench/<method>/seed0/relative/results.json``), and ``run_dir/cdf_domains.png``: the same per
    domain pair (``plot_domain_cdf``)."""
    results = _seed0_results(run_dir, methods)
    plot_methods_cdf(results, Path(run_dir) / "cdf.png", title)
    plot_domain_cdf(results, Path(run_dir) / "cdf_domains.png", f"{title}, per domain pair")


def domain_errors(results: dict[str, Path]) -> dict[str, dict[str, list[float]]]:
    """Domain pair (``report.domain_pair``: both directions pooled; same-trajectory pairs last, as one group)
    → method → the image-pair errors of its relative benchmark ``results.json``."""
    groups: dict[str, dict[str, list[float]]] = {}
    for method, f in results.items():
        if not Path(f).is_file():
            continue
        for p in json.loads(Path(f).read_text())["pairs"]:
            g = groups.setdefault(domain_pair(p["reference"], p["query"]), {})
            g.setdefault(method, []).append(float(p["error_deg"]))
    return dict(sorted(groups.items(), key=lambda kv: (kv[0] == INTRA_GROUP, kv[0])))


def plot_domain_cdf(results: dict[str, Path], path: Path, title: str) -> bool:
    """One subplot per domain pair, one line per method (``benchmark.plots.plot_grouped_cdf``); False when no
    method has results."""
    return plot_grouped_cdf(domain_errors(results), path, title)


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
