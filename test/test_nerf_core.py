"""Block NeRFs: blocks, normalisation, field, crossing depth, training/rendering/eval on a tiny block of
the committed sample bag (seconds of training, loose bounds), provenance, bad input.

The map here is the TEST stand-in built from the bag's ground-truth depth (icdc_ros.evaluation.truth_map)."""
from __future__ import annotations

import json
import math
import pickle
from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest
import torch

from icdc_ros.evaluation.nerf_depth import depth_metrics
from icdc_ros.nerf import manifest as mf
from icdc_ros.nerf.blocks import block_for_position, make_blocks
from icdc_ros.nerf.config import NerfConfig
from icdc_ros.nerf.field import HashGrid
from icdc_ros.nerf.normalize import fit_transform, share_inside_box
from icdc_ros.nerf.sampler import OccupancyGrid, composite
from icdc_ros.sfm.frames import load_trajectory
from icdc_ros.utils import InputError

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "P1" / "P1_sunny"
TINY = NerfConfig(hash_levels=6, hash_log2_size=10, hidden=16, grid_resolution=16, rays_per_step=256,
                  depth_rays_per_step=128, n_candidates=32, n_fine=16, check_every=20, max_tries=1,
                  keypoint_error_threshold_m=50.0)
MINUTES = 0.2
pytestmark = pytest.mark.timeout(300)


def test_blocks_partition_revisits_and_buffer():
    x = np.r_[np.linspace(0, 130, 60), np.linspace(130, 0, 30)[1:]]   # out and back: a revisit
    C = np.stack([x, np.zeros_like(x), np.zeros_like(x)], -1)
    blocks = make_blocks(C, 64.0, 0.2)
    assert len(blocks) == 3
    owner = {}
    for b in blocks:
        P = C[b.designated]
        assert P[:, 0].max() - P[:, 0].min() <= 64.0 + 1e-9
        assert set(b.designated) <= set(b.training)
        assert len(b.training) > len(b.designated) or len(blocks) == 1
        for i in b.designated:
            assert i not in owner
            owner[i] = b.index
    assert sorted(owner) == list(range(len(C)))          # exactly one designated block per frame
    for j in range(60, len(C)):                          # the way back falls into the way out's blocks
        k = int(np.argmin(np.abs(x[:60] - x[j])))
        assert abs(x[k] - x[j]) > 1.5 or owner[j] == owner[k] or abs(x[j] - 43.3) < 3 or abs(x[j] - 86.7) < 3
    assert block_for_position(blocks, [500.0, 0, 0]) is None
    assert block_for_position(blocks, [10.0, 0, 0]).index == owner[0]


def test_normalisation_median_diagonal_scale():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(5000, 3)) * [30, 3, 1] + [100, -5, 2]
    tf = fit_transform(X, 3.0)
    Xn = tf.apply(X)
    assert np.allclose(tf.apply(np.median(X, 0)[None]), 0, atol=1e-9)   # centred on the median point
    _, _, Vt = np.linalg.svd(Xn - Xn.mean(0), full_matrices=False)
    assert abs(abs(Vt[0] @ np.ones(3) / math.sqrt(3)) - 1) < 1e-3
    assert tf.scale == pytest.approx(1 / 3)
    assert np.allclose(tf.matrix()[:3, :3] @ X[0] + tf.matrix()[:3, 3], Xn[0])
    assert 0.5 < share_inside_box(Xn, 16) <= share_inside_box(Xn, 64) == 1.0


