"""SiLK-style extractor: block-wise similarities equal the full ones, mutual-NN labels, learning, loading."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from icdc_ros.features.registry import build_extractor
from icdc_ros.features.silk import SiLKLoss, SiLKLossConfig, SiLKNet, arch_dict, load_silk
from icdc_ros.utils import InputError

pytestmark = [pytest.mark.timeout(90), pytest.mark.usefixtures("one_torch_thread")]



def shifted_matches(H, W, dx, step=2):
    ys, xs = torch.meshgrid(torch.arange(0, H, step), torch.arange(0, W - dx, step), indexing="ij")
    p = torch.stack([xs.ravel(), ys.ravel()], 1).float()
    return torch.cat([p, p + torch.tensor([float(dx), 0.0])], 1)


def test_blockwise_equals_full_and_gradients_match():
    torch.manual_seed(0)
    D = torch.randn(2, 8, 16, 16, requires_grad=True)
    K = torch.randn(2, 1, 16, 16, requires_grad=True)
    m = shifted_matches(16, 16, 3)
    grads = []
    for block in (7, 10 ** 6):
        out_i = dict(descriptors=F.normalize(D[:1], dim=1), logits=K[:1])
        out_j = dict(descriptors=F.normalize(D[1:], dim=1), logits=K[1:])
        loss, _ = SiLKLoss(SiLKLossConfig(block_size=block))(out_i, out_j, [m], [False])
        g = torch.autograd.grad(loss, [D, K])
        grads.append((loss.detach(), g))
    assert torch.allclose(grads[0][0], grads[1][0], atol=1e-6)
    for a, b in zip(grads[0][1], grads[1][1]):
        assert torch.allclose(a, b, atol=1e-6)


def test_mutual_nearest_neighbour_labels():
    """D′ = D shifted by the matches' offset → every match is a mutual nearest neighbour (label 1)."""
    torch.manual_seed(1)
    D = F.normalize(torch.randn(1, 32, 12, 20), dim=1)
    D_shift = torch.roll(D, 4, dims=3)
    m = shifted_matches(12, 20, 4, 1)
    K = torch.zeros(1, 1, 12, 20)
    _, parts = SiLKLoss()(dict(descriptors=D, logits=K), dict(descriptors=D_shift, logits=K), [m], [True])
    assert parts["mnn_acc"] == pytest.approx(1.0)
    _, parts = SiLKLoss()(dict(descriptors=D, logits=K), dict(descriptors=torch.roll(D, 1, dims=2), logits=K), [m], [True])
    assert parts["mnn_acc"] < 0.2


def test_silk_learns_on_fixed_pair():
    torch.manual_seed(0)
    net = SiLKNet(width=0.25, dim=32).train()
    img = F.avg_pool2d(torch.randn(1, 3, 40, 44), 3, 1, 1)
    x = torch.cat([img[..., 4:36, 4:36], img[..., 4:36, 8:40]])  # J = I shifted by 4 px
    m = shifted_matches(32, 32, 4)
    m[:, 2] -= 8.0  # I′(x) = I(x + 4): p′ = p − 4 (m was built as p + 4)
    m = m[m[:, 2] >= 0]
    loss_fn, opt = SiLKLoss(), torch.optim.Adam(net.parameters(), 1e-3)
    losses = []
    for _ in range(15):
        out = net(x)
        loss, parts = loss_fn(*({k: v[s:s + 1] for k, v in out.items()} for s in (0, 1)), [m], [True])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0], losses


def test_checkpoint_loads_through_registry(tmp_path):
    net = SiLKNet(width=0.25, dim=16).eval()
    ckpt = dict(extractor="silk", silk_arch=arch_dict(net), state_dict=net.state_dict(), step=3)
    torch.save(ckpt, tmp_path / "s.pt")
    ext = build_extractor("silk", weights=tmp_path / "s.pt", max_keypoints=50, device="cpu")
    img = (np.random.default_rng(0).random((48, 64, 3)) * 255).astype(np.uint8)
    res = ext.extract(img)
    assert res["keypoints"].shape[1] == 2 and 0 < len(res["scores"]) <= 50
    assert res["descriptors"].shape == (16, len(res["scores"]))
    assert np.allclose(np.linalg.norm(res["descriptors"], axis=0), 1, atol=1e-4)
    desc = ext.describe(img, res["keypoints"][:5])  # at integer keypoints: the same descriptors
    assert np.allclose(desc, res["descriptors"][:, :5], atol=1e-5)
    torch.save(dict(arch=dict(mchan=4, dim=128), state_dict={}), tmp_path / "r.pt")
    with pytest.raises(InputError, match="not a silk network"):
        load_silk(tmp_path / "r.pt")
    with pytest.raises(InputError, match="needs --weights"):
        build_extractor("silk")
