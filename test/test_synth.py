"""Synthetic scene generator (icdc synth): determinism, exact truth, drift/anchors, domains, layout."""
from __future__ import annotations

import hashlib
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from icdc_ros.data.synth import DOMAINS, PRESETS, Renderer, build_place, camera_of, generate, plan_trajectory
from icdc_ros.utils import InputError

TEST = PRESETS["test"]


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("synth") / "a", TEST, seed=3, bags=False)


def _recordings(out: Path) -> list[Path]:
    return sorted(p for p in (out / "recordings").glob("*/*") if p.parent.name != "calibration")


def _read_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Plain-numpy reader: (stamps, N×4×4 poses) of 'stamp tx ty tz qx qy qz qw' lines."""
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    stamps = np.array([r[0] for r in rows])
    v = np.array([[float(x) for x in r[1:]] for r in rows])
    T = np.tile(np.eye(4), (len(v), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(v[:, 3:7]).as_matrix()
    T[:, :3, 3] = v[:, :3]
    return stamps, T


def _read_K(calib: Path) -> tuple[np.ndarray, int, int]:
    lines = (calib / "undistorted_calib_0.txt").read_text().splitlines()
    f = lines[0].split()
    w, h = map(int, lines[1].split())
    fx, fy, cx, cy = map(float, f[1:5])
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), w, h


def test_determinism(out, tmp_path):
    again = generate(tmp_path / "b", TEST, seed=3, bags=False)
    da = _tree_digest(out)
    assert da == _tree_digest(again)  # same seed → byte-identical images, depth, poses, files
    assert len([k for k in da if k.endswith(".png")]) == 2 * 2 * TEST.frames  # 2 trajectories × (cam0 + cam1)
    # another seed: another place, other poses, other pixels
    spec = TEST.places[0]
    renders = []
    for seed in (3, 4):
        place = build_place(spec.name, spec.layout, TEST.length_m * 1.2 + 10, np.random.SeedSequence([seed, 0, 0]))
        tr = plan_trajectory(TEST, place, 0, 0, DOMAINS["sunny"], (), seed)
        img = Renderer(place, DOMAINS["sunny"], ()).render(tr.drive.T_w_c[3], camera_of(TEST),
                                                            np.random.default_rng([seed, 0, 0, 2, 3]), 2)[0]
        renders.append((tr.drive.T_w_c, tr.drive.stamps_ns, img))
    _, T_file = _read_poses(_recordings(out)[1] / "ground_truth/poses.txt")
    assert np.allclose(renders[0][0], T_file, atol=1e-8)  # P1_sunny of seed 3, as written
    png = cv2.imread(str(sorted((_recordings(out)[1] / "undistorted_images/cam0").glob("*.png"))[3]), 0)
    assert np.array_equal(png, renders[0][2])
    assert not np.allclose(renders[0][0], renders[1][0], atol=1e-3)
    assert not np.any(np.isin(renders[0][1], renders[1][1]))
    assert np.mean(renders[0][2] != renders[1][2]) > 0.5


def test_existing_output_refused_and_untouched(out):
    before = _tree_digest(out)
    with pytest.raises(InputError, match="exists"):
        generate(out, TEST, seed=9, bags=False)
    assert _tree_digest(out) == before


def test_layout_files_parse(out):
    calib = out / "recordings" / "calibration"
    lines = (calib / "undistorted_calib_0.txt").read_text().splitlines()
    assert lines[0].split()[0] == "Pinhole" and len(lines[0].split()) == 9
    assert lines[1].split() == [str(TEST.width), str(TEST.height)] and lines[2] == "crop" and lines[3] == lines[1]
    K, w, h = _read_K(calib)
    assert abs(K[0, 0] / w - 501.4757919305817 / 800) < 1e-9  # 4Seasons field of view
    T = np.loadtxt(calib / "undistorted_calib_stereo.txt")
    assert T.shape == (4, 4) and np.allclose(T[:3, :3], np.eye(3)) and -3 <= T[0, 3] < 0
    cc = yaml.safe_load((calib / "camchain.yaml").read_text())
    assert cc["cam0"]["resolution"] == [w, h] and np.allclose(cc["T_cam1_cam0"], T)
    names = []
    for rec in _recordings(out):
        names.append(rec.name)
        times = [line.split() for line in (rec / "times.txt").read_text().splitlines()]
        ns = np.array([int(t[0]) for t in times])
        assert all(len(t) == 3 for t in times) and np.all(np.diff(ns) > 0)
        assert np.allclose([float(t[1]) for t in times], ns / 1e9, atol=1e-6)
        assert 0.05 < np.median(np.diff(ns)) / 1e9 < 0.25 and ns[0] > 1.5e18  # ~10 Hz, real epoch
        pngs = sorted(int(p.stem) for p in (rec / "undistorted_images/cam0").glob("*.png"))
        assert pngs == sorted(ns.tolist())
        g = (rec / "GNSSPoses.txt").read_text().splitlines()
        assert g[0] == ("# timestamp_ns, tran_x, tran_y, tran_z, quat_x, quat_y, quat_z, quat_w, scale, "
                        "fusion_quality, v3")
        rows = [r.split(",") for r in g[1:]]
        assert all(len(r) == 10 and r[8] == "1.000000" and r[9] == "2" for r in rows)
        assert {int(r[0]) for r in rows} <= set(ns.tolist())
        res = np.loadtxt(rec / "result.txt")
        assert res.shape == (len(ns), 8) and np.allclose(res[:, 0], ns / 1e9, atol=1e-6)
        dom = __import__("json").loads((rec / "domain.json").read_text())
        assert dom["place"] == rec.parent.name and rec.name == f"{dom['place']}_{dom['domain']}"
        depth = np.load(rec / "ground_truth/depth/cam0" / f"{ns[0]}.npy")
        assert depth.dtype == np.float32 and depth.shape == (h, w) and np.isnan(depth).any()
        assert np.nanmin(depth) > 0.3  # the camera never sits inside or against geometry
        assert "transform_S_AS" in (rec / "Transformations.txt").read_text()
    assert all(re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", n) for n in names)
    assert len(set(ns.tolist()) & set(int(line.split()[0]) for line in (_recordings(out)[0] / "times.txt")
                                          .read_text().splitlines())) == 0  # different dates


def _bilinear_inverse_depth(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Depth at sub-pixel positions from bilinear interpolation of 1/z (exact inside planar quads);
    NaN where any of the 4 neighbours is invalid or outside."""
    h, w = depth.shape
    x0, y0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < w) & (y0 + 1 < h)
    out = np.full(len(uv), np.nan)
    x0, y0, fx, fy = x0[ok], y0[ok], uv[ok, 0] - x0[ok], uv[ok, 1] - y0[ok]
    inv = 1.0 / depth
    val = (inv[y0, x0] * (1 - fx) * (1 - fy) + inv[y0, x0 + 1] * fx * (1 - fy)
           + inv[y0 + 1, x0] * (1 - fx) * fy + inv[y0 + 1, x0 + 1] * fx * fy)
    out[ok] = 1.0 / val
    return out


