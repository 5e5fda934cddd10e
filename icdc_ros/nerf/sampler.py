"""Ray sampling and volume rendering along z-depth parameterised rays.

A ray is (o_n, d_n) in normalised coordinates with x_n(t) = o_n + t · d_n and t the z-depth in metres
(d_n = s · R · R_w_c · (x, y, 1)). Intervals [e_i, e_i+1] carry one density σ_i (per normalised unit)
evaluated at their midpoint: α_i = 1 − exp(−σ_i |d_n| Δt_i), T_i = Π_{j<i} (1 − α_j), w_i = T_i α_i.

Samplers (``NerfConfig.sampler``):
- ``proposal`` (default): ``n_candidates`` log-spaced intervals whose densities come from the small
  proposal net (``field.proposal``); ``n_fine`` + 1 edges importance-sampled from its weights, where the
  field is evaluated and rendered. Training pulls the proposal's weights above the field's
  (``interlevel_loss``), as mip-NeRF 360 / nerfacto: the field may then be as thin as the truth, which a
  field that is its own proposal cannot (a 1 cm surface between 0.9 m apart candidates is invisible).
- ``occupancy``: ``n_candidates`` log-spaced proposal intervals, pruned by the cascaded occupancy grid
  (empty cells are skipped: no field evaluation there), densities of the occupied ones from the same
  field without gradient; then ``n_fine`` + 1 interval edges importance-sampled from those weights, where
  the field is evaluated with gradient and rendered (the proposal pass of mip-NeRF 360 with the field
  as its own proposal, and instant-ngp's grid to skip empty space).
- ``naive``: one pass of ``n_naive`` samples uniform in disparity (docs/design.md §7 baseline).

Depth (``depth``): the z-depth where the accumulated opacity first reaches ``opacity_threshold``,
interpolated exactly inside its interval for piecewise-constant density:
t = e_i + ln(T_i / (1 − thr)) / (σ_i |d_n|); NaN when the ray is not absorbed. ``depth_expected`` is
the weighted mean depth Σ w_i t_i / Σ w_i (NaN where Σ w_i < thr), reported for comparison.
``depth_spread`` (rendering only): the depth between the 0.25 and 0.75 crossings, the NeRF's confidence.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from icdc_ros.nerf.config import NerfConfig
from icdc_ros.nerf.field import NerfField


class OccupancyGrid:
    """Cascaded occupancy grid: box k (k < C) has half-size 2^k / 2 and R³ cells; a point uses the
    smallest box that contains it. Cells never seen by a training camera stay empty."""

    def __init__(self, cascades: int, res: int, threshold: float = 0.01, decay: float = 0.95, device="cpu"):
        self.C, self.R, self.threshold, self.decay = cascades, res, threshold, decay
        self.density = torch.full((cascades, res ** 3), 1e3, device=device)
        self.visible = torch.ones(cascades, res ** 3, dtype=torch.bool, device=device)
        self.occ = torch.ones(cascades, res ** 3, dtype=torch.bool, device=device)
        g = torch.stack(torch.meshgrid(*[torch.arange(res, device=device)] * 3, indexing="ij"), -1).reshape(-1, 3)
        self._cells = g.float()  # R³×3 (i, j, k) index order x, y, z

    def half(self, k: int) -> float:
        return 2.0 ** k / 2

    def centers(self, k: int) -> torch.Tensor:
        return ((self._cells + 0.5) / self.R * 2 - 1) * self.half(k)

    def _index(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        m = x.abs().amax(-1).clamp_min(1e-9)
        k = torch.ceil(torch.log2(2 * m)).clamp_min(0)
        inside = k < self.C
        k = k.clamp_max(self.C - 1).long()
        scale = torch.pow(2.0, k.float()) / 2
        ijk = ((x / scale[..., None] + 1) / 2 * self.R).floor().long().clamp(0, self.R - 1)
        flat = (ijk[..., 0] * self.R + ijk[..., 1]) * self.R + ijk[..., 2]
        return k, flat, inside

    def lookup(self, x: torch.Tensor) -> torch.Tensor:
        k, flat, inside = self._index(x)
        return self.occ[k, flat] & inside

    def set_visibility(self, origins_n: torch.Tensor, R_n_c: torch.Tensor, K: torch.Tensor, wh: tuple[int, int],
                       max_depth_n: float) -> None:
        """Cells whose centre projects into some training camera (normalised camera poses) within depth."""
        W, H = wh
        for k in range(self.C):
            X = self.centers(k)
            vis = torch.zeros(len(X), dtype=torch.bool, device=X.device)
            for o, R in zip(origins_n, R_n_c):
                Xc = (X - o) @ R   # camera frame (R columns = camera axes in normalised frame; scaled)
                z = Xc[:, 2]
                u = K[0, 0] * Xc[:, 0] / z.clamp_min(1e-9) + K[0, 2]
                v = K[1, 1] * Xc[:, 1] / z.clamp_min(1e-9) + K[1, 2]
                cell = 2 * self.half(k) / self.R
                pad = cell * K[0, 0] / z.clamp_min(1e-9)   # a cell's footprint in pixels
                vis |= (z > -cell) & (z < max_depth_n) & (u > -0.5 - pad) & (u < W - 0.5 + pad) \
                    & (v > -0.5 - pad) & (v < H - 0.5 + pad)
            self.visible[k] = vis
        self.occ &= self.visible

    @torch.no_grad()
    def update(self, field: NerfField, chunk: int = 1 << 16) -> None:
        """EMA-max update of every cell's density at a jittered point inside it (inner-box cells skipped)."""
        for k in range(self.C):
            X = self.centers(k)
            cell = 2 * self.half(k) / self.R
            X = X + (torch.rand_like(X) - 0.5) * cell
            need = self.visible[k].clone()
            if k > 0:
                need &= X.abs().amax(-1) > self.half(k - 1)
            idx = torch.nonzero(need).squeeze(1)
            sig = torch.zeros(len(X), device=X.device)
            for s in range(0, len(idx), chunk):
                sig[idx[s:s + chunk]] = field.density(X[idx[s:s + chunk]])
            self.density[k] = torch.where(need, torch.maximum(self.density[k] * self.decay, sig), self.density[k])
            self.occ[k] = (1 - torch.exp(-self.density[k] * cell) > self.threshold) & self.visible[k]

    def state(self) -> dict:
        return {"density": self.density.clone(), "visible": self.visible.clone(), "occ": self.occ.clone()}

    def load_state(self, st: dict) -> None:
        self.density, self.visible, self.occ = st["density"].float(), st["visible"].bool(), st["occ"].bool()

    def packed_bits(self) -> torch.Tensor:
        return torch.from_numpy(np.packbits(self.occ.cpu().numpy().reshape(-1)))

    def load_bits(self, bits: torch.Tensor) -> None:
        occ = np.unpackbits(bits.numpy())[: self.C * self.R ** 3].astype(bool).reshape(self.C, -1)
        self.occ = torch.from_numpy(occ).to(self.density.device)
        self.visible = self.occ.clone()


