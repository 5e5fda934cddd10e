"""Street-like places built from analytic primitives (world frame: metres, z up, ground z = 0).

A place is a road network of axis-aligned street segments with a driving route along them
(``straight`` street with a cross street, ``corner``: an L-turn at a crossroads, ``loop``: laps
around a block), façades on both sides (axis-aligned boxes with procedural façade textures),
parked cars, street lights, signs, bins, trees (trunk cylinders + crown spheres) and bushes.
Primitives tagged ``crown`` exist only in domains with foliage; ``extra:<name>`` primitives (a
construction barrier, a van) only in the trajectories that list ``<name>`` — the geometric
changes between domains.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from icdc_ros.data.synth import textures as tx

FACADE_RES_M = 0.03
GROUND_RES_M = 0.05
PROP_RES_M = 0.02


@dataclass
class Prim:
    """One primitive. kind 'box': (xmin, ymin, zmin, xmax, ymax, zmax); 'cyl' (vertical, no caps):
    (cx, cy, r, zmin, zmax); 'sph': (cx, cy, cz, r). ``tex``: side texture, ``top_tex``: texture of
    upward faces (boxes), ``emis``: emissive texture (−1 none), ``tag``: 'static' | 'crown' |
    'extra:<name>'; ``variant`` picks the crown texture of the domain's foliage."""
    kind: str
    params: tuple[float, ...]
    tex: int
    top_tex: int = -1
    emis: int = -1
    tag: str = "static"
    variant: int = 0


@dataclass
class Segment:
    """Axis-aligned street centre line from (x0, y0) to (x1, y1), half width ``hw``, sidewalk ``sw``."""
    x0: float
    y0: float
    x1: float
    y1: float
    hw: float
    sw: float

    @property
    def axis(self) -> int:
        return 0 if abs(self.y1 - self.y0) < 1e-9 else 1

    def rect(self, extra: float = 0.0) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the road (+ ``extra`` metres on every side)."""
        h = self.hw + extra
        return (min(self.x0, self.x1) - h, min(self.y0, self.y1) - h, max(self.x0, self.x1) + h, max(self.y0, self.y1) + h)

    def local(self, x, y):
        """(along, across) coordinates; across > 0 on the left of the direction of travel."""
        if self.axis == 0:
            d = np.sign(self.x1 - self.x0) or 1.0
            return (x - self.x0) * d, (y - self.y0) * d
        d = np.sign(self.y1 - self.y0) or 1.0
        return (y - self.y0) * d, -(x - self.x0) * d

    def world(self, s: float, c: float) -> tuple[float, float]:
        if self.axis == 0:
            d = np.sign(self.x1 - self.x0) or 1.0
            return self.x0 + s * d, self.y0 + c * d
        d = np.sign(self.y1 - self.y0) or 1.0
        return self.x0 - c * d, self.y0 + s * d

    @property
    def length(self) -> float:
        return abs(self.x1 - self.x0) + abs(self.y1 - self.y0)


@dataclass
class Place:
    """A place: streets, a closed or open driving route (road centre line, dense polyline), primitives,
    textures, and the ground texture's placement."""
    name: str
    layout: str
    segments: list[Segment]
    route: np.ndarray  # M×2 road centre line, ~0.25 m spacing
    route_closed: bool
    prims: list[Prim]
    atlas: tx.TextureAtlas
    ground_origin: tuple[float, float]  # world (x, y) of the ground texture's lower-left corner
    ground_tex: int
    snow_tex: int  # snow-cover factor of the ground (tyre tracks, cleared road)
    snow_noise_tex: int
    crown_tex: dict[str, list[int]] = field(default_factory=dict)  # foliage -> variant textures
    extras: dict[str, str] = field(default_factory=dict)  # extra object -> description
    lane_m: float = -1.6  # lane centre relative to the road centre (negative: right-hand traffic)


