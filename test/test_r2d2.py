"""R2D2: architecture, checkpoint loading, exact official multiscale extraction (golden files), describe-at-keypoints."""
from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from icdc_ros.features.extract import read_image
from icdc_ros.features.r2d2 import (FusedR2D2, R2D2Extractor, R2D2Net, load_r2d2, official_to_ours, pyramid)
from icdc_ros.utils import InputError

GOLDEN = {"brooklyn": "r2d2/brooklyn.png",
          "spring01": "fourseasons_sample/seasons/spring/01_*.png",
          "summer01": "fourseasons_sample/seasons/summer/01_*.png"}


def _image(shared_data, key):
    return read_image(next(iter(sorted(shared_data.glob(GOLDEN[key])))))


@pytest.fixture(scope="module")
def official(r2d2_weights):
    return R2D2Extractor(r2d2_weights, max_keypoints=5000, device="cpu")


def _official_ckpt(net: R2D2Net, path, net_string="Quad_L2Net_ConfCFS()"):
    """Save ``net`` like naver/r2d2 does: {'net': str, 'state_dict': {'module.ops.N...'}}."""
    from icdc_ros.features.r2d2 import _official_key_map
    inverse = {v: k for k, v in _official_key_map(net.mchan, net.dim).items()}
    state = {"module." + inverse.get(k, k): v for k, v in net.state_dict().items()}
    torch.save({"net": net_string, "state_dict": state}, path)
    return path


def test_architecture_and_fused_twin_agree():
    torch.manual_seed(0)
    net = R2D2Net().eval()
    for bn in net.bns:  # non-trivial running statistics
        if isinstance(bn, torch.nn.BatchNorm2d):
            bn.running_mean.uniform_(-0.5, 0.5)
            bn.running_var.uniform_(0.5, 2.0)
    assert sum(p.numel() for p in net.state_dict().values() if p.dtype.is_floating_point) == 485_795  # naver/r2d2 prints "486K parameters"
    x = torch.randn(1, 3, 64, 80)
    with torch.inference_mode():
        a, b = net(x), FusedR2D2(net).eval()(x)
    assert a["descriptors"].shape == (1, 128, 64, 80) and a["repeatability"].shape == (1, 1, 64, 80)
    assert torch.allclose(a["descriptors"].norm(dim=1), torch.ones(1, 64, 80), atol=1e-5)
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-5), k


def test_checkpoint_round_trip_and_mismatch_errors(tmp_path):
    torch.manual_seed(1)
    net = R2D2Net().eval()
    loaded = load_r2d2(_official_ckpt(net, tmp_path / "official_layout.pt"), "cpu")
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in net.state_dict().items())
    torch.save({"state_dict": net.state_dict()}, tmp_path / "ours.pt")
    assert torch.equal(load_r2d2(tmp_path / "ours.pt", "cpu").convs[0].weight, net.convs[0].weight)
    # another architecture: a wider net under the official name -> shape mismatch named
    with pytest.raises(InputError, match=r"shape mismatch: convs\.0\.weight"):
        load_r2d2(_official_ckpt(R2D2Net(mchan=6), tmp_path / "wide.pt"), "cpu")
    # ... a named, unsupported architecture
    with pytest.raises(InputError, match="Fast_Quad_L2Net_ConfCFS network"):
        load_r2d2(_official_ckpt(net, tmp_path / "fast.pt", "Fast_Quad_L2Net_ConfCFS()"), "cpu")
    # ... missing / unexpected keys
    state = dict(net.state_dict())
    state.pop("sal.weight")
    state["extra.weight"] = torch.zeros(1)
    torch.save(state, tmp_path / "partial.pt")
    with pytest.raises(InputError, match=r"missing keys: sal\.weight; unexpected keys: extra\.weight"):
        load_r2d2(tmp_path / "partial.pt", "cpu")
    # its architecture arguments are read without eval
    wide = R2D2Net(mchan=6).eval()
    assert load_r2d2(_official_ckpt(wide, tmp_path / "w6.pt", "Quad_L2Net_ConfCFS(mchan=6)"), "cpu").mchan == 6
    with pytest.raises(InputError, match="architecture string"):
        load_r2d2(_official_ckpt(net, tmp_path / "evil.pt", "__import__('os').system('true')"), "cpu")


class _Payload:  # a class: unpickling it needs code execution
    pass


