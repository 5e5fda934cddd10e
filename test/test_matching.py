"""The mutual-nearest-neighbour matcher and hloc-layout match files."""
from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from icdc_ros.features.h5io import names_to_pair, read_matches, write_matches
from icdc_ros.features.matching import match_numpy, mutual_nn_match


def _descs(n=200, d=128, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(d, n, generator=g), dim=0)


def test_recovers_a_permutation_with_noise():
    d0 = _descs()
    perm = torch.randperm(200, generator=torch.Generator().manual_seed(1))
    d1 = d0[:, perm] + 0.05 * _descs(seed=2)
    m0, s0 = mutual_nn_match(d0, d1)
    assert m0.dtype == torch.long and m0.shape == (200,)
    assert torch.equal(perm[m0], torch.arange(200))  # d1[:, m0[i]] is d0[:, i]
    assert (s0 > 0.9).all()


def test_mutual_check_ratio_and_distance():
    a = torch.tensor([[1.0, 0.0], [0.0, 1.0]]).T            # two points in image 0
    b = torch.tensor([[0.99, 0.14], [0.98, 0.2], [0.0, -1.0]]).T  # 0 and 1 both near a0; a1 has no mutual partner
    m0, s0 = mutual_nn_match(a, b)
    assert m0.tolist() == [0, -1] and s0[1] == 0
    m0, _ = mutual_nn_match(a, b, ratio=0.6)   # distances 0.14 vs 0.20: ratio 0.70 fails 0.6 ...
    assert m0.tolist() == [-1, -1]
    m0, _ = mutual_nn_match(a, b, ratio=0.8)   # ... and passes 0.8
    assert m0.tolist() == [0, -1]
    m0, _ = mutual_nn_match(a, b, max_distance=0.1)  # |a0 - b0| ≈ 0.14
    assert m0.tolist() == [-1, -1]
    m0, _ = mutual_nn_match(a, b, max_distance=0.2)
    assert m0.tolist() == [0, -1]


def test_equals_brute_force_mutual_nn_and_stays_one_to_one():
    """The mutual check (a row's best against its column's maximum) gives exactly the argmax-both-ways
    definition on random descriptors, with and without the ratio test; duplicated descriptors (exact
    ties) still give one-to-one matches."""
    g = torch.Generator().manual_seed(3)
    for n0, n1 in ((150, 220), (300, 90)):
        d0 = torch.nn.functional.normalize(torch.randn(32, n0, generator=g), dim=0)
        d1 = torch.nn.functional.normalize(torch.cat([d0[:, : n1 // 2] + 0.3 * torch.randn(32, n1 // 2, generator=g),
                                                      torch.randn(32, n1 - n1 // 2, generator=g)], 1), dim=0)
        sim = d0.T @ d1
        for ratio in (None, 0.9):
            m0, _ = mutual_nn_match(d0, d1, ratio=ratio)
            for i in range(n0):
                j = int(sim[i].argmax())
                ok = int(sim[:, j].argmax()) == i
                if ratio is not None:
                    top = sim[i].topk(2).values
                    ok &= bool((2 - 2 * top[0]).clamp_min(0).sqrt() <= ratio * (2 - 2 * top[1]).clamp_min(0).sqrt())
                assert int(m0[i]) == (j if ok else -1)
    d1 = torch.nn.functional.normalize(torch.randn(16, 6, generator=g), dim=0)
    m0, _ = mutual_nn_match(torch.cat([d1, d1], 1), d1)  # every descriptor twice in image 0
    assert m0[:6].tolist() == list(range(6)) and (m0[6:] == -1).all()


def test_batched_equals_single_and_empty_inputs():
    d0, d1 = torch.stack([_descs(50, seed=s) for s in range(3)]), torch.stack([_descs(60, seed=9 + s) for s in range(3)])
    mb, sb = mutual_nn_match(d0, d1, ratio=0.95)
    for i in range(3):
        m, s = mutual_nn_match(d0[i], d1[i], ratio=0.95)
        assert torch.equal(mb[i], m) and torch.allclose(sb[i], s)
    m, s = mutual_nn_match(_descs(5), torch.zeros(128, 0))
    assert m.tolist() == [-1] * 5 and s.shape == (5,)
    m, _ = mutual_nn_match(torch.zeros(128, 0), _descs(5))
    assert m.shape == (0,)
    m, _ = mutual_nn_match(_descs(4), _descs(1, seed=3), ratio=0.8)  # one candidate: no ratio test possible
    assert (m >= -1).all() and (m == 0).sum() <= 1


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_equals_cpu():
    d0, d1 = _descs(3000), _descs(2500, seed=5)
    m_cpu, _ = mutual_nn_match(d0, d1, ratio=0.9)
    m_gpu, _ = mutual_nn_match(d0.cuda(), d1.cuda(), ratio=0.9)
    assert torch.equal(m_cpu, m_gpu.cpu())


def test_numpy_wrapper_and_hloc_match_files(tmp_path):
    d0 = _descs(30).numpy()
    m0, s0 = match_numpy(d0, d0[:, ::-1].copy(), device="cpu")
    assert m0.dtype == np.int32 and np.array_equal(m0, np.arange(30)[::-1])
    path = tmp_path / "matches.h5"
    write_matches(path, "trajA/cam0/1", "trajB/cam0/2", m0, s0)
    with h5py.File(path) as f:  # hloc's current naming: name0/name1 with '/' -> '-'
        assert names_to_pair("trajA/cam0/1", "trajB/cam0/2") == "trajA-cam0-1/trajB-cam0-2"
        assert "trajA-cam0-1/trajB-cam0-2/matches0" in f
    pairs, scores = read_matches(path, "trajA/cam0/1", "trajB/cam0/2")
    assert pairs.shape == (30, 2) and np.array_equal(pairs[:, 1], m0) and np.allclose(scores, s0)
    rev, _ = read_matches(path, "trajB/cam0/2", "trajA/cam0/1")  # reversed pair: indices swapped
    assert np.array_equal(rev, pairs[:, ::-1])
    with h5py.File(path, "a") as f:  # hloc's older naming (name0_name1) is read too
        g = f.create_group("a.png_b.png")
        g["matches0"] = np.array([-1, 0], np.int32)
        g["matching_scores0"] = np.array([0, 0.9], np.float32)
    pairs, _ = read_matches(path, "a.png", "b.png")
    assert pairs.tolist() == [[1, 0]]
    from icdc_ros.utils import InputError
    with pytest.raises(InputError, match="no matches for pair"):
        read_matches(path, "a.png", "c.png")
