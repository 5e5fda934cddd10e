"""naver/r2d2's pipeline as an option of the trainer: the sampler (queries where the flow is valid,
max-pooled positives on the true correspondence, a hard-negative ring outside the positive radius,
distractors), the dense flow the augmentation builds from each pair's correspondences, the reliability
loss learning, and ``train(sampler="r2d2")`` end to end with a resume equal to an uninterrupted run."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from icdc_ros.features.augment import R2D2_AUGMENT, AugmentConfig, augment_pair
from icdc_ros.features.dataset import CorrespondenceDataset, PairSample, identity_matches
from icdc_ros.features.losses import ICDCLoss, R2D2LossConfig, sample_at
from icdc_ros.features.r2d2 import R2D2Net
from icdc_ros.features.r2d2_sampler import NghSampler, NghSamplerConfig, SampledReliabilityLoss, pick_pixels
from icdc_ros.features.train import TrainConfig, Trainer, train
from icdc_ros.utils import InputError

from test_augment import smooth_image
from test_train_extractor import homography, oracle  # noqa: F401  (the trainer tests' tiny datasets, fixtures)

pytestmark = [pytest.mark.timeout(180), pytest.mark.usefixtures("one_torch_thread")]

H = W = 48
SHIFT = (3, 2)  # J(x + 3, y + 2) = I(x, y)


def shifted_pair(seed: int = 0, C: int = 16):
    """Random unit descriptors D of I, D′ = D moved by SHIFT; the flow F(p) = p + SHIFT, unknown for x < 12."""
    g = torch.Generator().manual_seed(seed)
    D = F.normalize(torch.randn(1, C, H, W, generator=g), dim=1)
    D_p = F.normalize(torch.randn(1, C, H, W, generator=g), dim=1)
    D_p[:, :, SHIFT[1]:, SHIFT[0]:] = D[:, :, :H - SHIFT[1], :W - SHIFT[0]]
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    aflow = torch.stack([xs + SHIFT[0], ys + SHIFT[1]])[None].clone()
    aflow[:, :, :, :12] = float("nan")
    R = torch.full((1, 1, H, W), 0.5)
    return D, D_p, R, R.clone(), aflow


def test_positives_land_on_the_true_correspondence_and_the_ring_is_outside():
    D, D_p, R, R_p, aflow = shifted_pair()
    cfg = NghSamplerConfig(sub_q=4, border=8)
    s = NghSampler(cfg)(D, D_p, R, R_p, aflow)
    n = len(s.xy)
    assert n > 20 and (s.xy[:, 0] >= 12).all()                       # unknown flow: no query
    assert ((s.xy >= 8) & (s.xy < H - 8)).all() and (s.xy % 4 == 0).all()   # the grid inside the border
    assert torch.equal(s.xy_target, s.xy + torch.tensor(SHIFT))
    assert torch.equal(s.xy_positive, s.xy_target)                    # the exact match wins the max-pool
    assert torch.allclose(s.scores[:, 0], torch.ones(n), atol=1e-5) and s.labels[:, 0].all()
    assert s.labels.sum(1).eq(1).all()                                # one positive per query
    sampler = NghSampler(cfg)
    ring = sampler.ring_offsets.float().norm(dim=1)
    pos = sampler.pos_offsets.float().norm(dim=1)
    assert (ring >= cfg.neg_d).all() and (ring <= cfg.ngh).all() and (pos <= cfg.pos_d).all()
    assert ring.min() > pos.max()
    n_ring = len(sampler.ring_offsets)
    assert (s.scores[:, 1:1 + n_ring] < 0.9).all()                    # the ring holds other descriptors
    assert s.scores.shape[1] > 1 + n_ring                             # distractors follow


def test_max_pooling_recovers_a_correspondence_off_by_a_pixel():
    D, D_p, R, R_p, aflow = shifted_pair(1)
    off = aflow.clone()
    off[:, 0] += 1.0                                                  # the flow is 1 px wrong in x
    s = NghSampler(NghSamplerConfig(sub_q=4, border=8))(D, D_p, R, R_p, off)
    assert torch.equal(s.xy_target, s.xy + torch.tensor([SHIFT[0] + 1, SHIFT[1]]))
    assert torch.equal(s.xy_positive, s.xy + torch.tensor(SHIFT))
    assert torch.allclose(s.scores[:, 0], torch.ones(len(s.xy)), atol=1e-5)
    s = NghSampler(NghSamplerConfig(sub_q=4, border=8, maxpool_pos=False))(D, D_p, R, R_p, off)
    assert s.labels[:, :29].all() and not s.labels[:, 29:].any()       # every window offset is a positive


def test_padded_j_and_far_targets_are_left_out():
    D, D_p, R, R_p, aflow = shifted_pair(2)
    valid_j = torch.ones(1, H, W, dtype=torch.bool)
    valid_j[:, :, 36:] = False                                        # J's right side is padding
    sampler = NghSampler(NghSamplerConfig(sub_q=2, border=8))
    s = sampler(D, D_p, R, R_p, aflow, valid_j)
    assert (s.xy_target[:, 0] < 36).all() and len(s.xy) > 10
    n_ring = len(sampler.ring_offsets)
    ring_x = s.xy_target[:, None, 0] + sampler.ring_offsets[None, :, 0]
    assert torch.equal(s.valid[:, 1:1 + n_ring], (ring_x < 36))       # ring pixels on padding: neither + nor −
    far = aflow.clone()
    far[:, 0] += 100                                                  # every target off J
    assert len(sampler(D, D_p, R, R_p, far).xy) == 0


def test_distractors_skip_the_neighbourhood_of_the_positive_in_the_same_pair():
    D, D_p, R, R_p, aflow = shifted_pair(3)
    D2, D2_p, *_ = shifted_pair(4)
    cfg = NghSamplerConfig(sub_q=4, border=8, sub_d_neg=2, ngh=5, neg_d=4)
    sampler = NghSampler(cfg)
    s = sampler(torch.cat([D, D2]), torch.cat([D_p, D2_p]), R.repeat(2, 1, 1, 1), R_p.repeat(2, 1, 1, 1),
                aflow.repeat(2, 1, 1, 1))
    k = 1 + len(sampler.ring_offsets)
    grid = pick_pixels(torch.ones(H, W, dtype=torch.bool), 2, 8, None)
    xy3 = torch.cat([grid, grid])
    b3 = torch.cat([torch.zeros(len(grid)), torch.ones(len(grid))]).long()
    near = ((xy3[None] - s.xy_target[:, None]) ** 2).sum(-1) < cfg.neg_d ** 2
    assert torch.equal(s.valid[:, k:], ~(near & (b3[None] == s.batch[:, None])))
    assert s.valid[:, k:].sum() < s.valid[:, k:].numel()              # some were left out
    assert set(s.batch.tolist()) == {0, 1}


def test_random_queries_follow_r2d2s_density():
    ok = torch.ones(64, 64, dtype=torch.bool)
    g = torch.Generator().manual_seed(0)
    xy = pick_pixels(ok, -8, 16, g)
    assert len(xy) == 32 * 32 // 64 and ((xy >= 16) & (xy < 48)).all()
    assert len(torch.unique(xy[:, 0] * 64 + xy[:, 1])) == len(xy)     # without repetition
    few = torch.zeros(64, 64, dtype=torch.bool)
    few[20, 20:25] = True                                             # sparse correspondences: all kept
    assert len(pick_pixels(few, -8, 16, g)) == 5


def _sample(img, source="homography"):
    h, w = img.shape[:2]
    return PairSample("p", "a/cam0/1", "a/cam0/1", img, img, identity_matches(h, w, 1), True, source)


def _unnormalise(x):
    return x * torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1) + torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)


@pytest.mark.parametrize("source", ["homography", "truth"])
def test_dense_flow_follows_the_pixels_and_masks_the_padded_border(source):
    """The warp (homography pairs) or the correspondences (others) give the flow; I pixel p and J pixel
    F(p) show the same scene point; J's padding is marked; crops larger than the image are padded."""
    img = smooth_image(5, 60, 80)
    cfg = AugmentConfig(crop=96, **{**R2D2_AUGMENT, "color_jitter": 0.0, "hue_jitter": 0.0, "pixel_noise": 0.0})
    tp = augment_pair(_sample(img, source), cfg, np.random.default_rng(0))
    known = torch.isfinite(tp.aflow).all(0)
    assert 0.1 < known.float().mean() < 0.95 and 0.1 < tp.valid_j.float().mean() < 0.95  # a padded crop
    ys, xs = torch.nonzero(known, as_tuple=True)
    xy_j = tp.aflow[:, ys, xs].t()
    a = sample_at(_unnormalise(tp.image_i), torch.stack([xs, ys], 1).float())
    b = sample_at(_unnormalise(tp.image_j), xy_j)
    assert (a - b).abs().mean() < 0.02 and (a - b[torch.randperm(len(b))]).abs().mean() > 0.1
    tx, ty = (xy_j[:, k].round().long().clamp(0, 95) for k in (0, 1))
    assert tp.valid_j[ty, tx].float().mean() > 0.97                  # targets on real pixels of J
    dark = _unnormalise(tp.image_j).mean(0) < 1e-3                    # the padded border is black
    assert not (dark & tp.valid_j).any() and dark[~tp.valid_j].float().mean() > 0.75


