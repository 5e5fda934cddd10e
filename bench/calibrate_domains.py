#!/usr/bin/env python3
"""Domain calibration of the sample: which generator settings put the test place in the paper's regime.

    .venv/bin/python bench/calibrate_domains.py --out .cache/calibration [--candidates NAME ...] [--table DIR]

For every candidate (resolution, frames, rate, drive length, domain severity, keypoints): the test place of
the sample preset is generated (cam0 only: the benchmark reads cam0, whose images do not depend on cam1)
twice — its real domains, and the control (the same drives, geometric changes included, all rendered in the
first trajectory's domain) — and benchmarked with the **official R2D2 only** by the experiment's own relative
protocol (``icdc_ros.benchmark.relative``, true poses, the experiment's keypoint rule and pyramid options),
aggregated as ``benchmark.metrics`` does (mean over trajectory pairs of per-pair medians and AUCs). No trained
network informs it. Each candidate's result is cached in OUT/<name>/result.json (rerunning skips it); the
table of every candidate tried (settings → intra / cross AUC@20 and median per trajectory pair, the control,
the targets met) is written to TABLE/table.md and table.json (default bench/calibration/).

Targets (the sample-regime issue), on the test place:
- intra-domain AUC@20 ≥ 80 % and median ≤ 3° on every trajectory;
- cross-domain AUC@20 in [25 %, 0.7 × intra], median in [5°, 30°]; no cross trajectory pair median > 60°;
- control: cross-trajectory AUC@20 ≥ 0.9 × intra (the gap is appearance, not viewpoint);
- ≥ 100 intra and ≥ 300 cross pairs, ≥ 30 per trajectory pair.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path


from icdc_ros.benchmark import relative
from icdc_ros.data.player import find_bags
from icdc_ros.data.synth import PRESETS, generate
from icdc_ros.data.synth.domains import PlaceSpec, Preset, TrajectorySpec
from icdc_ros.experiment.orchestrate import benchmark_options
from icdc_ros.experiment.report import summarize_relative
from icdc_ros.features.weights import resolve_r2d2_weights
from icdc_ros.utils import atomic_write_text, cpu_model, logger, setup_logging

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Candidate:
    name: str
    width: int = 400
    height: int = 200
    frames: int = 60
    rate_hz: float = 5.0
    length_m: float = 110.0
    severity: float = 1.0
    max_keypoints: int = 1024
    min_size: int = 64          # R2D2 pyramid: smallest level's longest side
    keypoint_rule: str = "top-k"
    base: str = "sample"        # the preset whose places and test place are used
    night_severity: float | None = None  # night's own severity (None: ``severity``), in every place


CANDIDATES = {c.name: c for c in (
    # the previous sample (200×100, full severity) under the keypoint rule: k = 1024 takes nearly every local
    # maximum at this size (poor ones included) — intra fails; fewer, better keypoints do better
    Candidate("s200_sev1", 200, 100, 50, 5.0, severity=1.0),
    Candidate("s200_sev1_k256", 200, 100, 50, 5.0, severity=1.0, max_keypoints=256),
    Candidate("s400_sev05_k512", 400, 200, 60, 5.0, severity=0.5, max_keypoints=512),
    Candidate("s320_sev05_k512", 320, 160, 60, 5.0, severity=0.5, max_keypoints=512),
    Candidate("s320_sev035_k512", 320, 160, 60, 5.0, severity=0.35, max_keypoints=512),
    Candidate("s400_sev035_k512", 400, 200, 60, 5.0, severity=0.35, max_keypoints=512),
    # the bags' budget (≤ 50 MB with the blocks) holds 50 frames per trajectory at 320×160 (png camera images)
    Candidate("s320_sev035_k512_f50", 320, 160, 50, 5.0, severity=0.35, max_keypoints=512),
    # night is the one trajectory whose intra-domain AUC@20 stays under 80 %: night alone at a lower severity
    Candidate("s320_sev035_n02_f50", 320, 160, 50, 5.0, severity=0.35, max_keypoints=512, night_severity=0.2),
    Candidate("s320_sev035_n01_f50", 320, 160, 50, 5.0, severity=0.35, max_keypoints=512, night_severity=0.1),
    # 400×200 fits the budget only with 40 frames per trajectory
    Candidate("s400_sev035_k512_f40", 400, 200, 40, 5.0, severity=0.35, max_keypoints=512),
    Candidate("s400_sev07_k512", 400, 200, 60, 5.0, severity=0.7, max_keypoints=512),
    Candidate("s400_sev05_k1024", 400, 200, 60, 5.0, severity=0.5, max_keypoints=1024),
    Candidate("tiny", 96, 48, 10, 10.0, 16.0, severity=0.5, max_keypoints=128, min_size=32, base="test_split"),
)}


def control_preset(preset: Preset, place: str) -> Preset:
    """``preset`` with ``place``'s trajectories all in its first trajectory's domain (same drives and
    geometric changes; each keeps its name with a ``_ctl`` suffix)."""
    def ctl(spec: PlaceSpec) -> PlaceSpec:
        if spec.name != place:
            return spec
        dom = spec.trajectories[0].domain
        return replace(spec, trajectories=tuple(TrajectorySpec(dom, t.extras, f"{t.name or t.domain}_ctl")
                                                for t in spec.trajectories))
    return replace(preset, places=tuple(ctl(s) for s in preset.places))


def candidate_preset(c: Candidate) -> Preset:
    return replace(PRESETS[c.base], name=f"calib_{c.name}", width=c.width, height=c.height, frames=c.frames,
                   rate_hz=c.rate_hz, length_m=c.length_m, severity=c.severity, stereo=False,
                   domain_severity=() if c.night_severity is None else (("night", c.night_severity),))


def benchmark(bags: list[Path], out: Path, c: Candidate, weights: Path) -> dict:
    """The experiment's relative protocol with the official R2D2 → per trajectory pair rows + aggregates."""
    opts = benchmark_options("r2d2", {"min_size": c.min_size}, c.keypoint_rule)
    res = relative.main(bags, "truth", out, "r2d2", str(weights), c.max_keypoints, overwrite=True,
                        extractor_options=opts)
    s = summarize_relative(res)  # the experiment report's own summary (AUCs in %, counts per image / pair)
    return {"rows": s["per_trajectory_pair"], "intra": s["intra"], "cross": s["cross"],
            **{k: s[k] for k in ("keypoints_mean", "matches_mean", "inliers_mean")}}


