"""Benchmark plots (PNG): cumulative error distributions, cross-domain solid, intra-domain dashed."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

XLABEL = "error = max(rotation, translation direction) [°]"


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _cdf_axes(figsize=(6.4, 4.2)):
    return _pyplot().subplots(figsize=figsize, dpi=120)


def _step(ax, errs: Sequence[float], **kw) -> None:
    e = np.sort(np.asarray(errs, np.float64))
    ax.step(np.r_[0, e], np.r_[0, np.arange(1, len(e) + 1) / len(e)], where="post", **kw)


def _style(ax, max_deg: float, title: str, xlabel: bool = True, ylabel: bool = True) -> None:
    ax.set_xlim(0, max_deg)
    ax.set_ylim(0, 1)
    if xlabel:
        ax.set_xlabel(XLABEL)
    if ylabel:
        ax.set_ylabel("fraction of pairs")
    ax.set_title(title)
    ax.grid(alpha=0.3)


def _save(fig, path: Path, rect=(0, 0, 1, 1)) -> None:
    from icdc_ros.utils import atomic_path

    fig.tight_layout(rect=rect)
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png")
    _pyplot().close(fig)


def _finish(fig, ax, path: Path, max_deg: float, title: str) -> None:
    _style(ax, max_deg, f"{title}: cross solid, intra dashed")
    ax.legend(fontsize=6, ncol=2)
    _save(fig, path)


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


def plot_grouped_cdf(groups: Mapping[str, Mapping[str, Sequence[float]]], path: Path, title: str,
                     max_deg: float = 30.0, ncols: int = 3) -> bool:
    """One subplot per group (e.g. a domain pair), in it one line per label (e.g. a method) with the same
    colour in every subplot; False (nothing written) when no group has an error."""
    groups = {g: {k: v for k, v in d.items() if len(v)} for g, d in groups.items()}
    groups = {g: d for g, d in groups.items() if d}
    if not groups:
        return False
    labels = list(dict.fromkeys(k for d in groups.values() for k in d))
    ncols = min(ncols, len(groups))
    nrows = math.ceil(len(groups) / ncols)
    fig, axes = _pyplot().subplots(nrows, ncols, figsize=(3.6 * ncols, 2.9 * nrows + 0.4), dpi=110,
                                   squeeze=False, sharex=True, sharey=True)
    for i, (g, d) in enumerate(groups.items()):
        ax = axes[i // ncols][i % ncols]
        for label, errs in d.items():
            _step(ax, errs, color=f"C{labels.index(label)}", label=label)
        n = max(len(v) for v in d.values())
        bottom = i + ncols >= len(groups)  # no subplot below: its x axis is labelled
        _style(ax, max_deg, f"{g} ({n} pairs)", xlabel=bottom, ylabel=i % ncols == 0)
        ax.xaxis.set_tick_params(labelbottom=bottom)
    for j in range(len(groups), nrows * ncols):
        axes[j // ncols][j % ncols].axis("off")
    handles = {}
    for ax in axes.flat:
        for h, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, h)
    fig.legend([handles[k] for k in labels], labels, fontsize=7, loc="lower center", ncol=min(len(labels), 5))
    fig.suptitle(title, fontsize=10)
    _save(fig, path, rect=(0, 0.06, 1, 1))
    return True
