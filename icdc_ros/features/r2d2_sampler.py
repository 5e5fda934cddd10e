"""R2D2's own AP sampler (the idea of naver/r2d2's ``NghSampler2``) over a dense flow, and its
reliability loss.

For a batch of pairs with descriptor maps D (of I) and D′ (of J), reliability R, R′, and the absolute
flow F (F(p) = p′, the J position of I pixel p; NaN where no correspondence):

- **Queries**: pixels p of I at least ``border`` px from the crop's edge where F(p) is known and lands on
  a real (not padded) pixel of J. ``sub_q`` > 0: a regular grid of that step; ``sub_q`` < 0:
  (H − 2·border)(W − 2·border) / sub_q² of them at random (naver/r2d2's default −8; drawn among the
  valid pixels, so sparse correspondences still give queries).
- **Positive**: the best-matching descriptor of J within ``pos_d`` px of p′ = round(F(p)) (max-pooled:
  the correspondence may be off by a pixel or two).
- **Hard negatives**: a ring of J pixels between ``neg_d`` and ``ngh`` px from p′.
- **Distractors**: random (``sub_d_neg`` < 0) or grid (> 0) pixels of every J image of the batch, except
  those within ``neg_d`` of p′ in p's own pair.

Positions off J or on its padded border are left out (neither positive nor negative), so crops with a
padded border add nothing to the loss there. The loss is naver/r2d2's
``1 − [AP(p) · R̄(p) + κ (1 − R̄(p))]`` with R̄(p) = ½ (R(p) + R′(positive)), AP the quantised average
precision of ``losses.APLoss``; here it is averaged per pair so that ``ICDCLoss`` can treat intra- and
cross-domain pairs differently (the paper's adaptation).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from icdc_ros.features.losses import APLoss


@dataclass(frozen=True)
class NghSamplerConfig:
    """naver/r2d2's default sampler (``NghSampler2(ngh=7, subq=-8, subd=1, pos_d=3, neg_d=5, border=16,
    subd_neg=-8, maxpool_pos=True)``)."""

    ngh: int = 7                 # outer radius of the hard-negative ring (px)
    sub_q: int = -8              # queries: > 0 grid step, < 0 random at the density of a |sub_q| grid
    sub_d: int = 1               # step of the positive and ring offsets
    pos_d: int = 3               # positives within this radius of p′
    neg_d: int = 5               # ring from this radius to ngh; distractors this close to p′ are left out
    border: int = 16             # queries and distractors this far from the edge (at most a quarter of the crop)
    sub_d_neg: int = -8          # distractors: as sub_q (0 = none)
    maxpool_pos: bool = True     # one positive per query: the best of the pos_d window


@dataclass
class Sampled:
    """The sampler's output for n queries and K candidates each."""

    scores: torch.Tensor         # (n, K) descriptor similarities
    labels: torch.Tensor         # (n, K) bool, True = positive
    valid: torch.Tensor          # (n, K) bool, False = left out of the AP
    reliability: torch.Tensor    # (n,) R̄ = ½ (R(p) + R′(positive))
    batch: torch.Tensor          # (n,) pair index of each query
    xy: torch.Tensor             # (n, 2) query pixels in I (x, y)
    xy_target: torch.Tensor      # (n, 2) p′ = round(F(p)) in J
    xy_positive: torch.Tensor    # (n, 2) the chosen positive in J (p′ without max-pooling)