def test_truth_depth_and_poses_consistent(out):
    """Unproject frame i's true depth, move it with the true poses into frame j: the depth
    rendered at j agrees there (plain numpy, independent of the renderer's code)."""
    K, w, h = _read_K(out / "recordings" / "calibration")
    checked = 0
    for rec in _recordings(out):
        stamps, T = _read_poses(rec / "ground_truth/poses.txt")
        for i, j in ((0, 1), (2, 4), (5, 6)):
            di = np.load(rec / f"ground_truth/depth/cam0/{stamps[i]}.npy")
            dj = np.load(rec / f"ground_truth/depth/cam0/{stamps[j]}.npy")
            ys, xs = np.nonzero(np.isfinite(di))
            z = di[ys, xs].astype(np.float64)
            Xc = np.linalg.solve(K, np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64)) * z
            Xw = T[i][:3, :3] @ Xc + T[i][:3, 3:4]
            Xj = T[j][:3, :3].T @ (Xw - T[j][:3, 3:4])
            front = Xj[2] > 0.5
            uvw = K @ Xj[:, front]
            uv = (uvw[:2] / uvw[2]).T
            pred = Xj[2, front]
            got = _bilinear_inverse_depth(dj, uv)
            valid = np.isfinite(got)
            rel = np.abs(got[valid] - pred[valid]) / pred[valid]
            assert valid.sum() > 0.3 * w * h
            assert np.median(rel) < 1e-4, (rec.name, i, j, np.median(rel))
            assert np.mean(rel < 1e-3) > 0.75  # the rest: occlusion boundaries / disocclusions
            checked += 1
        # stereo truth: cam1 = cam0 shifted 0.3 m to the right
        _, T1 = _read_poses(rec / "ground_truth/poses_cam1.txt")
        rel = np.linalg.inv(T1[0]) @ T[0]
        assert np.allclose(rel[:3, 3], [-0.3, 0, 0], atol=1e-6) and np.allclose(rel[:3, :3], np.eye(3), atol=1e-6)
    assert checked == 6


