"""``icdc train-extractor``: train R2D2 (iCDC's adapted loss) or SiLK on correspondence datasets.

    icdc train-extractor --data DATA_DIR... --extractor r2d2 --out CKPT_DIR [--init W] [--steps N] [--minutes M]
    torchrun --nproc_per_node 2 -m icdc_ros train-extractor ...     # DDP (gloo on CPU, nccl on CUDA)

R2D2 starts from the official weights by default (the paper fine-tunes them; ``--init none`` starts from
random weights); SiLK starts from scratch (its published weights are not reachable here). Each step
draws ``batch`` pairs, augments them (``augment.py``) and takes one Adam step (naver/r2d2's lr 1e-4,
weight decay 5e-4). ``--sampler`` (R2D2 only; docs/training.md): ``r2d2`` (default) is naver/r2d2's own
pipeline — its augmentation (``augment.R2D2_AUGMENT``: tilt, pixel noise, colour jitter, scale-matched
crops) and its AP sampler over the pairs' dense flow (``r2d2_sampler``), with only the losses adapted
(``ICDCLoss``); ``ours`` samples up to 128 of the correspondences with one positive each
(``losses.ReliabilityLoss``) and our augmentation (random homography, Gaussian noise). SiLK always
trains with ours. Everything random is a function of (seed, rank, step), so a resumed run continues
the same sequence (with a ``--steps`` budget, a run resumed after a kill ends on the weights of an
uninterrupted one, bit for bit; ``--minutes`` stops where the clock says). ``CKPT_DIR/latest.pt`` is
always the newest complete checkpoint (written to a temporary file and renamed); ``step_<N>.pt`` keep
the last few. A checkpoint holds only tensors and plain values (``torch.load(weights_only=True)``):
``extractor``, ``arch`` (R2D2: mchan, dim — what ``load_r2d2`` reads) or ``silk_arch``, ``state_dict``,
``optimizer``, ``step``, ``world`` (ranks), ``config``, ``counters``, ``history`` ([step, held-out loss] rows). Held-out
loss: a fixed, deterministically augmented set of held-out pairs (``dataset.is_held_out``), in eval
mode, logged at the start and every ``val_every`` steps.

Bad input is counted, never fatal: a pair whose file is missing, an empty pair or one with too few
correspondences after cropping (redrawn), a non-finite loss or gradient (the step is skipped — no
optimiser step, and the BN running statistics its forward pass moved are put back; under DDP the decision
is all-reduced, so every rank skips together and the weights stay identical across ranks).

CPU defaults (bench/RESULTS_train.md): see ``DEVICE_DEFAULTS``; bf16 autocast only where the CPU has
native bf16 (``avx512_bf16`` / ``amx_bf16``) or on a CUDA device that supports it.
"""
from __future__ import annotations

import argparse
import hashlib
import io
import math
import os
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
from tqdm import tqdm

from icdc_ros.features.augment import R2D2_AUGMENT, AugmentConfig, TrainPair, augment_pair
from icdc_ros.features.dataset import CorrespondenceDataset
from icdc_ros.features.losses import ICDCLoss, R2D2LossConfig
from icdc_ros.features.r2d2 import R2D2Net, load_r2d2
from icdc_ros.features.r2d2_sampler import NghSamplerConfig, SampledReliabilityLoss
from icdc_ros.features.registry import R2D2_DEFAULT_WEIGHTS
from icdc_ros.features.silk import SiLKLoss, SiLKLossConfig, SiLKNet, arch_dict, load_silk
from icdc_ros.utils import InputError, atomic_write_bytes, load_weights_only, logger, remove_leftovers

EXTRACTORS = ("r2d2", "silk")
PRECISIONS = ("auto", "fp32", "bf16")
SAMPLERS = ("r2d2", "ours")   # R2D2's pipeline: naver/r2d2's (sampler + augmentation) or our own
# Sized so that a CPU step stays at a few seconds, for training "in minutes" (bench/RESULTS_train.md).
DEVICE_DEFAULTS = {"cpu": dict(batch=2, crop=128, steps=300, silk_width=0.5),
                   "cuda": dict(batch=8, crop=192, steps=20000, silk_width=1.0)}


