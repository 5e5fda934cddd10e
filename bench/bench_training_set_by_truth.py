"""A correspondence training set split by the truth: which of its matches carry the cross-domain gain (issue 19).

An analysis, not a method: it needs the sample's true depth and poses, which no trained network may see
otherwise. For each pair of a dataset (``icdc correspondences`` / the experiment's ``data/icdc/<place>``) every
match is scored against the true target of its pixel in I (true depth at full resolution, true poses, the
visibility test at max(5 cm, 1 % × z) as ``bench_sample_correspondences.py`` scores; within 2 full-resolution px
= correct), and a copy of the dataset is written with

* ``--keep correct``: only the correct matches (the wrong ones and those without a true target removed);
* ``--keep corrected``: every match that has a true target, moved onto it (the same pixels of I as the input,
  exact targets; matches without a true target removed);
* ``--keep shuffled``: ``corrected``, then each pair's own error vectors (target − true target) put back on its
  matches in a random order (seeded by the pair id): the same errors, by size and direction, no longer where the
  NeRF made them (a control: noise of the same amount, decorrelated from the image);
* ``--keep wrong``: only the wrong matches (for pictures and counts; not a training set anyone would want).

Frames are copied as they are (their ``T_w_c`` stays the map's pose the set was generated at); a pair left with
no match is dropped. The copy's ``report.json`` is the input's with ``pairs``/``intra``/``cross`` recounted and a
``truth_split`` entry (mode, matches in and kept, per cross / intra). Written atomically (the output appears
complete or not at all). The experiment then trains on it by ``--resume`` in a run directory whose
``data/icdc/<place>`` is the copy (``bench/experiment/variants.md``)::

    for p in P1 P2; do .venv/bin/python bench/bench_training_set_by_truth.py --data .cache/exp3/data/icdc/$p \\
        --bags bags/$p --keep corrected --out .cache/exp_corrected/data/icdc/$p; done
"""
from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from bench_correspondences import memo_depth
from bench_sample_correspondences import TRUTH_REL_DEPTH, match_errors
from icdc_ros.correspondence.dataset import MANIFEST, write_pair
from icdc_ros.correspondence.generate import bag_frames
from icdc_ros.data.player import find_bags
from icdc_ros.evaluation.correspondence_quality import full_resolution_truth, true_targets
from icdc_ros.utils import InputError, atomic_path, atomic_write_text, check_output_path, logger, setup_logging

MODES = ("correct", "corrected", "shuffled", "wrong")
WITHIN_PX = 2.0


def truth_frames(bags: list[Path]) -> dict:
    """frame identity → Frame with true pose and depth, for every cam0 frame of the bags."""
    return {f.name: f for b in bags for f in bag_frames(b, "ground_truth/pose", "ground_truth/depth")}


