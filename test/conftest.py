"""Shared fixtures. Tests that read ../shared/data skip cleanly when it is absent."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(REPO / ".cache" / "inductor"))
os.environ.setdefault("TORCH_HOME", str(REPO / ".cache" / "torch"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path to ../shared/data (real 4Seasons, R2D2, ScanNet, Sacre Coeur files), or skip."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is absent (a user's clone): real-data test skipped")
    return SHARED_DATA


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
