"""SIGKILL at a seeded random point of ``icdc train-nerf``, ``train-extractor``, ``refine-map``,
``correspondences`` and ``experiment`` (each a subprocess on a tiny input): afterwards every path another
stage reads is absent or complete, and resuming (the training verbs, the experiment) or re-running
completes; resumed training ends on the weights of an uninterrupted run, bit for bit (``--steps``
budgets), a resumed experiment on an uninterrupted run's report. The kill lands a seeded random delay
after a sign that the verb is in the middle of its work (its first checkpoint, its temporary output
directory, its first pair, its first stage output); ``ICDC_KILL_SEED`` picks another draw.
bench/bench_faults.py runs many seeds on the same helpers, and kills the online graph's process too."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import torch

from icdc_ros.cli import main as cli
from icdc_ros.utils import load_weights_only

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "P1" / "P1_sunny"
SEED = int(os.environ.get("ICDC_KILL_SEED", "0"))
TINY_NERF = dict(hash_levels=6, hash_log2_size=10, hidden=16, grid_resolution=16, rays_per_step=256,
                 depth_rays_per_step=128, n_candidates=32, n_fine=16, check_every=20, max_tries=1,
                 keypoint_error_threshold_m=50.0, checkpoint_every_s=0.0)  # a checkpoint after every step
pytestmark = [pytest.mark.timeout(120), pytest.mark.usefixtures("one_torch_thread")]


ICDC = [sys.executable, "-m", "icdc_ros"]


def kill_during(args: list[str], started: Callable[[], bool], delay_s: float, log: Path,
                timeout_s: float = 60.0, program: list[str] = ICDC) -> bool:
    """Run ``icdc ARGS`` (or ``PROGRAM ARGS``) as a subprocess, SIGKILL it ``delay_s`` after ``started()``
    first holds; returns whether it was still running when the signal went (False: it had finished before)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", ICDC_TORCH_THREADS="1", PYTHONPATH=str(REPO))
    with open(log, "w") as f:
        proc = subprocess.Popen([*program, *args], stdout=f, stderr=subprocess.STDOUT, env=env, cwd=REPO)
    try:
        deadline = time.monotonic() + timeout_s
        while not started():
            assert proc.poll() is None, f"icdc {args[0]} ended (rc {proc.returncode}) before the kill point:\n" \
                                        + log.read_text()[-2000:]
            assert time.monotonic() < deadline, f"icdc {args[0]}: no kill point within {timeout_s} s"
            time.sleep(0.005)
        time.sleep(delay_s)
        running = proc.poll() is None
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    return running


def kill_delay(verb: str, window_s: float, seed: int = SEED) -> float:
    """A seeded random delay in [0, window_s), one stream per verb."""
    return float(np.random.default_rng([seed, sum(map(ord, verb))]).uniform(0, window_s))


def temporaries(directory: Path) -> list[str]:
    return sorted(p.name for p in Path(directory).glob(".*") if p.name != ".icdc_output")