def test_crossing_depth_interpolated_inside_interval():
    """A wall of density 50 from t = 10.37 m: the 0.5 crossing is 10.37 + ln 2 / 50 exactly, not a sample."""
    edges = torch.linspace(0.5, 40, 65)[None].double()
    mids = 0.5 * (edges[:, 1:] + edges[:, :-1])
    # piecewise constant: intervals fully behind the wall get σ, the interval containing it the average
    t0 = 10.37
    frac = ((edges[:, 1:] - t0) / (edges[:, 1:] - edges[:, :-1])).clamp(0, 1)
    sigma = 50.0 * frac
    w, depth = composite(sigma, edges, torch.ones(1, dtype=torch.float64), 0.5)
    assert abs(float(depth) - (t0 + math.log(2) / 50)) < 0.02
    assert float(w.sum()) == pytest.approx(1.0, abs=1e-6)
    assert not any(abs(float(m) - float(depth)) < 1e-3 for m in mids[0])
    w, depth = composite(torch.zeros_like(sigma), edges, torch.ones(1, dtype=torch.float64), 0.5)
    assert math.isnan(float(depth))                     # not absorbed → NaN


def test_termination_spread_zero_on_a_wall_and_ln3_over_sigma_in_fog():
    """The depth between the 0.25 and 0.75 opacity crossings: < 1 cm for a wall (density 1e4 from 10.37 m),
    ln 3 / σ for a homogeneous fog of density σ (opacity 1 − e^{−σ(t − t0)}), NaN when never opaque."""
    from icdc_ros.nerf.sampler import termination_spread, transmittance

    edges = torch.linspace(0.5, 40, 257)[None].double()
    one = torch.ones(1, dtype=torch.float64)
    t0 = 10.37
    frac = ((edges[:, 1:] - t0) / (edges[:, 1:] - edges[:, :-1])).clamp(0, 1)
    assert float(termination_spread(transmittance(1e4 * frac, edges, one), edges)) < 0.01
    fog = termination_spread(transmittance(0.5 * frac, edges, one), edges)
    assert float(fog) == pytest.approx(math.log(3) / 0.5, rel=1e-6)
    assert math.isnan(float(termination_spread(transmittance(0.001 * frac, edges, one), edges)))   # 0.75 never reached by 40 m


def test_distortion_loss_equals_the_double_sum_and_prefers_one_surface():
    from icdc_ros.nerf.sampler import distortion_loss

    g = torch.Generator().manual_seed(0)
    edges = torch.sort(torch.rand(4, 17, generator=g, dtype=torch.float64) * 99 + 0.5, -1)[0]
    w = torch.rand(4, 16, generator=g, dtype=torch.float64) / 16
    s = torch.log(edges / 0.5) / math.log(100 / 0.5)
    m, ds = 0.5 * (s[:, 1:] + s[:, :-1]), s[:, 1:] - s[:, :-1]
    brute = ((w[:, :, None] * w[:, None, :] * (m[:, :, None] - m[:, None, :]).abs()).sum((1, 2))
             + (w ** 2 * ds).sum(-1) / 3).mean()
    assert float(distortion_loss(edges, w, 0.5, 100.0)) == pytest.approx(float(brute), rel=1e-12)
    one = torch.zeros_like(w)
    one[:, 8] = w.sum(-1)                                  # the same opacity in a single interval
    assert float(distortion_loss(edges, one, 0.5, 100.0)) < float(brute)


def _reference_hash_grid(g: HashGrid, u: torch.Tensor) -> torch.Tensor:
    """Instant-NGP's encoding written plainly (int64, one corner at a time): the spec of HashGrid."""
    from icdc_ros.nerf.field import PRIMES

    x = u[:, None, :] * g.res[None, :, None]
    x0 = torch.floor(x).long()
    f = x - x0
    res1 = g.res.long() + 1
    out = 0
    for c in range(8):
        bit = torch.tensor([(c >> 2) & 1, (c >> 1) & 1, c & 1])
        v = x0 + bit
        dense = v[..., 0] + v[..., 1] * res1 + v[..., 2] * res1 * res1
        hashed = (v[..., 0] * PRIMES[0]) ^ (v[..., 1] * PRIMES[1]) ^ (v[..., 2] * PRIMES[2])
        idx = torch.where(g.dense[None], dense, hashed) % g.size + torch.arange(g.levels) * g.size
        w = torch.where(bit.bool(), f, 1 - f).prod(-1)
        out = out + g.table.reshape(-1, g.features)[idx] * w[..., None]
    return out.reshape(len(u), -1)


