"""``icdc train-nerf``: one hash-grid NeRF per block per trajectory, photometric + sparse depth loss.

Depth supervision (DS-NeRF style) at the map points each training frame sees: (1) DS-NeRF's ray-
termination loss — the cross-entropy between the rendered weights w_i and the Gaussian N(z, σ²)
integrated over each interval (σ = depth_sigma_rel · z + depth_sigma_abs_m) — which concentrates the
termination distribution at the point so that the 0.5-opacity crossing (what we render) lands on it; and
(2) a relative L1 on the expected depth, |E[t] − z| / z, which gives a gradient even when no sample
interval covers z yet (early training, missed proposals). Relative, because map points range 1–64 m.

Restarts (paper): each try trains ``runs`` runs on slightly transformed scenes and keeps the run with the
lowest mean keypoint depth error; when none is below ``keypoint_error_threshold_m`` all are discarded and
the block retrains; after ``max_tries`` the block is abandoned (status + reason in its manifest). A run
whose loss turns NaN, or that collapses (median rendered keypoint depth < collapse_ratio · median keypoint
depth, i.e. density piled up at the camera), fails and is restarted. Checkpoints are atomic and periodic;
a rerun resumes. A checkpoint holds the run's weights, optimiser, occupancy grid and random state (ray
generator and torch's global generator), so a run with a ``--steps`` budget resumes to the weights of an
uninterrupted one, bit for bit; a ``--minutes`` budget ends where the clock says, and its learning-rate
schedule follows the measured time, so such a run is not reproducible, interrupted or not.
``--shard i/N`` trains the blocks j with j mod N = i (any scheduler can run shards).
"""
from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from icdc_ros.geometry.poses import camera_center, camera_depths
from icdc_ros.nerf import manifest as mf
from icdc_ros.nerf.blocks import Block, make_blocks
from icdc_ros.nerf.config import NerfConfig, device, sha256_json, threads_from_env
from icdc_ros.nerf.field import NerfField
from icdc_ros.nerf.inputs import (Frames, bag_digest, find_model, load_frames, model_digest,
                                  read_map_observations)
from icdc_ros.nerf.normalize import SceneTransform, camera_rays, drop_far_points, fit_transform, share_inside_box
from icdc_ros.nerf.sampler import OccupancyGrid, distortion_loss, interlevel_loss, render_batched, render_rays
from icdc_ros.nerf.stereo import stereo_depth_points
from icdc_ros.utils import InputError, load_weights_only, logger, remove_leftovers


# --- rays --------------------------------------------------------------------------------------------

@dataclass
class RaySet:
    o: torch.Tensor      # N×3
    d: torch.Tensor      # N×3
    target: torch.Tensor  # N×C colour in [0, 1] or N depth (metres)


def pixel_rays(fr: Frames, idx: list[int], tf: SceneTransform, dev) -> RaySet:
    os, ds, cs = [], [], []
    for i in idx:
        cam, img = fr.cameras[i], fr.images[i]
        uv = cam.pixel_grid().reshape(-1, 2)
        o, d = camera_rays(fr.T_w_c[i], cam, uv, tf)
        os.append(o), ds.append(d)
        cs.append((img.reshape(len(uv), -1).astype(np.float32) / 255.0))
    cat = lambda a: torch.from_numpy(np.concatenate(a).astype(np.float32)).to(dev)  # noqa: E731
    return RaySet(cat(os), cat(ds), cat(cs))


def frame_layout(fr: Frames, idx: list[int], dev) -> torch.Tensor:
    """F×3 (first ray index, width, height) of each frame's pixels in ``pixel_rays``' order (row-major)."""
    sizes = [(fr.cameras[i].width, fr.cameras[i].height) for i in idx]
    starts = np.concatenate([[0], np.cumsum([w * h for w, h in sizes])[:-1]])
    return torch.tensor([[int(s), w, h] for s, (w, h) in zip(starts, sizes)], dtype=torch.long, device=dev)


PATCH = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))    # (du, dv): centre, left, right, up, down