@dataclass
class TrainConfig:
    extractor: str = "r2d2"
    init: str | None = None          # weights to start from; None = R2D2's official weights / SiLK scratch; "none"
    steps: int | None = None         # None = the device default
    minutes: float = 0.0             # wall-clock limit (0 = none)
    batch: int | None = None
    crop: int | None = None
    lr: float = 1e-4                 # naver/r2d2
    weight_decay: float = 5e-4       # naver/r2d2
    seed: int = 0
    held_out_fraction: float = 0.1
    val_pairs: int = 8
    val_every: int = 50
    checkpoint_every: int = 50
    keep_checkpoints: int = 3
    precision: str = "auto"
    device: str | None = None
    mchan: int = 4                   # R2D2 width (official 4) when not initialised from weights
    silk_width: float | None = None  # SiLK width multiplier (None = the device default)
    freeze_layers: int = 0           # R2D2: first k trunk convs frozen (CPU speed)
    cross_peaky: bool = False
    cross_reliability_grad: bool = False
    augment: dict = field(default_factory=dict)   # AugmentConfig overrides (scale_range, noise_std, ...)
    sampler: str = "r2d2"            # R2D2: "r2d2" = naver/r2d2's sampler + augmentation, "ours" = our own

    def resolved(self, device: torch.device) -> "TrainConfig":
        d = DEVICE_DEFAULTS["cuda" if device.type == "cuda" else "cpu"]
        return replace(self, steps=self.steps if self.steps is not None else d["steps"],
                       batch=self.batch or d["batch"], crop=self.crop or d["crop"],
                       silk_width=self.silk_width or d["silk_width"])

    def r2d2_pipeline(self) -> bool:
        """Does this run use naver/r2d2's sampler and augmentation (R2D2 with ``sampler="r2d2"``)?"""
        if self.sampler not in SAMPLERS:
            raise InputError(f"sampler must be one of {SAMPLERS}, got {self.sampler!r}")
        return self.extractor == "r2d2" and self.sampler == "r2d2"

    def augment_config(self) -> AugmentConfig:
        """The augmentation: naver/r2d2's (``R2D2_AUGMENT``) or ours as the base, ``augment`` overriding."""
        aug = {**(R2D2_AUGMENT if self.r2d2_pipeline() else {}), **self.augment}
        if "scale_range" in aug:
            aug["scale_range"] = tuple(aug["scale_range"])
        return AugmentConfig(crop=int(self.crop), **aug)


def native_bf16(device: torch.device) -> bool:
    """Does bf16 autocast run natively here (CUDA bf16, or a CPU with avx512_bf16 / amx_bf16)?"""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def choose_precision(requested: str, device: torch.device) -> str:
    if requested not in PRECISIONS:
        raise InputError(f"precision must be one of {PRECISIONS}, got {requested!r}")
    return ("bf16" if native_bf16(device) else "fp32") if requested == "auto" else requested


# ------------------------------------------------------------------------------------- models
def build_model(cfg: TrainConfig, device: torch.device) -> nn.Module:
    """The network to train: from ``cfg.init`` weights, the default ones, or random (seeded)."""
    torch.manual_seed(cfg.seed)
    init = cfg.init if cfg.init not in ("", "none", "scratch") else None
    if cfg.extractor == "r2d2":
        if cfg.init is None and R2D2_DEFAULT_WEIGHTS.is_file():
            init = str(R2D2_DEFAULT_WEIGHTS)
        if init:
            _refuse_other_architecture(init, "r2d2")
            net = load_r2d2(init, device)
        else:
            net = R2D2Net(mchan=cfg.mchan).to(device)
        for conv in list(net.convs)[: cfg.freeze_layers]:
            conv.requires_grad_(False)
    elif cfg.extractor == "silk":
        net = load_silk(init, device) if init else SiLKNet(width=cfg.silk_width).to(device)
    else:
        raise InputError(f"--extractor must be one of {EXTRACTORS}, got {cfg.extractor!r}")
    if init:
        logger.info("%s initialised from %s", cfg.extractor, init)
    return net.train()