@pytest.mark.parametrize("args", [(12, 13, 2, 16, 4096), (4, 10, 2, 4, 64), (3, 8, 4, 4, 64)])
def test_hash_grid_equals_the_reference_encoding(args):
    torch.manual_seed(0)
    g = HashGrid(*args)
    with torch.no_grad():
        g.table.normal_()
    u = torch.rand(3000, 3)
    ref = _reference_hash_grid(g, u)
    out = g(u)
    assert torch.allclose(out, ref, atol=1e-5)
    r = torch.randn_like(ref)
    (grad_ref,) = torch.autograd.grad((ref * r).sum(), g.table)
    (grad,) = torch.autograd.grad((g(u) * r).sum(), g.table)
    assert torch.allclose(grad, grad_ref, atol=1e-4)
    with pytest.raises(ValueError, match="no gradient"):
        g(u.requires_grad_())


def test_hash_grid_gradients_and_dense_levels():
    g = HashGrid(4, 10, 2, 4, 64)
    assert g.dense.tolist()[:1] == [True] and not g.dense.tolist()[-1]
    u = torch.rand(100, 3)
    out = g(u)
    assert out.shape == (100, 8)
    out.sum().backward()
    assert g.table.grad.abs().sum() > 0
    eps = 1e-5
    assert torch.allclose(g(u), g(u + eps), atol=1e-6)  # continuous (trilinear)


def test_occupancy_grid_lookup_cascades():
    grid = OccupancyGrid(3, 8)
    grid.occ[:] = False
    grid.occ[2, 0] = True                                 # corner cell of the ×4 box
    assert bool(grid.lookup(torch.tensor([[-1.9, -1.9, -1.9]]))[0])
    assert not bool(grid.lookup(torch.tensor([[0.1, 0.1, 0.1]]))[0])
    assert not bool(grid.lookup(torch.tensor([[5.0, 0, 0]]))[0])   # outside every box
    bits = grid.packed_bits()
    g2 = OccupancyGrid(3, 8)
    g2.load_bits(bits)
    assert torch.equal(g2.occ, grid.occ)


def test_depth_metrics_nan_is_a_miss():
    truth = np.array([5.0, 10.0, 15.0, np.nan, 30.0])
    pred = np.array([5.05, np.nan, 15.5, 3.0, 30.0])
    m = depth_metrics(pred, truth, 20.0)
    assert m["pixels"] == 3 and m["coverage"] == pytest.approx(2 / 3)
    assert m["within_15cm"] == pytest.approx(1 / 3)
    assert m["median_abs_m"] == pytest.approx(0.275)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from icdc_ros.evaluation.truth_map import write_truth_map
    from icdc_ros.nerf.train import train

    root = tmp_path_factory.mktemp("nerf")
    write_truth_map([BAG], root / "map", per_frame=200)
    mans = train([BAG], root / "map", root / "nerf", TINY, MINUTES, holdout_every=5, shard=(0, 2))
    return root, mans


def test_train_block_manifest_and_weights(trained):
    root, mans = trained
    assert len(mans) == 1                                  # shard 0/2 of 2 blocks
    m = mans[0]
    assert m["status"] == "trained", m.get("reason")
    assert m["held_out"] and not set(m["held_out"]) & set(m["frames"])
    assert 0.5 < m["share_inside_box"]["x16"] <= 1.0
    assert TINY.stereo_points_per_frame > 0 and m["stereo_points"] > 0   # the sample is stereo: SGBM depth rays
    w = torch.load(root / "nerf" / "P1_sunny" / "block_000.pt", weights_only=True)
    assert w["field"]["grid.table"].dtype == torch.float16
    assert not (root / "nerf" / "P1_sunny" / "block_000.ckpt.pt").exists()
    part = mf.read_partition(root / "nerf", "P1_sunny")
    assert len(part["blocks"]) == 2 and len(part["designated"]) == 2 * len(load_trajectory(BAG, images=False))  # cam0 + cam1