def _overlap(a: tuple, b: tuple) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _round_corners(pts: np.ndarray, radius: float, closed: bool, step: float = 0.25) -> np.ndarray:
    """Dense polyline through axis-aligned corner points with circular fillets of ``radius``."""
    n = len(pts)
    out: list[np.ndarray] = []
    for i in range(n):
        p = pts[i]
        if not closed and i in (0, n - 1):
            out.append(p[None])
            continue
        a, b = pts[(i - 1) % n], pts[(i + 1) % n]
        da, db = (p - a) / np.linalg.norm(p - a), (b - p) / np.linalg.norm(b - p)
        p0, p1 = p - da * radius, p + db * radius
        centre = p0 + np.array([-da[1], da[0]]) * radius * np.sign(da[0] * db[1] - da[1] * db[0])
        a0, a1 = np.arctan2(*(p0 - centre)[::-1]), np.arctan2(*(p1 - centre)[::-1])
        da_ = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
        t = np.linspace(0, 1, max(4, int(abs(da_) * radius / step)))
        out.append(centre + radius * np.stack([np.cos(a0 + da_ * t), np.sin(a0 + da_ * t)], -1))
    if closed:
        out.append(out[0][:1])
    # densify straight parts
    poly = np.concatenate(out)
    dense = [poly[:1]]
    for a, b in zip(poly[:-1], poly[1:]):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        dense.append(a + (b - a) * (np.arange(1, k + 1) / k)[:, None])
    return np.concatenate(dense)


def layout_streets(layout: str, length_m: float) -> tuple[list[Segment], np.ndarray, bool]:
    """Street segments and route corner points for a layout sized for ``length_m`` of driving."""
    if layout == "straight":
        L = length_m + 25
        xc = 0.45 * L
        segs = [Segment(-30, 0, L + 30, 0, 5.0, 4.0), Segment(xc, -70, xc, 70, 4.5, 3.5)]
        return segs, _round_corners(np.array([[0.0, 0.0], [L, 0.0]]), 0, False), False
    if layout == "corner":
        a, b = 0.5 * length_m + 12, 0.5 * length_m + 15
        segs = [Segment(-30, 0, a + 40, 0, 5.0, 4.0), Segment(a, -45, a, b + 30, 5.0, 4.0)]
        return segs, _round_corners(np.array([[0.0, 0.0], [a, 0.0], [a, b]]), 10.0, False), False
    if layout == "loop":
        # perimeter ≈ 0.55 · length (the generator passes 1.2 × drive + 10 m) so that every drive laps the block
        # more than once: perimeter = 2 (A + B) − (8 − 2π) r with B = 0.75 A and r = 7
        A = max(24.0, (0.55 * length_m + 12.0) / 3.5)
        B = 0.75 * A
        segs = [Segment(-35, 0, A + 35, 0, 4.0, 3.0), Segment(A, -35, A, B + 35, 4.0, 3.0),
                Segment(A + 35, B, -35, B, 4.0, 3.0), Segment(0, B + 35, 0, -35, 4.0, 3.0)]
        corners = np.array([[0.0, 0.0], [A, 0.0], [A, B], [0.0, B]])
        return segs, _round_corners(corners, 7.0, True), True
    raise ValueError(f"unknown layout {layout!r}")


class _Builder:
    def __init__(self, rng: np.random.Generator, segs: list[Segment]) -> None:
        self.rng, self.segs = rng, segs
        self.atlas = tx.AtlasBuilder()
        self.prims: list[Prim] = []
        self.footprints: list[tuple] = []  # occupied xy rectangles (buildings, cars, props)
        self.roads = [s.rect() for s in segs]
        self.walks = [s.rect(s.sw) for s in segs]

    def free(self, rect: tuple, roads: bool = True, walks: bool = False) -> bool:
        if roads and any(_overlap(rect, r) for r in self.roads):
            return False
        if walks and any(_overlap(rect, r) for r in self.walks):
            return False
        return not any(_overlap(rect, f) for f in self.footprints)

    def box(self, rect: tuple, z0: float, z1: float, tex: int, top_tex: int = -1, emis: int = -1,
            tag: str = "static", occupy: bool = True) -> None:
        self.prims.append(Prim("box", (rect[0], rect[1], z0, rect[2], rect[3], z1), tex, top_tex, emis, tag))
        if occupy:
            self.footprints.append(rect)


def _side_rect(seg: Segment, s0: float, s1: float, c0: float, c1: float) -> tuple:
    (xa, ya), (xb, yb) = seg.world(s0, c0), seg.world(s1, c1)
    return (min(xa, xb), min(ya, yb), max(xa, xb), max(ya, yb))


