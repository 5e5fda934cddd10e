"""R2D2 (Revaud et al., NeurIPS 2019): the ``Quad_L2Net_ConfCFS`` network and its multiscale extraction.

Architecture (naver/r2d2, re-written): a fully convolutional L2-Net trunk whose strides are
replaced by dilations, so every output stays at the input resolution, and whose final 8x8 conv
is three 2x2 convs. From the 128-D trunk output ``x``:

    descriptors   D = x / ||x||                      (128-D, per pixel)
    reliability   R = softmax(clf(x^2))[1]           (per pixel, "is D discriminative")
    repeatability S = softplus(u) / (1 + softplus(u)),  u = sal(x^2)   ("is this a keypoint")

Keypoints are local maxima of S (3x3) with S >= 0.7 and R >= 0.7, scored by R*S, over an image
pyramid (factor 2^0.25, longest side 256..1024, scale <= 1), the top-k kept.

Coordinates (docs/design.md §3): x = column, y = row, pixel centre at integer coordinates of the full
image. The official code maps a level's pixel index ``i`` to ``i * W / w``; pixel ``i``'s centre
is at ``(i + 0.5) * W / w - 0.5`` (bilinear resize with align_corners=False), which is what we
return. ``official_to_ours`` converts official keypoints (e.g. the golden files) the same way.
"""
from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from icdc_ros.utils import InputError, load_weights_only, logger

ARCHITECTURE = "Quad_L2Net_ConfCFS"
RGB_MEAN = (0.485, 0.456, 0.406)  # ImageNet normalisation, as the official data loader
RGB_STD = (0.229, 0.224, 0.225)


def trunk_layers(mchan: int = 4, dim: int = 128) -> list[tuple[int, int, int, bool, bool]]:
    """(out_channels, kernel, dilation, batch-norm, relu) per conv. Dilation doubles where L2-Net strides."""
    c = 8 * mchan
    return [
        (c, 3, 1, True, True), (c, 3, 1, True, True),                 # L2-Net block 1
        (2 * c, 3, 1, True, True), (2 * c, 3, 2, True, True),         # block 2 ("stride 2" -> dilation 2)
        (4 * c, 3, 2, True, True), (4 * c, 3, 4, True, True),         # block 3 ("stride 2" -> dilation 4)
        (4 * c, 2, 4, True, False), (4 * c, 2, 8, True, False),       # the 8x8 conv as three 2x2 convs
        (dim, 2, 16, False, False),
    ]