def test_render_depth_contract_and_outside_pose(trained):
    from icdc_ros.nerf.render import load_renderer
    from icdc_ros.sfm.frames import load_trajectory

    root, _ = trained
    r = load_renderer(root / "nerf", "P1_sunny")
    tr = load_trajectory(BAG, images=False)
    cam = tr.camera.scaled(0.25)
    d = r.render_depth(tr.T_w_c[2], cam)
    assert d.shape == (cam.height, cam.width) and d.dtype == np.float32
    assert np.isfinite(d).mean() > 0.3 and np.nanmedian(d) > 1.0
    spread = r.render(tr.T_w_c[2], cam)["depth_spread"]     # 0.25 → 0.75 opacity: ≥ 0, NaN where not opaque
    assert spread.shape == d.shape and (spread[np.isfinite(spread)] >= 0).all()
    assert not np.isfinite(spread[np.isnan(d)]).any()
    far = tr.T_w_c[2].copy()
    far[:3, 3] += [1000.0, 0, 0]
    d = r.render_depth(far, cam)
    assert np.isnan(d).all() and "outside every block" in r.last_status
    d = r.render_depth(tr.T_w_c[-1], cam)                   # block_001 is not trained in this shard
    assert np.isnan(d).all() and "block_001" in r.last_status


def test_library_calls_leave_the_thread_count(trained, monkeypatch):
    """Training / loading / rendering NeRFs keeps the caller's torch threads (the experiment once ran on one
    thread after its render stage); only the verbs' entry points apply $ICDC_TORCH_THREADS."""
    from icdc_ros.nerf.render import load_renderer
    from icdc_ros.nerf.config import threads_from_env
    from icdc_ros.sfm.frames import load_trajectory

    root, _ = trained
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        tr = load_trajectory(BAG, images=False)
        load_renderer(root / "nerf", "P1_sunny").render_depth(tr.T_w_c[2], tr.camera.scaled(0.25))
        assert torch.get_num_threads() == 2
        monkeypatch.setenv("ICDC_TORCH_THREADS", "1")
        assert threads_from_env() == 1 and torch.get_num_threads() == (2 if torch.cuda.is_available() else 1)
    finally:
        torch.set_num_threads(before)