def test_r2d2_jitter_distorts_j_only():
    img = smooth_image(6, 60, 80)
    plain = AugmentConfig(crop=48, **{**R2D2_AUGMENT, "color_jitter": 0.0, "hue_jitter": 0.0, "pixel_noise": 0.0})
    a = augment_pair(_sample(img), plain, np.random.default_rng(1))
    b = augment_pair(_sample(img), AugmentConfig(crop=48, **R2D2_AUGMENT), np.random.default_rng(1))
    assert torch.equal(a.image_i, b.image_i)                          # naver/r2d2 leaves I alone
    assert torch.equal(torch.isfinite(a.aflow), torch.isfinite(b.aflow))  # photometry leaves the geometry alone
    assert (a.image_j - b.image_j).abs().mean() > 0.05


def _loss_steps(net, pair, steps=6, lr=1e-3):
    loss_fn = ICDCLoss(R2D2LossConfig(), dense_rel=SampledReliabilityLoss(NghSamplerConfig(sub_q=-4)))
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    losses = []
    for k in range(steps):
        out = net(torch.stack([pair.image_i, pair.image_j]))
        out_i, out_j = ({n: v[s:s + 1] for n, v in out.items()} for s in (0, 1))
        loss, parts = loss_fn(out_i, out_j, [pair.matches], [pair.intra], torch.Generator().manual_seed(0),
                              flows=pair.aflow[None], valid_j=pair.valid_j[None])
        assert parts["queries"] > 20
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def test_sampled_reliability_loss_decreases_on_a_tiny_pair():
    img = smooth_image(7, 80, 80)
    pair = augment_pair(_sample(img), AugmentConfig(crop=64, **R2D2_AUGMENT), np.random.default_rng(2))
    torch.manual_seed(0)
    losses = _loss_steps(R2D2Net(mchan=1).train(), pair)
    assert all(np.isfinite(losses)) and losses[-1] < losses[0] - 0.01, losses


