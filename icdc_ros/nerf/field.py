"""Hash-grid radiance field (Instant-NGP style), plain PyTorch (CPU or CUDA).

Positions are normalised scene coordinates (normalize.py); the grid spans the outermost nested box
(×2^(cascades−1), centred on the origin). Levels go geometrically from ``hash_base_res`` to
``hash_max_res`` cells per axis of that box; a level whose (res+1)³ vertices fit the table is indexed
densely, finer ones by the spatial hash of Müller et al. (primes 1, 2654435761, 805459861).
Density σ is per normalised unit length (trunc-exp activation); colour has the image's channels.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from icdc_ros.nerf.config import NerfConfig

PRIMES = (1, 2654435761, 805459861)


class _TruncExp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return torch.exp(x)

    @staticmethod
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        return g * torch.exp(x.clamp(-15, 15))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    return _TruncExp.apply(x)


class HashGrid(nn.Module):
    def __init__(self, levels: int, log2_size: int, features: int, base_res: int, max_res: int):
        super().__init__()
        self.levels, self.size, self.features = levels, 2 ** log2_size, features
        growth = math.exp((math.log(max_res) - math.log(base_res)) / max(levels - 1, 1))
        res = [int(math.floor(base_res * growth ** l)) for l in range(levels)]
        self.register_buffer("res", torch.tensor(res, dtype=torch.float32), persistent=False)
        self.register_buffer("dense", torch.tensor([(r + 1) ** 3 <= self.size for r in res]), persistent=False)
        self.table = nn.Parameter(torch.empty(levels, self.size, features).uniform_(-1e-4, 1e-4))
        self.register_buffer("primes", torch.tensor(PRIMES, dtype=torch.int64), persistent=False)

    @property
    def out_dim(self) -> int:
        return self.levels * self.features

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        """u: P×3 in [0, 1] → P×(levels·features). Corners are combined per axis by broadcasting
        (P×L×2 per axis → P×L×2×2×2), never as a P×L×8×3 tensor."""
        P = len(u)
        x = u[:, None, :] * self.res[None, :, None]                      # P×L×3
        x0 = torch.floor(x)
        f = x - x0
        v = x0.long()[..., None] + torch.arange(2, device=u.device)       # P×L×3×2
        r1 = self.res.long()[None, :, None] + 1
        vx, vy, vz = v[:, :, 0], v[:, :, 1], v[:, :, 2]                    # P×L×2 each
        dense = (vx[..., :, None, None] + (vy * r1)[..., None, :, None] + (vz * r1 * r1)[..., None, None, :])
        h = v * self.primes[None, None, :, None]
        hashed = torch.bitwise_xor(torch.bitwise_xor(h[:, :, 0][..., :, None, None], h[:, :, 1][..., None, :, None]),
                                   h[:, :, 2][..., None, None, :])
        idx = torch.where(self.dense[None, :, None, None, None], dense, hashed) & (self.size - 1)
        idx = idx + (torch.arange(self.levels, device=u.device) * self.size)[None, :, None, None, None]
        wa = torch.stack([1 - f, f], -1)                                  # P×L×3×2
        w = wa[:, :, 0][..., :, None, None] * wa[:, :, 1][..., None, :, None] * wa[:, :, 2][..., None, None, :]
        emb = self.table.reshape(-1, self.features).index_select(0, idx.reshape(-1)).reshape(P, self.levels, 8, -1)
        return (emb * w.reshape(P, self.levels, 8, 1)).sum(2).reshape(P, -1)


def sh_deg2(d: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics up to degree 2 (9) of unit directions P×3."""
    x, y, z = d.unbind(-1)
    return torch.stack([torch.full_like(x, 0.28209479), 0.48860251 * y, 0.48860251 * z, 0.48860251 * x,
                        1.09254843 * x * y, 1.09254843 * y * z, 0.31539157 * (3 * z * z - 1),
                        1.09254843 * x * z, 0.54627422 * (x * x - y * y)], -1)


class NerfField(nn.Module):
    def __init__(self, cfg: NerfConfig, channels: int = 1):
        super().__init__()
        self.half_extent = 2.0 ** (cfg.cascades - 1) / 2     # outermost box half-size (normalised units)
        self.grid = HashGrid(cfg.hash_levels, cfg.hash_log2_size, cfg.hash_features, cfg.hash_base_res, cfg.hash_max_res)
        self.density_mlp = nn.Sequential(nn.Linear(self.grid.out_dim, cfg.hidden), nn.ReLU(),
                                         nn.Linear(cfg.hidden, 1 + cfg.geo_features))
        self.color_mlp = nn.Sequential(nn.Linear(cfg.geo_features + 9, cfg.hidden), nn.ReLU(),
                                       nn.Linear(cfg.hidden, channels))
        self.background = nn.Parameter(torch.zeros(channels))   # sky colour (logit) for unabsorbed rays
        self.channels = channels

    def _geo(self, x_n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u = (x_n / (2 * self.half_extent) + 0.5).clamp(0, 1 - 1e-6)
        h = self.density_mlp(self.grid(u))
        inside = (x_n.abs() < self.half_extent).all(-1)
        sigma = trunc_exp(h[:, 0] - 1.0) * inside
        return sigma, h[:, 1:]

    def density(self, x_n: torch.Tensor) -> torch.Tensor:
        return self._geo(x_n)[0]

    def forward(self, x_n: torch.Tensor, d_n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(σ P, colour P×C in [0, 1]) at positions x_n with unit view directions d_n."""
        sigma, geo = self._geo(x_n)
        rgb = torch.sigmoid(self.color_mlp(torch.cat([geo, sh_deg2(d_n)], -1)))
        return sigma, rgb