def test_render_and_eval_cli(trained, tmp_path):
    from icdc_ros.evaluation import nerf_depth as evaluate
    from icdc_ros.nerf import render

    root, _ = trained
    out = tmp_path / "depth"
    assert render.run(Namespace(nerf=root / "nerf", bag=BAG, out=out, frames="held-out", scale=0.5, overwrite=False, poses=None, nerf_traj=None)) == 0
    files = sorted((out / "P1_sunny" / "cam0").glob("*.npy"))
    tr = load_trajectory(BAG, images=False)
    assert len(files) == len(range(4, len(tr), 5))                   # every 5th frame held out
    K = json.loads((out / "P1_sunny" / "cam0" / "intrinsics.json").read_text())
    assert (K["width"], K["height"]) == (tr.camera.width // 2, tr.camera.height // 2)
    assert np.load(files[0]).dtype == np.float32
    with pytest.raises(InputError, match="exists"):
        render.run(Namespace(nerf=root / "nerf", bag=BAG, out=out, frames="held-out", scale=0.5, overwrite=False, poses=None, nerf_traj=None))
    rep = evaluate.evaluate(root / "nerf", BAG, tmp_path / "eval", max_frames=3)
    s = rep["summary"]["block_000"]
    assert s["crossing_le20m"]["coverage"] > 0.5 and s["crossing_le20m"]["median_abs_m"] < 10.0
    assert s["psnr"] > 8
    assert {p.name for p in (tmp_path / "eval").iterdir()} == {"report.json", "report.md", "depth.png", ".icdc_output"}


def test_stale_provenance_refused_and_resume_skips(trained):
    from icdc_ros.nerf.train import train

    root, mans = trained
    again = train([BAG], root / "map", root / "nerf", TINY, MINUTES, holdout_every=5, shard=(0, 2))
    assert again[0]["weights_sha256"] == mans[0]["weights_sha256"]   # done blocks are skipped
    with pytest.raises(InputError, match="stale"):
        train([BAG], root / "map", root / "nerf", TINY, MINUTES * 2, holdout_every=5, shard=(0, 2))


def test_pickle_weights_refused(trained, tmp_path):
    import shutil

    from icdc_ros.nerf.render import load_renderer

    root, _ = trained
    nerf = tmp_path / "nerf"
    shutil.copytree(root / "nerf", nerf)
    wpath = nerf / "P1_sunny" / "block_000.pt"
    wpath.write_bytes(pickle.dumps({"x": Path("evil")}))           # needs code execution to unpickle
    man = json.loads((nerf / "P1_sunny" / "block_000.json").read_text())
    man["weights_sha256"] = mf.sha256_file(wpath)
    (nerf / "P1_sunny" / "block_000.json").write_text(json.dumps(man))
    with pytest.raises(InputError, match="weights_only"):
        load_renderer(nerf, "P1_sunny")


def test_too_few_frames_and_nan_loss_abandon(trained, tmp_path, monkeypatch):
    from icdc_ros.nerf import train as T

    root, _ = trained
    mans = T.train([BAG], root / "map", tmp_path / "a", NerfConfig(min_frames=1000), 0.05, shard=(0, 2))
    assert mans[0]["status"] == "abandoned" and "too few training frames" in mans[0]["reason"]
    with monkeypatch.context() as m:
        m.setattr(T, "depth_losses", lambda *a: (torch.tensor(float("nan")), torch.tensor(0.0)))
        mans = T.train([BAG], root / "map", tmp_path / "b", TINY, 0.02, shard=(0, 2))
    assert mans[0]["status"] == "abandoned" and "loss became nan" in mans[0]["reason"]
    # the same inputs keep an abandoned block unless --retry-abandoned, which trains it again
    assert T.train([BAG], root / "map", tmp_path / "b", TINY, 0.02, shard=(0, 2))[0]["status"] == "abandoned"
    mans = T.train([BAG], root / "map", tmp_path / "b", TINY, 0.02, shard=(0, 2), retry_abandoned=True)
    assert "loss became nan" not in mans[0].get("reason", "")


def test_export_transforms(trained, tmp_path):
    from icdc_ros.nerf.export import export_transforms

    root, mans = trained
    path = export_transforms(root / "nerf", BAG, "block_000", tmp_path / "ns")
    doc = json.loads(path.read_text())
    assert len(doc["frames"]) == len(mans[0]["frames"])
    T = np.array(doc["frames"][0]["transform_matrix"])
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-6)
    assert (tmp_path / "ns" / doc["frames"][0]["file_path"]).is_file()


def test_steps_budget_trains_exactly_that_many_steps(trained, tmp_path):
    """``--steps N`` replaces the wall-clock budget: every run takes N steps whatever the load, and the
    provenance says which budget made the blocks (a steps-trained block is stale for a minutes run)."""
    from icdc_ros.nerf import train as T

    root, mans_minutes = trained
    cfg = NerfConfig.from_dict({**TINY.to_dict(), "runs": 1, "max_tries": 1, "keypoint_error_threshold_m": 1e3})
    mans = T.train([BAG], root / "map", tmp_path / "s", cfg, 60.0, shard=(0, 2), steps=7)
    assert mans and all(m["status"] == "trained" for m in mans)
    for m in mans:
        assert m["steps_per_run"] == 7 and m["minutes_per_run"] is None
        assert [r["steps"] for r in m["runs"]] == [7] and m["steps"] == 7
    assert T.provenance_of(cfg, "b", "m", 0, 60.0, 7) != T.provenance_of(cfg, "b", "m", 0, 60.0)
    assert T.provenance_of(cfg, "b", "m", 0, 60.0) == T.provenance_of(cfg, "b", "m", 0, 60.0, 0)