def ray_far(o_n: torch.Tensor, d_n: torch.Tensor, half: float, far_m: float) -> torch.Tensor:
    """z-depth where the ray leaves the outermost box (capped at far_m)."""
    with torch.no_grad():
        d = torch.where(d_n.abs() < 1e-12, torch.full_like(d_n, 1e-12), d_n)
        t = ((torch.sign(d) * half - o_n) / d).amin(-1)
    return t.clamp(max=far_m)


def _sample_pdf(edges: torch.Tensor, w: torch.Tensor, n: int, stratified: bool) -> torch.Tensor:
    """n sorted samples per ray from the piecewise-constant pdf ∝ w over bins [edges_i, edges_i+1]."""
    pdf = w / w.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1).clamp(max=1)
    if stratified:
        u = (torch.arange(n, device=w.device) + torch.rand(len(w), n, device=w.device)) / n
    else:
        u = ((torch.arange(n, device=w.device) + 0.5) / n).expand(len(w), n)
    u = u.contiguous()
    i = torch.searchsorted(cdf.contiguous(), u, right=True).clamp(1, cdf.shape[-1] - 1)
    c0, c1 = cdf.gather(1, i - 1), cdf.gather(1, i)
    e0, e1 = edges.gather(1, i - 1), edges.gather(1, i)
    f = ((u - c0) / (c1 - c0).clamp_min(1e-12)).clamp(0, 1)
    return e0 + f * (e1 - e0)


