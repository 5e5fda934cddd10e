"""The project's one matcher (docs/design.md §5): mutual nearest neighbours on L2-normalised descriptors.

Batched torch, CPU or CUDA. For unit descriptors the squared distance is ``2 - 2 d0·d1``, so a
similarity matrix S = D0ᵀ D1 gives everything: nearest neighbour = argmax S, Lowe's ratio test on
distances ``dist1 <= ratio * dist2``, a distance threshold ``dist <= max_distance``. Returns hloc's
``matches0`` (index into image 1, −1 = unmatched) and ``matching_scores0`` (the similarity).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def mutual_nn_match(desc0: torch.Tensor, desc1: torch.Tensor, ratio: float | None = None,
                    max_distance: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """desc0 (B,D,N0) or (D,N0), desc1 (B,D,N1) or (D,N1) -> matches0 (B,N0) long, scores0 (B,N0) float.

    Descriptors are L2-normalised here (no-op for R2D2's). Batches pad with zero columns are safe:
    a zero descriptor has similarity 0 to everything and will not pass a threshold ≤ √2.
    """
    single = desc0.dim() == 2
    if single:
        desc0, desc1 = desc0[None], desc1[None]
    B, _, n0 = desc0.shape
    n1 = desc1.shape[-1]
    if n0 == 0 or n1 == 0:
        out = torch.full((B, n0), -1, dtype=torch.long, device=desc0.device)
        res = (out, torch.zeros((B, n0), device=desc0.device))
        return (res[0][0], res[1][0]) if single else res
    d0, d1 = F.normalize(desc0.float(), dim=1), F.normalize(desc1.float(), dim=1)
    sim = torch.einsum("bdn,bdm->bnm", d0, d1)
    k = 2 if ratio is not None and n1 > 1 else 1
    top0, nn0 = sim.topk(k, dim=2)  # best (and second best) in image 1 for each point of image 0
    best = top0[..., 0]
    # mutual check: point i of image 0 is its nearest neighbour's best too, i.e. it attains that column's
    # maximum (a max over dim 1 is much faster than an argmax over it on the CPU, bench/RESULTS_matching.md); should two rows tie
    # there, the lower index keeps the match, so matches stay one-to-one
    keep = best >= torch.gather(sim.amax(dim=1), 1, nn0[..., 0])
    ids0 = torch.arange(n0, device=sim.device)[None].expand(B, -1)
    first = torch.full((B, n1), n0, dtype=torch.long, device=sim.device)
    first.scatter_reduce_(1, nn0[..., 0], torch.where(keep, ids0, torch.full_like(ids0, n0)), reduce="amin")
    keep &= torch.gather(first, 1, nn0[..., 0]) == ids0
    dist = (2 - 2 * best).clamp_min(0).sqrt()
    if max_distance is not None:
        keep &= dist <= max_distance
    if k == 2:
        dist2 = (2 - 2 * top0[..., 1]).clamp_min(0).sqrt()
        keep &= dist <= ratio * dist2
    matches0 = torch.where(keep, nn0[..., 0], torch.full_like(nn0[..., 0], -1))
    scores0 = torch.where(keep, best, torch.zeros_like(best))
    return (matches0[0], scores0[0]) if single else (matches0, scores0)


def match_numpy(desc0: np.ndarray, desc1: np.ndarray, device: str | None = None, **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """hloc-layout descriptors (D×N0, D×N1) -> matches0 (N0, int32, −1 unmatched), scores0 (N0, float32)."""
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    m, s = mutual_nn_match(torch.as_tensor(np.asarray(desc0, np.float32), device=device),
                           torch.as_tensor(np.asarray(desc1, np.float32), device=device), **kwargs)
    return m.cpu().numpy().astype(np.int32), s.cpu().numpy().astype(np.float32)