def _buildings(b: _Builder, roof_tex: int) -> None:
    rng = b.rng
    for seg in b.segs:
        for side in (1, -1):
            s = -rng.uniform(0, 6)
            front = seg.hw + seg.sw
            while s < seg.length:
                w = rng.uniform(7, 22)
                gap = rng.uniform(0.0, 1.0) if rng.random() < 0.7 else rng.uniform(2, 6)
                h = float(rng.choice([rng.uniform(6, 11), rng.uniform(10, 20)]))
                for depth in (rng.uniform(9, 16), 7.0, 5.0, 3.5):
                    rect = _side_rect(seg, s, s + w, side * front, side * (front + depth))
                    if b.free(rect, walks=True):
                        alb, emis = tx.facade(rng, max(rect[2] - rect[0], rect[3] - rect[1]), h, FACADE_RES_M)
                        b.box(rect, 0.0, h, b.atlas.add(alb, FACADE_RES_M), roof_tex, b.atlas.add(emis, FACADE_RES_M))
                        break
                s += w + gap


def _street_props(b: _Builder, tex: dict[str, list[int]], route: np.ndarray, lane_m: float) -> None:
    rng = b.rng
    path = _lane_path(route, lane_m)

    for seg in b.segs:
        for side in (1, -1):
            # parked cars in the parking strip
            s = rng.uniform(-5, 5)
            while s < seg.length:
                L = rng.uniform(3.9, 4.9)
                if rng.random() < 0.7:
                    c_in, c_out = side * (seg.hw - 1.95), side * (seg.hw - 0.15)
                    rect = _side_rect(seg, s, s + L, c_in, c_out)
                    own = [r for r in b.roads if r != seg.rect()]
                    if not any(_overlap(rect, r) for r in own) and b.free(rect, roads=False) and _clear_of_path(rect, path):
                        body, cabin, roof = (rng.choice(tex["car_body"]), rng.choice(tex["car_cabin"]),
                                             rng.choice(tex["car_roof"]))
                        b.box(rect, 0.0, rng.uniform(0.9, 1.05), int(body), int(roof))
                        ci = _side_rect(seg, s + 0.3 * L, s + 0.85 * L, c_in + side * 0.15, c_out - side * 0.15)
                        b.box(ci, 0.9, rng.uniform(1.4, 1.55), int(cabin), int(roof), occupy=False)
                s += L + rng.uniform(0.8, 9.0)
            # street lights, signs, bins
            s = rng.uniform(0, 15)
            while s < seg.length:
                x, y = seg.world(s, side * (seg.hw + 0.5))
                rect = (x - 0.3, y - 0.3, x + 0.3, y + 0.3)
                if b.free(rect):
                    kind = rng.choice(["light", "light", "sign"])
                    if kind == "light":
                        h = rng.uniform(5.5, 7.5)
                        b.prims.append(Prim("cyl", (x, y, 0.09, 0.0, h), int(rng.choice(tex["pole"]))))
                        lx, ly = seg.world(s, side * (seg.hw - 0.6))
                        b.prims.append(Prim("sph", (lx, ly, h, 0.3), tex["lamp"][0], emis=tex["lamp_emis"][0]))
                        ax = (min(x, lx) - 0.05, min(y, ly) - 0.05, max(x, lx) + 0.05, max(y, ly) + 0.05)
                        b.box(ax, h - 0.08, h + 0.02, tex["metal"][0], occupy=False)
                    else:
                        h = rng.uniform(2.3, 2.8)
                        b.prims.append(Prim("cyl", (x, y, 0.05, 0.0, h), int(rng.choice(tex["pole"]))))
                        plate = _side_rect(seg, s - 0.03, s + 0.03, side * (seg.hw + 0.2), side * (seg.hw + 0.85))
                        b.box(plate, h - 0.05, h + rng.uniform(0.5, 0.8), int(rng.choice(tex["sign"])), occupy=False)
                    b.footprints.append(rect)
                s += rng.uniform(14, 26)
            s = rng.uniform(0, 10)
            while s < seg.length:  # trees with crowns, bushes and bins
                x, y = seg.world(s, side * (seg.hw + 2.0))
                rect = (x - 0.5, y - 0.5, x + 0.5, y + 0.5)
                r = rng.random()
                if b.free(rect):
                    if r < 0.6:
                        h, R = rng.uniform(2.4, 3.6), rng.uniform(1.4, 2.3)
                        b.prims.append(Prim("cyl", (x, y, rng.uniform(0.12, 0.22), 0.0, h + 0.8 * R), tex["bark"][0]))
                        v = int(rng.integers(0, 3))
                        b.prims.append(Prim("sph", (x, y, h + 0.6 * R, R), -1, tag="crown", variant=v))
                        for _ in range(int(rng.integers(0, 3))):
                            dx, dy = rng.uniform(-0.7, 0.7, 2) * R
                            b.prims.append(Prim("sph", (x + dx, y + dy, h + rng.uniform(0.7, 1.3) * R, 0.65 * R), -1,
                                                tag="crown", variant=v))
                    elif r < 0.8:
                        bx, by = seg.world(s, side * (seg.hw + seg.sw - 0.7))
                        for k in range(int(rng.integers(1, 4))):
                            ox, oy = seg.world(s + 1.1 * k, 0.0)
                            bx_, by_ = bx + (ox - seg.world(s, 0.0)[0]), by + (oy - seg.world(s, 0.0)[1])
                            b.prims.append(Prim("sph", (bx_, by_, 0.1, rng.uniform(0.55, 0.85)), tex["bush"][0]))
                    else:
                        b.box(rect if rng.random() < 0.5 else (x - 0.35, y - 0.35, x + 0.35, y + 0.35), 0.0,
                              rng.uniform(0.9, 1.2), int(rng.choice(tex["bin"])), tex["metal"][0])
                s += rng.uniform(7, 14)


