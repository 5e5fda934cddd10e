"""Benchmark plots (PNG): cumulative error distributions, cross-domain solid, intra-domain dashed."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np


def _cdf_axes(figsize=(6.4, 4.2)):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=figsize, dpi=120)


def _step(ax, errs: Sequence[float], **kw) -> None:
    e = np.sort(np.asarray(errs, np.float64))
    ax.step(np.r_[0, e], np.r_[0, np.arange(1, len(e) + 1) / len(e)], where="post", **kw)


def _finish(fig, ax, path: Path, max_deg: float, title: str) -> None:
    import matplotlib.pyplot as plt

    from icdc_ros.utils import atomic_path

    ax.set_xlim(0, max_deg)
    ax.set_ylim(0, 1)
    ax.set_xlabel("error = max(rotation, translation direction) [°]")
    ax.set_ylabel("fraction of pairs")
    ax.set_title(f"{title}: cross solid, intra dashed")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def plot_error_cdf(errors: Mapping[tuple[str, str], Sequence[float]], path: Path, max_deg: float = 30.0,
                   title: str = "relative pose") -> None:
    """One curve per (reference, query) trajectory pair."""
    fig, ax = _cdf_axes()
    for (ref, query), errs in sorted(errors.items()):
        if len(errs):
            _step(ax, errs, linestyle="--" if ref == query else "-", label=f"{ref}→{query}")
    _finish(fig, ax, path, max_deg, title)


def plot_methods_cdf(results: Mapping[str, Path], path: Path, title: str, max_deg: float = 30.0) -> None:
    """One colour per method (its relative benchmark ``results.json``), pooled per-pair errors, cross and intra."""
    fig, ax = _cdf_axes((7, 4.5))
    for i, (method, f) in enumerate(results.items()):
        if not Path(f).is_file():
            continue
        pairs = json.loads(Path(f).read_text())["pairs"]
        for intra, ls in ((False, "-"), (True, "--")):
            errs = [q["error_deg"] for q in pairs if (q["reference"] == q["query"]) == intra]
            if errs:
                _step(ax, errs, ls=ls, color=f"C{i}", label=f"{method} ({'intra' if intra else 'cross'})")
    _finish(fig, ax, path, max_deg, title)
