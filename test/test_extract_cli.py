"""``icdc extract``: hloc-layout features.h5, registry, bad input."""
from __future__ import annotations

import logging

import cv2
import h5py
import numpy as np
import pytest
import torch

from icdc_ros.cli import main as icdc
from icdc_ros.features.h5io import list_names, read_features
from icdc_ros.features.r2d2 import R2D2Net
from icdc_ros.features.registry import REGISTRY, Extractor, build_extractor
from icdc_ros.utils import InputError


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    d = tmp_path_factory.mktemp("imgs")
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.integers(0, 255, (180, 300)).astype(np.uint8), (0, 0), 1.5)
    cv2.imwrite(str(d / "gray.png"), texture)
    cv2.imwrite(str(d / "rgb.png"), np.dstack([texture, texture[::-1], 255 - texture]))
    return d


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "random.pt"
    torch.save({"state_dict": R2D2Net().eval().state_dict()}, path)
    return path


def _run(*argv):
    return icdc(["extract", *map(str, argv)])


def test_registry_protocol(random_weights):
    assert {"r2d2", "r2d2_default"} <= set(REGISTRY)
    ex = build_extractor("r2d2", random_weights, max_keypoints=10, device="cpu")
    assert isinstance(ex, Extractor) and ex.descriptor_dim == 128
    with pytest.raises(InputError, match="unknown extractor 'sift2'"):
        build_extractor("sift2")


def test_writes_hloc_layout_gray_and_rgb(images, tmp_path, r2d2_weights):
    out = tmp_path / "features.h5"
    weights = r2d2_weights
    assert _run("--extractor", "r2d2", "--weights", weights, "--max-keypoints", 300, "--device", "cpu",
                "--out", out, images / "gray.png", images / "rgb.png") == 0
    assert sorted(list_names(out)) == ["gray.png", "rgb.png"]
    with h5py.File(out) as f:
        for name in ("gray.png", "rgb.png"):
            g = f[name]
            n = len(g["scores"])
            assert 0 < n <= 300 and g["keypoints"].shape == (n, 2) and g["keypoints"].dtype == np.float32
            assert g["descriptors"].shape == (128, n) and g["scales"].shape == (n,)
            assert list(g["image_size"][()]) == [300, 180]
            kp = g["keypoints"][()]
            assert (kp >= -0.5).all() and (kp[:, 0] <= 299.5).all() and (kp[:, 1] <= 179.5).all()
    assert not list(tmp_path.glob(".features.h5*"))  # no temporary left behind
    # exists -> refused, untouched; --overwrite replaces
    before = out.read_bytes()
    assert _run("--extractor", "r2d2", "--weights", weights, "--out", out, images / "gray.png") == 2
    assert out.read_bytes() == before
    assert _run("--extractor", "r2d2_default", "--max-keypoints", 50, "--device", "cpu", "--out", out,
                "--overwrite", images / "gray.png") == 0
    assert list_names(out) == ["gray.png"] and len(read_features(out, "gray.png")["scores"]) == 50


def test_names_duplicates_and_roots(images, random_weights, tmp_path, caplog):
    out = tmp_path / "f.h5"
    with caplog.at_level(logging.WARNING, logger="icdc_ros"):
        assert _run("--extractor", "r2d2", "--weights", random_weights, "--device", "cpu", "--out", out,
                    images / "gray.png", images / "gray.png") == 0
    assert list_names(out) == ["gray.png"]
    other = tmp_path / "sub"
    other.mkdir()
    (other / "gray.png").write_bytes((images / "rgb.png").read_bytes())
    assert _run("--extractor", "r2d2", "--weights", random_weights, "--out", tmp_path / "g.h5",
                images / "gray.png", other / "gray.png") == 2  # same name, two files
    assert not (tmp_path / "g.h5").exists()
    nested = tmp_path / "root" / "trajA" / "cam0"
    nested.mkdir(parents=True)
    (nested / "123.png").write_bytes((images / "gray.png").read_bytes())
    assert _run("--extractor", "r2d2", "--weights", random_weights, "--device", "cpu", "--out", tmp_path / "n.h5",
                "--image-root", tmp_path / "root", nested / "123.png") == 0
    assert list_names(tmp_path / "n.h5") == ["trajA/cam0/123.png"]


def test_bad_inputs_are_named(images, random_weights, tmp_path, caplog):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG not really")
    tiny, huge = tmp_path / "tiny.png", tmp_path / "huge.png"
    cv2.imwrite(str(tiny), np.zeros((1, 1), np.uint8))
    cv2.imwrite(str(huge), np.zeros((4, 9000), np.uint8))
    wide = tmp_path / "wide.pt"
    torch.save({"net": "Quad_L2Net_ConfCFS()", "state_dict": R2D2Net(mchan=2).state_dict()}, wide)
    cases = [((bad,), "cannot read image .*broken.png"), ((tiny,), "tiny.png: image 1x1 is too small"),
             ((huge,), "huge.png is 9000x4: larger than"), ((tmp_path / "absent.png",), "absent.png \\(no such file\\)")]
    for imgs, message in cases:
        caplog.clear()
        out = tmp_path / "x.h5"
        assert _run("--extractor", "r2d2", "--weights", random_weights, "--device", "cpu", "--out", out, *imgs) == 2
        assert not out.exists()
        assert any(__import__("re").search(message, r.getMessage()) for r in caplog.records), (message, caplog.text)
    caplog.clear()
    assert _run("--extractor", "r2d2", "--weights", wide, "--out", tmp_path / "y.h5", images / "gray.png") == 2
    assert "does not fit Quad_L2Net_ConfCFS" in caplog.text and "shape mismatch" in caplog.text


def test_make_extractor_options_and_cache(random_weights, images):
    from icdc_ros.features.registry import CachedExtractor, make_extractor

    img = cv2.imread(str(images / "gray.png"), cv2.IMREAD_GRAYSCALE)
    # the official pyramid refuses a 300-px-wide image (min size 256 < 300 is fine, 400 is not)
    ex = make_extractor("r2d2", random_weights, 50, '{"min_size": 400}')
    assert ex.conf.min_size == 400
    with pytest.raises(InputError, match="too small"):
        ex.extract(img)
    with pytest.raises(InputError, match="JSON object"):
        make_extractor("r2d2", random_weights, 50, "[1]")
    with pytest.raises(InputError, match="R2D2 extractor options"):
        make_extractor("r2d2", random_weights, 50, {"min_sise": 100})
    calls = []
    inner = make_extractor("r2d2", random_weights, 50, {"min_size": 100})
    orig = inner.extract
    inner.extract = lambda im: calls.append(1) or orig(im)
    cached = CachedExtractor(inner)
    a, b = cached.extract(img), cached.extract(img.copy())
    assert len(calls) == 1 and np.array_equal(a["keypoints"], b["keypoints"])
    cached.extract(img[:, ::-1].copy())  # other content: extracted again
    assert len(calls) == 2 and cached.name == inner.name and cached.descriptor_dim == 128