def _lane_path(route: np.ndarray, lane_m: float) -> np.ndarray:
    """The lane centre line: the route shifted by ``lane_m`` along its left normal."""
    d = np.gradient(route, axis=0)
    d /= np.maximum(1e-9, np.linalg.norm(d, axis=1, keepdims=True))
    return route + lane_m * np.stack([-d[:, 1], d[:, 0]], -1)


def _clear_of_path(rect: tuple, path: np.ndarray, clearance: float = 1.35) -> bool:
    """True when the xy rectangle stays ``clearance`` metres away from the lane centre line."""
    dx = np.maximum(np.maximum(rect[0] - path[:, 0], path[:, 0] - rect[2]), 0)
    dy = np.maximum(np.maximum(rect[1] - path[:, 1], path[:, 1] - rect[3]), 0)
    return bool(np.min(np.hypot(dx, dy)) > clearance)


def _extras(b: _Builder, route: np.ndarray, tex: dict[str, list[int]], closed: bool) -> dict[str, str]:
    """The geometric changes: a construction barrier on the right parking strip, a van on the left
    (sides relative to the direction of travel), placed at a fraction of the (first lap of the) route."""
    arc = np.r_[0, np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))]
    out = {}
    for name, frac, side, dims, what in (
            ("barrier", 0.35, -1, (3.2, 0.35, 1.1), "construction barrier on the right parking strip"),
            ("van", 0.65, 1, (5.6, 2.1, 2.6), "parked van on the left parking strip")):
        i = int(np.searchsorted(arc, frac * arc[-1] * (0.5 if closed else 1.0)))
        p, d = route[i], route[min(i + 4, len(route) - 1)] - route[max(i - 4, 0)]
        axis = int(abs(d[1]) > abs(d[0]))
        seg = min((sg for sg in b.segs if sg.axis == axis), key=lambda sg: abs(sg.local(*p)[1]))
        s_at, _ = seg.local(*p)
        sign = 1.0 if np.dot(d, np.subtract(seg.world(1, 0), seg.world(0, 0))) > 0 else -1.0
        c_out = side * sign * (seg.hw - 0.3)
        rect = _side_rect(seg, s_at - dims[0] / 2, s_at + dims[0] / 2, c_out, c_out - side * sign * dims[1])
        t = tex["stripes"][0] if name == "barrier" else tex["van"][0]
        b.box(rect, 0.15 if name == "barrier" else 0.0, dims[2], t, tex["metal"][0], tag=f"extra:{name}")
        if name == "barrier":  # feet
            b.box(rect, 0.0, 0.15, tex["metal"][0], tag=f"extra:{name}", occupy=False)
        out[name] = what
    return out


