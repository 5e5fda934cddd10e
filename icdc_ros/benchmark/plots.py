"""Benchmark plots (PNG): cumulative error distributions, cross-domain solid, intra-domain dashed."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np


def plot_error_cdf(errors: Mapping[tuple[str, str], Sequence[float]], path: Path, max_deg: float = 30.0,
                   title: str = "relative pose") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from icdc_ros.utils import atomic_path

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for (ref, query), errs in sorted(errors.items()):
        if len(errs) == 0:
            continue
        e = np.sort(np.asarray(errs))
        ax.step(np.r_[0, e], np.r_[0, np.arange(1, len(e) + 1) / len(e)], where="post",
                linestyle="--" if ref == query else "-", label=f"{ref}→{query}")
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
