"""Pictures of a pair: correspondences coloured by loop error, and the paper's check —
J warped into I through the correspondences, beside I."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def warp_j_into_i(image_j: np.ndarray, aflow: np.ndarray) -> np.ndarray:
    """I-shaped image whose pixel p shows J at aflow(p) (bilinear); black where aflow is NaN."""
    import cv2

    ok = np.isfinite(aflow).all(-1)
    maps = np.where(ok[..., None], aflow, -10).astype(np.float32)
    out = cv2.remap(image_j, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderValue=0)
    out[~ok] = 0
    return out


def plot_pair(path: Path, image_i: np.ndarray, image_j: np.ndarray, matches: np.ndarray, loop_err_px: np.ndarray,
              aflow: np.ndarray, title: str = "", max_lines: int = 60, alpha_px: float = 2.0,
              err_label: str = "loop error (px)") -> Path:
    """PNG: row 1 both images with correspondences coloured by loop error (px; or any per-match error in
    ``loop_err_px``, named by ``err_label``, colour scale 0 to ``alpha_px``); row 2 I and J warped into I."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gray = lambda im: im if im.ndim == 3 else np.repeat(im[..., None], 3, -1)  # noqa: E731
    Ii, Ij = gray(image_i), gray(image_j)
    W = Ii.shape[1]
    fig, ax = plt.subplots(2, 1, figsize=(10, 6.5), constrained_layout=True)
    ax[0].imshow(np.concatenate([Ii, Ij], 1))
    step = max(len(matches) // 4000, 1)
    sc = ax[0].scatter(matches[::step, 0], matches[::step, 1], c=loop_err_px[::step], s=1, cmap="viridis",
                       vmin=0, vmax=alpha_px)
    ax[0].scatter(matches[::step, 2] + W, matches[::step, 3], c=loop_err_px[::step], s=1, cmap="viridis",
                  vmin=0, vmax=alpha_px)
    rng = np.random.default_rng(0)
    for m in matches[rng.choice(len(matches), min(max_lines, len(matches)), replace=False)] if len(matches) else []:
        ax[0].plot([m[0], m[2] + W], [m[1], m[3]], lw=0.5, color="w", alpha=0.7)
    fig.colorbar(sc, ax=ax[0], label=err_label, shrink=0.8)
    ax[0].set_title(f"{title}  {len(matches)} correspondences (I | J)")
    ax[1].imshow(np.concatenate([Ii, gray(warp_j_into_i(image_j, aflow))], 1))
    ax[1].set_title("I | J warped into I through the correspondences (black: none)")
    for a in ax:
        a.axis("off")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