def _offsets(cfg: NghSamplerConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(P, 2) positive and (R, 2) ring offsets (dx, dy); the centre (0, 0) is the first positive."""
    r = range(-cfg.ngh, cfg.ngh + 1, cfg.sub_d) if cfg.ngh else range(0, 1)
    pos, ring = [(0, 0)], []
    for dy in r:
        for dx in r:
            d2 = dx * dx + dy * dy
            if 0 < d2 <= cfg.pos_d ** 2:
                pos.append((dx, dy))
            elif cfg.neg_d ** 2 <= d2 <= cfg.ngh ** 2:
                ring.append((dx, dy))
    return torch.tensor(pos, dtype=torch.long).view(-1, 2), torch.tensor(ring, dtype=torch.long).view(-1, 2)


def pick_pixels(valid: torch.Tensor, step: int, border: int, generator: torch.Generator | None) -> torch.Tensor:
    """(k, 2) pixels (x, y) of a (H, W) mask, ``border`` px from the edge: every ``step``-th (step > 0) or
    (H − 2b)(W − 2b)/step² at random among the True ones (step < 0)."""
    H, W = valid.shape
    b = max(0, min(border, min(H, W) // 4))
    region = torch.zeros_like(valid)
    if step > 0:
        region[b:H - b:step, b:W - b:step] = True
    else:
        region[b:H - b, b:W - b] = True
    yx = torch.nonzero(valid & region)
    if step < 0:
        n = max(1, (H - 2 * b) * (W - 2 * b) // step ** 2)
        if len(yx) > n:
            yx = yx[torch.randperm(len(yx), generator=generator)[:n].to(yx.device)]
    return yx.flip(1)


class NghSampler(nn.Module):
    """Queries, max-pooled positives, a hard-negative ring and distractors from a dense flow (module docstring)."""

    def __init__(self, cfg: NghSamplerConfig = NghSamplerConfig()):
        super().__init__()
        if not 0 <= cfg.pos_d < cfg.neg_d <= cfg.ngh or cfg.sub_q == 0:
            raise ValueError(f"sampler needs 0 <= pos_d < neg_d <= ngh and sub_q != 0, got {cfg}")
        self.cfg = cfg
        pos, ring = _offsets(cfg)
        self.register_buffer("pos_offsets", pos, persistent=False)
        self.register_buffer("ring_offsets", ring, persistent=False)

    def targets(self, aflow: torch.Tensor, valid_j: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 2, H, W) p′ = round(F) (long) and (B, H, W) bool: F known, on J, on a real pixel of J."""
        B, _, H, W = aflow.shape
        known = torch.isfinite(aflow).all(1)
        t = torch.floor(torch.nan_to_num(aflow, nan=-1.0) + 0.5).long()
        ok = known & (t[:, 0] >= 0) & (t[:, 0] < W) & (t[:, 1] >= 0) & (t[:, 1] < H)
        if valid_j is not None:
            b = torch.arange(B, device=aflow.device).view(B, 1, 1)
            ok &= valid_j[b, t[:, 1].clamp(0, H - 1), t[:, 0].clamp(0, W - 1)]
        return t, ok

    def forward(self, D: torch.Tensor, D_prime: torch.Tensor, R: torch.Tensor, R_prime: torch.Tensor,
                aflow: torch.Tensor, valid_j: torch.Tensor | None = None,
                generator: torch.Generator | None = None) -> Sampled:
        """D, D′ (B, C, H, W) L2-normalised; R, R′ (B, 1, H, W); aflow (B, 2, H, W); valid_j (B, H, W) bool."""
        c = self.cfg
        B, C, H, W = D.shape
        dev = D.device
        t, ok = self.targets(aflow, valid_j)
        real_j = valid_j if valid_j is not None else torch.ones(B, H, W, dtype=torch.bool, device=dev)
        q = [pick_pixels(ok[b], c.sub_q, c.border, generator) for b in range(B)]
        b1 = torch.cat([torch.full((len(x),), b, dtype=torch.long, device=dev) for b, x in enumerate(q)])
        xy = torch.cat(q).to(dev) if q else torch.zeros(0, 2, dtype=torch.long, device=dev)
        x1, y1 = xy[:, 0], xy[:, 1]
        xy2 = t[b1, :, y1, x1]                                                          # (n, 2)
        dq = D[b1, :, y1, x1]                                                           # (n, C)

        def around(offsets):
            p = xy2[:, None, :] + offsets[None]                                          # (n, k, 2)
            on = (p[..., 0] >= 0) & (p[..., 0] < W) & (p[..., 1] >= 0) & (p[..., 1] < H)
            px, py = p[..., 0].clamp(0, W - 1), p[..., 1].clamp(0, H - 1)
            bb = b1[:, None].expand_as(px)
            keep = on & real_j[bb, py, px]
            return torch.einsum("nc,nkc->nk", dq, D_prime[bb, :, py, px]), keep, torch.stack([px, py], -1)

        pscores, pok, ppos = around(self.pos_offsets)
        if c.maxpool_pos:
            pscores, best = pscores.masked_fill(~pok, -2.0).max(1, keepdim=True)      # the centre is always kept
            chosen = ppos[torch.arange(len(best), device=dev), best[:, 0]]
            plabels = pvalid = torch.ones_like(pscores, dtype=torch.bool)
        else:
            chosen, plabels, pvalid = xy2, pok, pok
        nscores, nok, _ = around(self.ring_offsets)
        parts = [(pscores, plabels, pvalid), (nscores, torch.zeros_like(nok), nok)]
        if c.sub_d_neg:
            d = [pick_pixels(real_j[b], c.sub_d_neg, c.border, generator) for b in range(B)]
            b3 = torch.cat([torch.full((len(x),), b, dtype=torch.long, device=dev) for b, x in enumerate(d)])
            xy3 = torch.cat(d).to(dev)
            dscores = dq @ D_prime[b3, :, xy3[:, 1], xy3[:, 0]].t()                     # (n, m)
            far = ((xy3[None] - xy2[:, None]) ** 2).sum(-1) >= c.neg_d ** 2
            dok = far | (b3[None] != b1[:, None])
            parts.append((dscores, torch.zeros_like(dok), dok))
        scores, labels, valid = (torch.cat(z, 1) for z in zip(*parts))
        rel = 0.5 * (R[b1, 0, y1, x1] + R_prime[b1, 0, chosen[:, 1], chosen[:, 0]])
        return Sampled(scores, labels, valid, rel, b1, xy, xy2, chosen)


class SampledReliabilityLoss(nn.Module):
    """naver/r2d2's reliability loss over ``NghSampler`` queries, per pair: (loss (B,), AP (B,), queries (B,))."""

    def __init__(self, sampler: NghSamplerConfig = NghSamplerConfig(), kappa: float = 0.5, nq: int = 20):
        super().__init__()
        self.sampler, self.kappa = NghSampler(sampler), kappa
        self.ap = APLoss(nq, 0.0, 1.0)

    def forward(self, D: torch.Tensor, D_prime: torch.Tensor, R: torch.Tensor, R_prime: torch.Tensor,
                aflow: torch.Tensor, valid_j: torch.Tensor | None = None, detach: torch.Tensor | None = None,
                generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``detach`` (B,) bool: pairs whose reliability gets no gradient (cross-domain pairs in ``ICDCLoss``)."""
        B = D.shape[0]
        s = self.sampler(D, D_prime, R, R_prime, aflow, valid_j, generator)
        ap = self.ap(s.scores, s.labels, s.valid)
        rel = s.reliability
        if detach is not None:
            rel = torch.where(detach.to(rel.device)[s.batch], rel.detach(), rel)
        per_query = 1 - (ap * rel + self.kappa * (1 - rel))
        count = torch.bincount(s.batch, minlength=B)
        denom = count.clamp(min=1).to(per_query.dtype)
        loss = torch.zeros(B, dtype=per_query.dtype, device=D.device).index_add(0, s.batch, per_query) / denom
        mean_ap = torch.zeros(B, dtype=ap.dtype, device=D.device).index_add(0, s.batch, ap.detach()) / denom
        return loss, mean_ap, count