def _refuse_other_architecture(path: str, extractor: str) -> None:
    try:
        ckpt = load_weights_only(path, "--init checkpoint")
    except InputError:
        return  # the loader reports unreadable files
    other = ckpt.get("extractor") if isinstance(ckpt, dict) else None
    if other and other != extractor:
        raise InputError(f"--init {path} is a {other} checkpoint; --extractor {extractor} needs a {extractor} one")


def arch_of(net: nn.Module) -> dict:
    return {"silk_arch": arch_dict(net)} if isinstance(net, SiLKNet) else {"arch": dict(mchan=net.mchan, dim=net.dim)}


def build_loss(cfg: TrainConfig) -> nn.Module:
    if cfg.extractor == "r2d2":
        lc = R2D2LossConfig(cross_peaky=cfg.cross_peaky, cross_reliability_grad=cfg.cross_reliability_grad)
        dense = SampledReliabilityLoss(NghSamplerConfig(), lc.kappa, lc.nq) if cfg.r2d2_pipeline() else None
        return ICDCLoss(lc, dense_rel=dense)
    return SiLKLoss(SiLKLossConfig())


def state_sha256(state: dict) -> str:
    """A hash of a state dict's tensors (names, values): equal iff the weights are equal."""
    h = hashlib.sha256()
    for k in sorted(state):
        h.update(k.encode())
        h.update(state[k].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


# ------------------------------------------------------------------------------------ trainer
class Trainer:
    """One training run (offline, online or one DDP rank). ``fit`` loops; the node calls ``train_step``."""

    def __init__(self, cfg: TrainConfig, out_dir: str | Path, dataset: CorrespondenceDataset,
                 resume: bool = False, overwrite: bool = False):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        want = cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")
        if want == "cuda" and self.world > 1:
            want = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
        self.device = torch.device(want)
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
        self.cfg = cfg.resolved(self.device)
        self.precision = choose_precision(self.cfg.precision, self.device)
        self.aug = self.cfg.augment_config()
        self.out_dir, self.dataset = Path(out_dir), dataset
        self.counters: Counter = Counter()
        self.history: list[list[float]] = []
        self.step = 0
        latest = self.out_dir / "latest.pt"
        if latest.exists() and not (resume or overwrite):
            raise InputError(f"{self.out_dir} already holds checkpoints; pass --resume to continue or --overwrite")
        if self.rank == 0:
            remove_leftovers(self.out_dir, ".*.pt.*.tmp")  # checkpoint temporaries; one run owns the directory
        self.net = build_model(self.cfg, self.device)
        self.loss_fn = build_loss(self.cfg).to(self.device)
        params = [p for p in self.net.parameters() if p.requires_grad]
        self.opt = torch.optim.Adam(params, lr=self.cfg.lr, weight_decay=self.cfg.weight_decay)
        if latest.exists() and resume:
            self._resume(latest)
        elif latest.exists() and overwrite and self.rank == 0:
            for f in self.out_dir.glob("*.pt"):
                f.unlink()
        self.model = self.net
        if self.world > 1:
            if not dist.is_initialized():
                dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
            # R2D2: a rank whose batch holds only cross-domain pairs gives the heads no gradient (by design)
            self.model = nn.parallel.DistributedDataParallel(
                self.net, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=self.cfg.extractor == "r2d2")
        self.pool: list[int] = []
        self.val_indices: list[int] = []
        self.val_set: list[TrainPair] = []
        self.set_pool()

    # --- data ---------------------------------------------------------------------------------
    def set_pool(self, indices: list[int] | None = None) -> None:
        """Training indices (default: the dataset's training split); held-out pairs never train."""
        train, val = self.dataset.split(self.cfg.held_out_fraction)
        if not val and len(train) > 1 and self.cfg.held_out_fraction > 0:  # a tiny dataset still holds one out
            val = [min(train, key=lambda i: hashlib.sha1(self.dataset.entries[i][1]["pair_id"].encode()).digest())]
            train = [i for i in train if i not in val]
        held = set(val)
        self.pool = [i for i in (train if indices is None else indices) if i not in held]
        if val[: self.cfg.val_pairs] != self.val_indices[: self.cfg.val_pairs]:  # the first val_pairs held-out pairs
            self.val_set = self._make_val_set(val)
        self.val_indices = val

    def _make_val_set(self, indices: list[int]) -> list[TrainPair]:
        out = []
        for k, i in enumerate(indices[: self.cfg.val_pairs]):
            sample = self.dataset.load(i)
            for t in range(20):  # a held-out pair with few correspondences needs a lucky crop (tiny images)
                pair = sample and augment_pair(sample, self.aug, np.random.default_rng([self.cfg.seed, 7919, k, t]))
                if pair is not None:
                    out.append(pair)
                    break
        return out

    def sample_batch(self, step: int) -> list[TrainPair]:
        """``batch`` augmented pairs drawn from the pool, deterministically from (seed, rank, step)."""
        if not self.pool:
            raise InputError("no training pairs (the datasets are empty or every pair is held out)")
        rng = np.random.default_rng([self.cfg.seed, self.rank, step])
        pairs, tries = [], 0
        while len(pairs) < self.cfg.batch and tries < 10 * self.cfg.batch:
            tries += 1
            sample = self.dataset.load(self.pool[rng.integers(len(self.pool))])
            if sample is None:
                self.counters["pairs_unreadable_or_empty"] += 1
                continue
            pair = augment_pair(sample, self.aug, rng)
            if pair is None:
                self.counters["pairs_too_few_matches_after_crop"] += 1
                continue
            pairs.append(pair)
        return pairs

    # --- optimisation -------------------------------------------------------------------------
    def _forward_loss(self, model: nn.Module, pairs: list[TrainPair], generator: torch.Generator):
        B = len(pairs)
        x = torch.stack([p.image_i for p in pairs] + [p.image_j for p in pairs]).to(self.device)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            out = model(x)
        out = {k: v.float() for k, v in out.items()}
        out_i, out_j = {k: v[:B] for k, v in out.items()}, {k: v[B:] for k, v in out.items()}
        dense = {}
        if getattr(self.loss_fn, "dense_rel", None) is not None:
            dense = dict(flows=torch.stack([p.aflow for p in pairs]).to(self.device),
                         valid_j=torch.stack([p.valid_j for p in pairs]).to(self.device))
        return self.loss_fn(out_i, out_j, [p.matches.to(self.device) for p in pairs], [p.intra for p in pairs],
                            generator, **dense)

    def train_step(self, pairs: list[TrainPair]) -> dict | None:
        """One Adam step on ``pairs``; None if skipped (no pairs, or a non-finite loss / gradient)."""
        self.step += 1
        if not pairs:
            self.counters["batches_empty"] += 1
            if self.world == 1:
                return None
        gen = torch.Generator().manual_seed(hash((self.cfg.seed, self.rank, self.step)) & 0x7FFFFFFF)
        self.model.train()
        self.opt.zero_grad(set_to_none=False)
        buffers = [b.detach().clone() for b in self.net.buffers()]  # BN statistics: a skipped step keeps them
        if pairs:
            loss, parts = self._forward_loss(self.model, pairs, gen)
        else:  # an empty batch on one DDP rank still joins the all-reduce with zero gradients
            loss, parts = sum(p.sum() * 0 for p in self.net.parameters()), {}
        loss.backward()
        finite = torch.tensor([math.isfinite(loss.item())] + [bool(torch.isfinite(p.grad).all())
                              for p in self.net.parameters() if p.grad is not None]).all()
        if self.world > 1:
            flag = finite.float().reshape(1)
            dist.all_reduce(flag, op=dist.ReduceOp.MIN)
            finite = bool(flag.item())
        if not finite:
            self.counters["batches_non_finite"] += 1
            logger.warning("step %d: non-finite loss or gradient; batch skipped", self.step)
            self.opt.zero_grad()
            with torch.no_grad():  # the forward pass moved the BN running statistics (NaN, for a NaN batch)
                for b, saved in zip(self.net.buffers(), buffers):
                    b.copy_(saved)
            return None
        self.opt.step()
        self.counters["steps_trained"] += 1
        return dict(loss=loss.item(), **parts)

    @torch.no_grad()
    def validate(self) -> float | None:
        """Mean loss on the fixed held-out set (eval mode), or None without held-out pairs."""
        if not self.val_set:
            return None
        self.net.eval()
        losses = []
        for k in range(0, len(self.val_set), self.cfg.batch):
            gen = torch.Generator().manual_seed(self.cfg.seed * 1000 + k)
            loss, _ = self._forward_loss(self.net, self.val_set[k:k + self.cfg.batch], gen)
            losses.append(float(loss) * len(self.val_set[k:k + self.cfg.batch]))
        self.net.train()
        value = sum(losses) / len(self.val_set)
        self.history.append([self.step, value])
        return value

    # --- checkpoints --------------------------------------------------------------------------
    def _sync_buffers(self) -> None:
        """DDP keeps parameters equal; BN running statistics are rank 0's (broadcast) in a checkpoint."""
        if self.world > 1:
            for b in self.net.buffers():
                dist.broadcast(b.data, 0)

    def checkpoint_dict(self) -> dict:
        return dict(extractor=self.cfg.extractor, **arch_of(self.net), state_dict=self.net.state_dict(),
                    optimizer=self.opt.state_dict(), step=self.step, world=self.world, config=_plain(asdict(self.cfg)),
                    counters=dict(self.counters), history=[list(map(float, h)) for h in self.history])

    def save_checkpoint(self) -> dict | None:
        """Write ``step_<N>.pt`` and ``latest.pt`` atomically (rank 0); returns {path, step, sha256}."""
        self._sync_buffers()
        info = None
        if self.rank == 0:
            buf = io.BytesIO()
            torch.save(self.checkpoint_dict(), buf)
            data = buf.getvalue()
            path = self.out_dir / f"step_{self.step:07d}.pt"
            atomic_write_bytes(path, data)
            atomic_write_bytes(self.out_dir / "latest.pt", data)
            for old in sorted(self.out_dir.glob("step_*.pt"))[: -self.cfg.keep_checkpoints]:
                old.unlink(missing_ok=True)
            info = dict(path=str((self.out_dir / "latest.pt").resolve()), step=self.step,
                        sha256=hashlib.sha256(data).hexdigest(), step_path=str(path.resolve()))
        if self.world > 1:
            dist.barrier()
        return info

    def _resume(self, path: Path) -> None:
        ckpt = load_weights_only(path, "training checkpoint")
        if ckpt.get("extractor") != self.cfg.extractor:
            raise InputError(f"cannot resume {path}: it trains {ckpt.get('extractor')}, not {self.cfg.extractor}")
        try:
            self.net.load_state_dict(ckpt["state_dict"])
        except RuntimeError as exc:
            raise InputError(f"cannot resume {path}: its network does not fit this configuration ({exc})") from exc
        self.opt.load_state_dict(ckpt["optimizer"])
        self.step = int(ckpt["step"])
        self.counters.update(ckpt.get("counters", {}))
        self.history = [list(h) for h in ckpt.get("history", [])]
        logger.info("resumed %s at step %d", path, self.step)

    # --- the offline loop ---------------------------------------------------------------------
    def fit(self, on_checkpoint=None) -> dict:
        cfg, t0 = self.cfg, time.monotonic()
        logger.info("training %s on %s: %d train / %d held-out pairs, batch %d × %d², %s, %d steps%s, world %d",
                    cfg.extractor, self.device, len(self.pool), len(self.val_indices), cfg.batch, cfg.crop,
                    self.precision, cfg.steps, f" or {cfg.minutes} min" if cfg.minutes else "", self.world)
        initial = self.validate() if self.rank == 0 and self.step == 0 else None
        bar = tqdm(total=cfg.steps, initial=self.step, desc=f"train {cfg.extractor}", unit="step",
                   disable=self.rank != 0)
        last, val_step, val = None, None, None
        while self.step < cfg.steps and not self._out_of_time(t0):
            res = self.train_step(self.sample_batch(self.step + 1))
            bar.update(1)
            if res:
                bar.set_postfix(loss=f"{res['loss']:.3f}")
            if self.rank == 0 and self.step % cfg.val_every == 0:
                val, val_step = self.validate(), self.step
                if val is not None:
                    logger.info("step %d: held-out loss %.4f", self.step, val)
            if self.step % cfg.checkpoint_every == 0:
                last = self.save_checkpoint()
                if on_checkpoint and last:
                    on_checkpoint(last)
        bar.close()
        # the loss of the last step's weights: validated in the loop already when it ended on val_every
        final = (val if val_step == self.step else self.validate()) if self.rank == 0 else None
        if last is None or last["step"] != self.step:
            last = self.save_checkpoint()
        return dict(step=self.step, batch=cfg.batch, crop=cfg.crop, lr=cfg.lr, world=self.world,
                    pairs_seen=self.step * cfg.batch * self.world,
                    initial_val=initial, final_val=final, counters=dict(self.counters),
                    skipped=dict(self.dataset.skipped), checkpoint=last, seconds=time.monotonic() - t0,
                    weights_sha256=state_sha256(self.net.state_dict()))

    def _out_of_time(self, t0: float) -> bool:
        over = bool(self.cfg.minutes) and time.monotonic() - t0 > 60 * self.cfg.minutes
        if self.world > 1:  # every rank stops at the same step
            flag = torch.tensor([float(over)])
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            over = bool(flag.item())
        return over


def _plain(d):
    """A config dict with only weights_only-loadable values (tuples → lists, None kept)."""
    if isinstance(d, dict):
        return {k: _plain(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_plain(v) for v in d]
    return d


# ------------------------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", nargs="+", required=True, metavar="DATA_DIR", help="correspondence datasets (docs/design.md §5)")
    parser.add_argument("--extractor", choices=EXTRACTORS, default="r2d2")
    parser.add_argument("--out", required=True, metavar="CKPT_DIR", help="checkpoint directory (latest.pt = newest)")
    parser.add_argument("--init", metavar="W", help="initial weights (R2D2 default: the official ones; 'none' = random)")
    parser.add_argument("--steps", type=int, help=f"training steps (default: CPU {DEVICE_DEFAULTS['cpu']['steps']}, "
                                                  f"CUDA {DEVICE_DEFAULTS['cuda']['steps']})")
    parser.add_argument("--minutes", type=float, default=0.0, help="stop after this many minutes (0 = no limit)")
    parser.add_argument("--batch", type=int, help="pairs per step (per DDP rank)")
    parser.add_argument("--crop", type=int, help="crop side in pixels")
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--held-out", type=float, default=0.1, help="fraction of pairs held out for validation")
    parser.add_argument("--val-every", type=int, default=50)
    parser.add_argument("--checkpoint-every", type=int, default=50)
    parser.add_argument("--precision", choices=PRECISIONS, default="auto", help="auto = bf16 only where native")
    parser.add_argument("--device", help="cpu | cuda (default: cuda when present)")
    parser.add_argument("--mchan", type=int, default=4, help="R2D2 width without --init (official: 4)")
    parser.add_argument("--silk-width", type=float, help="SiLK width multiplier (default: CPU 0.5, CUDA 1)")
    parser.add_argument("--freeze-layers", type=int, default=0, help="R2D2: freeze the first K trunk convs")
    parser.add_argument("--sampler", choices=SAMPLERS, default=TrainConfig.sampler,
                        help="R2D2: naver/r2d2's sampler + augmentation (r2d2) or our own (ours); docs/training.md")
    parser.add_argument("--cross-peaky", action="store_true", help="keep L_peaky on cross-domain pairs")
    parser.add_argument("--cross-reliability-grad", action="store_true",
                        help="let the reliability learn from cross-domain pairs (the main text's reading)")
    parser.add_argument("--noise", type=float, help="pixel noise std (grey levels)")
    parser.add_argument("--color-jitter", type=float, help="colour jitter amplitude (0 = off)")
    parser.add_argument("--homography", type=float, help="random homography corner displacement (fraction of crop)")
    parser.add_argument("--threads", type=int, help="CPU intra-op threads (torch.set_num_threads; 1 is often faster "
                                                    "on a CPU shared with other jobs)")
    parser.add_argument("--resume", action="store_true", help="continue from CKPT_DIR/latest.pt")
    parser.add_argument("--overwrite", action="store_true", help="start afresh in an existing CKPT_DIR")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    aug = {k: v for k, v in dict(noise_std=args.noise, color_jitter=args.color_jitter,
                                 homography_px=args.homography).items() if v is not None}
    return TrainConfig(extractor=args.extractor, init=args.init, steps=args.steps, minutes=args.minutes,
                       batch=args.batch, crop=args.crop, lr=args.lr, seed=args.seed, held_out_fraction=args.held_out,
                       val_every=args.val_every, checkpoint_every=args.checkpoint_every, precision=args.precision,
                       device=args.device, mchan=args.mchan, silk_width=args.silk_width,
                       freeze_layers=args.freeze_layers, cross_peaky=args.cross_peaky,
                       cross_reliability_grad=args.cross_reliability_grad, augment=aug, sampler=args.sampler)


def train(cfg: TrainConfig, data_dirs: list, out_dir: str | Path, resume: bool = False, overwrite: bool = False) -> dict:
    """The library entry point (CLI, DDP ranks, tests): builds the dataset and trainer, runs ``fit``."""
    trainer = Trainer(cfg, out_dir, CorrespondenceDataset(data_dirs), resume=resume, overwrite=overwrite)
    return trainer.fit()


def run(args: argparse.Namespace) -> int:
    if (args.steps is not None and args.steps < 0) or args.minutes < 0:
        raise InputError("--steps and --minutes must be >= 0")
    if args.threads:
        torch.set_num_threads(args.threads)
    res = train(config_from_args(args), args.data, args.out, resume=args.resume, overwrite=args.overwrite)
    logger.info("rank %s/%s weights sha256 %s", os.environ.get("RANK", "0"), os.environ.get("WORLD_SIZE", "1"),
                res["weights_sha256"])
    if int(os.environ.get("RANK", "0")) == 0:
        fmt = lambda v: "n/a" if v is None else f"{v:.4f}"  # noqa: E731
        logger.info("done: step %d, held-out loss %s → %s, %s, skipped %s; %s", res["step"], fmt(res["initial_val"]),
                    fmt(res["final_val"]), res["counters"], res["skipped"], res["checkpoint"]["path"])
    if dist.is_initialized():
        dist.destroy_process_group()
    return 0


__all__ = ["TrainConfig", "Trainer", "train", "add_arguments", "run", "DEVICE_DEFAULTS", "SAMPLERS", "native_bf16",
           "state_sha256"]
