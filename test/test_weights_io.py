"""icdc_ros.utils.load_weights_only: the one weights-only torch.load of the package, and its callers' errors."""
import pickle
import re

import pytest
import torch

from icdc_ros.utils import InputError, load_weights_only


class _Payload:  # a class: unpickling it needs code execution
    pass


@pytest.fixture
def files(tmp_path):
    good = tmp_path / "good.pt"
    torch.save({"w": torch.arange(6, dtype=torch.float32).reshape(2, 3), "step": 7, "name": "x"}, good)
    data = good.read_bytes()
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    torch.save({"w": torch.zeros(2), "obj": _Payload()}, tmp_path / "code.pt")
    with open(tmp_path / "raw_pickle.pt", "wb") as f:
        pickle.dump({"obj": _Payload()}, f)
    (tmp_path / "empty.pt").write_bytes(b"")
    return tmp_path


def test_a_valid_file_loads(files):
    d = load_weights_only(files / "good.pt", "test weights")
    assert d["step"] == 7 and d["name"] == "x"
    assert torch.equal(d["w"], torch.arange(6, dtype=torch.float32).reshape(2, 3))


@pytest.mark.parametrize("name", ["truncated.pt", "empty.pt"])
def test_a_damaged_file_is_an_input_error_naming_it(files, name):
    with pytest.raises(InputError, match=rf"cannot read test weights .*{re.escape(name)}") as err:
        load_weights_only(files / name, "test weights")
    assert str(files / name) in str(err.value)


@pytest.mark.parametrize("name", ["code.pt", "raw_pickle.pt"])
def test_pickled_code_is_refused(files, name):
    with pytest.raises(InputError, match="pickle code execution") as err:
        load_weights_only(files / name, "test weights")
    assert str(files / name) in str(err.value) and "test weights" in str(err.value)


def test_a_missing_file_is_not_found(files):
    with pytest.raises(InputError, match=r"test weights .*absent\.pt not found"):
        load_weights_only(files / "absent.pt", "test weights")


def test_the_loaders_name_what_they_load(files):
    from icdc_ros.features.r2d2 import load_r2d2
    from icdc_ros.features.silk import load_silk
    from icdc_ros.nerf.train import Checkpointer

    for load, what in ((lambda p: load_r2d2(p, "cpu"), "R2D2 weights"), (lambda p: load_silk(p, "cpu"), "SiLK weights"),
                       (lambda p: Checkpointer(p, "prov").load(), "NeRF checkpoint")):
        with pytest.raises(InputError, match=f"cannot read {what} .*truncated.pt"):
            load(files / "truncated.pt")
        with pytest.raises(InputError, match=f"{what} .*code.pt: it needs pickle code execution"):
            load(files / "code.pt")