def assert_tensors_equal(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    differ = [k for k in a if not torch.equal(a[k], b[k])]
    assert differ == [], differ


# --- checks of what another stage reads ---------------------------------------------------------------

def check_nerf_dir(traj_dir: Path) -> None:
    """Every file a reader (render-depth, eval, a resume) opens is whole."""
    for p in traj_dir.iterdir():
        if p.name.startswith("."):
            continue  # a writer's temporary: no reader looks at it
        if p.suffix == ".json":
            json.loads(p.read_text())
        else:
            assert p.suffix == ".pt", p
            assert isinstance(load_weights_only(p, "NeRF file"), dict)


def check_checkpoints(ckpt_dir: Path) -> list[int]:
    steps = []
    for p in sorted(ckpt_dir.glob("*.pt")):
        ck = load_weights_only(p, "checkpoint")
        assert "state_dict" in ck and "optimizer" in ck
        steps.append(int(ck["step"]))
    return steps


def check_map(out: Path) -> None:
    import pycolmap

    from icdc_ros.data.poses_io import read_poses_txt

    rec = pycolmap.Reconstruction(str(out / "joint" / "model"))
    assert len(read_poses_txt(out / "joint" / "poses.txt")) == rec.num_reg_images() > 0
    json.loads((out / "joint" / "report.json").read_text())


def check_dataset(out: Path) -> int:
    from icdc_ros.features.dataset import CorrespondenceDataset

    ds = CorrespondenceDataset([out])
    assert all(ds.load(i) is not None for i in range(len(ds))) and not ds.skipped
    assert json.loads((out / "report.json").read_text())["pairs"] == len(ds)
    return len(ds)


# --- the verbs -------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def truth_map(tmp_path_factory) -> Path:
    from icdc_ros.evaluation.truth_map import write_truth_map

    out = tmp_path_factory.mktemp("map") / "map"
    write_truth_map([BAG], out, per_frame=200)
    return out


@pytest.fixture(scope="module")
def homography_data(tmp_path_factory) -> Path:
    from icdc_ros.correspondence.generate import generate_dataset

    out = tmp_path_factory.mktemp("data") / "homography"
    generate_dataset([BAG], "homography", out)
    return out


def nerf_args(map_dir: Path, out: Path, config: Path) -> list[str]:
    return ["train-nerf", "--bags", str(BAG), "--map", str(map_dir), "--out", str(out), "--steps", "40",
            "--config", str(config), "--shard", "0/2"]


def test_train_nerf_killed_resumes_to_the_uninterrupted_weights(truth_map, tmp_path):
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY_NERF))
    killed = tmp_path / "killed"
    ckpt = killed / BAG.name / "block_000.ckpt.pt"
    assert kill_during(nerf_args(truth_map, killed, config), ckpt.exists, kill_delay("train-nerf", 0.4),
                       tmp_path / "log")
    check_nerf_dir(killed / BAG.name)
    assert not (killed / BAG.name / "block_000.pt").exists()  # killed before the block was done
    assert cli(nerf_args(truth_map, killed, config)) == 0     # resumes from the checkpoint
    assert cli(nerf_args(truth_map, tmp_path / "whole", config)) == 0
    done = killed / BAG.name
    assert not ckpt.exists() and not [t for t in temporaries(done) if t.startswith(".block_000")]
    assert json.loads((done / "block_000.json").read_text())["steps"] == 40
    a = load_weights_only(done / "block_000.pt", "resumed")
    b = load_weights_only(tmp_path / "whole" / BAG.name / "block_000.pt", "uninterrupted")
    assert_tensors_equal(a["field"], b["field"])
    assert torch.equal(a["occupancy"], b["occupancy"])
    # a kill after the block's manifest was written, before its checkpoint was removed, or during a write:
    # the re-run keeps the trained block and removes what the killed run left
    (done / "block_000.ckpt.pt").write_bytes(b"left by a killed run")
    (done / ".block_000.pt.abc123.tmp").write_bytes(b"half")
    manifest = (done / "block_000.json").read_text()
    assert cli(nerf_args(truth_map, killed, config)) == 0
    assert not ckpt.exists() and temporaries(done) == []
    assert (done / "block_000.json").read_text() == manifest


def extractor_args(data: Path, out: Path, steps: int = 12, crop: int = 32) -> list[str]:
    return ["train-extractor", "--data", str(data), "--extractor", "silk", "--silk-width", "0.25", "--crop", str(crop),
            "--batch", "1", "--steps", str(steps), "--checkpoint-every", "2", "--held-out", "0",
            "--val-every", "1000000", "--device", "cpu", "--precision", "fp32", "--threads", "1", "--out", str(out)]


def test_train_extractor_killed_resumes_to_the_uninterrupted_weights(homography_data, tmp_path):
    killed = tmp_path / "killed"
    assert kill_during(extractor_args(homography_data, killed), (killed / "latest.pt").exists,
                       kill_delay("train-extractor", 0.2), tmp_path / "log")
    steps = check_checkpoints(killed)
    assert steps and max(steps) < 12
    assert cli(extractor_args(homography_data, killed) + ["--resume"]) == 0
    assert cli(extractor_args(homography_data, tmp_path / "whole")) == 0
    assert temporaries(killed) == []
    a = load_weights_only(killed / "latest.pt", "resumed")
    b = load_weights_only(tmp_path / "whole" / "latest.pt", "uninterrupted")
    assert a["step"] == b["step"] == 12
    assert_tensors_equal(a["state_dict"], b["state_dict"])


def writing(out: Path) -> bool:
    """Does ``atomic_path``'s temporary sibling of ``out`` exist (the verb is writing its output)?"""
    return any(out.parent.glob(f".{out.name}.tmp-*"))


def writing_pairs(out: Path) -> bool:
    """Has the dataset being written to ``out``'s temporary sibling listed its first pair?"""
    return any(m.stat().st_size > 0 for m in out.parent.glob(f".{out.name}.tmp-*/manifest.jsonl"))


