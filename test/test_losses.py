"""R2D2 losses and iCDC's adapted loss: values on constructed maps, autograd flags per pair kind, learning."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from icdc_ros.features.dataset import aflow_to_matches, matches_to_aflow
from icdc_ros.features.losses import (APLoss, CosimLoss, ICDCLoss, PeakyLoss, R2D2LossConfig, ReliabilityLoss,
                                      sample_at)
from icdc_ros.features.r2d2 import R2D2Net

pytestmark = [pytest.mark.timeout(120), pytest.mark.usefixtures("one_torch_thread")]



def grid_matches(H, W, step=4, shift=(0.0, 0.0)):
    ys, xs = torch.meshgrid(torch.arange(2, H - 2, step), torch.arange(2, W - 2, step), indexing="ij")
    p = torch.stack([xs.ravel(), ys.ravel()], 1).float()
    return torch.cat([p, p + torch.tensor(shift)], 1)


def test_sample_at_pixel_centres_are_integers():
    fmap = torch.arange(20.0).view(1, 4, 5)
    xy = torch.tensor([[0.0, 0.0], [4.0, 3.0], [1.5, 2.0]])
    assert torch.allclose(sample_at(fmap, xy)[:, 0], torch.tensor([0.0, 19.0, 11.5]))


def test_ap_loss_perfect_inverted_and_excluded():
    ap = APLoss(nq=20)
    scores = torch.tensor([[0.95, 0.1, 0.2, 0.05], [0.1, 0.9, 0.8, 0.7]])
    labels = torch.tensor([[1, 0, 0, 0], [1, 0, 0, 0]], dtype=torch.bool)
    res = ap(scores, labels)
    assert res[0] > 0.99 and res[1] < 0.3  # first ranked on top; second ranked last of 4 → AP ≈ 1/4
    valid = torch.tensor([[1, 1, 1, 1], [1, 0, 0, 0]], dtype=torch.bool)  # excluding the negatives → AP 1
    assert ap(scores, labels, valid)[1] > 0.99


def test_peaky_flat_vs_peaked():
    flat = torch.full((1, 1, 48, 48), 0.5)
    peaked = torch.zeros(1, 1, 48, 48)
    for cy in (8, 24, 40):
        for cx in (8, 24, 40):
            peaked[0, 0, cy - 1:cy + 2, cx - 1:cx + 2] = 1.0  # one 3×3 peak per 16×16 window
    lp = PeakyLoss(16)
    # as naver/r2d2, zero padding counts in the windows: a flat map is near 1, not exactly 1, at the border
    assert 0.85 < lp(flat).item() <= 1.0
    assert lp(peaked).item() < 0.3


def test_cosim_per_point():
    S = torch.rand(1, 32, 32)
    m = grid_matches(32, 32, 3)
    assert CosimLoss()(S, S, m).item() == pytest.approx(0.0, abs=1e-6)
    shifted = torch.roll(S, 5, dims=2)  # S′(x + 5) = S(x): matches shifted by +5 px agree
    ms = grid_matches(32, 32, 3, (5.0, 0.0))
    ms = ms[ms[:, 2] <= 31]
    assert CosimLoss()(S, shifted, ms).item() == pytest.approx(0.0, abs=1e-5)
    assert CosimLoss()(S, torch.rand(1, 32, 32), m).item() > 0.05


def test_negatives_at_min_distance_from_p_prime():
    """D′ = D: the positive is exact; only the negatives near p′ (smooth D) compete. With the minimum
    distance they are excluded (AP ≈ 1); without it p′ itself counts as a negative (AP ≈ ½)."""
    torch.manual_seed(0)
    D = F.normalize(F.avg_pool2d(torch.randn(1, 16, 40, 40), 5, 1, 2)[0], dim=0)
    R = torch.ones(1, 40, 40)
    m = grid_matches(40, 40, 6)
    far = ReliabilityLoss(neg_dist_px=5.0, n_random=64)(D, D, R, R, m, torch.Generator().manual_seed(0))[1]
    near = ReliabilityLoss(neg_dist_px=0.0, n_random=64)(D, D, R, R, m, torch.Generator().manual_seed(0))[1]
    assert far > 0.9 and near < 0.7


def test_reliability_kappa():
    """R = 0 → loss = 1 − κ whatever the AP; R = 1 → loss = 1 − AP."""
    D = F.normalize(torch.randn(8, 24, 24), dim=0)
    m = grid_matches(24, 24, 4)
    loss0, _ = ReliabilityLoss(kappa=0.5)(D, D, torch.zeros(1, 24, 24), torch.zeros(1, 24, 24), m)
    assert loss0.item() == pytest.approx(0.5, abs=1e-6)
    loss1, ap = ReliabilityLoss(kappa=0.5)(D, D, torch.ones(1, 24, 24), torch.ones(1, 24, 24), m)
    assert loss1.item() == pytest.approx(1 - ap.item(), abs=1e-5)


def _maps(B=2, H=32, W=32, C=16):
    g = torch.Generator().manual_seed(1)
    leaf = dict(descriptors=torch.randn(B, C, H, W, generator=g), reliability=torch.rand(B, 1, H, W, generator=g),
                repeatability=torch.rand(B, 1, H, W, generator=g))
    leaf = {k: v.requires_grad_() for k, v in leaf.items()}
    out = dict(descriptors=F.normalize(leaf["descriptors"], dim=1), reliability=leaf["reliability"],
               repeatability=leaf["repeatability"])
    return leaf, out


@pytest.mark.parametrize("cross_peaky,cross_rel", [(False, False), (True, False), (False, True)])
def test_adapted_loss_gradient_flags(cross_peaky, cross_rel):
    """Pair 0 intra, pair 1 cross: the cross pair's reliability gets a gradient only with the switch, its
    repeatability only through peakiness with the switch; descriptors always learn; intra gets all."""
    loss_fn = ICDCLoss(R2D2LossConfig(cross_peaky=cross_peaky, cross_reliability_grad=cross_rel))
    m = grid_matches(32, 32, 4, (1.0, 0.0))
    for split in ("i", "j"):
        leaf_i, out_i = _maps()
        leaf_j, out_j = _maps()
        loss, parts = loss_fn(out_i, out_j, [m, m], [True, False])
        loss.backward()
        leaf = leaf_i if split == "i" else leaf_j
        g = {k: v.grad.abs().flatten(1).sum(1) for k, v in leaf.items()}
        assert all(g[k][0] > 0 for k in g), "intra pair: every output learns"
        assert g["descriptors"][1] > 0
        assert (g["reliability"][1] > 0) == cross_rel
        assert (g["repeatability"][1] > 0) == cross_peaky


def test_aflow_roundtrip_and_loss_from_aflow():
    H, W = 20, 24
    aflow = np.full((H, W, 2), np.nan, np.float32)
    ys, xs = np.mgrid[0:H, 0:W]
    aflow[5:15, 4:20] = np.stack([xs + 2.0, ys - 1.0], -1)[5:15, 4:20]
    m = aflow_to_matches(aflow)
    assert len(m) == 160 and np.allclose(m[:, 2] - m[:, 0], 2) and np.allclose(m[:, 3] - m[:, 1], -1)
    back = matches_to_aflow(m, H, W)
    assert np.array_equal(np.isnan(back), np.isnan(aflow)) and np.allclose(back[5:15, 4:20], aflow[5:15, 4:20])


def test_loss_decreases_on_fixed_batch():
    """A small random-init R2D2 (mchan 1) fitted to one fixed textured pair for a few Adam steps."""
    torch.manual_seed(0)
    net = R2D2Net(mchan=1).train()
    img = F.avg_pool2d(torch.randn(1, 3, 40, 40), 3, 1, 1)
    x = torch.cat([img[..., 4:36, 4:36], img[..., 4:36, 6:38]])  # J = I shifted by 2 px
    m = grid_matches(32, 32, 2, (-2.0, 0.0))
    m = m[(m[:, 2] >= 0)]
    loss_fn = ICDCLoss(R2D2LossConfig(n_queries=64, n_random=64))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    losses = []
    for step in range(12):
        out = net(x)
        oi, oj = ({k: v[s:s + 1] for k, v in out.items()} for s in (0, 1))
        loss, _ = loss_fn(oi, oj, [m], [True], torch.Generator().manual_seed(0))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] - 0.05, losses