def test_gnss_anchor_fraction_and_noise(out):
    for rec in _recordings(out):
        stamps, T = _read_poses(rec / "ground_truth/poses.txt")
        rows = [r.split(",") for r in (rec / "GNSSPoses.txt").read_text().splitlines()[1:]]
        assert 0.18 <= len(rows) / len(stamps) <= 0.27
    # the larger presets, from the planner (no rendering)
    for name in ("sample", "default"):
        pre = PRESETS[name]
        place = build_place("P1", "straight", pre.length_m * 1.2 + 10, np.random.SeedSequence([0, 0, 0]))
        for tidx, dom in enumerate(("sunny", "snow", "dusk")):
            tr = plan_trajectory(pre, place, 0, tidx, DOMAINS[dom], (), 0)
            frac = len(tr.gnss_idx) / pre.frames
            assert 0.18 <= frac <= 0.27
            err_t = np.linalg.norm(tr.T_w_c_gnss[:, :3, 3] - tr.drive.T_w_c[tr.gnss_idx, :3, 3], axis=1)
            assert 0.005 < np.median(err_t) < 0.15  # a few cm
            R = np.einsum("nji,njk->nik", tr.T_w_c_gnss[:, :3, :3], tr.drive.T_w_c[tr.gnss_idx, :3, :3])
            ang = np.degrees(Rotation.from_matrix(R).magnitude())
            assert 0.01 < np.median(ang) < 0.5


def _drift(T_vio: np.ndarray, T_gt: np.ndarray) -> float:
    """KITTI-style odometry drift: mean translation error of the relative motion over all
    sub-sequences of ≥ 25 m (or 80 % of a shorter drive), divided by their path length."""
    seg = np.r_[0, np.cumsum(np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1))]
    min_len = min(25.0, 0.8 * seg[-1])
    errs = []
    for i in range(len(seg)):
        j = int(np.searchsorted(seg, seg[i] + min_len))
        if j >= len(seg):
            break
        rel_gt = np.linalg.inv(T_gt[i]) @ T_gt[j]
        rel_vio = np.linalg.inv(T_vio[i]) @ T_vio[j]
        errs.append(np.linalg.norm(rel_gt[:3, 3] - rel_vio[:3, 3]) / (seg[j] - seg[i]))
    return float(np.mean(errs))


