"""Procedural textures (numpy + OpenCV drawing, deterministic from a numpy Generator) and the
mip-mapped texture atlas the renderer samples by surface UV.

Texture images are uint8 H×W with row 0 at the *top* (highest v). A texture has a size of one
texel in metres (``res_m``) at mip level 0; surface coordinates (u, v) are metres along the surface
(u to the right as a viewer facing the surface sees it, v upwards).
"""
from __future__ import annotations

import string
from dataclasses import dataclass

import cv2
import numpy as np
import torch

MIP_LEVELS = 6


def value_noise(rng: np.random.Generator, shape: tuple[int, int], cell_px: float, octaves: int = 3,
                persistence: float = 0.5) -> np.ndarray:
    """Multi-octave value noise in [-1, 1] (approximately), float32 H×W; ``cell_px`` = coarsest cell."""
    h, w = shape
    out = np.zeros(shape, np.float32)
    amp, total = 1.0, 0.0
    for _ in range(octaves):
        gh, gw = max(2, int(np.ceil(h / cell_px)) + 1), max(2, int(np.ceil(w / cell_px)) + 1)
        grid = rng.uniform(-1, 1, (gh, gw)).astype(np.float32)
        out += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= persistence
        cell_px = max(1.0, cell_px / 2)
    return out / total


def _to_u8(a: np.ndarray) -> np.ndarray:
    return np.clip(np.round(a * 255.0), 0, 255).astype(np.uint8)


def _rect(img: np.ndarray, x0: float, y0: float, x1: float, y1: float, value) -> None:
    """Fill pixel rectangle [x0, x1) × [y0, y1) (floats, clipped) with value (scalar or array)."""
    h, w = img.shape[:2]
    a, b = int(np.clip(round(x0), 0, w)), int(np.clip(round(x1), 0, w))
    c, d = int(np.clip(round(y0), 0, h)), int(np.clip(round(y1), 0, h))
    if a < b and c < d:
        if not np.isscalar(value) and value.shape[:2] != (d - c, b - a):
            value = cv2.resize(np.asarray(value, np.float32), (b - a, d - c), interpolation=cv2.INTER_NEAREST)
        img[c:d, a:b] = value