def _ground(b: _Builder, bounds: tuple[float, float, float, float], lane_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Bake the ground albedo and snow-cover textures over ``bounds`` (xmin, ymin, xmax, ymax):
    dirt, paved sidewalks with curbs, asphalt with lane markings, parking bays and zebra crossings;
    the snow cover is thinner on the road and nearly gone in the tyre tracks."""
    rng = b.rng
    res = GROUND_RES_M
    W, H = int(np.ceil((bounds[2] - bounds[0]) / res)), int(np.ceil((bounds[3] - bounds[1]) / res))
    xs = (bounds[0] + (np.arange(W, dtype=np.float32) + 0.5) * res)
    ys = (bounds[3] - (np.arange(H, dtype=np.float32) + 0.5) * res)  # row 0 = top = max y

    def window(r: tuple) -> tuple[slice, slice]:
        c0, c1 = np.searchsorted(xs, r[0]), np.searchsorted(xs, r[2])
        r0, r1 = np.searchsorted(-ys, -r[3]), np.searchsorted(-ys, -r[1])
        return slice(int(r0), int(r1)), slice(int(c0), int(c1))

    noise = tx.value_noise(rng, (H, W), 40, 3)
    grain = rng.random((H, W), dtype=np.float32) - 0.5
    alb = 0.3 + 0.07 * noise  # dirt under and between buildings
    snow = np.ones((H, W), np.float32)
    road = np.zeros((H, W), bool)
    walk = np.zeros((H, W), bool)
    for sg in b.segs:
        walk[window(sg.rect(sg.sw))] = True
    for sg in b.segs:
        road[window(sg.rect())] = True
    walk &= ~road
    tile = 0.3
    tone = rng.uniform(-0.07, 0.07, 8191).astype(np.float32)
    ti, tj = np.floor(xs / tile).astype(np.int64), np.floor(ys / tile).astype(np.int64)
    paving = 0.5 + tone[(ti[None, :] * 73 + tj[:, None] * 179) % 8191] + 0.03 * noise
    joint = ((xs / tile) % 1 < 0.12)[None, :] | ((ys / tile) % 1 < 0.12)[:, None]
    alb = np.where(walk, np.where(joint, paving - 0.15, paving), alb)
    asphalt = 0.24 + 0.05 * noise + 0.1 * grain
    alb = np.where(road, asphalt, alb)
    snow = np.where(road, 0.75 + 0.2 * noise, snow)
    for i, sg in enumerate(b.segs):
        win = window(sg.rect(sg.sw))
        X, Y = np.meshgrid(xs[win[1]], ys[win[0]])
        a_, c_ = sg.local(X, Y)
        ac = np.abs(c_)
        others = np.zeros(X.shape, bool)
        for j, o in enumerate(b.segs):
            if j != i and o.axis != sg.axis:
                r = o.rect(0.5)
                others |= (X >= r[0]) & (X <= r[2]) & (Y >= r[1]) & (Y <= r[3])
        inside = road[win] & ~others & (ac <= sg.hw)
        mark = (ac < 0.07) & ((a_ % 9.0) < 3.0)  # dashed centre line
        mark |= np.abs(ac - (sg.hw - 2.05)) < 0.06  # parking strip line
        mark |= (np.abs((a_ % 5.5) - 0.05) < 0.06) & (ac > sg.hw - 2.05)  # parking bay ends
        for o in b.segs:  # zebra crossings before crossroads
            if o.axis == sg.axis:
                continue
            ap, _ = sg.local(o.x0 if o.axis == 1 else 0.0, o.y0 if o.axis == 0 else 0.0)
            for sign in (-1, 1):
                zone = (a_ - (ap + sign * (o.hw + 1.0))) * sign
                mark |= (zone > 0) & (zone < 3.0) & ((c_ % 1.0) < 0.5) & (ac < sg.hw - 0.3)
        wear = 0.8 + 0.4 * grain[win]
        sub = alb[win]
        sub[inside & mark] = (0.55 + 0.35 * wear)[inside & mark]
        track = (np.abs(np.abs(c_ - lane_m) - 0.8) < 0.22) | (np.abs(np.abs(c_ + lane_m) - 0.8) < 0.22)
        snow[win][inside & track] = (0.1 + 0.1 * wear)[inside & track]
        sub[walk[win] & (ac > sg.hw) & (ac < sg.hw + 0.2)] = 0.62  # curb
    img = tx._to_u8(alb)
    # manholes, patches and cracks on the road
    roadpx = np.argwhere(road[::20, ::20]) * 20
    for k in rng.choice(len(roadpx), size=min(len(roadpx), int(road.sum() * res * res / 40)), replace=False):
        yy, xx = roadpx[k]
        kind = rng.random()
        if kind < 0.25:
            cv2.circle(img, (int(xx), int(yy)), int(0.35 / res), int(rng.uniform(50, 90)), -1, cv2.LINE_AA)
            cv2.circle(img, (int(xx), int(yy)), int(0.35 / res), 30, 1, cv2.LINE_AA)
        elif kind < 0.5:
            w_, h_ = rng.uniform(0.5, 2.5, 2) / res
            cv2.rectangle(img, (int(xx), int(yy)), (int(xx + w_), int(yy + h_)), int(rng.uniform(40, 80)), -1)
        else:
            pts = np.cumsum(rng.normal(0, 0.3 / res, (8, 2)), axis=0) + [xx, yy]
            cv2.polylines(img, [pts.astype(np.int32)], False, 25, 1, cv2.LINE_AA)
    return img, tx._to_u8(snow)


def build_place(name: str, layout: str, length_m: float, seed_seq: np.random.SeedSequence) -> Place:
    """Build one place (geometry + textures) deterministically from ``seed_seq``."""
    rng = np.random.default_rng(seed_seq)
    segs, route, closed = layout_streets(layout, length_m)
    lane_m = -1.6
    b = _Builder(rng, segs)
    A = b.atlas
    tex: dict[str, list[int]] = {
        "car_body": [A.add(tx.car_body(rng, 4.6, 1.0, PROP_RES_M), PROP_RES_M) for _ in range(8)],
        "car_cabin": [A.add(tx.car_cabin(rng, 2.8, 0.6, PROP_RES_M), PROP_RES_M) for _ in range(4)],
        "car_roof": [A.add(tx.uniform(v, rng), 0.1, True) for v in (0.15, 0.5, 0.85)],
        "pole": [A.add(tx.pole(rng, PROP_RES_M), PROP_RES_M, True) for _ in range(3)],
        "sign": [A.add(tx.sign_plate(rng, 0.65, 0.65, PROP_RES_M), PROP_RES_M) for _ in range(6)],
        "bin": [A.add(tx.uniform(v, rng, noise=0.08), 0.05, True) for v in (0.2, 0.45, 0.7)],
        "metal": [A.add(tx.uniform(0.4, rng), 0.1, True)],
        "lamp": [A.add(tx.uniform(0.85, rng), 0.1, True)],
        "lamp_emis": [A.add(tx.uniform(1.0, rng, noise=0.0), 0.1, True)],
        "bark": [A.add(tx.bark(rng, PROP_RES_M), PROP_RES_M, True)],
        "bush": [A.add(tx.foliage(rng, PROP_RES_M, 0.22), PROP_RES_M, True)],
        "stripes": [A.add(tx.stripes(PROP_RES_M), PROP_RES_M, True)],
        "van": [A.add(tx.car_body(rng, 5.6, 2.6, PROP_RES_M), PROP_RES_M)],
    }
    crown = {"green": [A.add(tx.foliage(rng, PROP_RES_M, t), PROP_RES_M, True) for t in (0.25, 0.32, 0.2)],
             "autumn": [A.add(tx.foliage(rng, PROP_RES_M, t), PROP_RES_M, True) for t in (0.5, 0.62, 0.42)]}
    roof = A.add(tx.uniform(0.35, rng, noise=0.1), 0.2, True)
    extras = _extras(b, route, tex, closed)
    _buildings(b, roof)
    _street_props(b, tex, route, lane_m)
    lo, hi = route.min(0) - 40, route.max(0) + 40
    bounds = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    g_alb, g_snow = _ground(b, bounds, lane_m)
    ground_tex, snow_tex = A.add(g_alb, GROUND_RES_M), A.add(g_snow, GROUND_RES_M)
    snow_noise = A.add(tx._to_u8(0.5 + 0.5 * tx.value_noise(rng, (256, 256), 16, 4)), 0.02, True)
    return Place(name, layout, segs, route, closed, b.prims, A.build(), (bounds[0], bounds[1]), ground_tex, snow_tex,
                 snow_noise, crown, extras, lane_m)
