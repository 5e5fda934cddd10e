"""Vectorised ray casting of a place (torch, CPU or CUDA; no per-pixel Python loops).

Rays: one per pixel centre (integer pixel coordinates, docs/design.md §3) with camera-frame direction
(x', y', 1), so the ray parameter *is* the z-depth. Candidate (ray, primitive) pairs come from
each primitive's projected bounding box (its AABB clipped at the near plane), so the work grows
with the depth complexity, not with rays × primitives; the exact analytic intersections of boxes,
vertical cylinders, spheres and the ground plane z = 0 then give the nearest hit per ray.
Shadow rays (parallel, towards the sun) use the same idea with bounding boxes projected onto the
plane orthogonal to the sun direction.

Shading: procedural albedo from the texture atlas (mip-mapped by the pixel footprint), snow on
upward-facing surfaces, sun (with cast shadows) + hemispherical sky light + headlights +
emissive windows/lamps, sky gradient, then exposure, gamma, optical blur, vignetting and sensor
noise (read + shot noise), quantised to 8 bits.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch

from icdc_ros.data.synth.domains import Domain
from icdc_ros.data.synth.scene import Place
from icdc_ros.geometry.camera import PinholeCamera

BOX, CYL, SPH = 0, 1, 2
GROUND_ID, SKY_ID = -2, -1
NEAR = 0.05
MAX_GROUND_M = 400.0  # the ground plane ends here (z-depth); beyond is sky
_EDGES = torch.tensor([(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)])


class Renderer:
    """Renders one place in one domain (the primitives present in that domain, its lighting)."""

    def __init__(self, place: Place, domain: Domain, extras: tuple[str, ...], device: str | torch.device = "cpu"):
        self.place, self.domain, self.device = place, domain, torch.device(device)
        rows = []
        for gid, p in enumerate(place.prims):
            if p.tag == "crown" and domain.foliage == "bare":
                continue
            if p.tag.startswith("extra:") and p.tag[6:] not in extras:
                continue
            tex = place.crown_tex[domain.foliage][p.variant] if p.tag == "crown" else p.tex
            kind = {"box": BOX, "cyl": CYL, "sph": SPH}[p.kind]
            par = list(p.params) + [0.0] * (6 - len(p.params))
            if kind == BOX:
                lo, hi = par[:3], par[3:]
            elif kind == CYL:
                lo, hi = [par[0] - par[2], par[1] - par[2], par[3]], [par[0] + par[2], par[1] + par[2], par[4]]
            else:
                lo, hi = [par[0] - par[3], par[1] - par[3], par[2] - par[3]], [par[0] + par[3], par[1] + par[3], par[2] + par[3]]
            rows.append((kind, par, lo + hi, tex, p.top_tex if p.top_tex >= 0 else tex, p.emis, gid))
        dev = self.device
        self.kind = torch.tensor([r[0] for r in rows], dtype=torch.long, device=dev)
        self.par = torch.tensor([r[1] for r in rows], dtype=torch.float32, device=dev).reshape(-1, 6)
        aabb = torch.tensor([r[2] for r in rows], dtype=torch.float32, device=dev).reshape(-1, 6)
        self.aabb = aabb
        self.tex = torch.tensor([r[3] for r in rows], dtype=torch.long, device=dev)
        self.top_tex = torch.tensor([r[4] for r in rows], dtype=torch.long, device=dev)
        self.emis = torch.tensor([r[5] for r in rows], dtype=torch.long, device=dev)
        self.gid = torch.tensor([r[6] for r in rows], dtype=torch.long, device=dev)
        ix = torch.tensor([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], device=dev)
        self.corners = torch.where(ix.bool()[None], aabb[:, None, 3:], aabb[:, None, :3])  # P×8×3
        self.atlas = place.atlas.to(dev)
        el, az = np.radians(domain.sun_elevation_deg), np.radians(domain.sun_azimuth_deg)
        self.sun_dir = torch.tensor([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)],
                                    dtype=torch.float32, device=dev)

    # --- intersection -------------------------------------------------------------------------

    def _pair_t(self, o: torch.Tensor, d: torch.Tensor, prim: torch.Tensor) -> torch.Tensor:
        """Ray parameter of the first hit (t > 1e-4) of rays o + t·d with primitives ``prim``
        (one per pair; o, d: pairs×3); +inf where missed."""
        t = torch.full((len(prim),), float("inf"), device=o.device)
        kind, par = self.kind[prim], self.par[prim]
        eps = 1e-4
        m = kind == BOX
        if m.any():
            oo, dd, pp = o[m], d[m], par[m]
            inv = 1.0 / torch.where(dd.abs() < 1e-12, torch.full_like(dd, 1e-12), dd)
            t1, t2 = (pp[:, :3] - oo) * inv, (pp[:, 3:] - oo) * inv
            tn, tf = torch.minimum(t1, t2).amax(1), torch.maximum(t1, t2).amin(1)
            t[m] = torch.where((tn <= tf) & (tn > eps), tn, torch.full_like(tn, float("inf")))
        for k in (CYL, SPH):
            m = kind == k
            if not m.any():
                continue
            oo, dd, pp = o[m], d[m], par[m]
            if k == CYL:
                ox, oy = oo[:, 0] - pp[:, 0], oo[:, 1] - pp[:, 1]
                a = dd[:, 0] ** 2 + dd[:, 1] ** 2
                b = 2 * (dd[:, 0] * ox + dd[:, 1] * oy)
                c = ox ** 2 + oy ** 2 - pp[:, 2] ** 2
            else:
                oc = oo - pp[:, :3]
                a = (dd ** 2).sum(1)
                b = 2 * (dd * oc).sum(1)
                c = (oc ** 2).sum(1) - pp[:, 3] ** 2
            disc = b * b - 4 * a * c
            tt = (-b - torch.sqrt(disc.clamp(min=0))) / (2 * a.clamp(min=1e-12))
            ok = (disc > 0) & (tt > eps)
            if k == CYL:
                z = oo[:, 2] + tt * dd[:, 2]
                ok &= (z >= pp[:, 3]) & (z <= pp[:, 4])
            t[m] = torch.where(ok, tt, torch.full_like(tt, float("inf")))
        return t

    def _screen_rects(self, R: torch.Tensor, o: torch.Tensor, cam: PinholeCamera) -> tuple[torch.Tensor, torch.Tensor]:
        """Per primitive the pixel rectangle (x0, y0, x1, y1) covered by its AABB, and a keep mask."""
        Xc = (self.corners - o) @ R  # P×8×3 camera coordinates
        z = Xc[..., 2]
        a, b = Xc[:, _EDGES[:, 0]], Xc[:, _EDGES[:, 1]]  # edges crossing the near plane
        za, zb = a[..., 2], b[..., 2]
        cross = (za - NEAR) * (zb - NEAR) < 0
        s = ((NEAR - za) / torch.where(cross, zb - za, torch.ones_like(za))).clamp(0, 1)
        xing = a + (b - a) * s[..., None]
        pts = torch.cat([Xc, xing], 1)
        valid = torch.cat([z >= NEAR, cross], 1)
        zz = pts[..., 2].clamp(min=NEAR)
        u = cam.fx * pts[..., 0] / zz + cam.cx
        v = cam.fy * pts[..., 1] / zz + cam.cy
        inf = torch.tensor(float("inf"), device=o.device)
        x0 = torch.where(valid, u, inf).amin(1).floor()
        x1 = torch.where(valid, u, -inf).amax(1).ceil()
        y0 = torch.where(valid, v, inf).amin(1).floor()
        y1 = torch.where(valid, v, -inf).amax(1).ceil()
        keep = valid.any(1) & (x1 >= 0) & (x0 <= cam.width - 1) & (y1 >= 0) & (y0 <= cam.height - 1)
        rect = torch.stack([x0.clamp(0, cam.width - 1), y0.clamp(0, cam.height - 1),
                            x1.clamp(0, cam.width - 1), y1.clamp(0, cam.height - 1)], 1)
        return torch.nan_to_num(rect).long(), keep

    def trace(self, T_w_c: np.ndarray, cam: PinholeCamera) -> tuple[torch.Tensor, ...]:
        """Nearest hits of the pixel rays: (o, d (N×3, z_cam = 1), t (N, = z-depth, inf for sky),
        hit index into this renderer's primitives (N, −1 none/ground) and ground mask (N))."""
        dev = self.device
        R = torch.as_tensor(T_w_c[:3, :3], dtype=torch.float32, device=dev)
        o = torch.as_tensor(T_w_c[:3, 3], dtype=torch.float32, device=dev)
        W, H = cam.width, cam.height
        ys, xs = torch.meshgrid(torch.arange(H, device=dev, dtype=torch.float32),
                                torch.arange(W, device=dev, dtype=torch.float32), indexing="ij")
        dc = torch.stack([(xs - cam.cx) / cam.fx, (ys - cam.cy) / cam.fy, torch.ones_like(xs)], -1).reshape(-1, 3)
        d = dc @ R.T
        N = d.shape[0]
        rect, keep = self._screen_rects(R, o, cam)
        prims = torch.nonzero(keep).squeeze(1)
        rect = rect[prims]
        w, h = rect[:, 2] - rect[:, 0] + 1, rect[:, 3] - rect[:, 1] + 1
        area = w * h
        pair_prim = torch.repeat_interleave(prims, area)
        rep = torch.repeat_interleave(torch.arange(len(prims), device=dev), area)
        start = torch.cumsum(area, 0) - area
        local = torch.arange(int(area.sum()), device=dev) - start[rep]
        pix = (rect[rep, 1] + local // w[rep]) * W + rect[rep, 0] + local % w[rep]
        t_pair = self._pair_t(o.expand(len(pix), 3), d[pix], pair_prim)
        inf = float("inf")
        t = torch.full((N,), inf, device=dev).scatter_reduce(0, pix, t_pair, "amin")
        win = torch.isfinite(t_pair) & (t_pair == t[pix])
        big = torch.iinfo(torch.long).max
        hit = torch.full((N,), big, dtype=torch.long, device=dev).scatter_reduce(0, pix[win], pair_prim[win], "amin")
        hit = torch.where(hit == big, torch.full_like(hit, -1), hit)
        tg = torch.where(d[:, 2] < -1e-9, -o[2] / d[:, 2].clamp(max=-1e-9), torch.full_like(t, inf))
        tg = torch.where(tg < MAX_GROUND_M, tg, torch.full_like(t, inf))  # the ground ends at the horizon
        ground = tg < t
        t = torch.where(ground, tg, t)
        hit = torch.where(ground, torch.full_like(hit, -1), hit)
        return o, d, t, hit, ground

    def _shadow_grid(self, cell_m: float = 2.0) -> None:
        """Bin the primitives' bounding boxes, projected along the sun onto the plane orthogonal to
        it, into a 2D grid: a padded table cell → primitive indices (−1 = empty slot)."""
        s = self.sun_dir
        e1 = torch.linalg.cross(s, torch.tensor([0.0, 0.0, 1.0], device=s.device))
        e1 = e1 / e1.norm()
        self._sun_basis = torch.stack([e1, torch.linalg.cross(s, e1), s], 1)  # world -> (e1, e2, along sun)
        pc = self.corners @ self._sun_basis
        self._slo, self._shi = pc.amin(1), pc.amax(1)
        self._g0 = self._slo[:, :2].amin(0)
        ij0 = ((self._slo[:, :2] - self._g0) / cell_m).floor().long()
        ij1 = ((self._shi[:, :2] - self._g0) / cell_m).floor().long()
        self._gdim = (ij1.amax(0) + 1)
        n = (ij1 - ij0 + 1)
        area = n[:, 0] * n[:, 1]
        prim = torch.repeat_interleave(torch.arange(len(area), device=s.device), area)
        local = torch.arange(int(area.sum()), device=s.device) - (torch.cumsum(area, 0) - area)[prim]
        ci = ij0[prim, 0] + local % n[prim, 0]
        cj = ij0[prim, 1] + local // n[prim, 0]
        cell = cj * self._gdim[0] + ci
        order = torch.argsort(cell * len(area) + prim)  # deterministic order
        cell, prim = cell[order], prim[order]
        ncell = int(self._gdim[0] * self._gdim[1])
        counts = torch.bincount(cell, minlength=ncell)
        start = torch.cumsum(counts, 0) - counts
        slot = torch.arange(len(cell), device=s.device) - start[cell]
        self._gtab = torch.full((ncell, max(1, int(counts.max()))), -1, dtype=torch.long, device=s.device)
        self._gtab[cell, slot] = prim
        self._gcell = cell_m

    def shadowed(self, q: torch.Tensor) -> torch.Tensor:
        """Mask of points q (M×3) that do not see the sun (a primitive on the ray q + t·sun_dir)."""
        if not hasattr(self, "_gtab"):
            self._shadow_grid()
        qp = q @ self._sun_basis
        ij = ((qp[:, :2] - self._g0) / self._gcell).floor().long()
        inside = (ij >= 0).all(1) & (ij < self._gdim).all(1)
        cell = (ij[:, 1] * self._gdim[0] + ij[:, 0]).clamp(0, len(self._gtab) - 1)
        cand = torch.where(inside[:, None], self._gtab[cell], torch.full_like(self._gtab[cell], -1))  # M×K
        pc = cand.clamp(min=0)
        ok = (cand >= 0) & (qp[:, None, 0] >= self._slo[pc, 0]) & (qp[:, None, 0] <= self._shi[pc, 0]) \
            & (qp[:, None, 1] >= self._slo[pc, 1]) & (qp[:, None, 1] <= self._shi[pc, 1]) \
            & (qp[:, None, 2] <= self._shi[pc, 2])
        r, k = torch.nonzero(ok, as_tuple=True)
        out = torch.zeros(len(q), dtype=torch.bool, device=q.device)
        if len(r):
            tt = self._pair_t(q[r], self.sun_dir.expand(len(r), 3), cand[r, k])
            out[r[torch.isfinite(tt)]] = True
        return out

    # --- shading ------------------------------------------------------------------------------

    def _surface(self, o, d, t, hit, ground, fx: float):
        """Normals, albedo, emissive and snow-cover factor at the hits (M = finite hits)."""
        p = o + t[:, None] * d
        n = torch.zeros_like(p)
        u = torch.zeros_like(t)
        v = torch.zeros_like(t)
        tex = torch.full_like(hit, self.place.ground_tex)
        emis = torch.full_like(hit, -1)
        cover = torch.ones_like(t)
        g = ground
        n[g, 2] = 1.0
        u[g] = p[g, 0] - self.place.ground_origin[0]
        v[g] = p[g, 1] - self.place.ground_origin[1]
        k = self.kind[hit.clamp(min=0)]
        par = self.par[hit.clamp(min=0)]
        mb = (~g) & (hit >= 0) & (k == BOX)
        if mb.any():
            pb, db, pp = p[mb], d[mb], par[mb]
            inv = 1.0 / torch.where(db.abs() < 1e-12, torch.full_like(db, 1e-12), db)
            t1, t2 = (pp[:, :3] - o) * inv, (pp[:, 3:] - o) * inv
            ax = torch.minimum(t1, t2).argmax(1)
            sign = -torch.sign(db.gather(1, ax[:, None]).squeeze(1))
            nb = torch.zeros_like(pb)
            nb.scatter_(1, ax[:, None], sign[:, None])
            n[mb] = nb
            xm, ym, zm, xM, yM = pp[:, 0], pp[:, 1], pp[:, 2], pp[:, 3], pp[:, 4]
            # u to the right of a viewer facing the face, v up (top/bottom faces: u = x, v = y)
            uu = torch.where(ax == 0, torch.where(sign > 0, pb[:, 1] - ym, yM - pb[:, 1]),
                             torch.where(ax == 1, torch.where(sign > 0, xM - pb[:, 0], pb[:, 0] - xm), pb[:, 0] - xm))
            vv = torch.where(ax == 2, pb[:, 1] - ym, pb[:, 2] - zm)
            u[mb], v[mb] = uu, vv
            hb = hit[mb]
            tex[mb] = torch.where(ax == 2, self.top_tex[hb], self.tex[hb])
            emis[mb] = torch.where(ax == 2, torch.full_like(hb, -1), self.emis[hb])
        for kk in (CYL, SPH):
            m = (~g) & (hit >= 0) & (k == kk)
            if not m.any():
                continue
            pm, pp = p[m], par[m]
            if kk == CYL:
                nn = torch.stack([pm[:, 0] - pp[:, 0], pm[:, 1] - pp[:, 1], torch.zeros_like(pm[:, 0])], 1) / pp[:, 2:3]
                r = pp[:, 2]
                vv = pm[:, 2] - pp[:, 3]
            else:
                nn = (pm - pp[:, :3]) / pp[:, 3:4]
                r = pp[:, 3]
                vv = (torch.asin(nn[:, 2].clamp(-1, 1)) + np.pi / 2) * r
            n[m] = nn
            u[m] = (torch.atan2(nn[:, 1], nn[:, 0]) + np.pi) * r
            v[m] = vv
            tex[m] = self.tex[hit[m]]
            emis[m] = self.emis[hit[m]]
        dn = d / d.norm(dim=1, keepdim=True)
        cos = (n * dn).sum(1).abs().clamp(min=0.02)
        footprint = t / fx / cos.sqrt()
        albedo = self.atlas.sample(tex, u, v, footprint)
        emitted = torch.zeros_like(t)
        me = emis >= 0
        if me.any():
            emitted[me] = self.atlas.sample(emis[me], u[me], v[me], footprint[me])
        if self.domain.snow > 0:
            cover[g] = self.atlas.sample(tex.new_full((int(g.sum()),), self.place.snow_tex), u[g], v[g], footprint[g])
        return p, n, albedo, emitted, cover, footprint

    def render(self, T_w_c: np.ndarray, cam: PinholeCamera, rng: np.random.Generator,
               supersample: int = 1, vehicle_T_w_c: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(mono8 image H×W, z-depth float32 H×W with NaN for sky, primitive ids int32 H×W:
        index into ``place.prims``, −2 ground, −1 sky). With ``supersample`` = s the image averages
        s×s rays per pixel; depth and ids are always those of the pixel-centre ray. ``vehicle_T_w_c``: the
        pose the headlights hang from (cam0's, for both cameras of a rig; default: the rendering camera's)."""
        dom = self.domain
        o, d, t, hit, ground = self.trace(T_w_c, cam)
        ids = torch.where(ground, torch.full_like(hit, GROUND_ID),
                          torch.where(hit >= 0, self.gid[hit.clamp(min=0)], torch.full_like(hit, SKY_ID)))
        depth = torch.where(torch.isfinite(t), t, torch.full_like(t, float("nan")))
        if supersample > 1:
            scam = cam.scaled(supersample)
            o, d, t, hit, ground = self.trace(T_w_c, scam)
        else:
            scam = cam
        rad = self._radiance(o, d, t, hit, ground, scam, T_w_c if vehicle_T_w_c is None else vehicle_T_w_c)
        img = rad.reshape(scam.height, scam.width).cpu().numpy().astype(np.float32)
        if supersample > 1:
            img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        # camera: exposure, gamma, blur, vignetting, noise
        ys, xs = np.mgrid[0:cam.height, 0:cam.width]
        r2 = ((xs - cam.cx) ** 2 + (ys - cam.cy) ** 2) / (cam.fx ** 2)
        img = img * dom.exposure * (1.0 - 0.35 * r2).astype(np.float32)
        dn = 255.0 * np.clip(img, 0, 1) ** (1.0 / dom.gamma)
        if dom.blur_px > 0:
            dn = cv2.GaussianBlur(dn, (0, 0), dom.blur_px * cam.width / 400.0 + 0.3)
        dn = dn + rng.normal(0, 1, dn.shape) * np.sqrt(dom.read_noise_dn ** 2 + dom.shot_noise ** 2 * dn)
        image = np.clip(np.round(dn), 0, 255).astype(np.uint8)
        H, W = cam.height, cam.width
        return (image, depth.reshape(H, W).cpu().numpy().astype(np.float32),
                ids.reshape(H, W).cpu().numpy().astype(np.int32))

    def _radiance(self, o, d, t, hit, ground, cam: PinholeCamera, vehicle_T_w_c: np.ndarray) -> torch.Tensor:
        dom = self.domain
        rad = torch.empty_like(t)
        sky = ~torch.isfinite(t)
        if sky.any():
            dn = d[sky] / d[sky].norm(dim=1, keepdim=True)
            el = dn[:, 2].clamp(0, 1)
            rad[sky] = dom.sky_zenith + (dom.sky_horizon - dom.sky_zenith) * (1 - el) ** 3
            if dom.sun > 0:  # sun glow
                rad[sky] += 0.6 * dom.sun * torch.clamp((dn @ self.sun_dir - 0.97) / 0.03, 0, 1) ** 2
        m = ~sky
        if not m.any():
            return rad
        p, n, albedo, emitted, cover, fp = self._surface(o, d[m], t[m], hit[m], ground[m], cam.fx)
        if dom.snow > 0:
            nz = n[:, 2]
            noise = self.atlas.sample(torch.full_like(hit[m], self.place.snow_noise_tex), p[:, 0], p[:, 1], fp)
            amount = (dom.snow * cover * ((nz - 0.5) / 0.4).clamp(0, 1) * (0.6 + 0.8 * noise)).clamp(0, 1)
            # slush: uncovered road is wet and dark
            wet = ground[m] & (cover < 0.5)
            albedo = torch.where(wet, albedo * 0.55, albedo)
            albedo = albedo + amount * (0.82 + 0.15 * noise - albedo)
        light = dom.ambient * (0.55 + 0.45 * n[:, 2])
        if dom.sun > 0:
            lam = (n @ self.sun_dir).clamp(min=0)
            if dom.shadows:
                lit = lam > 0
                vis = torch.ones_like(lam)
                if lit.any():
                    vis[lit] = (~self.shadowed(p[lit] + 0.02 * n[lit])).float()
                lam = lam * vis
            light = light + dom.sun * lam
        if dom.headlights > 0:
            lamp = torch.as_tensor(vehicle_T_w_c[:3, 3], dtype=torch.float32, device=p.device) - torch.tensor(
                [0.0, 0.0, 0.85], device=p.device)
            fwd = torch.as_tensor(vehicle_T_w_c[:3, 2], dtype=torch.float32, device=p.device)
            lv = lamp - p
            dist2 = (lv ** 2).sum(1)
            lv = lv / dist2.sqrt()[:, None]
            cone = ((-lv @ fwd - 0.82) / 0.13).clamp(0, 1)
            light = light + dom.headlights * cone * (n * lv).sum(1).clamp(min=0) / dist2.clamp(min=1.0) * 6.0
        out = albedo * light + dom.emissive * emitted
        rad[m] = out
        return rad