def test_sampled_reliability_loss_decreases_from_the_official_weights(r2d2_weights):
    from icdc_ros.features.r2d2 import load_r2d2

    img = smooth_image(8, 80, 80)
    pair = augment_pair(_sample(img), AugmentConfig(crop=64, **R2D2_AUGMENT), np.random.default_rng(3))
    losses = _loss_steps(load_r2d2(r2d2_weights, "cpu").train(), pair, steps=4, lr=1e-4)
    assert losses[-1] < losses[0], losses


def test_cross_pairs_give_the_reliability_no_gradient():
    D, D_p, R, R_p, aflow = shifted_pair(9)
    R = R.clone().requires_grad_(True)
    loss_fn = SampledReliabilityLoss(NghSamplerConfig(sub_q=4, border=8))
    loss, ap, count = loss_fn(D, D_p, R, R_p, aflow, detach=torch.tensor([True]))
    assert count.item() > 0 and ap.item() > 0.99
    loss.sum().backward()
    assert R.grad is None or not R.grad.any()
    loss, *_ = loss_fn(D, D_p, R, R_p, aflow, detach=torch.tensor([False]))
    loss.sum().backward()
    assert R.grad.abs().sum() > 0


# ------------------------------------------------------------------------------- the trainer
TINY_R2D2 = dict(extractor="r2d2", init="none", mchan=1, crop=48, batch=2, val_every=10 ** 6,
                 checkpoint_every=10 ** 6, sampler="r2d2")