def test_refine_map_killed_while_writing_leaves_no_partial_map(tmp_path):
    out = tmp_path / "map"
    args = ["refine-map", "--bags", str(BAG), "--out", str(out), "--gnss-only"]
    kill_during(args, lambda: writing(out) or out.exists(), kill_delay("refine-map", 0.1), tmp_path / "log")
    if out.exists():  # the map appears whole, by one rename, or not at all
        check_map(out)
    assert cli(args + ["--overwrite"]) == 0  # a killed run's leftovers do not block a re-run
    check_map(out)


def test_correspondences_killed_mid_dataset_leaves_no_partial_dataset(tmp_path):
    out = tmp_path / "data"
    args = ["correspondences", "--bags", str(BAG), "--source", "truth", "--ref-spacing-m", "1", "--out", str(out)]
    assert kill_during(args, lambda: writing_pairs(out), kill_delay("correspondences", 0.15), tmp_path / "log")
    assert not out.exists()
    assert [t for t in temporaries(tmp_path) if t.startswith(".data.tmp-")]  # the killed run's (see docs)
    assert cli(args) == 0  # no --overwrite needed: the dataset was never there
    assert check_dataset(out) > 50
    assert not [t for t in temporaries(tmp_path) if t.startswith(".data.")]  # the re-run removed the dead writer's


# --- icdc experiment -------------------------------------------------------------------------------------

def experiment_args(bags: Path, out: Path, steps: int = 1) -> list[str]:
    """The cheapest experiment that still runs every kind of stage it caches: a homography dataset, a SiLK
    training run and both benchmarks (no NeRF, no map: the synthetic bags carry true poses)."""
    return ["experiment", "--bags", str(bags), "--out", str(out), "--methods", "silk_homography", "--seeds", "1",
            "--silk-steps", str(steps), "--batch", "1", "--crop", "64", "--max-keypoints", "256", "--threads", "1"]


def check_whole_file(p: Path) -> None:
    """``p`` parses as its format (a half-written file does not)."""
    if p.suffix == ".json":
        json.loads(p.read_text())
    elif p.suffix == ".jsonl":
        for line in p.read_text().splitlines():
            json.loads(line)
    elif p.suffix == ".pt":
        assert isinstance(load_weights_only(p, "weights"), dict)
    elif p.suffix == ".npy":
        np.load(p)
    elif p.suffix == ".npz":
        with np.load(p) as z:
            for k in z.files:
                z[k]
    elif p.suffix == ".png":
        assert p.read_bytes()[-8:-4] == b"IEND", f"{p}: truncated PNG"
    elif p.suffix == ".h5":
        import h5py

        with h5py.File(p, "r") as f:
            f.visititems(lambda _, obj: obj[()] if isinstance(obj, h5py.Dataset) else None)
    elif p.suffix in (".txt", ".md"):
        p.read_text()
    else:  # a format without a cheap parser here (COLMAP .bin, .mcap): readable
        p.read_bytes()


def check_experiment(run: Path) -> list[str]:
    """Every file of an experiment run directory that a later stage, a resume or a reader opens is whole,
    and every stage that counts as done (the experiment skips it on --resume) is complete; returns the
    hidden temporaries (no reader opens them)."""
    hidden = []
    for p in sorted(run.rglob("*")):
        rel = p.relative_to(run)
        if any(part.startswith(".") for part in rel.parts):
            if p.name != ".icdc_output" and not any(part.startswith(".") for part in rel.parts[:-1]):
                hidden.append(str(rel))
            continue
        if p.is_file():
            check_whole_file(p)
    for d in run.glob("data/*/*"):
        if not d.name.startswith("."):
            check_dataset(d)
    for t in run.glob("train/*/seed*"):
        steps = check_checkpoints(t)
        if (t / "done.json").is_file():  # done: its final checkpoint is there
            assert json.loads((t / "done.json").read_text())["step"] == max(steps)
    for b in run.glob("bench/*/seed*/*"):
        if not b.name.startswith("."):
            assert (b / "results.json").is_file(), b
    return hidden


def comparable_report(run: Path) -> dict:
    """report.json without what differs between two runs of the same inputs: clocks and timings."""
    rep = json.loads((run / "report.json").read_text())
    for k in ("started_utc", "invocation_utc", "timings_s", "elapsed_s", "stages_s"):
        rep.pop(k)
    return rep