def test_interlevel_loss_zero_when_the_proposal_bounds_the_field():
    from icdc_ros.nerf.sampler import interlevel_loss

    prop_e = torch.linspace(1.0, 9.0, 9)[None]                   # 8 proposal intervals of 1 m
    prop_w = torch.tensor([[0, 0, 0, 0.9, 0.1, 0, 0, 0]])        # mass on [4, 5)
    fine_e = torch.tensor([[4.0, 4.2, 4.4, 4.6, 4.8, 5.0]])
    w = torch.tensor([[0.1, 0.2, 0.4, 0.2, 0.05]])               # inside [4, 5): bounded by 0.9
    assert float(interlevel_loss(fine_e, w, prop_e, prop_w)) == 0.0
    far = fine_e + 2.0                                           # the field's mass where the proposal has none
    miss = interlevel_loss(far, w, prop_e, prop_w)
    assert float(miss) == pytest.approx(float((w ** 2 / (w + 1e-7)).sum()), rel=1e-4)
    p = prop_w.clone().requires_grad_()
    interlevel_loss(far, w, prop_e, p).backward()
    assert float(p.grad[0, 5:7].min()) < 0                       # pulls proposal mass onto [6, 7]


@pytest.mark.parametrize("sampler", ["proposal", "occupancy", "naive"])
def test_every_sampler_trains_and_renders(trained, tmp_path, sampler):
    """Each sampler learns depth from the map in a few steps (loose bound: a tiny block, seconds of
    training), its weights reload through the renderer, and only the proposal sampler stores the
    proposal net (its shape is part of the field hash)."""
    from icdc_ros.evaluation.truth_map import truth_depths
    from icdc_ros.nerf import train as T
    from icdc_ros.nerf.render import load_renderer
    from icdc_ros.sfm.frames import load_trajectory

    root, _ = trained
    cfg = NerfConfig.from_dict({**TINY.to_dict(), "sampler": sampler, "keypoint_error_threshold_m": 1e3})
    man = T.train([BAG], root / "map", tmp_path / "n", cfg, 60.0, holdout_every=5, shard=(0, 2), steps=60)[0]
    assert man["status"] == "trained" and man["config"]["sampler"] == sampler
    r = load_renderer(tmp_path / "n", "P1_sunny")
    assert (r.models[0].field.proposal is not None) == (sampler == "proposal")
    tr = load_trajectory(BAG, "cam0", images=False)
    truth = truth_depths(BAG)[int(tr.stamps_ns[0])]
    d = r.render_depth(tr.T_w_c[0], tr.camera)
    ok = np.isfinite(truth) & (truth < 20)
    rel = np.abs(np.nan_to_num(d[ok], nan=0.0) - truth[ok]) / truth[ok]
    assert float(np.median(rel)) < 0.3
    other = NerfConfig.from_dict({**cfg.to_dict(), "prop_levels": 3})
    assert (other.field_hash() != cfg.field_hash()) == (sampler == "proposal")


