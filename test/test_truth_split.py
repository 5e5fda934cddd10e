"""bench/bench_training_set_by_truth.py: a training set split by the truth (which matches carry the gain)."""
from __future__ import annotations

import json

import numpy as np
import pytest


@pytest.fixture()
def script(repo_root, monkeypatch):
    import importlib

    monkeypatch.syspath_prepend(str(repo_root / "bench"))   # it imports its sibling bench scripts
    return importlib.import_module("bench_training_set_by_truth")


def test_matches_are_split_by_their_true_target(script):
    truth = np.full((4, 5, 2), np.nan)
    truth[1, 2], truth[3, 4] = (10.0, 11.0), (20.0, 21.0)
    m = np.array([[2, 1, 10.5, 11.5],     # 0.7 px from its true target: correct
                  [4, 3, 25.0, 21.0],     # 5 px off: wrong, but it has a true target
                  [1, 1, 3.0, 3.0]], np.float32)   # its pixel has no true target (occluded): wrong
    keep, rows = script.split_matches(m, truth, "correct")
    assert keep.tolist() == [0] and np.array_equal(rows, m[:1])
    keep, rows = script.split_matches(m, truth, "wrong")
    assert keep.tolist() == [1, 2] and np.array_equal(rows, m[1:])
    keep, rows = script.split_matches(m, truth, "corrected")
    assert keep.tolist() == [0, 1] and np.array_equal(rows[:, :2], m[:2, :2])
    assert np.array_equal(rows[:, 2:], [[10, 11], [20, 21]])
    keep, rows = script.split_matches(m, truth, "shuffled", np.random.default_rng(3))   # this rng swaps the two offsets
    assert keep.tolist() == [0, 1] and np.allclose(rows[:, 2:], [[15, 11], [20.5, 21.5]])


def moved(data_dir, reference) -> float:
    """The largest distance between a match's target in ``data_dir`` and the same pixel's in ``reference``."""
    from icdc_ros.features.dataset import CorrespondenceDataset

    ds, worst = CorrespondenceDataset([data_dir]), 0.0
    ref = {reference.entries[k][1]["pair_id"]: reference.load(k).matches for k in range(len(reference))}
    for k in range(len(ds)):
        m, r = ds.load(k).matches, ref[ds.entries[k][1]["pair_id"]]
        at = {(x, y): (u, v) for x, y, u, v in r}
        assert all((x, y) in at for x, y in m[:, :2])   # the same pixels of I (a subset)
        worst = max(worst, max(np.hypot(u - at[x, y][0], v - at[x, y][1]) for x, y, u, v in m))
    return worst


def test_a_dataset_split_by_the_truth(script, synth_test_dir, tmp_path):
    """The oracle's own set (true depth, true poses) split by the truth: nothing is wrong, so ``wrong`` keeps no
    pair and ``corrected`` moves no match; a set of shifted targets is all wrong, and ``corrected`` repairs it."""
    from icdc_ros.correspondence.dataset import write_frame, write_pair
    from icdc_ros.correspondence.generate import generate_dataset
    from icdc_ros.data.player import find_bags
    from icdc_ros.features.dataset import CorrespondenceDataset
    from icdc_ros.utils import InputError

    bags, _ = find_bags([synth_test_dir / "bags"])
    bags = [b for b in bags if b.parent.name == bags[0].parent.name]   # one place
    oracle = tmp_path / "oracle"
    rep = generate_dataset(bags, "truth", oracle)
    assert rep["pairs"] > 0
    corrected = script.split_dataset(oracle, bags, tmp_path / "corrected", "corrected")
    assert corrected["pairs"] == rep["pairs"] and corrected["truth_split"]["mode"] == "corrected"
    a = CorrespondenceDataset([oracle])
    assert len(CorrespondenceDataset([tmp_path / "corrected"])) == len(a)
    assert moved(tmp_path / "corrected", a) < 2.0      # the oracle's targets are (almost) the truth's own
    wrong = script.split_dataset(oracle, bags, tmp_path / "wrong", "wrong")
    split = wrong["truth_split"]
    assert split["cross_kept"] + split["intra_kept"] <= 0.01 * (split["cross_in"] + split["intra_in"])

    # targets shifted by 5 px: every match is wrong; ``correct`` keeps none, ``corrected`` puts them back
    shifted = tmp_path / "shifted"
    (shifted / "frames").mkdir(parents=True)
    for line in (oracle / "manifest.jsonl").read_text().splitlines():
        e = json.loads(line)
        z = np.load(oracle / e["path"])
        for f in (e["frame_i"], e["frame_j"]):
            fz = np.load(oracle / "frames" / f"{f}.npz")
            write_frame(shifted, f, fz["image"], fz["K"], fz["T_w_c"])
        write_pair(shifted, e["frame_i"], e["frame_j"], z["matches"] + np.float32([0, 0, 5, 0]), e["intra"],
                   e["source"], pair_id=e["pair_id"])
    (shifted / "report.json").write_text((oracle / "report.json").read_text())
    none = script.split_dataset(shifted, bags, tmp_path / "none", "correct")
    assert none["pairs"] == 0 and none["truth_split"]["cross_kept"] + none["truth_split"]["intra_kept"] == 0
    back = script.split_dataset(shifted, bags, tmp_path / "back", "corrected")
    assert back["pairs"] == rep["pairs"] and moved(tmp_path / "back", a) < 2.0
    # an existing output is refused, nothing is half written
    with pytest.raises(InputError, match="exists"):
        script.split_dataset(oracle, bags, tmp_path / "back", "correct")
    with pytest.raises(InputError, match="not a finished correspondence dataset"):
        script.split_dataset(tmp_path, bags, tmp_path / "x", "correct")
    assert not (tmp_path / "x").exists()