def patch_rays(layout: torch.Tensor, n: int, gen: torch.Generator, stride: int = 1) -> torch.Tensor:
    """n×5 indices into ``pixel_rays`` of random plus-shaped patches (``PATCH`` order, arms of ``stride``
    pixels), wholly inside a frame."""
    dev = layout.device
    f = torch.randint(0, len(layout), (n,), generator=gen, device=dev)
    start, w, h = layout[f, 0], layout[f, 1], layout[f, 2]
    u = stride + (torch.rand(n, generator=gen, device=dev) * (w - 2 * stride)).long().clamp(max=w - 2 * stride - 1)
    v = stride + (torch.rand(n, generator=gen, device=dev) * (h - 2 * stride)).long().clamp(max=h - 2 * stride - 1)
    return torch.stack([start + (v + stride * dv) * w + (u + stride * du) for du, dv in PATCH], -1)


def planarity_loss(expected: torch.Tensor, colour: torch.Tensor, tau: float, eps: float = 1e-2) -> torch.Tensor:
    """The planarity prior on patches: ``expected`` n×5 expected depths (``PATCH`` order), ``colour`` n×5×C the
    patches' image values. Mean over patches of w · (ρ(Δx) + ρ(Δy)) with Δ = (1/z_a + 1/z_b − 2/z_c) · z_c, the
    second difference of inverse depth relative to the centre's (zero on a plane), ρ the Charbonnier function
    √(Δ² + ε²) − ε, w = exp(−(|I_right − I_left| + |I_down − I_up|) / tau) (edges are where depth may jump)."""
    inv = 1.0 / expected.clamp_min(1e-3)
    zc = expected[:, 0]
    dx = (inv[:, 1] + inv[:, 2] - 2 * inv[:, 0]) * zc
    dy = (inv[:, 3] + inv[:, 4] - 2 * inv[:, 0]) * zc
    rho = lambda t: torch.sqrt(t * t + eps * eps) - eps   # noqa: E731
    grad = (colour[:, 2] - colour[:, 1]).abs().mean(-1) + (colour[:, 4] - colour[:, 3]).abs().mean(-1)
    w = torch.exp(-grad / tau)
    ok = torch.isfinite(dx) & torch.isfinite(dy)
    return ((w * (rho(dx) + rho(dy)))[ok]).sum() / ok.sum().clamp_min(1)


def keypoint_depths(fr: Frames, idx: list[int], cfg: NerfConfig) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Per frame (i, uv, z-depth) of its map points, points > max_point_distance_m from the camera dropped."""
    out = []
    for i in idx:
        if i not in fr.obs:
            continue
        uv, X = fr.obs[i]
        T = fr.T_w_c[i]
        keep = drop_far_points(X, np.broadcast_to(T[:3, 3], X.shape), cfg.max_point_distance_m)
        z = camera_depths(T, X)
        keep &= (z > cfg.near_m) & fr.cameras[i].in_image(uv)
        if keep.any():
            out.append((i, uv[keep], z[keep]))
    return out


def keypoint_rays(fr: Frames, kps, tf: SceneTransform, dev) -> RaySet:
    """Depth rays of (i, uv, z, ...) per frame (map points; stereo points carry their σ as a 4th entry)."""
    os, ds, zs = [], [], []
    for i, uv, z, *_ in kps:
        o, d = camera_rays(fr.T_w_c[i], fr.cameras[i], uv, tf)
        os.append(o), ds.append(d), zs.append(z)
    cat = lambda a: torch.from_numpy(np.concatenate(a).astype(np.float32)).to(dev)  # noqa: E731
    return RaySet(cat(os), cat(ds), cat(zs))


# --- losses ------------------------------------------------------------------------------------------

def depth_losses(out: dict, z: torch.Tensor, cfg: NerfConfig,
                 sigma: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(DS-NeRF termination cross-entropy, relative L1 of the expected depth) for depth rays; the prior's σ is
    rel · z + abs, or at least ``sigma`` (per ray) where given."""
    e, w = out["edges"], out["weights"]
    sig = cfg.depth_sigma_rel * z + cfg.depth_sigma_abs_m
    sig = (sig if sigma is None else torch.maximum(sig, sigma))[:, None]
    cdf = 0.5 * (1 + torch.erf((e - z[:, None]) / (sig * math.sqrt(2))))
    g = cdf[:, 1:] - cdf[:, :-1]
    mass = g.sum(-1, keepdim=True)
    ok = mass.squeeze(1) > 1e-3
    ce = -(g / mass.clamp_min(1e-9) * torch.log(w + 1e-6)).sum(-1)
    ce = (ce * ok).sum() / ok.sum().clamp_min(1)
    l1 = ((expected_depth(w, out["mids"]) - z).abs() / z).mean()
    return ce, l1


