"""A SiLK-style extractor (Gleize et al., "SiLK: Simple Learned Keypoints", ICCV 2023), written anew.

Network (reads like SiLK's figure): a VGG-like trunk of 3×3 conv + BN + ReLU layers without pooling
(so every output stays at the input resolution; SiLK's default trunk is unpadded and loses a border,
ours pads), then two heads on the trunk feature:

    keypoint logits  k = conv1×1(relu(conv3×3(f)))           (B, 1, H, W)
    descriptors      D = normalise(conv1×1(relu(conv3×3(f))))  (B, dim, H, W)

Loss, for correspondences p_k ↔ p′_k (rounded to pixels q_k, q′_k):

    L_desc = InfoNCE both ways: −log softmax_j(⟨D(q_k), D′_j⟩/τ)[q′_k], and I′ → I alike (τ = temperature)
    L_kp   = BCE(k(q_k), y_k) + BCE(k′(q′_k), y_k), y_k = 1 iff q_k and q′_k are mutual nearest
             neighbours of each other's descriptors over the whole other image (the match is "correct")

Similarities of the queries against all H×W pixels are computed in blocks of ``block_size`` queries
under activation checkpointing, so memory is O(block_size · H · W), not O((H·W)²).
SiLK's published weights are not reachable here: this extractor is trained from scratch.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from icdc_ros.utils import InputError, load_weights_only

ARCHITECTURE = "silk"


@dataclass(frozen=True)
class SiLKArch:
    channels: tuple[int, ...] = (64, 64, 128, 128)  # SiLK's VGG-4 widths
    dim: int = 128
    width: float = 1.0                             # width multiplier (CPU defaults use < 1)

    def widths(self) -> list[int]:
        return [max(8, int(round(c * self.width))) for c in self.channels]


class SiLKNet(nn.Module):
    """Input (B, 3, H, W) normalised RGB → dict(descriptors (B, dim, H, W), logits (B, 1, H, W))."""

    def __init__(self, channels: tuple[int, ...] = SiLKArch.channels, dim: int = 128, width: float = 1.0):
        super().__init__()
        self.arch = SiLKArch(tuple(channels), dim, width)
        layers, cin = [], 3
        for c in self.arch.widths():
            layers += [nn.Conv2d(cin, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU(inplace=True)]
            cin = c
        self.trunk = nn.Sequential(*layers)

        def head(cout: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(cin, cin, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(cin, cout, 1))
        self.keypoint_head, self.descriptor_head = head(1), head(dim)
        self.dim = dim

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        f = self.trunk(x)
        return dict(descriptors=F.normalize(self.descriptor_head(f), dim=1), logits=self.keypoint_head(f))


def _block_stats(q: torch.Tensor, keys: torch.Tensor, inv_t: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(logsumexp_j ⟨q, k_j⟩/τ, argmax_j) for a block of queries (b, C) against all keys (M, C)."""
    s = q @ keys.t() * inv_t
    return torch.logsumexp(s, 1), s.detach().argmax(1).to(s.dtype)


@dataclass(frozen=True)
class SiLKLossConfig:
    temperature: float = 0.1   # ours (SiLK tunes τ); InfoNCE softmax temperature
    block_size: int = 256      # queries per similarity block
    n_queries: int = 1024      # correspondences used per pair
    w_keypoint: float = 1.0


