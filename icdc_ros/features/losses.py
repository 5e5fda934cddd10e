"""R2D2's losses and iCDC's adapted total loss (paper appendix; docs/design.md §6).

Symbols: images I, I′ with descriptor maps D, D′, reliability R, R′, repeatability S, S′; a pair's
correspondences p_k ↔ p′_k, k = 1…N (pixels, centres at integer coordinates, docs/design.md §3).

    L_peaky = 1 − mean_{windows}( max_{N×N} S − mean_{N×N} S )                   (R2D2, N = 16)
    L_cosim = 1 − cos( S[p₁…p_N], S′[p′₁…p′_N] )            (appendix: per point, not per patch)
    L_rep   = L_peaky + L_cosim
    L_AP,R  = 1 − [ AP(p) · R(p) + κ · (1 − R(p)) ]    (κ = 0.5, naver/r2d2's default), averaged
              over query points p; AP is the differentiable quantised AP of D(p) against D′ at p′ (the
              positive) and at negatives: query-image points at least ``neg_dist_px`` from p′
    L       = 1[D = D′] · L_rep + L_rel                     (iCDC's adapted loss)

For a cross-domain pair (D ≠ D′) there are no repeatability terms and no gradient through the
reliability output (R enters L_AP,R detached, so only the descriptors learn from it). Two switches
give the main text's reading instead: ``cross_peaky`` keeps the peakiness term on cross pairs,
``cross_reliability_grad`` lets the reliability learn from them.

Two samplers give L_AP,R its query points and negatives: ``ReliabilityLoss`` below (our own: up to
``n_queries`` of the pair's correspondences, one positive, the other queries' p′ and random points of I′
as negatives), or naver/r2d2's (``r2d2_sampler.SampledReliabilityLoss``: a grid of queries where the
dense flow is valid, max-pooled positives, a hard-negative ring, distractors), passed to ``ICDCLoss``
as ``dense_rel``. Either way the same formula, and the same intra/cross treatment above.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


def sample_at(fmap: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of a (C, H, W) map at N×2 pixel coordinates (x, y), centres at integers → (N, C)."""
    C, H, W = fmap.shape
    grid = torch.stack([xy[:, 0] * (2 / max(W - 1, 1)) - 1, xy[:, 1] * (2 / max(H - 1, 1)) - 1], -1)
    return F.grid_sample(fmap[None], grid.view(1, 1, -1, 2).to(fmap.dtype), mode="bilinear",
                         align_corners=True)[0, :, 0].t()


class PeakyLoss(nn.Module):
    """L_peaky = 1 − mean(maxpool_{N+1}(S̃) − avgpool_{N+1}(S̃)), S̃ = 3×3 average of S (R2D2). Per image (B,)."""

    def __init__(self, N: int = 16):
        super().__init__()
        self.N = N

    def forward(self, S: torch.Tensor) -> torch.Tensor:
        S = F.avg_pool2d(S, 3, stride=1, padding=1)
        k, p = self.N + 1, self.N // 2
        peak = F.max_pool2d(S, k, stride=1, padding=p) - F.avg_pool2d(S, k, stride=1, padding=p)
        return 1 - peak.flatten(1).mean(1)


class CosimLoss(nn.Module):
    """L_cosim = 1 − cos(S[p₁…p_N], S′[p′₁…p′_N]) for one pair: S, S′ (1, H, W), matches N×4."""

    def forward(self, S: torch.Tensor, S_prime: torch.Tensor, matches: torch.Tensor) -> torch.Tensor:
        s = sample_at(S, matches[:, :2])[:, 0]
        s_prime = sample_at(S_prime, matches[:, 2:])[:, 0]
        return 1 - F.cosine_similarity(s, s_prime, dim=0, eps=1e-8)