def test_refuses_pickled_code_and_garbage(tmp_path):
    with open(tmp_path / "pickled.pt", "wb") as f:
        pickle.dump({"net": "Quad_L2Net_ConfCFS()", "obj": _Payload()}, f)
    torch.save({"net": "Quad_L2Net_ConfCFS()", "obj": _Payload()}, tmp_path / "pickled2.pt")
    for name in ("pickled.pt", "pickled2.pt"):
        with pytest.raises(InputError, match="pickle code execution"):
            load_r2d2(tmp_path / name, "cpu")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="garbage.pt"):
        load_r2d2(tmp_path / "garbage.pt", "cpu")
    with pytest.raises(InputError, match="not found"):
        load_r2d2(tmp_path / "absent.pt", "cpu")


def test_pyramid_is_the_official_one():
    levels = pyramid(400, 800)
    assert [(h, w) for _, h, w, used in levels if used] == [(400, 800), (336, 673), (283, 566), (238, 476),
                                                          (200, 400), (168, 336), (141, 283)]
    big = pyramid(820, 1280)  # longest side > 1024: the first two levels are only resized through
    assert [used for *_, used in big][:3] == [False, False, True] and len(big) == 10
    assert not any(used for *_, used in pyramid(1, 1))


@pytest.mark.parametrize("key", sorted(GOLDEN))
def test_matches_official_golden_output(shared_data, official, key):
    """≥ 98 % of the official keypoints within 0.5 px (our convention), descriptor cosine ≥ 0.99, same count."""
    gold = np.load(shared_data / f"r2d2/golden/{key}.npz")
    image = _image(shared_data, key)
    assert tuple(gold["imsize"]) == (image.shape[1], image.shape[0])
    ours = official.extract(image)
    gk = official_to_ours(gold["keypoints"], *gold["imsize"])
    assert len(ours["scores"]) == len(gold["scores"]) == 5000
    assert ours["descriptors"].shape == (128, 5000) and ours["keypoints"].dtype == np.float32
    dist, idx = cKDTree(ours["keypoints"]).query(gk[:, :2])
    ok = dist <= 0.5
    assert ok.mean() >= 0.98, f"{key}: only {ok.mean():.3%} of official keypoints within 0.5 px"
    assert np.allclose(ours["scales"][idx[ok]], gk[ok, 2], rtol=1e-4)
    gd = gold["descriptors"][ok].astype(np.float32)
    cos = (ours["descriptors"].T[idx[ok]] * gd).sum(1) / np.linalg.norm(gd, axis=1)
    assert cos.min() >= 0.99, f"{key}: descriptor cosine down to {cos.min():.4f}"
    assert np.allclose(np.sort(ours["scores"]), np.sort(gold["scores"]), atol=1e-4)
    assert np.all(np.diff(ours["scores"]) <= 0)  # sorted by decreasing score


def test_describe_at_keypoints_gray_rgb_and_other_weights(shared_data, official, tmp_path):
    image = _image(shared_data, "spring01")[::2, ::2][:168, :336].copy()  # 336x168: two levels, fast
    feats = official.extract(image)
    assert len(feats["scores"]) > 100 and len(np.unique(feats["scales"])) == 2
    rgb = official.extract(np.repeat(image[..., None], 3, axis=2))  # gray == its RGB replication
    assert np.array_equal(rgb["keypoints"], feats["keypoints"])
    again = official.describe(image, feats["keypoints"], feats["scales"])
    cos = (again * feats["descriptors"]).sum(0)
    assert again.shape == feats["descriptors"].shape and cos.min() > 0.9999
    # between pixels: bilinear, still unit-norm and close to the neighbours
    shifted = official.describe(image, feats["keypoints"] + 0.5, feats["scales"])
    assert np.allclose(np.linalg.norm(shifted, axis=0), 1, atol=1e-5)
    assert np.median((shifted * feats["descriptors"]).sum(0)) > 0.8
    # another checkpoint describes the same keypoints without re-detecting
    torch.manual_seed(2)
    other = R2D2Net().eval()
    torch.save({"state_dict": other.state_dict()}, tmp_path / "other.pt")
    d = R2D2Extractor(tmp_path / "other.pt", device="cpu").describe(image, feats["keypoints"], feats["scales"])
    assert d.shape == (128, len(feats["scores"])) and np.median((d * feats["descriptors"]).sum(0)) < 0.9
    assert official.describe(image, np.zeros((0, 2), np.float32)).shape == (128, 0)
    with pytest.raises(InputError, match="too small"):
        official.extract(np.zeros((1, 1), np.uint8))