def test_train_with_the_r2d2_sampler_end_to_end(oracle, homography, tmp_path):
    res = train(TrainConfig(steps=2, held_out_fraction=0.2, val_pairs=2, **TINY_R2D2), [oracle, homography],
                tmp_path / "r")
    assert res["step"] == 2 and res["counters"]["steps_trained"] == 2
    assert np.isfinite(res["initial_val"]) and np.isfinite(res["final_val"])
    ckpt = torch.load(tmp_path / "r" / "latest.pt", weights_only=True)
    assert ckpt["config"]["sampler"] == "r2d2" and ckpt["extractor"] == "r2d2"


def test_trainer_uses_the_chosen_pipeline(oracle, tmp_path):
    r2 = Trainer(TrainConfig(steps=1, **TINY_R2D2), tmp_path / "a", CorrespondenceDataset([oracle]))
    ours = Trainer(TrainConfig(steps=1, **{**TINY_R2D2, "sampler": "ours"}), tmp_path / "b",
                   CorrespondenceDataset([oracle]))
    assert r2.loss_fn.dense_rel is not None and ours.loss_fn.dense_rel is None
    assert r2.aug.dense_flow and r2.aug.tilt == 0.5 and r2.aug.photometric_on == "j"
    assert not ours.aug.dense_flow and ours.aug.homography_px > 0
    pair = r2.sample_batch(1)[0]
    assert pair.aflow.shape == (2, 48, 48) and pair.valid_j.shape == (48, 48)
    silk = TrainConfig(extractor="silk", sampler="r2d2", crop=48)
    assert not silk.r2d2_pipeline() and not silk.augment_config().dense_flow   # SiLK keeps its pipeline
    with pytest.raises(InputError, match="sampler"):
        TrainConfig(sampler="nope", crop=48).augment_config()


def test_resume_with_the_r2d2_sampler_equals_an_uninterrupted_run(homography, tmp_path):
    cfg = dict(TINY_R2D2, batch=1, checkpoint_every=2, held_out_fraction=0.0)
    Trainer(TrainConfig(steps=2, **cfg), tmp_path / "a", CorrespondenceDataset([homography])).fit()
    b = Trainer(TrainConfig(steps=4, **cfg), tmp_path / "a", CorrespondenceDataset([homography]), resume=True).fit()
    c = Trainer(TrainConfig(steps=4, **cfg), tmp_path / "c", CorrespondenceDataset([homography])).fit()
    assert b["step"] == 4 and b["weights_sha256"] == c["weights_sha256"]


def test_cli_sampler_flag():
    import argparse

    from icdc_ros.features.train import add_arguments, config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = ["--data", "d", "--out", "o"]
    assert config_from_args(parser.parse_args(base)).sampler == "r2d2"
    assert config_from_args(parser.parse_args(base + ["--sampler", "ours"])).sampler == "ours"
    with pytest.raises(SystemExit):
        parser.parse_args(base + ["--sampler", "nope"])