def test_vio_drift_at_least_one_percent(out):
    for rec in _recordings(out):
        _, T = _read_poses(rec / "ground_truth/poses.txt")
        _, Tv = _read_poses(rec / "result.txt")
        assert _drift(Tv, T) >= 0.01
    pre = PRESETS["default"]
    for pidx, spec in enumerate(pre.places):
        place = build_place(spec.name, spec.layout, pre.length_m * 1.2 + 10, np.random.SeedSequence([0, pidx, 0]))
        for tidx, ts in enumerate(spec.trajectories):
            tr = plan_trajectory(pre, place, pidx, tidx, DOMAINS[ts.domain], ts.extras, 0)
            assert 0.01 <= _drift(tr.T_vio_c, tr.drive.T_w_c) < 0.1
            if spec.layout == "loop":  # revisits: passes within 2 m of its start after a lap
                c = tr.drive.T_w_c[:, :3, 3]
                later = np.linalg.norm(c[len(c) // 2:] - c[0], axis=1)
                assert later.min() < 2.0, (tr.name, later.min())


def test_domains_differ_in_appearance_not_geometry():
    pre = PRESETS["test"]
    place = build_place("P1", "straight", 60.0, np.random.SeedSequence([1, 0, 0]))
    cam = camera_of(pre)
    tr = plan_trajectory(pre, place, 0, 0, DOMAINS["sunny"], (), 1)
    T = tr.drive.T_w_c[4]
    renders = {}
    for name, extras in (("sunny", ()), ("overcast", ()), ("snow", ("barrier",)), ("night", ("barrier", "van"))):
        renders[name] = Renderer(place, DOMAINS[name], extras).render(T, cam, np.random.default_rng(0))
    tags = np.array([p.tag for p in place.prims])
    img0, d0, id0 = renders["sunny"]
    for name in ("snow", "night", "overcast"):
        img, d, ids = renders[name]
        assert np.mean(np.abs(img.astype(float) - img0)) > (25 if name != "overcast" else 8), name
        static = (id0 == ids) & ((id0 < 0) | (tags[np.maximum(id0, 0)] == "static"))
        assert static.mean() > 0.6
        assert np.array_equal(d[static], d0[static], equal_nan=True)  # same geometry, same depth
        changed = ~np.isclose(d, d0, equal_nan=True)
        dyn = np.isin(ids, np.nonzero(tags != "static")[0]) | np.isin(id0, np.nonzero(tags != "static")[0])
        assert not (changed & ~dyn).any()  # depth changes only at crowns / extra objects
    # the geometric change is visible: the barrier appears in the snow frame only (or is off-view)
    barrier = np.nonzero(tags == "extra:barrier")[0]
    assert not np.isin(renders["sunny"][2], barrier).any()
    assert DOMAINS["snow"].labels("P1", ("barrier",))["extra_objects"] == ["barrier"]


def test_geometric_change_visible_along_drive():
    """Somewhere along the snow drive of the test preset the barrier (present only there) is seen."""
    pre = PRESETS["test"]
    spec = pre.places[0]
    place = build_place(spec.name, spec.layout, pre.length_m * 1.2 + 10, np.random.SeedSequence([0, 0, 0]))
    tr = plan_trajectory(pre, place, 0, 1, DOMAINS["snow"], ("barrier",), 0)
    r = Renderer(place, DOMAINS["snow"], ("barrier",))
    barrier = [i for i, p in enumerate(place.prims) if p.tag == "extra:barrier"]
    seen = sum(np.isin(r.render(T, camera_of(pre), np.random.default_rng(0))[2], barrier).sum() for T in tr.drive.T_w_c)
    assert seen > 20


def test_sample_stereo_drives_the_samples_p1():
    """`--preset sample_stereo` is the committed sample's P1 with cam1: the same drives (poses, stamps, GNSS)."""
    mono, stereo = PRESETS["sample"], PRESETS["sample_stereo"]
    assert stereo.stereo and not mono.stereo and stereo.places == mono.places[:1]
    assert (stereo.width, stereo.height, stereo.frames, stereo.rate_hz) == (mono.width, mono.height, mono.frames, mono.rate_hz)
    spec = mono.places[0]
    place = build_place(spec.name, spec.layout, mono.length_m * 1.2 + 10, np.random.SeedSequence([0, 0, 0]))
    for tidx, ts in enumerate(spec.trajectories):
        a, b = (plan_trajectory(p, place, 0, tidx, DOMAINS[ts.domain], ts.extras, 0) for p in (mono, stereo))
        assert np.array_equal(a.drive.T_w_c, b.drive.T_w_c) and np.array_equal(a.drive.stamps_ns, b.drive.stamps_ns)
        assert np.array_equal(a.gnss_idx, b.gnss_idx)


def test_cli_synth_makes_bags(tmp_path, synth_test_dir):
    """`icdc synth --compressed png` (same preset and seed as the raw ``synth_test_dir``): the same
    recordings, bags whose camera images are CompressedImage and read back through bagio exactly
    as the raw bags (every message, byte for byte)."""
    pytest.importorskip("icdc_ros.data.importer")
    from icdc_ros.cli import main
    from icdc_ros.data import bagio
    from icdc_ros.data.bagio import bag_metadata, bag_trajectory, domain_labels
    assert main(["synth", "--out", str(tmp_path / "s"), "--preset", "test", "--compressed", "png"]) == 0
    bags = sorted((tmp_path / "s" / "bags").glob("*/*"))
    assert [b.name for b in bags] == ["P1_snow", "P1_sunny"]
    for b in bags:
        assert (b / "metadata.yaml").is_file()
        assert bag_trajectory(b) == b.name and domain_labels(b)["place"] == "P1"
        assert bag_metadata(b)["icdc.image_format"] == "png"
        stored = bagio.bag_topics(b, decompress=False)
        for ns in ("camera", "camera1"):
            assert stored[f"/{b.name}/{ns}/image_raw/compressed"] == bagio.COMPRESSED_IMAGE
            assert f"/{b.name}/{ns}/image_raw" not in stored
        assert stored[f"/{b.name}/ground_truth/depth"] == bagio.IMAGE  # truth depth stays raw 32FC1
        raw = synth_test_dir / "bags" / "P1" / b.name
        assert "icdc.image_format" not in bag_metadata(raw)
        # the source names the generator's command, not the temporary directory it wrote in: bags (and their
        # digest, the NeRF blocks' provenance) do not depend on where they were generated
        assert bag_metadata(b)["icdc.source"] == bag_metadata(raw)["icdc.source"] == \
            f"icdc synth --preset test --seed 0: recordings/P1/{b.name}"
        assert bagio.bag_topics(b) == bagio.bag_topics(raw)
        got = [(m.topic, m.msgtype, m.stamp_ns, m.data) for m in bagio.iter_bag(b)]
        want = [(m.topic, m.msgtype, m.stamp_ns, m.data) for m in bagio.iter_bag(raw)]
        assert len(got) == len(want) > 0 and got == want
    assert domain_labels(bags[0])["extra_objects"] == ["barrier"]
    # the codec changes the bags only: same random draws, same recordings
    assert _tree_digest(tmp_path / "s" / "recordings") == _tree_digest(synth_test_dir / "recordings")
    assert main(["synth", "--out", str(tmp_path / "s"), "--preset", "test"]) == 2  # exists: refused
    assert main(["synth", "--out", str(tmp_path / "t"), "--preset", "test", "--no-bags", "--compressed", "png"]) == 2
    assert not (tmp_path / "t").exists()


@pytest.mark.parametrize("shape, wrap", [((367, 523), False), ((50, 50), True), ((2003, 1501), False)])
def test_mip_levels_keep_the_texture_in_place(shape, wrap):
    """Every mip level shows the pattern at the same surface position as level 0 (the renderer blends
    levels by view distance; a shifted level moved image features by up to ~0.5 px)."""
    from icdc_ros.data.synth import textures as tx
    rng = np.random.default_rng(0)
    res = 0.03
    img = tx._to_u8(0.5 + 0.4 * tx.value_noise(rng, shape, 12, 4))
    b = tx.AtlasBuilder()
    t = b.add(img, res, wrap)
    atlas = b.build()
    period = (shape[1] * res, shape[0] * res)
    n, step = 96, 0.6 * res
    import torch
    for u0, v0 in ((0.1, 0.1), (0.55 * period[0], 0.45 * period[1]), (0.9 * period[0] - n * step, 0.9 * period[1] - n * step)):
        uu, vv = np.meshgrid(u0 + np.arange(n) * step, v0 + np.arange(n)[::-1] * step)
        u = torch.tensor(uu.ravel(), dtype=torch.float32)
        v = torch.tensor(vv.ravel(), dtype=torch.float32)
        tex = torch.full_like(u, t, dtype=torch.long)
        base = atlas.sample(tex, u, v, torch.full_like(u, res)).reshape(n, n).numpy().astype(np.float64)
        for lvl in (1, 2):
            cur = atlas.sample(tex, u, v, torch.full_like(u, res * 2 ** lvl)).reshape(n, n).numpy().astype(np.float64)
            ref = cv2.GaussianBlur(base, (0, 0), 0.5 * 2 ** lvl * res / step)
            (dx, dy), _ = cv2.phaseCorrelate(ref, cv2.GaussianBlur(cur, (0, 0), 0.5))
            shift_texels = np.hypot(dx, dy) * step / (res * 2 ** lvl)  # in texels of that level ≈ pixels
            assert shift_texels < 0.08, (shape, wrap, (u0, v0), lvl, shift_texels)


def test_both_cameras_of_a_rig_see_one_pair_of_headlights():
    """At night the lamps hang from the car (cam0's pose): cam1's image lit from cam0's lamps differs from
    the one lit from its own pose, and rendering cam0 with its own pose as the vehicle changes nothing."""
    pre = PRESETS["test"]
    place = build_place("P1", "straight", 40.0, np.random.SeedSequence([0, 0, 0]))
    tr = plan_trajectory(pre, place, 0, 0, DOMAINS["night"], (), 0)
    cam, T0 = camera_of(pre), tr.drive.T_w_c[3]
    T1 = T0.copy()
    T1[:3, 3] += T0[:3, 0] * 0.3
    r = Renderer(place, DOMAINS["night"], ())
    own = r.render(T1, cam, np.random.default_rng(0))[0]
    car = r.render(T1, cam, np.random.default_rng(0), vehicle_T_w_c=T0)[0]
    assert np.abs(own.astype(int) - car.astype(int)).mean() > 0.2
    same = r.render(T0, cam, np.random.default_rng(0), vehicle_T_w_c=T0)[0]
    assert np.array_equal(same, r.render(T0, cam, np.random.default_rng(0))[0])