class Transmittance(NamedTuple):
    """R×K intervals: density per metre of z, interval lengths, transmittance before and after each."""
    sig: torch.Tensor
    dt: torch.Tensor
    T: torch.Tensor
    T_incl: torch.Tensor

    def weights(self) -> torch.Tensor:
        return self.T * (1 - torch.exp(-self.sig * self.dt))

    def crossing(self, edges: torch.Tensor, thr: float) -> torch.Tensor:
        """z-depth where the accumulated opacity first reaches thr (NaN where it never does), exact for a
        piecewise-constant density."""
        crossed = self.T_incl <= 1 - thr
        has = crossed.any(-1)
        i = torch.argmax(crossed.int(), -1, keepdim=True)
        Ti, si = self.T.gather(1, i), self.sig.gather(1, i)
        s = (torch.log(Ti.clamp_min(1e-12) / (1 - thr)) / si.clamp_min(1e-12)).clamp_min(0)
        s = torch.minimum(s, self.dt.gather(1, i))
        return torch.where(has, (edges.gather(1, i) + s).squeeze(1), torch.full_like(has, float("nan"), dtype=edges.dtype))


def transmittance(sigma: torch.Tensor, edges: torch.Tensor, dn: torch.Tensor) -> Transmittance:
    """The transmittance of intervals [edges_i, edges_i+1] with densities sigma (per normalised unit, R×K)."""
    sig, dt = sigma * dn[:, None], edges[:, 1:] - edges[:, :-1]
    T_incl = torch.exp(-torch.cumsum(sig * dt, -1))
    T = torch.cat([torch.ones_like(T_incl[:, :1]), T_incl[:, :-1]], -1)
    return Transmittance(sig, dt, T, T_incl)


def composite(sigma: torch.Tensor, edges: torch.Tensor, dn: torch.Tensor, thr: float):
    """Weights and crossing depth of intervals [edges_i, edges_i+1] with densities sigma (R×K)."""
    tr = transmittance(sigma, edges, dn)
    return tr.weights(), tr.crossing(edges, thr)


def termination_spread(tr: Transmittance, edges: torch.Tensor, lo: float = 0.25, hi: float = 0.75) -> torch.Tensor:
    """Depth between the lo and hi accumulated-opacity crossings of each ray (metres; NaN where the ray
    never reaches hi): ~0 on an opaque surface, large for a semi-transparent smear whose 0.5 crossing
    (the rendered depth) is ill-defined — the NeRF's own confidence in its depth."""
    return tr.crossing(edges, hi) - tr.crossing(edges, lo)


def render_rays(field: NerfField, grid: OccupancyGrid | None, cfg: NerfConfig, o_n: torch.Tensor, d_n: torch.Tensor,
                train: bool = False) -> dict[str, torch.Tensor]:
    """Render R rays; returns depth (crossing), depth_expected, rgb (R×C), acc, weights, edges, mids."""
    R = len(o_n)
    dn = d_n.norm(dim=-1)
    near = torch.full((R,), cfg.near_m, device=o_n.device)
    far = torch.maximum(ray_far(o_n, d_n, field.half_extent, cfg.far_m), near * 1.01)
    if cfg.sampler == "naive":
        n = cfg.n_naive
        u = (torch.arange(n + 1, device=o_n.device) / n).expand(R, n + 1)
        if train:
            u = torch.cat([u[:, :1], (u[:, 1:-1] + (torch.rand(R, n - 1, device=o_n.device) - 0.5) / n), u[:, -1:]], 1)
        edges = 1 / (1 / near[:, None] * (1 - u) + 1 / far[:, None] * u)   # uniform in disparity
    else:
        n = cfg.n_candidates
        u = (torch.arange(n + 1, device=o_n.device) / n).expand(R, n + 1)
        if train:
            u = u + (torch.rand(R, 1, device=o_n.device) - 0.5) / n
            u = u.clamp(0, 1)
        ce = near[:, None] * torch.pow((far / near)[:, None], u)             # log-spaced proposal edges
        cm = 0.5 * (ce[:, 1:] + ce[:, :-1])
    if cfg.sampler == "proposal":
        x = (o_n[:, None] + cm[..., None] * d_n[:, None]).reshape(-1, 3)
        with torch.set_grad_enabled(train and torch.is_grad_enabled()):
            prop_w = transmittance(field.proposal.density(x).reshape(cm.shape), ce, dn).weights()
        edges = _sample_pdf(ce, prop_w.detach() + 1e-5, cfg.n_fine + 1, stratified=train).detach()
        edges, _ = torch.sort(edges, -1)
    elif cfg.sampler == "occupancy":
        with torch.no_grad():
            x = o_n[:, None] + cm[..., None] * d_n[:, None]
            occ = grid.lookup(x) if grid is not None else torch.ones_like(cm, dtype=torch.bool)
            sig = torch.zeros_like(cm)
            if occ.any():
                sig[occ] = field.density(x[occ])
            wc = transmittance(sig, ce, dn).weights()
            pdf = wc + occ * (0.01 / n) + 1e-5
        edges = _sample_pdf(ce, pdf, cfg.n_fine + 1, stratified=train).detach()
        edges, _ = torch.sort(edges, -1)
    mids = 0.5 * (edges[:, 1:] + edges[:, :-1])
    x = o_n[:, None] + mids[..., None] * d_n[:, None]
    dirs = (d_n / dn[:, None])[:, None].expand_as(x)
    sigma, rgb = field(x.reshape(-1, 3), dirs.reshape(-1, 3))
    sigma, rgb = sigma.reshape(mids.shape), rgb.reshape(*mids.shape, -1)
    tr = transmittance(sigma, edges, dn)
    w, depth = tr.weights(), tr.crossing(edges, cfg.opacity_threshold)
    acc = w.sum(-1)
    color = (w[..., None] * rgb).sum(1) + (1 - acc)[:, None] * torch.sigmoid(field.background)[None]
    expected = (w * mids).sum(-1) / acc.clamp_min(1e-9)
    expected = torch.where(acc >= cfg.opacity_threshold, expected, torch.full_like(expected, math.nan))
    out = {"depth": depth, "depth_expected": expected, "rgb": color, "acc": acc, "weights": w, "edges": edges,
           "mids": mids}
    if not train:
        with torch.no_grad():
            out["depth_spread"] = termination_spread(tr, edges)
    if cfg.sampler == "proposal":
        out.update(prop_edges=ce, prop_weights=prop_w)
    return out


