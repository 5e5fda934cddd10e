"""Dataset writer (DESIGN §5): a writer killed mid-pair never leaves a pair that readers see half
written; the manifest lists only complete pairs; the reader loads what the writer wrote."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from icdc_ros.correspondence.dataset import MANIFEST, pair_id_of, write_frame, write_pair
from icdc_ros.features.dataset import CorrespondenceDataset

WRITER = """
import sys, numpy as np
from icdc_ros.correspondence.dataset import write_frame, write_pair
d = sys.argv[1]
img = np.zeros((100, 200), np.uint8)
write_frame(d, "A/cam0/1", img, np.eye(3), np.eye(4))
write_frame(d, "B/cam0/1", img, np.eye(3), np.eye(4))
m = np.random.default_rng(0).uniform(0, 100, (400_000, 4)).astype(np.float32)  # ~6 MB per pair file
for k in range(10_000):
    m[0, 0] = k
    write_pair(d, "A/cam0/1", "B/cam0/1", m, False, "truth", pair_id=f"p{k:05d}")
    print(k, flush=True)
"""


def test_roundtrip(tmp_path):
    img = np.arange(200, dtype=np.uint8).reshape(10, 20)
    write_frame(tmp_path, "A/cam0/5", img, np.eye(3), np.eye(4))
    write_frame(tmp_path, "B/cam0/7", img, np.eye(3), np.eye(4))
    m = np.array([[1, 2, 3, 4], [5, 6, 7, 8]], np.float32)
    e = write_pair(tmp_path, "A/cam0/5", "B/cam0/7", m, False, "truth", [0.1, 0.2], [0.01, 0.02])
    assert e["pair_id"] == pair_id_of("A/cam0/5", "B/cam0/7") and e["count"] == 2
    s = CorrespondenceDataset([tmp_path]).load(0)
    np.testing.assert_array_equal(s.matches, m)
    np.testing.assert_array_equal(s.image_i, img)
    assert not s.intra and s.source == "truth"


def test_writer_killed_mid_pair_leaves_only_complete_pairs(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE, env=env, text=True)
    try:
        for _ in range(3):  # let it write a few pairs, then kill it at a random point inside the next one
            proc.stdout.readline()
        time.sleep(np.random.default_rng().uniform(0.0, 0.05))
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    lines = (tmp_path / MANIFEST).read_text().splitlines()
    files = sorted(p.name for p in (tmp_path / "pairs").iterdir())
    visible = [f for f in files if not f.startswith(".")]
    assert len(lines) >= 3 and len(visible) in (len(lines), len(lines) + 1)  # at most one renamed, not yet listed
    ds = CorrespondenceDataset([tmp_path])
    assert len(ds) == len(lines)
    for i in range(len(ds)):
        s = ds.load(i)
        assert s is not None and s.matches.shape == (400_000, 4) and s.matches[0, 0] == i
    assert not ds.skipped  # nothing half written was ever listed
    # a later writer appends after the killed one; the reader picks it up
    write_pair(tmp_path, "A/cam0/1", "B/cam0/1", np.ones((3, 4), np.float32), False, "truth", pair_id="after")
    assert ds.refresh() == [len(lines)] and ds.load(len(lines)).matches.shape == (3, 4)