def expected_depth(w: torch.Tensor, mids: torch.Tensor) -> torch.Tensor:
    """Weight-averaged sample depth of each ray (R×K weights and interval midpoints → R), the training losses'
    differentiable depth (rays with almost no weight are averaged over at least 1e-3 of it)."""
    return (w * mids).sum(-1) / w.sum(-1).clamp_min(1e-3)


def keypoint_error(field, grid, cfg, kr: RaySet, n: int = 2000, seed: int = 0) -> tuple[float, float]:
    """(mean |crossing depth − z| in metres, NaN counted as |z|; median rendered / median z)."""
    g = torch.Generator().manual_seed(seed)
    sel = torch.randperm(len(kr.o), generator=g)[:n].to(kr.o.device)
    out = render_batched(field, grid, cfg, kr.o[sel], kr.d[sel])
    z, dep = kr.target[sel], out["depth"]
    err = torch.where(torch.isnan(dep), z, (dep - z).abs())
    med = torch.nanmedian(torch.where(torch.isnan(dep), torch.zeros_like(dep), dep)) / z.median()
    return float(err.mean()), float(med)


# --- one block -----------------------------------------------------------------------------------------

class RunFailed(Exception):
    pass


def make_grid(cfg: NerfConfig, fr: Frames, idx: list[int], tf: SceneTransform, dev) -> OccupancyGrid | None:
    if cfg.sampler != "occupancy":
        return None
    grid = OccupancyGrid(cfg.cascades, cfg.grid_resolution, cfg.occupancy_threshold, cfg.grid_decay, dev)
    grid.density.zero_()
    cam = fr.cameras[idx[0]]
    o = torch.tensor(np.stack([tf.apply(fr.T_w_c[i][None, :3, 3])[0] for i in idx]), dtype=torch.float32, device=dev)
    A = torch.tensor(np.stack([tf.R @ fr.T_w_c[i][:3, :3] for i in idx]), dtype=torch.float32, device=dev)
    grid.set_visibility(o, A, torch.tensor(cam.K, dtype=torch.float32), (cam.width, cam.height), cfg.far_m * tf.scale)
    return grid


def make_optimizer(field: NerfField, cfg: NerfConfig) -> torch.optim.Optimizer:
    tables = [p for n, p in field.named_parameters() if n.endswith("grid.table")]
    return torch.optim.Adam([{"params": tables, "eps": 1e-15},
                             {"params": [p for n, p in field.named_parameters() if not n.endswith("grid.table")],
                              "weight_decay": 1e-6}], lr=cfg.lr, betas=(0.9, 0.99))