def targets(real: dict, control: dict) -> dict[str, bool]:
    """Which of the issue's targets the candidate meets (module docstring)."""
    intra_rows = [r for r in real["rows"] if r["intra"]]
    cross_rows = [r for r in real["rows"] if not r["intra"]]
    intra, cross = real["intra"]["auc20"], real["cross"]["auc20"]
    return {"intra_auc20>=80_every": all(r["auc20"] >= 80 for r in intra_rows),
            "intra_median<=3_every": all(r["median_deg"] <= 3 for r in intra_rows),
            "cross_auc20_in[25,0.7intra]": 25 <= cross <= 0.7 * intra,
            "cross_median_in[5,30]": 5 <= real["cross"]["median_deg"] <= 30,
            "no_cross_pair_median>60": all(r["median_deg"] <= 60 for r in cross_rows),
            "control_cross>=0.9intra": control["cross"]["auc20"] >= 0.9 * control["intra"]["auc20"],
            "pairs": (real["intra"]["pairs"] >= 100 and real["cross"]["pairs"] >= 300
                      and all(r["pairs"] >= 30 for r in real["rows"]))}


def run_candidate(c: Candidate, out: Path, weights: Path, seed: int = 0, keep: bool = False) -> dict:
    """Generate the candidate's test place (real and control), benchmark both → OUT/<name>/result.json."""
    f = out / c.name / "result.json"
    if f.is_file():
        cached = json.loads(f.read_text())
        # a field added since reads as its default (None) in an older result
        settings = {k: v for k, v in asdict(c).items() if v is not None or k in cached["candidate"]}
        if cached["candidate"] == settings and cached.get("seed") == seed:
            return cached
        logger.info("%s: the cached result is of other settings; running it again", c.name)
    t0 = time.time()
    preset = candidate_preset(c)
    test_place = preset.places[-1].name
    result = {"candidate": asdict(c), "test_place": test_place, "seed": seed}
    for kind, pre in (("real", preset), ("control", control_preset(preset, test_place))):
        gen = out / c.name / f"gen_{kind}"
        generate(gen, pre, seed, overwrite=True, only_places=(test_place,))
        bags, errors = find_bags([gen / "bags" / test_place])
        if errors or not bags:
            raise RuntimeError(f"{c.name} {kind}: no bags ({errors})")
        result[kind] = benchmark(bags, out / c.name / f"bench_{kind}", c, weights)
        if not keep:
            shutil.rmtree(gen)
    result["targets"] = targets(result["real"], result["control"])
    result["machine"] = cpu_model()
    result["seconds"] = round(time.time() - t0, 1)
    atomic_write_text(f, json.dumps(result, indent=1) + "\n")
    return result