def test_experiment_killed_resumes_to_a_complete_report(synth_split_dir, tmp_path):
    """A kill after the first stage output (the dataset) lands in training, a benchmark or the report;
    --resume keeps what was done and completes the run: every number follows from the files, and the
    report equals an uninterrupted run's (clocks and timings aside)."""
    from icdc_ros.experiment.report import summarize_absolute, summarize_relative

    run = tmp_path / "run"
    args = experiment_args(synth_split_dir / "bags", run)
    data = run / "data" / "homography" / "P1"
    assert kill_during(args, (data / "report.json").exists, kill_delay("experiment", 5.0), tmp_path / "log")
    check_experiment(run)
    made = (data / "report.json").stat().st_mtime_ns
    assert cli(args + ["--resume"]) == 0
    hidden = check_experiment(run)
    assert all(".tmp" in h for h in hidden), hidden  # at most what the killed writer left, never read
    assert (data / "report.json").stat().st_mtime_ns == made  # the finished stage was kept
    rep = json.loads((run / "report.json").read_text())
    assert rep["complete"] and rep["test_place"] == "P2" and rep["bench_poses"] == "truth"
    bench = run / "bench" / "silk_homography" / "seed0"
    summary = {"relative": summarize_relative(json.loads((bench / "relative" / "results.json").read_text()))} | {
        kind: summarize_absolute(json.loads((bench / kind / "results.json").read_text()))
        for kind in ("absolute", "absolute_global")} | {"keypoint_rule": "top-k", "max_keypoints": 256}
    assert json.loads(json.dumps(summary, default=float)) == rep["methods"]["silk_homography"]["seeds"][0]
    assert json.loads((run / "train" / "silk_homography" / "seed0" / "done.json").read_text())["step"] == 1
    data_report = json.loads((data / "report.json").read_text())
    assert rep["datasets"] == {"homography/P1": {k: data_report[k] for k in ("pairs", "intra", "cross", "drops")}}
    whole = tmp_path / "whole"
    assert cli(experiment_args(synth_split_dir / "bags", whole)) == 0
    assert comparable_report(run) == comparable_report(whole)  # resumed = uninterrupted (clocks aside)


def test_experiment_depth_of_a_trajectory_appears_whole(tmp_path, monkeypatch):
    """The experiment's depth stage counts a trajectory as rendered by atomic_path's marker: render_bag
    writes frame by frame (cam0/intrinsics.json after the first), so DIR/<traj> must not exist before
    its last frame; a killed render's temporary is swept by the next one."""
    from icdc_ros.experiment import orchestrate
    from icdc_ros.nerf import render

    out = tmp_path / "depth" / "P1_sunny"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    (out.parent / f".P1_sunny.tmp-{dead}-abc" / "cam0").mkdir(parents=True)  # a killed render's
    seen = []

    def frame_by_frame(nerf_dir, bag, root, frames, scale, overwrite, poses=None):  # as render_bag writes
        cam = root / "P1_sunny" / "cam0"
        cam.mkdir(parents=True)
        for k in range(3):
            np.save(cam / f"{k}.npy", np.full((2, 3), k, np.float32))
            (cam / "intrinsics.json").write_text("{}")
            seen.append(out.exists())
        return {"frames": 3}

    monkeypatch.setattr(render, "render_bag", frame_by_frame)
    assert orchestrate._render_whole(tmp_path / "nerf", tmp_path / "bag", out, 0.5) == {"frames": 3}
    assert seen == [False, False, False]
    assert sorted(p.name for p in (out / "cam0").iterdir()) == ["0.npy", "1.npy", "2.npy", "intrinsics.json"]
    assert (out / ".icdc_output").is_file() and sorted(p.name for p in out.parent.iterdir()) == ["P1_sunny"]
    assert float(np.load(out / "cam0" / "2.npy")[0, 0]) == 2.0


def test_atomic_path_removes_dead_writers_temporaries_only(tmp_path):
    """A killed writer's ``.NAME.tmp-<pid>-*`` / ``.NAME.old-<pid>`` are removed by the next write of NAME;
    a live writer's (this process) and other outputs' temporaries stay."""
    from icdc_ros.utils import atomic_path

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    for name in (f".out.tmp-{dead}-abc", f".out.old-{dead}", f".out.tmp-{os.getpid()}-live", f".other.tmp-{dead}-x"):
        (tmp_path / name).mkdir()
    (tmp_path / f".out.tmp-{dead}-file").write_text("half")
    with atomic_path(tmp_path / "out") as tmp:
        tmp.mkdir()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["out", f".out.tmp-{os.getpid()}-live", f".other.tmp-{dead}-x"])
