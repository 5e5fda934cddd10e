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


def _int32(p: int) -> int:
    """The low 32 bits of p as a signed int32 (the hash keeps only low bits, so int32 wrap-around is exact)."""
    p &= 0xFFFFFFFF
    return p - (1 << 32) if p >= 1 << 31 else p


class _CornerGather(torch.autograd.Function):
    """out[l, p] = Σ_c w[c, l, p] · table[idx[c, l, p]] for a table of S rows × F features; the gradient
    goes to the table only (positions are inputs, never learnt). Two-float rows are gathered as one
    8-byte word each, and the backward scatters one feature plane at a time (both faster on CPU than
    row-wise index_select / index_add; bench/RESULTS_hashgrid.md)."""

    @staticmethod
    def forward(ctx, table: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        S, F = table.shape
        flat = idx.reshape(-1)
        if F == 2 and table.dtype == torch.float32:
            emb = table.contiguous().view(-1).view(torch.float64).index_select(0, flat).view(torch.float32)
        else:
            emb = table.index_select(0, flat)
        ctx.save_for_backward(idx, w)
        ctx.S = S
        return emb.reshape(*idx.shape, F).mul_(w[..., None]).sum(0)

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        idx, w = ctx.saved_tensors
        flat = idx.reshape(-1).long()
        grad = torch.zeros(g.shape[-1], ctx.S, dtype=g.dtype, device=g.device)
        for k, gk in enumerate(g.movedim(-1, 0)):
            grad[k].scatter_add_(0, flat, (w * gk[None]).reshape(-1))
        return grad.T, None, None


class HashGrid(nn.Module):
    def __init__(self, levels: int, log2_size: int, features: int, base_res: int, max_res: int):
        super().__init__()
        self.levels, self.size, self.features = levels, 2 ** log2_size, features
        growth = math.exp((math.log(max_res) - math.log(base_res)) / max(levels - 1, 1))
        res = [int(math.floor(base_res * growth ** l)) for l in range(levels)]
        dense = [(r + 1) ** 3 <= self.size for r in res]
        self.n_dense = sum(dense)              # resolutions grow, so the dense levels come first
        self.register_buffer("res", torch.tensor(res, dtype=torch.float32), persistent=False)
        self.register_buffer("dense", torch.tensor(dense), persistent=False)
        self.table = nn.Parameter(torch.empty(levels, self.size, features).uniform_(-1e-4, 1e-4))
        self.register_buffer("primes", torch.tensor([_int32(p) for p in PRIMES], dtype=torch.int32), persistent=False)
        self.register_buffer("offset", torch.arange(levels, dtype=torch.int32) * self.size, persistent=False)
        r1 = torch.tensor(res, dtype=torch.int32) + 1
        self.register_buffer("strides", torch.stack([torch.ones_like(r1), r1, r1 * r1]), persistent=False)  # 3×L

    @property
    def out_dim(self) -> int:
        return self.levels * self.features

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        """u: P×3 in [0, 1] → P×(levels·features). Laid out axis × corner × level × point so that every
        broadcast runs over contiguous level×point planes, in int32 (the table index needs only the low
        log2_size bits; the level offset is xor-ed into the x term, which equals adding it)."""
        if u.requires_grad:
            raise ValueError("HashGrid: positions get no gradient (pass a tensor that does not require grad)")
        P, L, nd = len(u), self.levels, self.n_dense
        x = u.T.contiguous()[:, None, :] * self.res[None, :, None]       # 3×L×P
        x0 = torch.floor(x)
        f = x - x0
        v0 = x0.int()
        v = torch.stack([v0, v0 + 1], 1)                                  # 3×2×L×P (axis, corner bit)
        a = (v * self.primes[:, None, None, None]) & (self.size - 1)
        a[0] ^= self.offset[None, :, None]
        idx = (a[0][:, None, None] ^ a[1][None, :, None]) ^ a[2][None, None, :]   # 2×2×2×L×P
        if nd:
            d = v[:, :, :nd] * self.strides[:, None, :nd, None]
            d[0] += self.offset[None, :nd, None]
            idx[:, :, :, :nd] = (d[0][:, None, None] + d[1][None, :, None]) + d[2][None, None, :]
        wa = torch.stack([1 - f, f], 1)                                   # 3×2×L×P
        w = (wa[0][:, None, None] * wa[1][None, :, None]) * wa[2][None, None, :]
        out = _CornerGather.apply(self.table.reshape(-1, self.features), idx.reshape(8, L, P), w.reshape(8, L, P))
        return out.permute(1, 0, 2).reshape(P, -1)


def sh_deg2(d: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics up to degree 2 (9) of unit directions P×3."""
    x, y, z = d.unbind(-1)
    return torch.stack([torch.full_like(x, 0.28209479), 0.48860251 * y, 0.48860251 * z, 0.48860251 * x,
                        1.09254843 * x * y, 1.09254843 * y * z, 0.31539157 * (3 * z * z - 1),
                        1.09254843 * x * z, 0.54627422 * (x * x - y * y)], -1)


def box_density(x_n: torch.Tensor, half_extent: float, grid: "HashGrid", mlp: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    """(σ, the MLP's other outputs) at normalised positions: the grid spans the outermost box (±half_extent),
    σ = trunc_exp(first output − 1) inside it and 0 outside."""
    u = (x_n / (2 * half_extent) + 0.5).clamp(0, 1 - 1e-6)
    h = mlp(grid(u))
    inside = (x_n.abs() < half_extent).all(-1)
    return trunc_exp(h[:, 0] - 1.0) * inside, h[:, 1:]


class ProposalField(nn.Module):
    """Density only, coarse and cheap (mip-NeRF 360's proposal MLP, nerfacto's hash-grid form): trained to
    bound the main field's weights from above, so that a surface thin enough for an accurate depth is
    still found by the coarse pass that places the fine samples."""

    def __init__(self, cfg: NerfConfig):
        super().__init__()
        self.half_extent = 2.0 ** (cfg.cascades - 1) / 2
        self.grid = HashGrid(cfg.prop_levels, cfg.prop_log2_size, 2, cfg.hash_base_res, cfg.prop_max_res)
        self.mlp = nn.Sequential(nn.Linear(self.grid.out_dim, cfg.prop_hidden), nn.ReLU(), nn.Linear(cfg.prop_hidden, 1))

    def density(self, x_n: torch.Tensor) -> torch.Tensor:
        return box_density(x_n, self.half_extent, self.grid, self.mlp)[0]


class NerfField(nn.Module):
    def __init__(self, cfg: NerfConfig, channels: int = 1):
        super().__init__()
        self.proposal = ProposalField(cfg) if cfg.sampler == "proposal" else None
        self.half_extent = 2.0 ** (cfg.cascades - 1) / 2     # outermost box half-size (normalised units)
        self.grid = HashGrid(cfg.hash_levels, cfg.hash_log2_size, cfg.hash_features, cfg.hash_base_res, cfg.hash_max_res)
        self.density_mlp = nn.Sequential(nn.Linear(self.grid.out_dim, cfg.hidden), nn.ReLU(),
                                         nn.Linear(cfg.hidden, 1 + cfg.geo_features))
        self.color_mlp = nn.Sequential(nn.Linear(cfg.geo_features + 9, cfg.hidden), nn.ReLU(),
                                       nn.Linear(cfg.hidden, channels))
        self.background = nn.Parameter(torch.zeros(channels))   # sky colour (logit) for unabsorbed rays
        self.channels = channels

    def _geo(self, x_n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return box_density(x_n, self.half_extent, self.grid, self.density_mlp)

    def density(self, x_n: torch.Tensor) -> torch.Tensor:
        return self._geo(x_n)[0]

    def forward(self, x_n: torch.Tensor, d_n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(σ P, colour P×C in [0, 1]) at positions x_n with unit view directions d_n."""
        sigma, geo = self._geo(x_n)
        rgb = torch.sigmoid(self.color_mlp(torch.cat([geo, sh_deg2(d_n)], -1)))
        return sigma, rgb