def train_run(cfg: NerfConfig, fr: Frames, idx: list[int], kps, tf: SceneTransform, budget_s: float, seed: int,
              ckpt: "Checkpointer", state: dict | None, desc: str, max_steps: int = 0, stereo=()) -> dict:
    """Train one run for ``budget_s`` seconds of training time, or for exactly ``max_steps`` steps when
    that is > 0 (a budget that does not depend on the machine's load); returns its weights and
    keypoint error (over the map's points and the ``stereo`` points together: with stereo the map's points
    are the minority and the less accurate, see ``icdc_ros.nerf.stereo``)."""
    dev = device()
    torch.manual_seed(seed)
    channels = 1 if fr.images[idx[0]].ndim == 2 else fr.images[idx[0]].shape[2]
    field = NerfField(cfg, channels).to(dev)
    grid = make_grid(cfg, fr, idx, tf, dev)
    opt = make_optimizer(field, cfg)
    step, elapsed = 0, 0.0
    if state is not None:
        field.load_state_dict(state["field"])
        opt.load_state_dict(state["optim"])
        if grid is not None:
            grid.load_state(state["grid"])
        step, elapsed = int(state["step"]), float(state["elapsed_s"])
    px = pixel_rays(fr, idx, tf, dev)
    kr = keypoint_rays(fr, kps, tf, dev)
    sr = keypoint_rays(fr, stereo, tf, dev) if stereo else None
    ns = cfg.stereo_rays_per_step if sr is not None else 0
    npl = cfg.planarity_patches if cfg.planarity_weight > 0 else 0
    layout = frame_layout(fr, idx, dev) if npl else None
    check = kr   # the restart check's points: all of the block's depth supervision (with stereo, mostly SGBM's)
    if sr is not None:
        s_sigma = torch.from_numpy(np.concatenate([s for *_, s in stereo]).astype(np.float32)).to(dev)
        check = RaySet(*(torch.cat([getattr(kr, k), getattr(sr, k)]) for k in ("o", "d", "target")))
    gen = torch.Generator(device=dev).manual_seed(seed + step)
    if state is not None and "rng" in state:  # continue both random streams where the checkpoint left them
        restore_rng(state["rng"], gen, dev)
    total, unit = (max_steps, "step") if max_steps > 0 else (budget_s, "s")

    def spent() -> float:  # the budget used so far, in its unit
        return step if max_steps > 0 else elapsed

    bar = tqdm(total=int(total), initial=int(spent()), unit=unit, desc=desc, leave=False)
    last_ckpt = time.monotonic()
    while spent() < total:
        t0 = time.perf_counter()
        for group in opt.param_groups:
            group["lr"] = cfg.lr * 0.1 ** (spent() / total)
        pi = torch.randint(0, len(px.o), (cfg.rays_per_step,), generator=gen, device=dev)
        ki = torch.randint(0, len(kr.o), (cfg.depth_rays_per_step,), generator=gen, device=dev)
        si = torch.randint(0, len(sr.o), (ns,), generator=gen, device=dev) if ns else None
        qi = patch_rays(layout, npl, gen, cfg.planarity_stride_px).reshape(-1) if npl else None
        o = torch.cat([px.o[pi], kr.o[ki]] + ([sr.o[si]] if ns else []) + ([px.o[qi]] if npl else []))
        d = torch.cat([px.d[pi], kr.d[ki]] + ([sr.d[si]] if ns else []) + ([px.d[qi]] if npl else []))
        out = render_rays(field, grid, cfg, o, d, train=True)
        nb, nk = cfg.rays_per_step, cfg.rays_per_step + cfg.depth_rays_per_step
        nsk = nk + ns
        l_rgb = torch.mean((out["rgb"][:nb] - px.target[pi]) ** 2)
        loss, l1 = l_rgb, torch.full((), math.nan)
        if nk > nb:   # the map's points (depth_rays_per_step 0: stereo depth alone)
            ce, l1 = depth_losses({k: out[k][nb:nk] for k in ("edges", "weights", "mids")}, kr.target[ki], cfg)
            loss = loss + cfg.depth_weight * ce + cfg.depth_l1_weight * l1
        if ns:
            ce_s, l1_s = depth_losses({k: out[k][nk:nsk] for k in ("edges", "weights", "mids")}, sr.target[si], cfg,
                                      s_sigma[si])
            loss = loss + cfg.depth_weight * ce_s + cfg.depth_l1_weight * l1_s
            l1 = l1 if nk > nb else l1_s      # the progress bar's depth error: the map's, else stereo's
        if npl:
            expected = expected_depth(out["weights"][nsk:], out["mids"][nsk:])
            loss = loss + cfg.planarity_weight * planarity_loss(expected.reshape(npl, len(PATCH)),
                                                                px.target[qi].reshape(npl, len(PATCH), -1),
                                                                cfg.planarity_edge_tau)
        if "prop_weights" in out:
            loss = loss + cfg.interlevel_weight * interlevel_loss(out["edges"], out["weights"], out["prop_edges"],
                                                                  out["prop_weights"])
        if cfg.distortion_weight > 0:
            loss = loss + cfg.distortion_weight * distortion_loss(out["edges"], out["weights"], cfg.near_m, cfg.far_m)
        if not torch.isfinite(loss):
            bar.close()
            raise RunFailed(f"loss became {loss.item()} at step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        if grid is not None and step >= 32 and step % cfg.grid_update_every == 0:
            grid.update(field)
        if step % cfg.check_every == 0 and step >= 2 * cfg.check_every:
            _, med_ratio = keypoint_error(field, grid, cfg, check, n=512, seed=step)
            if med_ratio < cfg.collapse_ratio:
                bar.close()
                raise RunFailed(f"collapse at step {step}: median rendered keypoint depth is {med_ratio:.2f} × "
                                f"the map's (density piled up at the camera)")
        dt = time.perf_counter() - t0
        elapsed += dt
        bar.update(int(spent()) - bar.n)
        if step % 10 == 0:
            bar.set_postfix(step=step, psnr=f"{-10 * math.log10(max(l_rgb.item(), 1e-10)):.1f}", l1=f"{l1.item():.3f}")
        if time.monotonic() - last_ckpt > cfg.checkpoint_every_s:
            ckpt.save_run({"field": field.state_dict(), "optim": opt.state_dict(),
                           "grid": grid.state() if grid is not None else {}, "step": step, "elapsed_s": elapsed,
                           "rng": rng_state(gen, dev)})
            last_ckpt = time.monotonic()
    bar.close()
    err, med_ratio = keypoint_error(field, grid, cfg, check)
    if med_ratio < cfg.collapse_ratio:
        raise RunFailed(f"collapse: median rendered keypoint depth {med_ratio:.2f} × the map's")
    return {"field": {k: v.detach().cpu() for k, v in field.state_dict().items()},
            "occupancy": grid.packed_bits() if grid is not None else torch.zeros(0, dtype=torch.uint8),
            "keypoint_error_m": err, "steps": step, "elapsed_s": elapsed, "channels": channels,
            "it_per_s": step / max(elapsed, 1e-9)}


def rng_state(gen: torch.Generator, dev: torch.device) -> dict:
    """The random state a run's next step draws from: its ray generator and torch's global generator (the
    samplers' stratified jitter, the occupancy grid's update points), as uint8 tensors."""
    st = {"rays": gen.get_state(), "torch": torch.get_rng_state()}
    if dev.type == "cuda":
        st["cuda"] = torch.cuda.get_rng_state(dev)
    return st


def restore_rng(st: dict, gen: torch.Generator, dev: torch.device) -> None:
    """Set ``gen`` and torch's global generator(s) to a :func:`rng_state`, so that a resumed run draws what
    the uninterrupted one would have drawn."""
    gen.set_state(st["rays"])
    torch.set_rng_state(st["torch"])
    if dev.type == "cuda" and "cuda" in st:
        torch.cuda.set_rng_state(st["cuda"], dev)


class Checkpointer:
    """Atomic, periodic checkpoint of a block's training: finished runs' results + the current run's state."""

    def __init__(self, path: Path, provenance: str):
        self.path, self.provenance = Path(path), provenance
        self.data: dict = {"provenance": provenance, "runs": [], "current": None, "position": [0, 0]}

    def load(self) -> None:
        if self.path.is_file():
            d = load_weights_only(self.path, "NeRF checkpoint")
            if d.get("provenance") != self.provenance:
                raise InputError(f"checkpoint {self.path} is from other inputs or another config "
                                 f"(provenance {d.get('provenance')} ≠ {self.provenance}); remove it or pass --overwrite")
            self.data = d
            logger.info("resuming %s: try/run %s, %d finished run(s)", self.path.name, d["position"], len(d["runs"]))

    def save_run(self, current: dict) -> None:
        self.data["current"] = current
        mf.save_tensors(self.path, self.data)

    def finish_run(self, result: dict, position: list[int]) -> None:
        self.data["runs"].append(result)
        self.data["current"] = None
        self.data["position"] = position
        mf.save_tensors(self.path, self.data)


def train_block(cfg: NerfConfig, fr: Frames, blk: Block, held_out: set[int], minutes: float, out_dir: Path,
                provenance: str, base: dict, max_steps: int = 0) -> dict:
    """Train (or abandon) one block; writes block_<k>.pt and block_<k>.json; returns the manifest."""
    idx = [i for i in blk_frames(fr, blk.training) if i not in held_out]
    man = dict(base, format=mf.FORMAT, block=blk.to_dict(), name=blk.name, provenance=provenance,
               config=cfg.to_dict(), config_hash=cfg.hash(), field_hash=cfg.field_hash(),
               frames=[fr.names[i] for i in idx],
               designated=[fr.names[i] for i in blk_frames(fr, blk.designated)],
               held_out=[fr.names[i] for i in blk_frames(fr, blk.training) if i in held_out],
               minutes_per_run=None if max_steps else minutes, steps_per_run=max_steps or None)
    kps = keypoint_depths(fr, idx, cfg)
    n_pts = int(sum(len(z) for _, _, z in kps))
    stereo = stereo_depth_points(fr, idx, cfg, cfg.seed + blk.index)
    if cfg.stereo_points_per_frame > 0 and "cam1" in fr.cams:   # a stereo bag: say what stereo gave
        man["stereo_points"] = int(sum(len(z) for _, _, z, _ in stereo))
        if not stereo:
            logger.warning("%s/%s: a stereo bag, but no stereo pair gave valid SGBM depth: the map's points only",
                           fr.traj, blk.name)

    def abandon(reason: str) -> dict:
        logger.warning("%s/%s abandoned: %s", fr.traj, blk.name, reason)
        man.update(status="abandoned", reason=reason)
        mf.write_json(out_dir / f"{blk.name}.json", man)
        return man

    if len(idx) < cfg.min_frames:
        return abandon(f"too few training frames ({len(idx)} < min_frames {cfg.min_frames})")
    if n_pts < cfg.min_points:
        return abandon(f"too few map points within {cfg.max_point_distance_m} m of their camera "
                       f"({n_pts} < min_points {cfg.min_points})")
    X = np.concatenate([fr.obs[i][1][drop_far_points(fr.obs[i][1], np.broadcast_to(fr.T_w_c[i][:3, 3], fr.obs[i][1].shape),
                                                      cfg.max_point_distance_m)] for i, _, _ in kps])
    base_tf = fit_transform(X, cfg.unit_box_m)
    Xn = base_tf.apply(X)
    man["points"] = n_pts
    man["share_inside_box"] = {f"x{2 ** k}": share_inside_box(Xn, 2 ** k) for k in range(cfg.cascades)}
    logger.info("%s/%s: %d training frames, %d map points, %.0f %% inside the ×16 box (paper: ~80 %%)",
                fr.traj, blk.name, len(idx), n_pts, 100 * man["share_inside_box"]["x16"])
    ckpt = Checkpointer(out_dir / f"{blk.name}.ckpt.pt", provenance)
    ckpt.load()
    rng = np.random.default_rng(cfg.seed + 1000 * blk.index)
    transforms = [base_tf] + [base_tf.jittered(rng) for _ in range(cfg.runs * cfg.max_tries - 1)]
    runs_log = []
    for tr in range(cfg.max_tries):
        results = []
        for r in range(cfg.runs):
            k = tr * cfg.runs + r
            tf = transforms[k]
            done = [x for x in ckpt.data["runs"] if x["position"] == [tr, r]]
            if done:
                res = done[0]
            else:
                state = ckpt.data["current"] if ckpt.data["position"] == [tr, r] else None
                ckpt.data["position"] = [tr, r]
                try:
                    res = train_run(cfg, fr, idx, kps, tf, minutes * 60, cfg.seed + k, ckpt, state,
                                    f"{fr.traj}/{blk.name} try {tr} run {r}", max_steps, stereo)
                    res["failure"] = ""
                except RunFailed as exc:
                    logger.warning("%s/%s try %d run %d failed: %s", fr.traj, blk.name, tr, r, exc)
                    res = {"keypoint_error_m": math.inf, "failure": str(exc)}
                res["position"] = [tr, r]
                res["transform"] = torch.tensor(tf.matrix())
                ckpt.finish_run(res, [tr, r + 1] if r + 1 < cfg.runs else [tr + 1, 0])
            results.append((res, tf))
            runs_log.append({"try": tr, "run": r, "keypoint_error_m": float(res["keypoint_error_m"]),
                             "failure": res.get("failure", ""), "steps": int(res.get("steps", 0)),
                             "it_per_s": float(res.get("it_per_s", 0.0))})
        man["runs"] = runs_log
        best, tf = min(results, key=lambda x: x[0]["keypoint_error_m"])
        if best["keypoint_error_m"] < cfg.keypoint_error_threshold_m:
            sha = mf.save_tensors(out_dir / f"{blk.name}.pt", {
                "field": {k: (v.half() if v.is_floating_point() else v) for k, v in best["field"].items()},
                "occupancy": best["occupancy"], "channels": torch.tensor(best["channels"])})
            man.update(status="trained", reason="", transform=tf.to_dict(), weights=f"{blk.name}.pt",
                       weights_sha256=sha, keypoint_error_m=float(best["keypoint_error_m"]),
                       steps=int(best["steps"]), it_per_s=float(best["it_per_s"]), channels=int(best["channels"]))
            mf.write_json(out_dir / f"{blk.name}.json", man)
            ckpt.path.unlink(missing_ok=True)
            return man
        logger.warning("%s/%s try %d: best mean keypoint depth error %.2f m ≥ threshold %.2f m; retraining",
                       fr.traj, blk.name, tr, best["keypoint_error_m"], cfg.keypoint_error_threshold_m)
    ckpt.path.unlink(missing_ok=True)
    return abandon(f"no run under the keypoint depth error threshold {cfg.keypoint_error_threshold_m} m after "
                   f"{cfg.max_tries} tries of {cfg.runs} run(s): " +
                   "; ".join(f"{x['keypoint_error_m']:.2f} m{' (' + x['failure'] + ')' if x['failure'] else ''}"
                             for x in runs_log))


def blk_frames(fr: Frames, cam0_idx: list[int]) -> list[int]:
    """Frame indices (both cameras) whose stamp is that of one of the given cam0 frames."""
    c0 = fr.cam0_index()
    stamps = {int(fr.stamps_ns[c0[j]]) for j in cam0_idx}
    return [i for i in range(len(fr)) if int(fr.stamps_ns[i]) in stamps]


# --- the trajectory level ----------------------------------------------------------------------------------

def partition(fr: Frames, cfg: NerfConfig, holdout_every: int) -> tuple[list[Block], set[int]]:
    """Blocks over the cam0 camera centres and the held-out frame indices (every N-th cam0 stamp)."""
    c0 = fr.cam0_index()
    blocks = make_blocks(np.stack([camera_center(fr.T_w_c[i]) for i in c0]), cfg.block_size_m, cfg.block_buffer)
    held = set(blk_frames(fr, [j for j in range(len(c0)) if holdout_every > 0 and j % holdout_every == holdout_every - 1]))
    return blocks, held


def parse_shard(text: str | None) -> tuple[int, int]:
    if not text:
        return 0, 1
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise InputError(f"--shard must be i/N (e.g. 0/4), got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise InputError(f"--shard {text}: need 0 <= i < N")
    return i, n


def provenance_of(cfg: NerfConfig, bag_hash: str, map_hash: str, holdout_every: int, minutes: float,
                  steps: int = 0) -> str:
    budget = {"steps": steps} if steps else {"minutes": minutes}  # a minutes budget hashes without a steps key
    return sha256_json({"config": cfg.to_dict(), "bag": bag_hash, "map": map_hash, "holdout_every": holdout_every,
                        **budget})[:16]


def train(bags: list[Path], map_dir: Path, out: Path, cfg: NerfConfig, minutes: float, holdout_every: int = 0,
          shard: tuple[int, int] = (0, 1), overwrite: bool = False, retry_abandoned: bool = False,
          steps: int = 0) -> list[dict]:
    """Train every block of every bag's trajectory that belongs to ``shard``; returns their manifests.
    Blocks already trained (or abandoned, unless ``retry_abandoned``) from the same inputs are kept."""
    model = find_model(map_dir)
    obs = read_map_observations(model)
    map_hash = model_digest(model)
    jobs = []
    for bag in bags:
        fr = load_frames(Path(bag), obs)
        prov = provenance_of(cfg, bag_digest(bag), map_hash, holdout_every, minutes, steps)
        blocks, held = partition(fr, cfg, holdout_every)
        tdir = mf.traj_dir(out, fr.traj)
        part_path = tdir / "blocks.json"
        if part_path.is_file():
            old = mf.read_json(part_path, "NeRF partition")
            if old.get("provenance") != prov and not overwrite:
                raise InputError(f"{part_path}: blocks of {fr.traj} were trained from other inputs or another config "
                                 f"(provenance {old.get('provenance')} ≠ {prov}): stale; pass --overwrite to retrain")
            if old.get("provenance") != prov:
                for p in tdir.glob("block_*"):
                    p.unlink()
        c0 = fr.cam0_index()
        designated = {}
        for b in blocks:
            for i in blk_frames(fr, b.designated):
                designated[fr.names[i]] = b.name
        mf.write_json(part_path, {"format": mf.FORMAT, "traj": fr.traj, "provenance": prov, "bag": str(bag),
                                  "bag_digest": bag_digest(bag), "map": str(model), "map_digest": map_hash,
                                  "config": cfg.to_dict(), "holdout_every": holdout_every, "frames": fr.names,
                                  "designated": designated, "held_out": [fr.names[i] for i in sorted(held)],
                                  "blocks": [b.to_dict() for b in blocks], "cam0_frames": [fr.names[i] for i in c0]})
        jobs += [(fr, b, held, prov, tdir, str(bag)) for b in blocks]
    manifests = []
    for j, (fr, b, held, prov, tdir, bag) in enumerate(jobs):
        if j % shard[1] != shard[0]:
            continue
        remove_leftovers(tdir, f".{b.name}.*.tmp")  # this block's only: shards train other blocks here
        path = tdir / f"{b.name}.json"
        if path.is_file():
            old = mf.read_json(path, "block manifest")
            keep = ("trained",) if retry_abandoned else ("trained", "abandoned")
            if old.get("provenance") == prov and old.get("status") in keep:
                logger.info("%s/%s already %s; skipped", fr.traj, b.name, old["status"])
                (tdir / f"{b.name}.ckpt.pt").unlink(missing_ok=True)  # a run killed before it removed it
                manifests.append(old)
                continue
        manifests.append(train_block(cfg, fr, b, held, minutes, tdir, prov, {"traj": fr.traj, "bag": bag}, steps))
    return manifests


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bags", nargs="+", required=True, type=Path, metavar="BAG", help="trajectory bags (one domain each)")
    parser.add_argument("--map", required=True, type=Path, metavar="MAP_DIR", help="map (MAP_DIR/joint COLMAP model)")
    parser.add_argument("--out", required=True, type=Path, metavar="NERF_DIR")
    parser.add_argument("--minutes", type=float, default=3.0, help="training budget per block run (minutes)")
    parser.add_argument("--steps", type=int, default=0,
                        help="training budget per block run in steps instead (> 0: replaces --minutes; the same "
                             "NeRFs whatever the machine's load)")
    parser.add_argument("--holdout-every", type=int, default=0, metavar="N",
                        help="hold every N-th frame out of training (listed in the manifest); 0 = none")
    parser.add_argument("--shard", metavar="i/N", help="train only blocks j with j mod N = i")
    parser.add_argument("--config", type=Path, metavar="JSON", help="NerfConfig overrides (JSON object)")
    parser.add_argument("--overwrite", action="store_true", help="retrain stale blocks (other inputs/config)")
    parser.add_argument("--retry-abandoned", action="store_true",
                        help="train the blocks abandoned by an earlier run again (e.g. one starved by a loaded CPU)")


def load_config(path: Path | None) -> NerfConfig:
    if path is None:
        return NerfConfig()
    return NerfConfig.from_dict(mf.read_json(path, "NeRF config"))


def run(args: argparse.Namespace) -> int:
    threads_from_env()
    if args.minutes <= 0 or args.steps < 0:
        raise InputError("--minutes must be > 0 and --steps >= 0")
    if args.holdout_every < 0 or args.holdout_every == 1:
        raise InputError("--holdout-every must be 0 (none) or >= 2")
    mans = train(args.bags, args.map, args.out, load_config(args.config), args.minutes, args.holdout_every,
                 parse_shard(args.shard), args.overwrite, args.retry_abandoned, args.steps)
    for m in mans:
        logger.info("%s/%s: %s %s", m["traj"], m["name"], m["status"], m.get("reason") or
                    f"keypoint depth error {m.get('keypoint_error_m', float('nan')):.3f} m")
    return 0
