"""The domain calibration (bench/calibrate_domains.py) on a tiny place, and the generator's domain severity."""
from __future__ import annotations

import importlib.util
import json
import sys
from dataclasses import replace

import numpy as np
import pytest

from icdc_ros.data import bagio
from icdc_ros.data.player import find_bags
from icdc_ros.data.synth import PRESETS, generate
from icdc_ros.data.synth.domains import DOMAINS, NEUTRAL, with_severity


def _script(repo_root):
    spec = importlib.util.spec_from_file_location("calibrate_domains", repo_root / "bench" / "calibrate_domains.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def test_severity_moves_towards_neutral_and_keeps_the_kind():
    night, neutral = DOMAINS["night"], DOMAINS[NEUTRAL]
    assert with_severity(night, 1.0) is night
    half = with_severity(night, 0.5)
    assert half.ambient == pytest.approx(np.sqrt(night.ambient * neutral.ambient))  # half the stops
    assert half.headlights == pytest.approx(night.headlights / 2)  # overcast has none
    assert night.ambient < half.ambient < neutral.ambient
    snow = with_severity(DOMAINS["snow"], 0.3)
    assert 0 < snow.snow < 1 and snow.foliage == "bare"
    sunny = with_severity(DOMAINS["sunny"], 0.3)
    assert sunny.shadows and sunny.sun > 0 and sunny.sun_azimuth_deg == DOMAINS["sunny"].sun_azimuth_deg
    with pytest.raises(ValueError):
        with_severity(night, 0.0)
    pre = replace(PRESETS["sample"], severity=0.35, domain_severity=(("night", 0.2),))
    assert pre.domain("night") == with_severity(night, 0.2) and pre.domain("snow") == with_severity(DOMAINS["snow"], 0.35)
    assert PRESETS["sample"].domain("night") is night  # the committed sample: every domain as defined


def test_only_places_and_named_trajectories(tmp_path):
    pre = replace(PRESETS["test_split"], frames=3)
    generate(tmp_path / "one", pre, only_places=("P2",), bags=False)
    assert sorted(p.name for p in (tmp_path / "one" / "recordings").iterdir()) == ["P2", "calibration"]
    full = tmp_path / "full"
    generate(full, pre, bags=False)
    a = tmp_path / "one" / "recordings" / "P2" / "P2_night" / "ground_truth" / "poses.txt"
    assert a.read_text() == (full / "recordings" / "P2" / "P2_night" / "ground_truth" / "poses.txt").read_text()


def test_calibration_runs_on_a_tiny_place(repo_root, r2d2_weights, tmp_path):
    cal = _script(repo_root)
    c = cal.CANDIDATES["tiny"]
    res = cal.run_candidate(c, tmp_path / "work", r2d2_weights, keep=True)
    real, ctl = res["real"], res["control"]
    # the control renders the same drives in one domain: same poses, all in the first trajectory's domain
    ctl_bags, _ = find_bags([tmp_path / "work" / "tiny" / "gen_control" / "bags"])
    real_bags, _ = find_bags([tmp_path / "work" / "tiny" / "gen_real" / "bags"])
    assert sorted(bagio.bag_trajectory(b) for b in ctl_bags) == ["P2_night_ctl", "P2_overcast_ctl"]
    assert {bagio.domain_labels(b)["domain"] for b in ctl_bags} == {"overcast"}
    assert {bagio.domain_labels(b)["domain"] for b in real_bags} == {"overcast", "night"}
    for r in (real, ctl):
        assert r["intra"]["pairs"] > 0 and r["cross"]["pairs"] > 0
        assert 0 <= r["cross"]["auc20"] <= 100 and r["keypoints_mean"] <= c.max_keypoints
        assert {x["intra"] for x in r["rows"]} == {True, False}
    assert set(res["targets"]) >= {"intra_auc20>=80_every", "control_cross>=0.9intra", "pairs"}
    assert res["targets"]["pairs"] is False  # 10 frames cannot give 30 pairs per trajectory pair
    again = cal.run_candidate(c, tmp_path / "work", r2d2_weights)  # cached
    assert again == json.loads(json.dumps(res))
    assert [r["candidate"]["name"] for r in cal.tried(tmp_path / "work")] == ["tiny"]
    cal.write_table(cal.tried(tmp_path / "work"), tmp_path / "table")
    md = (tmp_path / "table" / "table.md").read_text()
    assert "| tiny | 96×48 | 10 |" in md and "Targets not met" in md
    assert json.loads((tmp_path / "table" / "table.json").read_text())[0]["candidate"]["name"] == "tiny"