def _night(c: dict) -> str:
    return "" if c.get("night_severity") is None else f" (night {c['night_severity']:g})"


def _short(traj: str) -> str:
    return traj.split("_", 1)[-1]


def write_table(results: list[dict], table_dir: Path) -> None:
    """Every candidate tried → table.md (one row per candidate, the per-pair medians beside it) + table.json."""
    table_dir.mkdir(parents=True, exist_ok=True)
    lines = ["# Domain calibration: every candidate tried (official R2D2 only)", "",
             "Written by `bench/calibrate_domains.py`; test place only, true poses, the experiment's relative protocol "
             "and keypoint rule. AUC@20 in %, medians in °, aggregated as `benchmark.metrics` (mean over trajectory "
             "pairs). Control: the same drives all in one domain.", "",
             "| candidate | size | frames | rate | severity | k | kpts / matches / inliers | intra AUC@20 / median | "
             "cross AUC@20 / median | control intra / cross AUC@20 | pairs intra / cross | targets met |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        c, re, ct = r["candidate"], r["real"], r["control"]
        met = sum(r["targets"].values())
        lines.append(f"| {c['name']} | {c['width']}×{c['height']} | {c['frames']} | {c['rate_hz']:g} Hz | "
                     f"{c['severity']:g}{_night(c)} | {c['max_keypoints']} | {re['keypoints_mean']:.0f} / {re['matches_mean']:.0f} / "
                     f"{re['inliers_mean']:.0f} | {re['intra']['auc20']:.1f} / {re['intra']['median_deg']:.2f} | "
                     f"{re['cross']['auc20']:.1f} / {re['cross']['median_deg']:.2f} | {ct['intra']['auc20']:.1f} / "
                     f"{ct['cross']['auc20']:.1f} | {re['intra']['pairs']} / {re['cross']['pairs']} | "
                     f"{met}/{len(r['targets'])} |")
    lines += ["", "## Per trajectory pair (real domains): median ° / AUC@20 %", ""]
    for r in results:
        rows = r["real"]["rows"]
        lines.append(f"- **{r['candidate']['name']}**: " + "; ".join(
            f"{_short(x['reference'])}→{_short(x['query'])} {x['median_deg']:.1f}/{x['auc20']:.0f}" for x in rows))
    lines += ["", "## Targets not met", ""]
    for r in results:
        miss = [k for k, v in r["targets"].items() if not v]
        lines.append(f"- {r['candidate']['name']}: {', '.join(miss) or 'none'} ({r['seconds']:.0f} s on {r['machine']})")
    atomic_write_text(table_dir / "table.md", "\n".join(lines) + "\n")
    atomic_write_text(table_dir / "table.json", json.dumps(results, indent=1) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / ".cache" / "calibration", help="work directory (generated places)")
    ap.add_argument("--candidates", nargs="+", default=[n for n in CANDIDATES if n != "tiny"], choices=sorted(CANDIDATES))
    ap.add_argument("--table", type=Path, default=REPO / "bench" / "calibration", help="where table.md/json go")
    ap.add_argument("--r2d2-weights", default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", action="store_true", help="keep the generated places")
    args = ap.parse_args(argv)
    setup_logging()
    weights = resolve_r2d2_weights(args.r2d2_weights)
    for name in args.candidates:
        logger.info("calibration candidate %s", name)
        run_candidate(CANDIDATES[name], args.out, weights, args.seed, args.keep)
        write_table(tried(args.out), args.table)
    return 0


def tried(out: Path) -> list[dict]:
    """Every candidate's cached result under ``out`` (this invocation's and earlier ones'), in the order of
    ``CANDIDATES`` (then by name)."""
    order = {n: i for i, n in enumerate(CANDIDATES)}
    found = [json.loads(f.read_text()) for f in out.glob("*/result.json")]
    return sorted(found, key=lambda r: (order.get(r["candidate"]["name"], len(order)), r["candidate"]["name"]))


if __name__ == "__main__":
    sys.exit(main())