class R2D2Net(nn.Module):
    """``Quad_L2Net_ConfCFS``: input (B,3,H,W) normalised RGB -> per-pixel D (B,128,H,W), R and S (B,1,H,W)."""

    def __init__(self, mchan: int = 4, dim: int = 128):
        super().__init__()
        self.mchan, self.dim = mchan, dim
        self.convs, self.bns, self.relu = nn.ModuleList(), nn.ModuleList(), []
        cin = 3
        for cout, k, d, bn, relu in trunk_layers(mchan, dim):
            # k=3: pad d each side; k=2: taps at -d/2 and +d/2 (d even) -> output aligned with input
            self.convs.append(nn.Conv2d(cin, cout, k, padding=((k - 1) * d) // 2, dilation=d))
            self.bns.append(nn.BatchNorm2d(cout, affine=False) if bn else nn.Identity())
            self.relu.append(relu)
            cin = cout
        self.clf = nn.Conv2d(dim, 2, 1)  # reliability classifier (2-way softmax)
        self.sal = nn.Conv2d(dim, 1, 1)  # repeatability classifier (softplus, as the official code)

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        for conv, bn, relu in zip(self.convs, self.bns, self.relu):
            x = bn(conv(x))
            if relu:
                x = F.relu(x)
        return x

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return r2d2_heads(self.trunk(x), self.clf, self.sal)

    def maps(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(unnormalised trunk output x, R, S): what detection needs; D = x/||x|| only where kept."""
        x = self.trunk(x)
        out = r2d2_heads(x, self.clf, self.sal)
        return x, out["reliability"], out["repeatability"]


def r2d2_heads(x: torch.Tensor, clf: nn.Module, sal: nn.Module) -> dict[str, torch.Tensor]:
    """Trunk output x -> D = x/||x||, R = softmax(clf(x²))[1], S = σ⁺/(1+σ⁺) with σ⁺ = softplus(sal(x²))."""
    x2 = x * x
    softplus = F.softplus(sal(x2))
    return dict(descriptors=F.normalize(x, p=2, dim=1),
                reliability=F.softmax(clf(x2), dim=1)[:, 1:2],
                repeatability=softplus / (1 + softplus))


class FusedR2D2(nn.Module):
    """Inference twin of an eval-mode ``R2D2Net``: each BN folded into its conv (w' = w/σ, b' = (b-μ)/σ)."""

    def __init__(self, net: R2D2Net):
        super().__init__()
        self.convs, self.relu = nn.ModuleList(), list(net.relu)
        for conv, bn in zip(net.convs, net.bns):
            fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size,
                              padding=conv.padding, dilation=conv.dilation).to(conv.weight.device)
            w, b = conv.weight.detach(), conv.bias.detach()
            if isinstance(bn, nn.BatchNorm2d):
                inv = torch.rsqrt(bn.running_var + bn.eps)
                w, b = w * inv[:, None, None, None], (b - bn.running_mean) * inv
            fused.weight.data.copy_(w)
            fused.bias.data.copy_(b)
            self.convs.append(fused)
        self.clf, self.sal, self.dim = net.clf, net.sal, net.dim
        # both 1x1 heads as one conv on x²: channels (clf0, clf1, sal)
        self.head = nn.Conv2d(net.dim, 3, 1).to(net.clf.weight.device)
        self.head.weight.data.copy_(torch.cat([net.clf.weight, net.sal.weight]).detach())
        self.head.bias.data.copy_(torch.cat([net.clf.bias, net.sal.bias]).detach())

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        for conv, relu in zip(self.convs, self.relu):
            x = conv(x)
            if relu:
                x = F.relu_(x)
        return x

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return r2d2_heads(self.trunk(x), self.clf, self.sal)

    def detection_maps(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(R, S) from the trunk output x: both 1x1 heads as one conv on x²."""
        h = self.head(x * x)
        softplus = F.softplus(h[:, 2:3])
        return F.softmax(h[:, :2], dim=1)[:, 1:2], softplus / (1 + softplus)

    def maps(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.trunk(x)
        return (x, *self.detection_maps(x))


# ---------------------------------------------------------------------------------------- loading
def _official_key_map(mchan: int, dim: int) -> dict[str, str]:
    """Official ``ops.N`` names (conv, [bn], [relu] appended in order) -> ours."""
    out, n = {}, 0
    for i, (_, _, _, bn, relu) in enumerate(trunk_layers(mchan, dim)):
        out.update({f"ops.{n}.weight": f"convs.{i}.weight", f"ops.{n}.bias": f"convs.{i}.bias"})
        n += 1
        if bn:
            for p in ("running_mean", "running_var", "num_batches_tracked"):
                out[f"ops.{n}.{p}"] = f"bns.{i}.{p}"
            n += 1
        n += relu
    return out


def _parse_net_string(net: str, path: Path) -> dict:
    """``"Quad_L2Net_ConfCFS(mchan=4)"`` -> {"mchan": 4}; anything else is refused (never eval'd)."""
    try:
        call = ast.parse(net.strip(), mode="eval").body
        assert isinstance(call, ast.Call) and isinstance(call.func, ast.Name) and not call.args
        name, kwargs = call.func.id, {kw.arg: ast.literal_eval(kw.value) for kw in call.keywords}
    except (SyntaxError, AssertionError, ValueError) as exc:
        raise InputError(f"checkpoint {path}: cannot read its architecture string {net!r}") from exc
    if name != ARCHITECTURE:
        raise InputError(f"checkpoint {path} is a {name} network; only {ARCHITECTURE} is supported")
    unknown = set(kwargs) - {"mchan", "dim"}
    if unknown:
        raise InputError(f"checkpoint {path}: unsupported {ARCHITECTURE} arguments {sorted(unknown)}")
    return kwargs


def load_r2d2(path: str | Path, device: str | torch.device | None = None) -> R2D2Net:
    """Load an R2D2 checkpoint (official ``{'net', 'state_dict'}`` or ours / a bare state dict), eval mode.

    Loaded by ``load_weights_only``: a checkpoint that needs pickle code execution is refused.
    """
    path = Path(path)
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    ckpt = load_weights_only(path, "R2D2 weights")
    if not isinstance(ckpt, dict):
        raise InputError(f"checkpoint {path} holds a {type(ckpt).__name__}, not a state dict")
    other = ckpt.get("extractor")
    if isinstance(other, str) and not other.startswith("r2d2"):
        raise InputError(f"checkpoint {path} holds a {other} network, not {ARCHITECTURE} (R2D2)")
    arch = ckpt.get("arch", {})
    if not isinstance(ckpt.get("net"), str) and not isinstance(arch, dict):
        raise InputError(f"checkpoint {path}: its 'arch' entry is a {type(arch).__name__}, not R2D2's {{mchan, dim}}")
    kwargs = _parse_net_string(ckpt["net"], path) if isinstance(ckpt.get("net"), str) else dict(arch)
    state = next((ckpt[k] for k in ("state_dict", "model") if isinstance(ckpt.get(k), dict)), ckpt)
    state = {k.removeprefix("module."): v for k, v in state.items() if isinstance(v, torch.Tensor)}
    try:
        net = R2D2Net(**kwargs)
    except (TypeError, ValueError) as exc:
        raise InputError(f"checkpoint {path}: architecture {kwargs} does not build {ARCHITECTURE} ({exc})") from exc
    keymap = _official_key_map(net.mchan, net.dim)
    state = {keymap.get(k, k): v for k, v in state.items()}
    own = net.state_dict()
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    shapes = [f"{k}: checkpoint {tuple(state[k].shape)} vs {ARCHITECTURE} {tuple(own[k].shape)}"
              for k in own if k in state and state[k].shape != own[k].shape]
    if missing or unexpected or shapes:
        def show(keys):
            return ", ".join(keys[:5]) + (f" (+{len(keys) - 5} more)" if len(keys) > 5 else "")
        parts = [f"missing keys: {show(missing)}" if missing else "",
                 f"unexpected keys: {show(unexpected)}" if unexpected else "",
                 f"shape mismatch: {show(shapes)}" if shapes else ""]
        raise InputError(f"checkpoint {path} does not fit {ARCHITECTURE}(mchan={net.mchan}, dim={net.dim}): "
                         + "; ".join(p for p in parts if p))
    net.load_state_dict(state)
    logger.debug("loaded R2D2 weights %s", path)
    return net.eval().to(device)


# ----------------------------------------------------------------------------------- extraction
@dataclass(frozen=True)
class MultiscaleConfig:
    """naver/r2d2 ``extract.py`` defaults."""
    scale_f: float = 2 ** 0.25
    min_size: int = 256
    max_size: int = 1024
    min_scale: float = 0.0
    max_scale: float = 1.0
    reliability_thr: float = 0.7
    repeatability_thr: float = 0.7


def pyramid(height: int, width: int, conf: MultiscaleConfig = MultiscaleConfig()) -> list[tuple[float, int, int, bool]]:
    """The official pyramid: (scale s, level height, level width, extracted?) in order, starting at s = 1.

    Each level is resized from the previous one (a cascade), as the official loop does; levels finer
    than ``max_size`` are computed only to be resized further.
    """
    assert conf.max_scale <= 1
    levels, s, h, w = [], 1.0, height, width
    while s + 0.001 >= max(conf.min_scale, conf.min_size / max(height, width)):
        levels.append((s, h, w, s - 0.001 <= min(conf.max_scale, conf.max_size / max(height, width))))
        s /= conf.scale_f
        h, w = round(height * s), round(width * s)
    return levels


def level_to_full(ij: torch.Tensor, full: tuple[int, int], level: tuple[int, int]) -> torch.Tensor:
    """Pixel indices (…, 2) as (x, y) on a level of size (h, w) -> our full-resolution coordinates."""
    (H, W), (h, w) = full, level
    ratio = torch.tensor([W / w, H / h], dtype=torch.float32, device=ij.device)
    return (ij.float() + 0.5) * ratio - 0.5


def official_to_ours(xys: np.ndarray, width: int, height: int, conf: MultiscaleConfig = MultiscaleConfig()) -> np.ndarray:
    """Official keypoints (x, y, scale) with x = i*W/w -> ours (x = (i+0.5)*W/w - 0.5), scale kept."""
    xys = np.asarray(xys, dtype=np.float64).copy()
    levels = [lv for lv in pyramid(height, width, conf) if lv[3]]
    level_scale = np.array([32 / s for s, *_ in levels])
    idx = np.abs(np.log(xys[:, 2:3] / level_scale[None])).argmin(1)
    for k, (_, h, w, _) in enumerate(levels):
        sel = idx == k
        xys[sel, 0] += 0.5 * (width / w - 1)
        xys[sel, 1] += 0.5 * (height / h - 1)
    return xys.astype(np.float32)


def to_tensor(image: np.ndarray, device: torch.device | str = "cpu") -> torch.Tensor:
    """uint8 HxW (gray) or HxWx3 (RGB) -> (1,3,H,W) float32, normalised like the official loader."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise InputError(f"R2D2 expects a uint8 image, got {image.dtype}")
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)  # as PIL's convert('RGB')
    if image.ndim != 3 or image.shape[2] != 3:
        raise InputError(f"R2D2 expects an HxW or HxWx3 image, got shape {image.shape}")
    x = torch.from_numpy(np.ascontiguousarray(image)).to(device).permute(2, 0, 1)[None].float().div_(255)
    mean = torch.tensor(RGB_MEAN, device=device).view(1, 3, 1, 1)
    std = torch.tensor(RGB_STD, device=device).view(1, 3, 1, 1)
    return (x - mean) / std


def _channels_last(x: torch.Tensor) -> torch.Tensor:
    """NHWC on the CPU: oneDNN convolutions then skip a layout reorder per layer (bench/RESULTS_r2d2.md)."""
    return x.contiguous(memory_format=torch.channels_last) if x.device.type == "cpu" else x


def _levels_images(img: torch.Tensor, conf: MultiscaleConfig):
    """Yield (level, image at that level) for the extracted levels, resizing in cascade."""
    H, W = img.shape[-2:]
    for level in pyramid(H, W, conf):
        _, h, w, used = level
        if img.shape[-2:] != (h, w):
            img = F.interpolate(img, (h, w), mode="bilinear", align_corners=False)
        if used:
            yield level, img


@torch.inference_mode()
def extract_multiscale(net: nn.Module, img: torch.Tensor, max_keypoints: int | None = 5000,
                       conf: MultiscaleConfig = MultiscaleConfig(),
                       tick: Callable[[str], None] | None = None) -> dict[str, torch.Tensor]:
    """Official multiscale R2D2 on one normalised image (1,3,H,W): keypoints (N,2) ours, scales, scores, descriptors (N,D).

    Sorted by decreasing score. ``net`` is an ``R2D2Net`` or its ``FusedR2D2`` (anything with ``maps``).
    Per level: S, R maps; 3x3 max-filter NMS on S; thresholds; score R*S; descriptors gathered.
    ``tick(stage)``, when given, is called as each stage ends — per level "resize", "network" (``net.maps``),
    "nms" (NMS, thresholds, scores, descriptors), then "topk" once — for timing breakdowns
    (``icdc_ros.evaluation.timing``); it changes nothing in the result.
    """
    H, W = img.shape[-2:]
    kps, scales, scores, descs = [], [], [], []
    for (s, h, w, _), level_img in _levels_images(img, conf):
        x = _channels_last(level_img)
        if tick is not None:
            tick("resize")
        raw, R, S = net.maps(x)
        if tick is not None:
            tick("network")
        S, R = S[0, 0], R[0, 0]
        # 3x3 non-maximum suppression on S, then the two thresholds
        peak = S == F.max_pool2d(S[None], 3, stride=1, padding=1)[0]
        peak &= (S >= conf.repeatability_thr) & (R >= conf.reliability_thr)
        y, x_ = peak.nonzero(as_tuple=True)
        kps.append(level_to_full(torch.stack([x_, y], -1), (H, W), (h, w)))
        scales.append(torch.full((len(y),), 32 / s, device=img.device))
        scores.append(R[y, x_] * S[y, x_])  # score = reliability x repeatability
        descs.append(F.normalize(raw[0][:, y, x_].t(), dim=1))  # D = x/||x|| at the keypoints only
        if tick is not None:
            tick("nms")
    kps, scales, scores, descs = (torch.cat(t) for t in (kps, scales, scores, descs))
    if max_keypoints and len(scores) > max_keypoints:
        order = torch.topk(scores, max_keypoints, sorted=True).indices
    else:
        order = torch.argsort(scores, descending=True)
    out = dict(keypoints=kps[order], scales=scales[order], scores=scores[order], descriptors=descs[order])
    if tick is not None:
        tick("topk")
    return out


@torch.inference_mode()
def describe_at(net: nn.Module, img: torch.Tensor, keypoints: torch.Tensor, scales: torch.Tensor | None = None,
                conf: MultiscaleConfig = MultiscaleConfig()) -> torch.Tensor:
    """Descriptors (N, D) at given keypoints (N, 2, ours), without detecting.

    Each keypoint is described on the pyramid level of its R2D2 scale (32/s, nearest in log scale;
    without scales, the finest extracted level), by bilinear sampling of that level's descriptor map,
    then L2-normalised. Only the levels that some keypoint needs are computed.
    """
    H, W = img.shape[-2:]
    keypoints = keypoints.to(img.device, torch.float32).reshape(-1, 2)
    levels = [lv for lv in pyramid(H, W, conf) if lv[3]]
    if not levels:
        raise InputError(f"image {W}x{H} is too small for the R2D2 pyramid (min size {conf.min_size})")
    if scales is None:
        which = torch.zeros(len(keypoints), dtype=torch.long, device=img.device)
    else:
        level_scale = torch.tensor([32 / s for s, *_ in levels], device=img.device)
        which = (scales.to(img.device).reshape(-1, 1).float().log() - level_scale.log()).abs().argmin(1)
    # align_corners=False normalised coordinates are the same at every level: (x + 0.5) / W * 2 - 1
    grid = (keypoints + 0.5) / torch.tensor([W, H], device=img.device) * 2 - 1
    out = torch.zeros(len(keypoints), getattr(net, "dim", 128), device=img.device)
    last = int(which.max()) if len(which) else -1
    for k, (_, level_img) in enumerate(_levels_images(img, conf)):
        if k > last:
            break
        sel = (which == k).nonzero(as_tuple=True)[0]
        if len(sel):
            D = net(_channels_last(level_img))["descriptors"]
            d = F.grid_sample(D, grid[sel].view(1, 1, -1, 2), mode="bilinear", align_corners=False)[0, :, 0].t()
            out[sel] = F.normalize(d, dim=1)
    return out


class R2D2Extractor:
    """The ``Extractor`` of the registry for R2D2 (see ``registry.py``)."""

    name = "r2d2"
    descriptor_dim = 128

    def __init__(self, weights: str | Path, max_keypoints: int = 5000, device: str | None = None,
                 conf: MultiscaleConfig = MultiscaleConfig()):
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.weights, self.max_keypoints, self.conf = Path(weights), max_keypoints, conf
        self.net = load_r2d2(weights, self.device)
        self.fused = FusedR2D2(self.net).eval()
        if self.device.type == "cpu":
            self.fused = self.fused.to(memory_format=torch.channels_last)

    def _check(self, image: np.ndarray) -> None:
        h, w = np.asarray(image).shape[:2]
        if not any(lv[3] for lv in pyramid(h, w, self.conf)):
            raise InputError(f"image {w}x{h} is too small for R2D2's pyramid (longest side must be >= "
                             f"{self.conf.min_size} px at a scale <= {self.conf.max_scale})")

    def extract(self, image: np.ndarray) -> dict[str, np.ndarray]:
        self._check(image)
        res = extract_multiscale(self.fused, to_tensor(image, self.device), self.max_keypoints, self.conf)
        res = {k: v.cpu().numpy() for k, v in res.items()}
        res["descriptors"] = np.ascontiguousarray(res["descriptors"].T)  # hloc layout D x N
        return res

    def describe(self, image: np.ndarray, keypoints: np.ndarray, scales: np.ndarray | None = None) -> np.ndarray:
        self._check(image)
        d = describe_at(self.fused, to_tensor(image, self.device), torch.as_tensor(keypoints),
                        None if scales is None else torch.as_tensor(scales), self.conf)
        return np.ascontiguousarray(d.cpu().numpy().T)