class SiLKLoss(nn.Module):
    """L = L_desc + w·L_kp over a batch (mean over pairs); see module docstring. Domains are not told apart."""

    def __init__(self, cfg: SiLKLossConfig = SiLKLossConfig()):
        super().__init__()
        self.cfg = cfg

    def _direction(self, D_q: torch.Tensor, D_k: torch.Tensor, iq: torch.Tensor, ik: torch.Tensor):
        """InfoNCE terms and NN indices for queries at flat pixels iq of D_q (C, HW) against all of D_k."""
        inv_t = 1.0 / self.cfg.temperature
        q, keys = D_q[:, iq].t(), D_k.t()
        lse, nn_idx = [], []
        for s in range(0, len(iq), self.cfg.block_size):
            blk = q[s:s + self.cfg.block_size]
            if torch.is_grad_enabled() and blk.requires_grad:
                out = checkpoint(_block_stats, blk, keys, inv_t, use_reentrant=False)
            else:
                out = _block_stats(blk, keys, inv_t)
            lse.append(out[0])
            nn_idx.append(out[1].long())
        pos = (q * keys[ik]).sum(1) * inv_t
        return (torch.cat(lse) - pos), torch.cat(nn_idx)

    def pair(self, D: torch.Tensor, D_p: torch.Tensor, K: torch.Tensor, K_p: torch.Tensor, m: torch.Tensor,
             generator=None) -> tuple[torch.Tensor, dict]:
        """One pair: descriptors D, D′ (C, H, W), keypoint logits K, K′ (1, H, W), matches N×4."""
        C, H, W = D.shape
        if len(m) > self.cfg.n_queries:
            m = m[torch.randperm(len(m), generator=generator)[: self.cfg.n_queries].to(m.device)]
        qi = torch.round(m[:, :2]).long()
        qj = torch.round(m[:, 2:]).long()
        ii = qi[:, 1].clamp(0, H - 1) * W + qi[:, 0].clamp(0, W - 1)
        ij = qj[:, 1].clamp(0, H - 1) * W + qj[:, 0].clamp(0, W - 1)
        Df, Dpf = D.reshape(C, -1), D_p.reshape(C, -1)
        nce_ij, nn_ij = self._direction(Df, Dpf, ii, ij)
        nce_ji, nn_ji = self._direction(Dpf, Df, ij, ii)
        desc = 0.5 * (nce_ij.mean() + nce_ji.mean())
        y = ((nn_ij == ij) & (nn_ji == ii)).to(D.dtype)  # mutual nearest neighbours on the true match
        k_i, k_j = K.reshape(-1)[ii], K_p.reshape(-1)[ij]
        kp = 0.5 * (F.binary_cross_entropy_with_logits(k_i, y) + F.binary_cross_entropy_with_logits(k_j, y))
        return desc + self.cfg.w_keypoint * kp, dict(desc=desc.item(), keypoint=kp.item(), mnn_acc=y.mean().item())

    def forward(self, out_i: dict, out_j: dict, matches: list[torch.Tensor], intra: list[bool],
                generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        losses, parts = [], dict(desc=0.0, keypoint=0.0, mnn_acc=0.0)
        maps = [o[k].unbind(0) for o in (out_i, out_j) for k in ("descriptors", "logits")]
        for b, m in enumerate(matches):
            loss, p = self.pair(maps[0][b], maps[2][b], maps[1][b], maps[3][b], m, generator)
            losses.append(loss)
            for k in parts:
                parts[k] += p[k] / len(matches)
        return torch.stack(losses).mean(), parts


# ---------------------------------------------------------------------------------------- loading
def load_silk(path: str | Path, device: str | torch.device | None = None) -> SiLKNet:
    """A SiLK checkpoint written by ``icdc train-extractor --extractor silk`` (weights_only), eval mode."""
    path = Path(path)
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    ckpt = load_weights_only(path, "SiLK weights")
    if not isinstance(ckpt, dict) or ckpt.get("extractor") != ARCHITECTURE:
        got = ckpt.get("extractor", ckpt.get("net", "an unnamed network")) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise InputError(f"checkpoint {path} holds {got}, not a {ARCHITECTURE} network")
    arch, state = ckpt.get("silk_arch"), ckpt.get("state_dict")
    if not isinstance(arch, dict) or not isinstance(state, dict):
        raise InputError(f"checkpoint {path} lacks its {'silk_arch' if not isinstance(arch, dict) else 'state_dict'} "
                         f"entry (damaged, or not written by icdc train-extractor)")
    try:
        net = SiLKNet(**arch)
    except (TypeError, ValueError) as exc:
        raise InputError(f"checkpoint {path}: silk_arch {arch} does not build a SiLKNet ({exc})") from exc
    state = {k.removeprefix("module."): v for k, v in state.items()}
    try:
        net.load_state_dict(state)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        raise InputError(f"checkpoint {path} does not fit SiLKNet({arch}): "
                         f"{' '.join(x.strip() for x in first[:3])}") from exc
    return net.eval().to(device)


class SiLKExtractor:
    """The registry's ``Extractor`` for SiLK: single scale, keypoints = local maxima (radius ``nms_px``) of σ(k)."""

    name = "silk"

    def __init__(self, weights: str | Path, max_keypoints: int = 5000, device: str | None = None,
                 nms_px: int = 4, min_score: float = 0.0):
        from icdc_ros.features.r2d2 import to_tensor
        self._to_tensor = to_tensor
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.net = load_silk(weights, self.device)
        self.descriptor_dim = self.net.dim
        self.max_keypoints, self.nms_px, self.min_score = max_keypoints, nms_px, min_score

    @torch.inference_mode()
    def extract(self, image: np.ndarray) -> dict[str, np.ndarray]:
        out = self.net(self._to_tensor(image, self.device))
        prob = torch.sigmoid(out["logits"])[0, 0]
        r = self.nms_px
        peak = (prob == F.max_pool2d(prob[None], 2 * r + 1, stride=1, padding=r)[0]) & (prob > self.min_score)
        y, x = peak.nonzero(as_tuple=True)
        scores = prob[y, x]
        order = torch.argsort(scores, descending=True)[: self.max_keypoints or None]
        y, x, scores = y[order], x[order], scores[order]
        desc = out["descriptors"][0][:, y, x]
        return dict(keypoints=torch.stack([x, y], 1).float().cpu().numpy(), scores=scores.cpu().numpy(),
                    descriptors=np.ascontiguousarray(desc.cpu().numpy()))

    @torch.inference_mode()
    def describe(self, image: np.ndarray, keypoints: np.ndarray, scales: np.ndarray | None = None) -> np.ndarray:
        from icdc_ros.features.losses import sample_at
        D = self.net(self._to_tensor(image, self.device))["descriptors"][0]
        d = F.normalize(sample_at(D, torch.as_tensor(keypoints, dtype=torch.float32, device=self.device)), dim=1)
        return np.ascontiguousarray(d.t().cpu().numpy())


def arch_dict(net: SiLKNet) -> dict:
    a = asdict(net.arch)
    a["channels"] = list(a["channels"])
    return a


def build_silk(weights, max_keypoints: int = 5000, device: str | None = None, **options) -> SiLKExtractor:
    """Registry factory: SiLK needs ``--weights`` (a checkpoint of ``icdc train-extractor --extractor silk``)."""
    if weights is None:
        raise InputError("extractor silk needs --weights CKPT (train one with icdc train-extractor --extractor silk; "
                         "SiLK's published weights are not available here)")
    return SiLKExtractor(weights, max_keypoints=max_keypoints, device=device, **options)
