"""Offline extractor training: oracle (true-depth) and homography pairs, held-out loss, checkpoints,
resume, bad input, DDP with 2 gloo processes (torchrun)."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from icdc_ros.correspondence.dataset import MANIFEST, write_frame, write_pair
from icdc_ros.correspondence.dense import dense_correspondences
from icdc_ros.features.dataset import CorrespondenceDataset, identity_matches
from icdc_ros.features.r2d2 import load_r2d2
from icdc_ros.features.train import TrainConfig, Trainer, state_sha256, train
from icdc_ros.utils import InputError

pytestmark = [pytest.mark.timeout(180), pytest.mark.usefixtures("one_torch_thread")]

REPO = Path(__file__).resolve().parents[1]
H, W = 96, 128
K = np.array([[100.0, 0, (W - 1) / 2], [0, 100.0, (H - 1) / 2], [0, 0, 1]])
TINY_SILK = dict(extractor="silk", silk_width=0.25, crop=40, batch=2, val_every=10 ** 6, checkpoint_every=10 ** 6)


def texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((H, W, 3), np.float32)
    for s in (3, 7, 13):
        img += cv2.resize(rng.random((H // s + 1, W // s + 1, 3)).astype(np.float32), (W, H),
                          interpolation=cv2.INTER_CUBIC) / 3
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def oracle_pair(seed: int):
    """A textured plane at 4 m seen by camera I (identity) and camera J (moved, turned): images and true
    depths, so that ``dense_correspondences`` gives oracle matches."""
    rng = np.random.default_rng(seed)
    img_i, depth_i = texture(seed), np.full((H, W), 4.0, np.float32)
    a = rng.uniform(-0.08, 0.08)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    T_w_j = np.eye(4)
    T_w_j[:3, :3], T_w_j[:3, 3] = R, [rng.uniform(-0.3, 0.3), rng.uniform(-0.1, 0.1), rng.uniform(-0.3, 0.3)]
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1) @ R.T  # in world
    t = (4.0 - T_w_j[2, 3]) / rays[..., 2]  # hit the plane z = 4 (I's frame = world)
    X = T_w_j[:3, 3] + rays * t[..., None]
    map_x = (K[0, 0] * X[..., 0] / X[..., 2] + K[0, 2]).astype(np.float32)
    map_y = (K[1, 1] * X[..., 1] / X[..., 2] + K[1, 2]).astype(np.float32)
    img_j = cv2.remap(img_i, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    depth_j = (t * (R.T @ rays.reshape(-1, 3).T).T.reshape(H, W, 3)[..., 2]).astype(np.float32)
    return img_i, img_j, depth_i, depth_j, T_w_j


def make_dataset(root: Path, n: int, kind: str = "oracle") -> Path:
    for k in range(n):
        fi, fj = f"A/cam0/{k}", f"B/cam0/{k}"
        if kind == "homography":
            img = texture(100 + k)
            write_frame(root, fi, img, K, np.eye(4))
            write_pair(root, fi, fi, identity_matches(H, W, 4), intra=True, source="homography")
            continue
        img_i, img_j, d_i, d_j, T_w_j = oracle_pair(k)
        cross = k % 2 == 1
        if cross:  # another "domain": darker, colder
            img_j = np.clip(img_j.astype(np.float32) * [0.6, 0.7, 1.1] + 20, 0, 255).astype(np.uint8)
        dc = dense_correspondences(d_i, d_j, K, K, np.eye(4), T_w_j)
        write_frame(root, fi, img_i, K, np.eye(4))
        write_frame(root, fj, img_j, K, T_w_j)
        write_pair(root, fi, fj, dc.matches[::3], intra=not cross, source="truth",
                   loop_err_px=dc.loop_err_px[::3], depth_err_m=dc.depth_err_m[::3])
    return root


@pytest.fixture(scope="module")
def oracle(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("oracle"), 10)


@pytest.fixture(scope="module")
def homography(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("homography"), 8, "homography")


def test_oracle_pairs_are_true_correspondences(oracle):
    ds = CorrespondenceDataset([oracle])
    s = ds.load(0)
    assert len(ds) == 10 and s.intra and s.source == "truth" and len(s.matches) > 500
    a = s.image_i[np.rint(s.matches[:, 1]).astype(int), np.rint(s.matches[:, 0]).astype(int)].astype(float)
    b = s.image_j[np.rint(s.matches[:, 3]).astype(int), np.rint(s.matches[:, 2]).astype(int)].astype(float)
    assert np.abs(a - b).mean() < 6  # matched pixels look alike (nearest-pixel rounding only)


@pytest.mark.parametrize("source", ["oracle", "homography"])
def test_training_lowers_held_out_loss(source, oracle, homography, tmp_path):
    data = oracle if source == "oracle" else homography
    res = train(TrainConfig(steps=15, held_out_fraction=0.2, val_pairs=4, **TINY_SILK), [data], tmp_path / "ckpt")
    assert res["step"] == 15 and res["counters"]["steps_trained"] == 15
    assert res["final_val"] < res["initial_val"], res
    ckpt = torch.load(tmp_path / "ckpt" / "latest.pt", weights_only=True)
    assert ckpt["step"] == 15 and ckpt["extractor"] == "silk" and state_sha256(ckpt["state_dict"]) == res["weights_sha256"]
    assert [h[0] for h in ckpt["history"]] == [0, 15]


def test_last_step_is_validated_once(homography, tmp_path, monkeypatch):
    """A run that ends on ``val_every`` reports that validation as its final loss instead of repeating it."""
    from icdc_ros.features.train import Trainer

    calls = []
    validate = Trainer.validate
    monkeypatch.setattr(Trainer, "validate", lambda self: calls.append(self.step) or validate(self))
    cfg = {**TINY_SILK, "crop": 32, "batch": 1, "val_every": 2, "checkpoint_every": 4}
    res = train(TrainConfig(steps=4, held_out_fraction=0.2, val_pairs=2, **cfg), [homography], tmp_path / "ckpt")
    ckpt = torch.load(tmp_path / "ckpt" / "latest.pt", weights_only=True)
    assert calls == [0, 2, 4] and [h[0] for h in ckpt["history"]] == [0, 2, 4]
    assert res["final_val"] == ckpt["history"][-1][1] and res["final_val"] != ckpt["history"][0][1]


def test_resume_continues_and_equals_an_uninterrupted_run(homography, tmp_path):
    cfg = TrainConfig(**{**TINY_SILK, "crop": 32, "batch": 1, "checkpoint_every": 2})
    a = Trainer(TrainConfig(**{**cfg.__dict__, "steps": 4}), tmp_path / "a", CorrespondenceDataset([homography])).fit()
    assert a["step"] == 4 and sorted(p.name for p in (tmp_path / "a").glob("*.pt")) == \
        ["latest.pt", "step_0000002.pt", "step_0000004.pt"]
    with pytest.raises(InputError, match="--resume"):
        Trainer(cfg, tmp_path / "a", CorrespondenceDataset([homography]))
    b = Trainer(TrainConfig(**{**cfg.__dict__, "steps": 6}), tmp_path / "a", CorrespondenceDataset([homography]),
                resume=True).fit()
    assert b["step"] == 6 and b["counters"]["steps_trained"] == 6
    c = Trainer(TrainConfig(**{**cfg.__dict__, "steps": 6}), tmp_path / "c", CorrespondenceDataset([homography])).fit()
    assert b["weights_sha256"] == c["weights_sha256"]  # per-step seeding: the resumed run is the same run


def test_bad_input_is_counted_not_fatal(homography, tmp_path):
    data = tmp_path / "data"
    make_dataset(data, 4, "homography")
    write_pair(data, "A/cam0/0", "A/cam0/0", np.zeros((0, 4)), intra=True, source="homography", pair_id="empty")
    with open(data / MANIFEST, "a") as f:
        f.write(json.dumps({"pair_id": "gone", "path": "pairs/gone.npz"}) + "\n{not json\n")
    tr = Trainer(TrainConfig(steps=6, held_out_fraction=0.0, **{**TINY_SILK, "crop": 32}), tmp_path / "ck",
                 CorrespondenceDataset([data]))
    real = tr.loss_fn.forward

    def nan_at_step_3(*a, **k):
        loss, parts = real(*a, **k)
        return (loss * float("nan"), parts) if tr.step == 3 else (loss, parts)
    tr.loss_fn.forward = nan_at_step_3
    before = [p.detach().clone() for p in tr.net.parameters()]
    res = tr.fit()
    assert res["step"] == 6 and res["counters"]["batches_non_finite"] == 1 and res["counters"]["steps_trained"] == 5
    assert all(torch.isfinite(p).all() for p in tr.net.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, tr.net.parameters()))
    assert tr.dataset.skipped["bad_manifest_line"] == 1
    assert tr.dataset.skipped["missing_file"] >= 1 and tr.dataset.skipped["empty_pair"] >= 1
    assert res["counters"]["pairs_unreadable_or_empty"] == tr.dataset.skipped["missing_file"] + tr.dataset.skipped["empty_pair"]


def test_init_of_another_architecture_is_refused(homography, tmp_path, r2d2_weights):
    silk_ckpt = tmp_path / "silk" / "latest.pt"
    train(TrainConfig(steps=1, **TINY_SILK), [homography], silk_ckpt.parent)
    with pytest.raises(InputError, match="silk checkpoint"):
        Trainer(TrainConfig(extractor="r2d2", init=str(silk_ckpt)), tmp_path / "x", CorrespondenceDataset([homography]))
    with pytest.raises(InputError, match="not a silk network"):
        Trainer(TrainConfig(extractor="silk", init=str(r2d2_weights)), tmp_path / "y",
                CorrespondenceDataset([homography]))


def test_r2d2_fine_tunes_from_official_weights(oracle, tmp_path, r2d2_weights):
    """The paper's setting (default init, adapted loss, intra + cross oracle pairs), 2 short steps; the
    checkpoint is an R2D2 checkpoint that ``load_r2d2`` (icdc extract, benchmarks) reads."""
    res = train(TrainConfig(extractor="r2d2", steps=2, crop=48, batch=2, held_out_fraction=0.2), [oracle], tmp_path / "r")
    assert res["counters"]["steps_trained"] == 2 and np.isfinite(res["final_val"])
    net = load_r2d2(tmp_path / "r" / "latest.pt", "cpu")
    official = load_r2d2(r2d2_weights, "cpu")
    diffs = [(a - b).abs().max().item() for a, b in zip(net.parameters(), official.parameters())]
    assert max(diffs) > 0 and max(diffs) < 0.05  # fine-tuned, not re-initialised


@pytest.mark.parametrize("extractor", ["silk", "r2d2"])
def test_ddp_two_gloo_processes_identical_weights(extractor, homography, oracle, tmp_path):
    """torchrun, 2 CPU processes (gloo): SiLK on homography pairs; a small R2D2 on intra + cross oracle pairs
    (a rank with only cross pairs leaves the heads without gradient: DDP must still agree)."""
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    net = ["--silk-width", "0.25"] if extractor == "silk" else ["--init", "none", "--mchan", "1"]
    data = homography if extractor == "silk" else oracle
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "icdc_ros",
           "train-extractor", "--data", str(data), "--extractor", extractor, *net, "--crop", "32", "--threads", "1",
           "--batch", "1", "--steps", "3", "--checkpoint-every", "2", "--device", "cpu", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=150, env=env, cwd=REPO)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-3000:]
    hashes = dict(re.findall(r"rank (\d)/2 weights sha256 ([0-9a-f]{64})", log))
    assert set(hashes) == {"0", "1"} and hashes["0"] == hashes["1"], log[-2000:]
    ckpt = torch.load(out / "latest.pt", weights_only=True)
    assert ckpt["step"] == 3 and state_sha256(ckpt["state_dict"]) == hashes["0"]