def test_eval_depth_render_poses(trained, tmp_path):
    """--poses map renders where the training map puts the frames (here the bag's poses), truth at the
    true poses; the report carries the render poses' error against the truth."""
    from icdc_ros.evaluation import nerf_depth as evaluate

    root, _ = trained
    at_map = evaluate.evaluate(root / "nerf", BAG, tmp_path / "m", max_frames=2, poses="map")
    at_bag = evaluate.evaluate(root / "nerf", BAG, tmp_path / "b", max_frames=2, poses="bag")
    at_truth = evaluate.evaluate(root / "nerf", BAG, tmp_path / "t", max_frames=2, poses="truth")
    for k, v in at_bag["pose_error"].items():                   # the test map was built from the bag's poses
        assert at_map["pose_error"][k] == pytest.approx(v, abs=1e-6)
    m, b = at_map["summary"]["all"]["crossing_le20m"], at_bag["summary"]["all"]["crossing_le20m"]
    assert m["median_abs_m"] == pytest.approx(b["median_abs_m"], abs=1e-3)
    assert 0.005 < at_bag["pose_error"]["median_position_m"] < 0.5
    assert at_truth["pose_error"]["median_position_m"] == 0.0
    assert at_truth["summary"]["all"]["crossing_le20m"] != at_bag["summary"]["all"]["crossing_le20m"]
    assert "rendered at the truth poses" in (tmp_path / "t" / "report.md").read_text()
    from icdc_ros.sfm.frames import load_trajectory

    with pytest.raises(InputError, match="--poses"):
        evaluate.render_poses(load_trajectory(BAG, "cam0", images=False),
                              type("R", (), {"partition": {"map": str(tmp_path / "gone")},
                                             "nerf_dir": root / "nerf", "traj": "P1_sunny"})(), "map")


def test_planarity_prior_patches_and_loss():
    """Plus-shaped patches lie wholly inside one frame with arms of the stride; the prior is zero on any plane
    (1/z affine in the pixel), positive on a bump, and weaker across an image edge."""
    from icdc_ros.nerf.train import PATCH, patch_rays, planarity_loss

    layout = torch.tensor([[0, 40, 20], [800, 30, 10]])            # two frames: 40×20 and 30×10 pixels
    q = patch_rays(layout, 2000, torch.Generator().manual_seed(0), stride=3)
    assert q.shape == (2000, len(PATCH))
    frame = (q[:, 0] >= 800).long()
    start, w, h = layout[frame, 0], layout[frame, 1], layout[frame, 2]
    u, v = (q - start[:, None]) % w[:, None], (q - start[:, None]) // w[:, None]
    assert bool(((v >= 0) & (v < h[:, None]) & (u >= 0) & (u < w[:, None])).all())
    assert bool((u[:, 1] == u[:, 0] - 3).all() and (u[:, 2] == u[:, 0] + 3).all() and (v[:, 1:3] == v[:, :1]).all())
    assert bool((v[:, 3] == v[:, 0] - 3).all() and (v[:, 4] == v[:, 0] + 3).all())
    assert set(frame.tolist()) == {0, 1}
    vv, uu = torch.meshgrid(torch.arange(20.0), torch.arange(40.0), indexing="ij")
    z = (1.0 / (0.01 * uu + 0.02 * vv + 0.1)).reshape(-1)
    q0 = patch_rays(layout[:1], 200, torch.Generator().manual_seed(1), stride=3)
    flat = torch.zeros(800, 1)
    assert float(planarity_loss(z[q0], flat[q0], 0.05)) == pytest.approx(0.0, abs=1e-6)
    bump = z.clone()
    bump[q0[:, 0]] *= 1.2
    on_flat = float(planarity_loss(bump[q0], flat[q0], 0.05))
    assert on_flat > 0.05
    edge = torch.zeros(len(q0), len(PATCH), 1)
    edge[:, 2] = 0.5                                                  # an intensity edge across every patch
    assert 0 < float(planarity_loss(bump[q0], edge, 0.05)) < 0.01 * on_flat


def test_planarity_and_stereo_only_training(trained, tmp_path):
    """A block trains with the planarity prior and without the map's depth rays (stereo depth alone)."""
    from icdc_ros.nerf import train as T

    root, _ = trained
    cfg = NerfConfig.from_dict({**TINY.to_dict(), "planarity_weight": 1.0, "planarity_patches": 16,
                                "depth_rays_per_step": 0, "keypoint_error_threshold_m": 1e3})
    man = T.train([BAG], root / "map", tmp_path / "n", cfg, 60.0, holdout_every=5, shard=(0, 2), steps=20)[0]
    assert man["status"] == "trained" and man["steps"] == 20 and np.isfinite(man["keypoint_error_m"])