@torch.no_grad()
def render_batched(field: NerfField, grid: OccupancyGrid | None, cfg: NerfConfig, o: torch.Tensor, d: torch.Tensor,
                   chunk: int = 8192) -> dict[str, torch.Tensor]:
    """``render_rays`` without gradient in chunks of ``chunk`` rays: depth, depth_expected, depth_spread, rgb, acc."""
    outs = [render_rays(field, grid, cfg, o[s:s + chunk], d[s:s + chunk], train=False) for s in range(0, len(o), chunk)]
    return {k: torch.cat([x[k] for x in outs]) for k in ("depth", "depth_expected", "depth_spread", "rgb", "acc")}


def interlevel_loss(edges: torch.Tensor, w: torch.Tensor, prop_edges: torch.Tensor, prop_w: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's L_prop: each fine interval's weight w_i (no gradient) should not exceed the proposal
    weight over the proposal intervals that overlap it; Σ max(0, w_i − bound_i)² / (w_i + ε), per ray."""
    w = w.detach()
    edges = edges.detach()
    cw = torch.cat([torch.zeros_like(prop_w[:, :1]), torch.cumsum(prop_w, -1)], -1)
    lo = (torch.searchsorted(prop_edges.contiguous(), edges[:, :-1].contiguous(), right=True) - 1).clamp(0, prop_w.shape[1])
    hi = torch.searchsorted(prop_edges.contiguous(), edges[:, 1:].contiguous(), right=False).clamp(0, prop_w.shape[1])
    bound = cw.gather(1, hi) - cw.gather(1, lo)
    return (torch.clamp(w - bound, min=0) ** 2 / (w + 1e-7)).sum(-1).mean()


def distortion_loss(edges: torch.Tensor, w: torch.Tensor, near: float, far: float) -> torch.Tensor:
    """mip-NeRF 360's L_dist over each ray's weights, with the intervals in s = log(t/near) / log(far/near)
    ∈ [0, 1] (scale-free, as the log-spaced proposal): Σ_ij w_i w_j |m_i − m_j| + ⅓ Σ_i w_i² Δs_i, in O(n)
    by prefix sums. It is smallest when each ray's weight sits in one short interval: an opaque surface
    instead of a semi-transparent smear (whose 0.5-opacity crossing lies behind the surface)."""
    s = torch.log(edges.clamp_min(near) / near) / math.log(far / near)
    m = 0.5 * (s[:, 1:] + s[:, :-1])
    ds = s[:, 1:] - s[:, :-1]
    wm = w * m
    cw = torch.cumsum(w, -1) - w        # Σ_{j<i} w_j
    cwm = torch.cumsum(wm, -1) - wm     # Σ_{j<i} w_j m_j
    cross = 2 * (w * (m * cw - cwm)).sum(-1)
    return (cross + (w ** 2 * ds).sum(-1) / 3).mean()
