"""Shared fixtures. Tests that read ../shared/data skip cleanly when it is absent; tests that need the
official R2D2 weights take the ``r2d2_weights`` fixture and skip without them. No test downloads them:
$ICDC_R2D2_WEIGHTS_URL names a missing local file, so a resolution that would download fails fast."""
from __future__ import annotations

import os
import random
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
# A domain of this session's own: another ROS process on the machine (a second test run, a demo) cannot
# leak messages into the in-process graphs of the tests (LOCALHOST discovery still sees every local process).
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randrange(1, 101)))
os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(REPO / ".cache" / "inductor"))
os.environ.setdefault("TORCH_HOME", str(REPO / ".cache" / "torch"))
# As the Makefile does: a development checkout uses the weights in ../shared/data (a user's clone has none).
if not os.environ.get("ICDC_R2D2_WEIGHTS") and (SHARED_DATA / "r2d2" / "r2d2_WASF_N16.pt").is_file():
    os.environ["ICDC_R2D2_WEIGHTS"] = str(SHARED_DATA / "r2d2" / "r2d2_WASF_N16.pt")
os.environ["ICDC_R2D2_WEIGHTS_URL"] = "file:///nonexistent/icdc-tests-never-download/r2d2_WASF_N16.pt"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path to ../shared/data (real 4Seasons, R2D2, ScanNet, Sacre Coeur files), or skip."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is absent (a user's clone): real-data test skipped")
    return SHARED_DATA


@pytest.fixture(scope="session")
def r2d2_weights() -> Path:
    """The official R2D2 weights ($ICDC_R2D2_WEIGHTS or the user cache, never downloaded), or skip."""
    from icdc_ros.features.weights import find_r2d2_weights

    path = find_r2d2_weights()
    if path is None:
        pytest.skip("no official R2D2 weights ($ICDC_R2D2_WEIGHTS or ~/.cache/icdc_ros/r2d2_WASF_N16.pt): test skipped")
    return path


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def synth_test_dir(tmp_path_factory) -> Path:
    """`icdc synth --preset test --seed 0` made once per test session (recordings + bags)."""
    from icdc_ros.cli import main

    out = tmp_path_factory.mktemp("synth") / "test_preset"
    assert main(["synth", "--preset", "test", "--seed", "0", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="session")
def synth_split_dir(tmp_path_factory) -> Path:
    """`icdc synth --preset test_split --seed 0`: two tiny places (train on P1, test on P2)."""
    from icdc_ros.cli import main

    out = tmp_path_factory.mktemp("synth") / "test_split"
    assert main(["synth", "--preset", "test_split", "--seed", "0", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op torch thread for a module: on 2 cores shared with other jobs, two OpenMP threads ran
    small networks up to 10× slower (bench/RESULTS_train.md)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _rclpy_context():
    import rclpy

    rclpy.init()
    yield
    rclpy.shutdown()


@pytest.fixture
def ros():
    """An rclpy context for one test (nodes are created and spun in-process)."""
    yield from _rclpy_context()


@pytest.fixture(scope="module")
def ros_module():
    """An rclpy context shared by a module's tests (many short node tests)."""
    yield from _rclpy_context()


def capture_package_log(caplog, level: int):
    """Records of the package logger at ``level`` and above, each once: ``icdc_ros.cli.main`` may stop the
    logger propagating to the root logger, where caplog listens. A generator for a fixture to yield from."""
    from icdc_ros.utils import logger

    propagate = logger.propagate
    logger.propagate = False
    logger.addHandler(caplog.handler)
    caplog.handler.setLevel(level)
    try:
        yield caplog
    finally:
        logger.removeHandler(caplog.handler)
        logger.propagate = propagate