def _text(rng: np.random.Generator, img: np.ndarray, x0: int, y0: int, x1: int, y1: int, value: float) -> None:
    """Random upper-case letters filling the box (shop signs, plates): sharp high-frequency detail."""
    hpx = y1 - y0
    if hpx < 6 or x1 - x0 < 10:
        return
    scale = hpx / 30.0
    n = max(2, int((x1 - x0) / (20 * scale)))
    word = "".join(rng.choice(list(string.ascii_uppercase + "  0123456789"), n))
    thick = max(1, int(round(scale * 2)))
    mask = np.zeros(img.shape, np.uint8)  # putText draws on 8-bit images: draw a mask, blend it in
    cv2.putText(mask, word, (x0 + 2, y1 - max(1, hpx // 5)), cv2.FONT_HERSHEY_SIMPLEX, scale, 255, thick, cv2.LINE_AA)
    a = mask.astype(np.float32) / 255.0
    img[:] = img * (1 - a) + value * a


def facade(rng: np.random.Generator, width_m: float, height_m: float, res_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(albedo, emissive) uint8 textures of one building façade: wall material (brick, plaster,
    concrete panels), floors of windows with frames/sills/curtains, a ground floor with doors,
    shop windows and signs. ``emissive`` holds the windows and signs lit at night."""
    H, W = max(8, int(np.ceil(height_m / res_m))), max(8, int(np.ceil(width_m / res_m)))
    px = 1.0 / res_m  # pixels per metre
    style = rng.choice(["brick", "plaster", "panels", "plaster", "brick"])
    base = rng.uniform(0.3, 0.75)
    wall = base + 0.06 * value_noise(rng, (H, W), 0.8 * px, 4)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    if style == "brick":
        row = np.floor(yy / (0.075 * px))
        col = np.floor((xx / px + (row % 2) * 0.125) / 0.25)
        tone = rng.uniform(-0.09, 0.09, 4096).astype(np.float32)
        wall = wall + tone[((row * 131 + col * 17) % 4096).astype(np.int64)]
        mortar = ((yy / (0.075 * px)) % 1 < 0.22) | (((xx / px + (row % 2) * 0.125) / 0.25) % 1 < 0.06)
        wall = np.where(mortar, wall + rng.choice([-0.15, 0.12]), wall)
    elif style == "panels":
        pw, ph = rng.uniform(1.2, 2.5) * px, rng.uniform(0.8, 1.6) * px
        tone = rng.uniform(-0.05, 0.05, 997).astype(np.float32)
        wall = wall + tone[((np.floor(yy / ph) * 31 + np.floor(xx / pw)) % 997).astype(np.int64)]
        wall = np.where(((yy % ph) < 2) | ((xx % pw) < 2), wall - 0.18, wall)
    else:  # plaster with vertical rain streaks
        streak = value_noise(rng, (max(2, H // 16), W), 0.3 * px, 2)
        wall = wall - 0.06 * np.clip(cv2.resize(streak, (W, H)), 0, 1) + 0.03 * value_noise(rng, (H, W), 3, 2)
    wall += 0.025 * rng.standard_normal((H, W)).astype(np.float32)  # grain
    emis = np.zeros((H, W), np.float32)

    floor_h = rng.uniform(2.9, 3.5)
    ground_h = rng.uniform(3.6, 4.4) if height_m > 6 else floor_h
    col_w = rng.uniform(2.2, 3.6)
    win_w, win_h = rng.uniform(0.9, min(1.7, col_w - 0.6)), rng.uniform(1.2, 1.8)
    mullion = rng.random() < 0.6
    frame_tone = rng.choice([rng.uniform(0.75, 0.95), rng.uniform(0.08, 0.2)])
    n_cols = max(1, int(width_m / col_w))
    margin = (width_m - n_cols * col_w) / 2
    # cornice and floor bands
    band_tone = np.clip(base + rng.choice([-0.2, 0.2]), 0.05, 0.95)
    _rect(wall, 0, 0, W, 0.35 * px, band_tone)
    if rng.random() < 0.5:
        for f in range(1, int((height_m - ground_h) / floor_h) + 1):
            y = H - (ground_h + (f - 1) * floor_h) * px
            _rect(wall, 0, y - 0.12 * px, W, y + 0.05 * px, band_tone)
    z = ground_h
    while z + floor_h <= height_m - 0.3:
        for c in range(n_cols):
            x0 = (margin + c * col_w + (col_w - win_w) / 2) * px
            y1 = H - (z + 0.9) * px
            y0 = y1 - win_h * px
            x1 = x0 + win_w * px
            _rect(wall, x0 - 0.08 * px, y0 - 0.08 * px, x1 + 0.08 * px, y1 + 0.06 * px, frame_tone)  # frame
            _rect(wall, x0 - 0.15 * px, y1, x1 + 0.15 * px, y1 + 0.08 * px, 0.85)  # sill
            ww, wh = int(x1) - int(x0), int(y1) - int(y0)
            if ww <= 2 or wh <= 2:
                continue
            glass = rng.uniform(0.05, 0.22) + 0.12 * np.linspace(1, 0, wh, dtype=np.float32)[:, None] * np.ones(ww)
            if rng.random() < 0.45:  # curtain / blind
                cw = int(ww * rng.uniform(0.2, 0.5))
                glass[:, :cw] = rng.uniform(0.5, 0.8) + 0.05 * np.sin(np.arange(cw) * 2.0)
            if rng.random() < 0.2:  # blinds pulled down partway, slatted
                bh = int(wh * rng.uniform(0.2, 0.7))
                glass[:bh] = rng.uniform(0.4, 0.7) - 0.12 * (np.arange(bh)[:, None] % 3 == 0)
            _rect(wall, x0, y0, x1, y1, glass)
            if mullion:
                _rect(wall, (x0 + x1) / 2 - 0.03 * px, y0, (x0 + x1) / 2 + 0.03 * px, y1, frame_tone)
                _rect(wall, x0, y0 + 0.3 * (y1 - y0) - 0.03 * px, x1, y0 + 0.3 * (y1 - y0) + 0.03 * px, frame_tone)
            if rng.random() < 0.35:
                _rect(emis, x0, y0, x1, y1, rng.uniform(0.4, 1.0))
        z += floor_h
    # ground floor: doors, shop windows, signs
    x = rng.uniform(0.3, 1.5)
    while x < width_m - 1.2:
        kind = rng.choice(["door", "shop", "shop", "wall"])
        if kind == "door":
            w_ = 1.1
            _rect(wall, (x - 0.1) * px, H - 2.35 * px, (x + w_ + 0.1) * px, H, frame_tone)
            door = rng.uniform(0.1, 0.35) + 0.04 * value_noise(rng, (int(2.2 * px), int(w_ * px)), 6, 2)
            _rect(wall, x * px, H - 2.2 * px, (x + w_) * px, H, door)
            _rect(wall, (x + 0.15) * px, H - 2.0 * px, (x + w_ - 0.15) * px, H - 1.3 * px, 0.08)
            _rect(wall, (x + w_ - 0.25) * px, H - 1.1 * px, (x + w_ - 0.15) * px, H - 1.0 * px, 0.9)  # handle
            _rect(emis, (x + 0.15) * px, H - 2.0 * px, (x + w_ - 0.15) * px, H - 1.3 * px, 0.4)
        elif kind == "shop" and ground_h > 3.5:
            w_ = min(rng.uniform(2.0, 4.0), width_m - x - 0.3)
            y_top = H - 2.6 * px
            _rect(wall, (x - 0.12) * px, y_top - 0.12 * px, (x + w_ + 0.12) * px, H - 0.4 * px, frame_tone)
            g = (rng.uniform(0.1, 0.3) + 0.08 * value_noise(rng, (int(2.2 * px), int(w_ * px) + 1), 8, 3))
            _rect(wall, x * px, y_top, (x + w_) * px, H - 0.5 * px, g)
            _rect(emis, x * px, y_top, (x + w_) * px, H - 0.5 * px, rng.uniform(0.5, 0.9))
            if rng.random() < 0.8:  # sign board with text
                sy0, sy1 = y_top - 0.85 * px, y_top - 0.25 * px
                light = rng.random() < 0.5
                _rect(wall, x * px, sy0, (x + w_) * px, sy1, 0.9 if light else 0.12)
                _text(rng, wall, int(x * px), int(sy0), int((x + w_) * px), int(sy1), 0.1 if light else 0.95)
                _rect(emis, x * px, sy0, (x + w_) * px, sy1, 0.7)
        else:
            w_ = rng.uniform(0.8, 2.5)
        x += w_ + rng.uniform(0.4, 1.5)
    if rng.random() < 0.6:  # drain pipe
        xp = rng.uniform(0.2, width_m - 0.2) * px
        _rect(wall, xp, 0, xp + 0.1 * px, H, 0.2)
    # dirt towards the ground
    wall -= 0.12 * np.clip((yy - (H - 0.6 * px)) / (0.6 * px), 0, 1)
    return _to_u8(wall), _to_u8(emis)


def car_body(rng: np.random.Generator, length_m: float, height_m: float, res_m: float) -> np.ndarray:
    """Side of a car body: paint, wheel arches, door lines, lights."""
    H, W = max(4, int(height_m / res_m)), max(4, int(length_m / res_m))
    px = 1 / res_m
    paint = rng.choice([rng.uniform(0.05, 0.2), rng.uniform(0.45, 0.65), rng.uniform(0.8, 0.95)])
    img = paint + 0.03 * value_noise(rng, (H, W), 0.5 * px, 2)
    img += 0.1 * np.linspace(0.5, -0.5, H, dtype=np.float32)[:, None]  # sky reflection
    for xw in (0.18, 0.82):  # wheels
        cv2.circle(img, (int(xw * W), H - int(0.05 * px)), int(0.34 * px), 0.05, -1, cv2.LINE_AA)
        cv2.circle(img, (int(xw * W), H - int(0.05 * px)), int(0.16 * px), 0.6, -1, cv2.LINE_AA)
    for xd in (0.38, 0.62):
        _rect(img, xd * W, 0, xd * W + 2, H * 0.8, paint - 0.2)
    _rect(img, 0.45 * W, 0.25 * H, 0.45 * W + 0.15 * px, 0.25 * H + 0.04 * px, 0.9)  # handle
    _rect(img, 0, 0.2 * H, 0.04 * W, 0.45 * H, 0.95)  # lights
    _rect(img, 0.96 * W, 0.2 * H, W, 0.45 * H, 0.3)
    plate_h = int(0.12 * px)
    if plate_h > 3:
        _rect(img, 0.02 * W, 0.55 * H, 0.02 * W + 0.5 * px, 0.55 * H + plate_h, 0.92)
    return _to_u8(img)


def car_cabin(rng: np.random.Generator, length_m: float, height_m: float, res_m: float) -> np.ndarray:
    """Cabin: dark glass with pillars."""
    H, W = max(4, int(height_m / res_m)), max(4, int(length_m / res_m))
    img = np.full((H, W), rng.uniform(0.05, 0.15), np.float32)
    img += 0.15 * np.linspace(1, 0, H, dtype=np.float32)[:, None]
    pillar = rng.uniform(0.1, 0.8)
    for xp in (0.0, 0.48, 0.96):
        _rect(img, xp * W, 0, xp * W + 0.05 * W, H, pillar)
    _rect(img, 0, 0, W, 0.08 * H, pillar)
    return _to_u8(img)


def bark(rng: np.random.Generator, res_m: float) -> np.ndarray:
    """Tree bark, tiling 1 m × 2 m."""
    H, W = int(2 / res_m), int(1 / res_m)
    n = value_noise(rng, (H // 6, W), 3, 3)
    img = 0.25 + 0.12 * cv2.resize(n, (W, H)) + 0.05 * rng.standard_normal((H, W)).astype(np.float32)
    return _to_u8(img)


def foliage(rng: np.random.Generator, res_m: float, tone: float) -> np.ndarray:
    """Leafy crown: clumps of leaves with dark gaps, tiling 4 m."""
    S = int(4 / res_m)
    n = value_noise(rng, (S, S), 0.5 / res_m, 4) + 0.5 * rng.standard_normal((S, S)).astype(np.float32)
    img = tone + 0.16 * np.tanh(2 * n)
    img = np.where(n < -0.55, 0.35 * img, img)  # gaps between leaf clumps
    return _to_u8(img)


def pole(rng: np.random.Generator, res_m: float) -> np.ndarray:
    """Metal pole with a few bands/stickers, tiling 1 m × 8 m."""
    H, W = int(8 / res_m), int(1 / res_m)
    img = rng.uniform(0.35, 0.6) + 0.03 * value_noise(rng, (H, W), 10, 2)
    for _ in range(3):
        y = rng.uniform(0.3, 0.8) * H
        _rect(img, 0, y, W, y + rng.uniform(0.05, 0.3) / res_m, rng.uniform(0.1, 0.9))
    return _to_u8(img)


def sign_plate(rng: np.random.Generator, w_m: float, h_m: float, res_m: float) -> np.ndarray:
    """Traffic / street-name sign: border and text."""
    H, W = max(6, int(h_m / res_m)), max(6, int(w_m / res_m))
    light = rng.random() < 0.5
    img = np.full((H, W), 0.9 if light else 0.15, np.float32)
    b = max(1, int(0.04 / res_m))
    img[:b], img[-b:], img[:, :b], img[:, -b:] = 0.05, 0.05, 0.05, 0.05
    _text(rng, img, b + 1, b + 1, W - b - 1, H - b - 1, 0.05 if light else 0.95)
    return _to_u8(img)


def stripes(res_m: float, period_m: float = 0.5) -> np.ndarray:
    """Construction-barrier stripes (diagonal), tiling."""
    S = int(2 * period_m / res_m)
    yy, xx = np.mgrid[0:S, 0:S]
    img = np.where(((xx + yy) * res_m / period_m) % 2 < 1, 0.92, 0.15).astype(np.float32)
    return _to_u8(img)


def uniform(value: float, rng: np.random.Generator, size: int = 32, noise: float = 0.03) -> np.ndarray:
    return _to_u8(value + noise * value_noise(rng, (size, size), 8, 2))


@dataclass
class TextureAtlas:
    """All textures of a scene with their mip pyramids in one flat uint8 tensor.

    ``offset/width/height`` are (n_tex, MIP_LEVELS) int64; ``res_m`` (n_tex, 2) metres per texel
    along u and v at level 0; ``wrap`` (n_tex,) bool: tile (True) or clamp at the border (False).
    Level 0 sizes are multiples of 2^(MIP_LEVELS − 1), so every level is an exact 2×2 box average of
    the one below, anchored at u = 0 (left column) and v = 0 (bottom row) like the sampler: texel
    (i, j) of level k covers the same surface square at every level (see ``AtlasBuilder.build``)."""
    data: torch.Tensor
    offset: torch.Tensor
    width: torch.Tensor
    height: torch.Tensor
    res_m: torch.Tensor
    wrap: torch.Tensor

    def to(self, device: torch.device) -> "TextureAtlas":
        return TextureAtlas(*(getattr(self, f).to(device) for f in ("data", "offset", "width", "height", "res_m", "wrap")))

    def _bilinear(self, tex: torch.Tensor, lvl: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        w, h = self.width[tex, lvl], self.height[tex, lvl]
        res = self.res_m[tex] * torch.pow(2.0, lvl.to(u.dtype))[:, None]
        x = u / res[:, 0] - 0.5
        y = h.to(u.dtype) - 0.5 - v / res[:, 1]  # row 0 is the top (highest v)
        x0, y0 = torch.floor(x), torch.floor(y)
        fx, fy = x - x0, y - y0
        x0, y0 = x0.long(), y0.long()
        wrap = self.wrap[tex]
        out = torch.zeros_like(u)
        for dx, dy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
            xi, yi = x0 + dx, y0 + dy
            xi = torch.where(wrap, torch.remainder(xi, w), xi.clamp(min=0).minimum(w - 1))
            yi = torch.where(wrap, torch.remainder(yi, h), yi.clamp(min=0).minimum(h - 1))
            out = out + wgt * self.data[self.offset[tex, lvl] + yi * w + xi].to(u.dtype)
        return out

    def sample(self, tex: torch.Tensor, u: torch.Tensor, v: torch.Tensor, footprint_m: torch.Tensor) -> torch.Tensor:
        """Trilinear (mip-mapped) texture values in [0, 1] at surface coords (u, v) in metres;
        ``footprint_m`` is the size of the pixel's footprint on the surface (selects the mip level)."""
        lvl = torch.log2((footprint_m / self.res_m[tex].prod(1).sqrt()).clamp(min=1e-6)).clamp(0, MIP_LEVELS - 1)
        l0 = torch.floor(lvl).long().clamp(max=MIP_LEVELS - 2)
        f = lvl - l0.to(lvl.dtype)
        a = self._bilinear(tex, l0, u, v)
        b = self._bilinear(tex, l0 + 1, u, v)
        return (a + f * (b - a)) / 255.0


class AtlasBuilder:
    """Collects uint8 textures; ``build()`` makes the mip pyramids and the flat atlas."""

    def __init__(self) -> None:
        self.images: list[np.ndarray] = []
        self.res: list[float] = []
        self.wraps: list[bool] = []

    def add(self, img: np.ndarray, res_m: float, wrap: bool = False) -> int:
        assert img.dtype == np.uint8 and img.ndim == 2
        self.images.append(img)
        self.res.append(float(res_m))
        self.wraps.append(bool(wrap))
        return len(self.images) - 1

    def build(self) -> TextureAtlas:
        """Mip pyramids, level by level an exact 2×2 box average. So that a texel keeps its surface
        square at every level, level 0 is first brought to a multiple of 2^(MIP_LEVELS − 1) texels:
        a clamped texture is padded by its edge texels on the right and at the top (the sampler
        anchors u at the left and v at the bottom, and clamping reads the same edge values); a tiled
        one is resampled over its period (its texel size per axis follows). A plain halving of odd
        sizes would shift and stretch coarse levels by up to a texel, a view-distance-dependent
        offset of up to ~0.5 px in the rendered images that biases every geometric measurement."""
        block = 2 ** (MIP_LEVELS - 1)
        chunks, offs, ws, hs, res, pos = [], [], [], [], [], 0
        for img, res_m, wrap in zip(self.images, self.res, self.wraps):
            h, w = img.shape
            H, W = -(-h // block) * block, -(-w // block) * block
            if wrap and (H, W) != (h, w):
                tiled = np.tile(img.astype(np.float32), (3, 3))
                big = cv2.resize(tiled, (3 * W, 3 * H), interpolation=cv2.INTER_CUBIC)
                level = _to_u8(big[H:2 * H, W:2 * W] / 255.0)
            else:
                level = cv2.copyMakeBorder(img, H - h, 0, 0, W - w, cv2.BORDER_REPLICATE)
            res.append((res_m * w / W, res_m * h / H) if wrap else (res_m, res_m))
            o, w_, h_ = [], [], []
            for k in range(MIP_LEVELS):
                if k:
                    level = cv2.resize(level, (level.shape[1] // 2, level.shape[0] // 2), interpolation=cv2.INTER_AREA)
                o.append(pos)
                w_.append(level.shape[1])
                h_.append(level.shape[0])
                chunks.append(level.reshape(-1))
                pos += level.size
            offs.append(o), ws.append(w_), hs.append(h_)
        return TextureAtlas(torch.from_numpy(np.concatenate(chunks)), torch.tensor(offs), torch.tensor(ws),
                            torch.tensor(hs), torch.tensor(res, dtype=torch.float32), torch.tensor(self.wraps))