def split_matches(matches: np.ndarray, truth_aflow: np.ndarray, mode: str,
                  rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Index of the matches ``mode`` keeps (in input order) and their rows: for ``corrected`` moved onto the truth,
    for ``shuffled`` onto the truth plus a permutation (``rng``) of their own error vectors."""
    err = match_errors(matches, truth_aflow)
    if mode == "correct":
        keep = np.flatnonzero(err <= WITHIN_PX)
    elif mode == "wrong":
        keep = np.flatnonzero(err > WITHIN_PX)
    elif mode in ("corrected", "shuffled"):
        keep = np.flatnonzero(np.isfinite(err))
    else:
        raise InputError(f"--keep must be one of {MODES}, got {mode!r}")
    rows = np.array(matches[keep], np.float32)
    if mode in ("corrected", "shuffled"):
        xi, yi = np.rint(rows[:, 0]).astype(int), np.rint(rows[:, 1]).astype(int)
        true = truth_aflow[yi, xi]
        offset = rows[:, 2:] - true
        if mode == "shuffled":
            true = true + offset[(rng or np.random.default_rng(0)).permutation(len(rows))]
        rows[:, 2:] = true
    return keep, rows


def split_dataset(data: Path, bags: list[Path], out: Path, mode: str, overwrite: bool = False) -> dict:
    """Write the ``mode`` copy of dataset ``data`` to ``out`` (see the module docstring); returns its report."""
    data, out = Path(data), Path(out)
    if mode not in MODES:
        raise InputError(f"--keep must be one of {MODES}, got {mode!r}")
    if not (data / MANIFEST).is_file() or not (data / "report.json").is_file():
        raise InputError(f"{data} is not a finished correspondence dataset (no {MANIFEST} or report.json)")
    check_output_path(out, overwrite, "correspondences")
    entries = [json.loads(line) for line in (data / MANIFEST).read_text().splitlines() if line.strip()]
    frames = truth_frames(bags)
    missing = sorted({e[k] for e in entries for k in ("frame_i", "frame_j")} - set(frames))
    if missing:
        raise InputError(f"{len(missing)} frames of {data} have no true pose and depth in {[str(b) for b in bags]} "
                         f"(first: {missing[0]})")
    truth_of = memo_depth(full_resolution_truth)   # each frame's full-resolution true depth, once
    counts: Counter = Counter()
    with atomic_path(out, "correspondences") as tmp:
        tmp.mkdir(parents=True)
        shutil.copytree(data / "frames", tmp / "frames")
        for k, e in enumerate(entries, 1):
            z = np.load(data / e["path"])
            fi, fj = frames[e["frame_i"]], frames[e["frame_j"]]
            aflow = true_targets(truth_of(fi), truth_of(fj), fi.camera.K, fj.camera.K, fi.T_w_c, fj.T_w_c,
                                 TRUTH_REL_DEPTH)
            rng = np.random.default_rng(int.from_bytes(hashlib.sha256(e["pair_id"].encode()).digest()[:8], "little"))
            keep, rows = split_matches(z["matches"], aflow, mode, rng)
            kind = "intra" if e["intra"] else "cross"
            counts[f"{kind}_in"] += len(z["matches"])
            counts[f"{kind}_kept"] += len(rows)
            if not len(rows):
                counts[f"{kind}_pairs_dropped"] += 1
                continue
            extra = {key: v for key, v in e.items() if key not in
                     ("pair_id", "path", "frame_i", "frame_j", "intra", "source", "count")}
            write_pair(tmp, e["frame_i"], e["frame_j"], rows, bool(e["intra"]), e["source"],
                       z["loop_err_px"][keep], z["depth_err_m"][keep], pair_id=e["pair_id"], extra=extra)
            counts[f"{kind}_pairs"] += 1
            if k % 50 == 0:
                logger.info("%s: %d / %d pairs", out.name, k, len(entries))
        report = json.loads((data / "report.json").read_text())
        report.update(pairs=counts["intra_pairs"] + counts["cross_pairs"], intra=counts["intra_pairs"],
                      cross=counts["cross_pairs"],
                      truth_split={"mode": mode, "within_px": WITHIN_PX, "truth_rel_depth": TRUTH_REL_DEPTH,
                                   "input": str(data), **{k: int(v) for k, v in sorted(counts.items())}})
        atomic_write_text(tmp / "report.json", json.dumps(report, indent=1))
    logger.info("%s: %s", out, json.dumps(report["truth_split"]))
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="input dataset directory (manifest.jsonl, report.json)")
    ap.add_argument("--bags", type=Path, nargs="+", required=True,
                    help="the place's bags (or a folder of them), for true depth and poses")
    ap.add_argument("--keep", required=True, choices=MODES)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args(argv)
    setup_logging()
    bags, errors = find_bags(args.bags)
    try:
        if errors or not bags:
            raise InputError("; ".join(errors) or f"no bags in {args.bags}")
        split_dataset(args.data, bags, args.out, args.keep, args.overwrite)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