class APLoss(nn.Module):
    """Differentiable quantised average precision (Revaud et al., ICCV 2019), as R2D2's ``APLoss``.

    Scores in [min, max] are soft-assigned to ``nq`` bins with triangular kernels (the top and bottom
    bins extend to ±∞); precision and recall per bin give AP = Σ_b prec_b · Δrec_b per query row.
    """

    def __init__(self, nq: int = 20, min: float = 0.0, max: float = 1.0):
        super().__init__()
        self.nq = nq
        self.register_buffer("centres", torch.linspace(max, min, nq), persistent=False)  # descending
        self.delta = (max - min) / (nq - 1)

    def forward(self, scores: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """scores, labels, valid: (n, M) → AP (n,). ``valid`` False excludes an entry (neither + nor −)."""
        c = self.centres.to(scores.dtype)
        q = (1 - (scores[:, None, :] - c[None, :, None]).abs() / self.delta).clamp(min=0)  # (n, nq, M)
        q = torch.cat([torch.where(scores[:, None, :] > c[0], 1.0, q[:, :1]), q[:, 1:-1],
                       torch.where(scores[:, None, :] < c[-1], 1.0, q[:, -1:])], 1)
        if valid is not None:
            q = q * valid[:, None, :].to(q.dtype)
        nbs = q.sum(-1)                                   # soft count per bin
        rec = (q * labels[:, None, :].to(q.dtype)).sum(-1)  # soft positives per bin
        prec = rec.cumsum(-1) / (1e-16 + nbs.cumsum(-1))
        rec = rec / rec.sum(-1, keepdim=True).clamp(min=1e-16)
        return (prec * rec).sum(-1)


class ReliabilityLoss(nn.Module):
    """L_AP,R = 1 − [AP·R + κ(1 − R)] at query points p of I, against D′ (one pair).

    Queries: up to ``n_queries`` of the correspondences. Per query p_k: the positive is D′(p′_k); the
    negatives are D′ at the other queries' p′_l and at ``n_random`` uniform points of I′, each kept
    only if at least ``neg_dist_px`` from p′_k. R(p) = ½(R(p_k) + R′(p′_k)) as naver/r2d2's sampler.
    """

    def __init__(self, kappa: float = 0.5, nq: int = 20, n_queries: int = 128, n_random: int = 256,
                 neg_dist_px: float = 5.0):
        super().__init__()
        self.kappa, self.n_queries, self.n_random, self.neg_dist_px = kappa, n_queries, n_random, neg_dist_px
        self.ap = APLoss(nq, 0.0, 1.0)

    def forward(self, D: torch.Tensor, D_prime: torch.Tensor, R: torch.Tensor, R_prime: torch.Tensor,
                matches: torch.Tensor, generator: torch.Generator | None = None,
                detach_reliability: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(loss, mean AP) for one pair: D, D′ (C, H, W) L2-normalised, R, R′ (1, H, W), matches N×4."""
        dev = D.device
        if len(matches) > self.n_queries:
            matches = matches[torch.randperm(len(matches), generator=generator)[: self.n_queries].to(dev)]
        p, p_prime = matches[:, :2], matches[:, 2:]
        H, W = D_prime.shape[-2:]
        rand = torch.rand(self.n_random, 2, generator=generator).to(dev) * torch.tensor([W - 1, H - 1], device=dev)
        negatives = torch.cat([p_prime, rand])                                          # (M, 2)
        d = F.normalize(sample_at(D, p), dim=1)                                         # (n, C)
        d_pos = F.normalize(sample_at(D_prime, p_prime), dim=1)                         # (n, C)
        d_neg = F.normalize(sample_at(D_prime, negatives), dim=1)                       # (M, C)
        scores = torch.cat([(d * d_pos).sum(1, keepdim=True), d @ d_neg.t()], 1)       # (n, 1 + M)
        far = torch.cdist(p_prime, negatives) >= self.neg_dist_px
        valid = torch.cat([torch.ones_like(far[:, :1]), far], 1)
        labels = torch.zeros_like(valid)
        labels[:, 0] = True
        ap = self.ap(scores, labels, valid)
        rel = 0.5 * (sample_at(R, p)[:, 0] + sample_at(R_prime, p_prime)[:, 0])
        if detach_reliability:
            rel = rel.detach()
        return (1 - (ap * rel + self.kappa * (1 - rel))).mean(), ap.detach().mean()


@dataclass(frozen=True)
class R2D2LossConfig:
    """Weights and sampler settings; the numbers are naver/r2d2's defaults (docs/design.md §6), except our sampler."""

    N: int = 16                        # peakiness window (R2D2 N = 16)
    kappa: float = 0.5                 # AP threshold κ
    nq: int = 20                       # AP quantisation bins
    n_queries: int = 128               # query points per pair for L_AP,R
    n_random: int = 256                # random negatives per pair
    neg_dist_px: float = 5.0           # negatives at least this far from p′ (naver/r2d2's neg_d = 5)
    w_peaky: float = 1.0
    w_cosim: float = 1.0
    w_rel: float = 1.0
    cross_peaky: bool = False          # keep L_peaky on cross-domain pairs (main-text reading)
    cross_reliability_grad: bool = False  # let R learn from cross-domain pairs (main-text reading)


class ICDCLoss(nn.Module):
    """L = 1[D = D′]·(L_peaky + L_cosim) + L_AP,R over a batch (mean over pairs); see module docstring.

    ``dense_rel`` (an ``r2d2_sampler.SampledReliabilityLoss``): L_AP,R from naver/r2d2's sampler over the
    pairs' dense flows (``forward``'s ``flows`` / ``valid_j``) instead of ``ReliabilityLoss``."""

    def __init__(self, cfg: R2D2LossConfig = R2D2LossConfig(), dense_rel: nn.Module | None = None):
        super().__init__()
        self.cfg = cfg
        self.peaky, self.cosim = PeakyLoss(cfg.N), CosimLoss()
        self.rel = ReliabilityLoss(cfg.kappa, cfg.nq, cfg.n_queries, cfg.n_random, cfg.neg_dist_px)
        self.dense_rel = dense_rel

    def forward(self, out_i: dict, out_j: dict, matches: list[torch.Tensor], intra: list[bool],
                generator: torch.Generator | None = None, flows: torch.Tensor | None = None,
                valid_j: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        """``flows`` (B, 2, H, W) and ``valid_j`` (B, H, W): only with ``dense_rel`` (which needs them)."""
        c = self.cfg
        peaky = 0.5 * (self.peaky(out_i["repeatability"]) + self.peaky(out_j["repeatability"]))  # (B,)
        total, parts = [], dict(peaky=0.0, cosim=0.0, rel=0.0, ap=0.0)
        dense = None
        if self.dense_rel is not None:
            if flows is None:
                raise ValueError("ICDCLoss with the r2d2 sampler needs the pairs' dense flows")
            detach = torch.tensor([not same and not c.cross_reliability_grad for same in intra])
            dense = self.dense_rel(out_i["descriptors"], out_j["descriptors"], out_i["reliability"],
                                   out_j["reliability"], flows, valid_j, detach, generator)
            parts["queries"] = float(dense[2].float().mean())
        # one unbind per map (not B selects: each select's backward would allocate a full-size gradient)
        D, R, S = (out_i[k].unbind(0) for k in ("descriptors", "reliability", "repeatability"))
        D_p, R_p, S_p = (out_j[k].unbind(0) for k in ("descriptors", "reliability", "repeatability"))
        for b, (m, same) in enumerate(zip(matches, intra)):
            if dense is not None:
                rel, ap = dense[0][b], dense[1][b]
            else:
                rel, ap = self.rel(D[b], D_p[b], R[b], R_p[b], m, generator,
                                   detach_reliability=not same and not c.cross_reliability_grad)
            loss = c.w_rel * rel
            if same or c.cross_peaky:
                loss = loss + c.w_peaky * peaky[b]
            if same:
                cos = self.cosim(S[b], S_p[b], m)
                loss = loss + c.w_cosim * cos
                parts["cosim"] += cos.item() / len(matches)
            total.append(loss)
            parts["peaky"] += peaky[b].item() / len(matches)
            parts["rel"] += rel.item() / len(matches)
            parts["ap"] += ap.item() / len(matches)
        return torch.stack(total).mean(), parts
