"""``icdc experiment``: the paper's experiment (§IV, Tables II–V) on a set of places.

    icdc experiment --bags DIR --out RUN_DIR [--methods M...] [--seeds N] [--test-place P] [--r2d2-weights W]

Split as the paper: train on every place but one, test on the held-out place (its trajectories are
never seen in training). Stages, each cached under RUN_DIR (``--resume`` continues a run; a stage whose
output exists is skipped):

1. ``maps/<place>``: ``icdc refine-map`` of each training place (the sparse-map source needs its points);
2. NeRF blocks per training trajectory: taken from ``--nerf ROOT`` (``ROOT/<place>/<traj>/blocks.json``,
   provenance-checked against the bags when rendering; the committed sample has ``bags/nerf/``), else
   trained into ``nerf/<place>`` with ``--nerf-minutes``;
3. ``depth/``: NeRF depth of every training frame at ``--render-scale`` (DESIGN §5 files);
4. ``data/<source>/<place>``: correspondence datasets — ``homography`` (R2D2's and SiLK's own
   self-supervision), ``sparse`` (the refined map's points), ``icdc`` (NeRF depth, loop + depth tests),
   ``oracle`` (the synthetic ground-truth depth);
5. ``train/<method>/seed<k>``: R2D2 fine-tuned from the official weights (as the paper), SiLK from scratch
   (no SiLK weights offline);
6. ``bench/<method>/seed<k>/{relative,absolute}``: the relative and absolute benchmark on the test place;
7. ``report.json`` / ``report.md`` / ``cdf.png`` / ``methods.png`` (+ a correspondence and a depth picture):
   mean ± spread over seeds, and the gap reduction at AUC@20° as the paper computes it:
   (cross_trained − cross_default) / (intra_default − cross_default), per family against its own default
   (R2D2 against the official weights; SiLK, which has no default weights here, against ``silk_homography``).

The seed of a run varies the training (pair order, crops, augmentation) and the robust estimators; the
default weights' spread is the estimators' alone. SuperPoint, the paper's lower bound, has no weights
offline and is listed as unavailable.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from icdc_ros.benchmark.plots import plot_methods_cdf
from icdc_ros.data import bagio
from icdc_ros.utils import InputError, atomic_write_text, cpu_model, logger

FAMILY_DEFAULT = {"r2d2": "r2d2_default", "silk": "silk_homography"}


@dataclass(frozen=True)
class Method:
    family: str            # r2d2 | silk
    source: str | None     # training correspondences (None: not trained)
    note: str


METHODS: dict[str, Method] = {
    "r2d2_default": Method("r2d2", None, "official r2d2_WASF_N16 weights"),
    "r2d2_homography": Method("r2d2", "homography", "fine-tuned on random homographies of the training images"),
    "r2d2_sparse": Method("r2d2", "sparse", "fine-tuned on sparse-map correspondences (refined SfM points)"),
    "r2d2_icdc": Method("r2d2", "icdc", "fine-tuned on iCDC correspondences (NeRF depth)"),
    "r2d2_oracle": Method("r2d2", "oracle", "fine-tuned on true-depth correspondences (upper reference)"),
    "silk_homography": Method("silk", "homography", "SiLK from scratch on random homographies"),
    "silk_icdc": Method("silk", "icdc", "SiLK from scratch on iCDC correspondences"),
}
UNAVAILABLE = {"superpoint": "SuperPoint (the paper's lower bound): no weights reachable offline"}


@dataclass
class ExperimentConfig:
    methods: tuple[str, ...] = tuple(METHODS)
    seeds: int = 3
    test_place: str | None = None          # default: the last place in sorted order
    r2d2_weights: str | None = None        # default: registry.R2D2_DEFAULT_WEIGHTS
    nerf_root: str | None = None           # ROOT/<place>/<traj>/blocks.json; None: <bags>/nerf when present
    nerf_minutes: float = 2.0              # per block, when the NeRFs are trained here
    nerf_config: dict = field(default_factory=dict)  # NerfConfig overrides for blocks trained here
    render_scale: float = 0.25             # NeRF depth scale for correspondences (CPU)
    r2d2_steps: int = 30                   # fine-tuning steps per run (CPU budget: README "The experiment")
    silk_steps: int = 30
    batch: int | None = None               # None: the trainer's device default
    crop: int | None = None
    lr: float = 1e-4
    max_keypoints: int = 1024
    r2d2_options: dict = field(default_factory=lambda: {"min_size": 64})  # pyramid on 200-px images
    bench_poses: str = "auto"              # truth | map | auto (truth when the bags have it)
    threads: int = 0                       # torch intra-op threads (0: leave as is)


# --- helpers ----------------------------------------------------------------------------------------

def places_of(bags: list[Path]) -> dict[str, list[Path]]:
    """Place → its trajectory bags (the bag's domain label ``place``, else its parent folder's name)."""
    out: dict[str, list[Path]] = {}
    for b in bags:
        place = str(bagio.domain_labels(b).get("place") or Path(b).parent.name)
        out.setdefault(place, []).append(Path(b))
    return dict(sorted(out.items()))


def has_truth(bag: Path) -> bool:
    reader = bagio.open_bag(bag)
    try:
        return bagio.topic(bagio.bag_trajectory(bag), "ground_truth/pose") in reader.topics
    finally:
        reader.close()


def summarize_relative(res: dict) -> dict:
    """results.json of the relative benchmark → {intra, cross: {auc5, auc10, auc20 (%), median_deg, pairs}}."""
    out = {}
    for kind in ("intra", "cross"):
        t = res["table2"][kind]
        out[kind] = {f"auc{k}": 100 * float(v) for k, v in t["auc"].items()}
        out[kind]["median_deg"] = float(t["median_deg"])
        out[kind]["pairs"] = int(sum(p["pairs"] for p in res["trajectory_pairs"] if p["intra"] == (kind == "intra")))
    return out


def summarize_absolute(res: dict) -> dict:
    t4 = res["failed_not_localized"]["table4"]
    keys = res["failed_not_localized"]["thresholds"]
    return {kind: {k: float(t4[kind][k]) for k in keys} for kind in ("intra", "cross")}


def evaluate_method(name: str, extractor: str, weights: str | Path | None, test_bags: list[Path], poses: str,
                    out: Path, seed: int, max_keypoints: int = 1024, extractor_options: dict | None = None,
                    resume: bool = True, ex=None) -> dict:
    """Relative + absolute benchmark of one network on the test place → ``out/{relative,absolute}/`` and
    the per-method summary of report.json (features are extracted once for both benchmarks; pass a
    ``CachedExtractor`` as ``ex`` to share them across seeds of the same weights)."""
    from icdc_ros.benchmark import absolute, relative
    from icdc_ros.features.registry import CachedExtractor, make_extractor

    out = Path(out)
    opts = extractor_options if extractor == "r2d2" else {}
    results = {}
    for kind, mod in (("relative", relative), ("absolute", absolute)):
        f = out / kind / "results.json"
        if not (resume and f.is_file()):
            if ex is None:
                ex = CachedExtractor(make_extractor(extractor, weights, max_keypoints, opts))
            t0 = time.time()
            if kind == "relative":
                mod.main(test_bags, poses, out / kind, extractor, str(weights) if weights else None, max_keypoints,
                         seed=seed, overwrite=True, extractor_options=opts, ex=ex)
            else:
                mod.main(test_bags, poses, out / kind, extractor, str(weights) if weights else None,
                         max_keypoints=max_keypoints, overwrite=True, extractor_options=opts, ex=ex,
                         cfg=_pose_config(seed))
            logger.info("%s seed %d: %s benchmark in %.0f s", name, seed, kind, time.time() - t0)
        results[kind] = json.loads(f.read_text())
    return {"relative": summarize_relative(results["relative"]), "absolute": summarize_absolute(results["absolute"])}


def _pose_config(seed: int):
    from icdc_ros.localization.pose import PoseConfig

    return PoseConfig(seed=seed)


def mean_spread(values: list[dict]) -> dict:
    """Per-seed summaries → the same nested dict with ``{"mean", "std", "n"}`` leaves (std over seeds, ddof 0)."""
    first = values[0]
    if isinstance(first, dict):
        return {k: mean_spread([v[k] for v in values]) for k in first}
    xs = np.asarray(values, np.float64)
    return {"mean": float(np.mean(xs)), "std": float(np.std(xs)), "n": int(len(xs))}


def gap_reduction(default: dict, trained: dict, min_gap: float = 5.0) -> tuple[float | None, str]:
    """The paper's gap reduction at AUC@20° in percent, from mean summaries; None + reason when the
    default's intra − cross gap is under ``min_gap`` points."""
    intra_d = default["relative"]["intra"]["auc20"]["mean"]
    cross_d = default["relative"]["cross"]["auc20"]["mean"]
    cross_t = trained["relative"]["cross"]["auc20"]["mean"]
    gap = intra_d - cross_d
    if gap < min_gap:
        return None, f"the default's intra − cross gap is {gap:.1f} AUC@20 points (< {min_gap:g})"
    return float(100 * (cross_t - cross_d) / gap), ""


def assign_gap_reductions(per_method: dict[str, dict]) -> None:
    """Set ``gap_reduction_auc20`` and ``gap_reduction_reason`` of every benchmarked method (mean-leaf
    summaries with their ``family``), each against its family's default (``FAMILY_DEFAULT``)."""
    for method, r in per_method.items():
        if "relative" not in r:
            continue
        ref = FAMILY_DEFAULT[r["family"]]
        if method == ref:
            r["gap_reduction_auc20"], r["gap_reduction_reason"] = None, "the family's reference"
        elif "relative" not in per_method.get(ref, {}):
            r["gap_reduction_auc20"], r["gap_reduction_reason"] = None, f"{ref} was not run"
        else:
            r["gap_reduction_auc20"], r["gap_reduction_reason"] = gap_reduction(per_method[ref], r)


# --- the experiment ---------------------------------------------------------------------------------

class Experiment:
    def __init__(self, bags: list[Path], run_dir: Path, cfg: ExperimentConfig, bags_root: Path | None = None):
        from icdc_ros.features.registry import R2D2_DEFAULT_WEIGHTS

        unknown = [m for m in cfg.methods if m not in METHODS]
        if unknown:
            raise InputError(f"unknown --methods {unknown}; known: {', '.join(METHODS)}")
        self.cfg, self.run_dir = cfg, Path(run_dir)
        self.places = places_of(bags)
        if len(self.places) < 2:
            raise InputError(f"the experiment needs ≥ 2 places (train on all but one, test on it); got {list(self.places)}")
        self.test_place = cfg.test_place or list(self.places)[-1]
        if self.test_place not in self.places:
            raise InputError(f"--test-place {self.test_place!r} is not among the bags' places {list(self.places)}")
        self.train_places = [p for p in self.places if p != self.test_place]
        self.weights = Path(cfg.r2d2_weights) if cfg.r2d2_weights else R2D2_DEFAULT_WEIGHTS
        self.unavailable = dict(UNAVAILABLE)
        if any(METHODS[m].family == "r2d2" for m in cfg.methods) and not self.weights.is_file():
            for m in cfg.methods:
                if METHODS[m].family == "r2d2":
                    self.unavailable[m] = (f"the official R2D2 weights are not at {self.weights} (CC BY-NC-SA, not "
                                           "shipped): download r2d2_WASF_N16.pt from naver/r2d2 and pass --r2d2-weights")
        self.methods = [m for m in cfg.methods if m not in self.unavailable]
        root = Path(cfg.nerf_root) if cfg.nerf_root else (Path(bags_root) / "nerf" if bags_root else None)
        self.nerf_root = root
        test_bags = self.places[self.test_place]
        poses = cfg.bench_poses
        if poses == "auto":
            poses = "truth" if all(has_truth(b) for b in test_bags) else "map"
        self.bench_poses = poses
        self._default_ex = None
        run_file = self.run_dir / "run.json"  # when the run began (kept by --resume)
        if not run_file.is_file():
            atomic_write_text(run_file, json.dumps({"started_utc": datetime.now(timezone.utc).isoformat(timespec="seconds")}))
        self.started_utc = json.loads(run_file.read_text())["started_utc"]
        self.timings: dict[str, float] = self.load_timings()

    # stage helpers: each returns its output, skipping work whose output exists
    def _timed(self, key: str, fn, *a, **k):
        """Run one stage; its wall time is added to ``timings.json`` (cumulative over resumed invocations)."""
        t0 = time.time()
        out = fn(*a, **k)
        # one file per process, so that runs of disjoint --methods sharing RUN_DIR never lose an update
        f = self.run_dir / "timings" / f"{os.getpid()}.json"
        mine = json.loads(f.read_text()) if f.is_file() else {}
        mine[key] = mine.get(key, 0.0) + time.time() - t0
        atomic_write_text(f, json.dumps(mine, indent=1))
        self.timings = self.load_timings()
        return out

    def load_timings(self) -> dict[str, float]:
        total: dict[str, float] = {}
        for f in sorted((self.run_dir / "timings").glob("*.json")):
            for k, v in json.loads(f.read_text()).items():
                total[k] = total.get(k, 0.0) + v
        return total

    def map_dir(self, place: str) -> Path:
        from icdc_ros.sfm import refine

        out = self.run_dir / "maps" / place
        if not (out / "joint" / "poses.txt").is_file():
            self._timed("maps_s", refine.main, self.places[place], out, overwrite=True)
        return out

    def nerf_dir(self, place: str) -> Path:
        trajs = [bagio.bag_trajectory(b) for b in self.places[place]]
        if self.nerf_root and all((self.nerf_root / place / t / "blocks.json").is_file() for t in trajs):
            return self.nerf_root / place
        from icdc_ros.nerf.config import NerfConfig
        from icdc_ros.nerf.train import train as train_nerf

        out = self.run_dir / "nerf" / place
        logger.info("no NeRF blocks of %s under %s: training them (%.1f min per block)", place, self.nerf_root,
                    self.cfg.nerf_minutes)
        self._timed("nerf_s", train_nerf, self.places[place], self.map_dir(place), out,
                    NerfConfig.from_dict(dict(self.cfg.nerf_config)),
                    self.cfg.nerf_minutes, 10, (0, 1), False)
        return out

    def depth_dir(self) -> Path:
        from icdc_ros.nerf.render import render_bag

        out = self.run_dir / "depth"
        for place in self.train_places:
            nd = self.nerf_dir(place)
            for b in self.places[place]:
                traj = bagio.bag_trajectory(b)
                if not (out / traj / "cam0" / "intrinsics.json").is_file():
                    self._timed("render_s", render_bag, nd, b, out, "all", self.cfg.render_scale, overwrite=True)
        return out

    def dataset(self, source: str, place: str) -> Path:
        from icdc_ros.correspondence.generate import generate_dataset

        out = self.run_dir / "data" / source / place
        if (out / "report.json").is_file():
            return out
        spec = {"homography": lambda: "homography", "oracle": lambda: "truth",
                "sparse": lambda: f"sparse:{self.map_dir(place)}", "icdc": lambda: f"depth:{self.depth_dir()}"}[source]()
        self._timed("correspondences_s", generate_dataset, self.places[place], spec, out, overwrite=True)
        return out

    def checkpoint(self, method: str, seed: int) -> Path:
        from icdc_ros.features.train import TrainConfig, train

        m = METHODS[method]
        out = self.run_dir / "train" / method / f"seed{seed}"
        if (out / "done.json").is_file():
            return out / "latest.pt"
        data = [self.dataset(m.source, p) for p in self.train_places]
        reports = [json.loads((d / "report.json").read_text()) for d in data]
        if not sum(r["pairs"] for r in reports):
            raise InputError(f"{method}: the {m.source} source gave no training pair on "
                             f"{', '.join(self.train_places)} (drops: {[r['drops'] for r in reports]})")
        data = [d for d, r in zip(data, reports) if r["pairs"]]
        steps = self.cfg.r2d2_steps if m.family == "r2d2" else self.cfg.silk_steps
        tc = TrainConfig(extractor=m.family, init=str(self.weights) if m.family == "r2d2" else None, steps=steps,
                         batch=self.cfg.batch, crop=self.cfg.crop, lr=self.cfg.lr, seed=seed,
                         checkpoint_every=max(steps, 1), val_every=max(steps, 1))
        res = self._timed("train_s", train, tc, data, out, overwrite=True)
        atomic_write_text(out / "done.json", json.dumps({"step": res["step"], "initial_val": res["initial_val"],
                                                         "final_val": res["final_val"],
                                                         "counters": res["counters"]}, default=float))
        return out / "latest.pt"

    def evaluate(self, method: str, seed: int) -> dict:
        m = METHODS[method]
        weights = self.weights if m.source is None else self.checkpoint(method, seed)
        extractor = "r2d2" if m.family == "r2d2" else "silk"
        poses = "truth" if self.bench_poses == "truth" else str(self.map_dir(self.test_place) / "joint")
        out = self.run_dir / "bench" / method / f"seed{seed}"
        ex = None
        if m.source is None:  # the same weights for every seed: extract the test images once
            from icdc_ros.features.registry import CachedExtractor, make_extractor

            if self._default_ex is None:
                self._default_ex = CachedExtractor(make_extractor(extractor, weights, self.cfg.max_keypoints,
                                                                  self.cfg.r2d2_options))
            ex = self._default_ex
        return self._timed("benchmark_s", evaluate_method, method, extractor, weights, self.places[self.test_place],
                           poses, out, seed, self.cfg.max_keypoints, self.cfg.r2d2_options, ex=ex)

    def run(self) -> dict:
        """Every method × seed; the report is rewritten after each method (pending ones are listed), so an
        interrupted run still has a valid report of what finished, and ``--resume`` completes it."""
        t0 = time.time()
        done: dict[str, dict] = {}
        order = sorted(self.methods, key=lambda m: METHODS[m].source == "icdc")  # NeRF-depth methods last
        report = {}
        for method in order:
            runs = []
            for seed in range(self.cfg.seeds):
                logger.info("experiment: %s seed %d", method, seed)
                runs.append(self.evaluate(method, seed))
            done[method] = {"note": METHODS[method].note, "family": METHODS[method].family,
                            "source": METHODS[method].source, "seeds": runs, **mean_spread(runs)}
            report = self.report(done, [m for m in order if m not in done], t0)
        return report

    def report(self, done: dict[str, dict], pending: list[str], t0: float) -> dict:
        per_method = {m: dict(done[m]) for m in METHODS if m in done}  # the paper's order
        assign_gap_reductions(per_method)
        for method in pending:
            per_method[method] = {"unavailable": "pending: not run yet (the run was interrupted; --resume finishes it)"}
        for method, why in self.unavailable.items():
            per_method.setdefault(method, {"unavailable": why})
        report = {
            "command": "icdc experiment", "started_utc": self.started_utc,
            "invocation_utc": datetime.fromtimestamp(t0, timezone.utc).isoformat(timespec="seconds"),
            "machine": f"{cpu_model()}, torch {_torch_version()}", "config": asdict(self.cfg) | {"methods": list(self.cfg.methods)},
            "places": {p: [str(b) for b in bs] for p, bs in self.places.items()}, "train_places": self.train_places,
            "test_place": self.test_place, "bench_poses": self.bench_poses, "r2d2_weights": str(self.weights),
            "complete": not pending, "methods": per_method,
            "timings_s": {k: round(v, 1) for k, v in self.timings.items()}, "datasets": self._dataset_reports(),
        }
        report["elapsed_s"] = round(time.time() - t0, 1)  # this invocation; timings_s: every stage, all invocations
        report["stages_s"] = round(sum(self.timings.values()), 1)
        self.figures(per_method)
        write_report(self.run_dir, report)
        return report

    def _dataset_reports(self) -> dict:
        out = {}
        for f in sorted((self.run_dir / "data").glob("*/*/report.json")):
            r = json.loads(f.read_text())
            out[f"{f.parent.parent.name}/{f.parent.name}"] = {k: r.get(k) for k in ("pairs", "intra", "cross", "drops")}
        return out

    def figures(self, per_method: dict) -> None:
        plot_methods_cdf({m: self.run_dir / "bench" / m / "seed0" / "relative" / "results.json"
                          for m in per_method if "unavailable" not in per_method[m]}, self.run_dir / "cdf.png",
                         f"relative pose on {self.test_place} (seed 0)")
        d = self.run_dir / "data" / "icdc"
        if d.is_dir():
            plot_dataset_pair(sorted(d.iterdir())[0], self.run_dir / "correspondences.png")


def _torch_version() -> str:
    import torch

    return torch.__version__


# --- figures and report -------------------------------------------------------------------------------


def plot_dataset_pair(data_dir: Path, path: Path) -> Path | None:
    """The cross-domain pair with the most correspondences of a dataset, drawn by ``correspondence.plots``."""
    from icdc_ros.correspondence.plots import plot_pair
    from icdc_ros.features.dataset import CorrespondenceDataset, matches_to_aflow

    ds = CorrespondenceDataset([data_dir], require=False)
    cross = [i for i, (_, e) in enumerate(ds.entries) if not e["intra"]]
    if not cross:
        return None
    best = max(cross, key=lambda i: ds.entries[i][1]["count"])
    s = ds.load(best)
    if s is None:
        return None
    h, w = s.image_i.shape[:2]
    e = ds.entries[best][1]
    return plot_pair(path, s.image_i, s.image_j, s.matches, np.zeros(len(s.matches), np.float32),
                     matches_to_aflow(s.matches, h, w), f"{e['frame_i']} ↔ {e['frame_j']}")


def _pm(leaf, fmt: str = "{:.1f}") -> str:
    """A number, or a ``{"mean", "std", "n"}`` leaf as mean ± std (mean alone for one run)."""
    if not isinstance(leaf, dict):
        return fmt.format(leaf)
    if leaf["n"] > 1:
        return (fmt + " ± " + fmt).format(leaf["mean"], leaf["std"])
    return fmt.format(leaf["mean"])


def methods_tables(methods: dict[str, dict], heading: str = "##") -> list[str]:
    """Markdown lines of Table II (relative AUC / median, intra vs cross, gap reduction) and Table IV
    (absolute) for per-method summaries, plain numbers or mean-leaf ones (the experiment's and the main job's)."""
    lines = [f"{heading} Relative pose (Table II layout): AUC @ 5 / 10 / 20° in %, median error °", "",
             "| method | intra AUC | intra median | cross AUC | cross median | gap reduction @20° |",
             "|---|---|---|---|---|---|"]
    for m, r in methods.items():
        if "unavailable" in r:
            lines.append(f"| {m} | — | — | — | — | unavailable: {r['unavailable']} |")
            continue
        rel = r["relative"]
        auc = lambda k: " / ".join(_pm(rel[k][f"auc{t}"]) for t in (5, 10, 20))  # noqa: E731
        gr = r.get("gap_reduction_auc20")
        lines.append(f"| {m} | {auc('intra')} | {_pm(rel['intra']['median_deg'])} | {auc('cross')} | "
                     f"{_pm(rel['cross']['median_deg'])} | {'—' if gr is None else f'{gr:.0f} %'}"
                     f"{'' if gr is not None else ' (' + r.get('gap_reduction_reason', '') + ')'} |")
    lines += ["", f"{heading} Absolute pose (Table IV layout): % localized within 0.25 m, 2° / 0.5 m, 5° / 5 m, 10°", "",
              "| method | intra | cross |", "|---|---|---|"]
    for m, r in methods.items():
        if "absolute" in r:
            lines.append(f"| {m} | " + " | ".join(" / ".join(_pm(v) for v in r["absolute"][k].values())
                                                 for k in ("intra", "cross")) + " |")
    return lines


def report_markdown(report: dict) -> str:
    lines = [f"# icdc experiment — train on {', '.join(report['train_places'])}, test on {report['test_place']}", "",
             f"Run {report['started_utc']} on {report['machine']}, {report['stages_s']:.0f} s of stages "
             f"(this invocation {report['elapsed_s']:.0f} s); "
             f"{report['config']['seeds']} seed(s), mean ± std over seeds; benchmark poses: {report['bench_poses']}.", ""]
    lines += methods_tables(report["methods"])
    pairs = next((r["relative"]["cross"]["pairs"]["mean"] for r in report["methods"].values() if "relative" in r), 0)
    lines += ["", f"Cross-domain pairs per run: {pairs:.0f}. Figures: `cdf.png` (cross solid, intra dashed), "
              "`correspondences.png` (an iCDC training pair).", "",
              "## Training data", "", "| dataset | pairs | intra | cross |", "|---|---|---|---|"]
    for k, d in report["datasets"].items():
        lines.append(f"| {k} | {d['pairs']} | {d['intra']} | {d['cross']} |")
    lines += ["", "## Time", "", " · ".join(f"{k} {v:.0f}" for k, v in report["timings_s"].items()), ""]
    return "\n".join(lines)


def write_report(run_dir: Path, report: dict) -> None:
    atomic_write_text(Path(run_dir) / "report.json", json.dumps(report, indent=1, default=float) + "\n")
    atomic_write_text(Path(run_dir) / "report.md", report_markdown(report))


# --- CLI -----------------------------------------------------------------------------------------------

def add_arguments(p: argparse.ArgumentParser) -> None:
    d = ExperimentConfig()
    p.add_argument("--bags", nargs="+", type=Path, required=True, help="bag folders (every bag below them)")
    p.add_argument("--out", type=Path, required=True, help="run directory")
    p.add_argument("--methods", nargs="+", default=list(d.methods), help=f"of {', '.join(METHODS)}")
    p.add_argument("--seeds", type=int, default=d.seeds)
    p.add_argument("--test-place", default=None, help="held-out place (default: the last one)")
    p.add_argument("--r2d2-weights", default=None, help="official r2d2_WASF_N16.pt (default: $ICDC_R2D2_WEIGHTS or "
                                                         "../shared/data/r2d2/)")
    p.add_argument("--nerf", default=None, help="NeRF root ROOT/<place>/<traj>/ (default: <bags>/nerf when present)")
    p.add_argument("--nerf-minutes", type=float, default=d.nerf_minutes)
    p.add_argument("--nerf-config", default="", help="JSON NerfConfig overrides for blocks trained here")
    p.add_argument("--render-scale", type=float, default=d.render_scale)
    p.add_argument("--r2d2-steps", type=int, default=d.r2d2_steps)
    p.add_argument("--silk-steps", type=int, default=d.silk_steps)
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--crop", type=int, default=None)
    p.add_argument("--max-keypoints", type=int, default=d.max_keypoints)
    p.add_argument("--r2d2-options", default=json.dumps(d.r2d2_options), help="JSON R2D2 pyramid options")
    p.add_argument("--bench-poses", default=d.bench_poses, choices=("auto", "truth", "map"))
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out (finished stages are kept)")
    p.add_argument("--overwrite", action="store_true", help="start afresh in an existing --out")


def run(args: argparse.Namespace) -> int:
    import shutil

    from icdc_ros.data.player import find_bags

    bags, errors = find_bags(args.bags)
    if errors or not bags:
        raise InputError("; ".join(errors) or f"no bags in {args.bags}")
    if args.seeds < 1:
        raise InputError("--seeds must be >= 1")
    try:
        r2d2_options = json.loads(args.r2d2_options) if args.r2d2_options else {}
        nerf_config = json.loads(args.nerf_config) if args.nerf_config else {}
    except json.JSONDecodeError as exc:
        raise InputError(f"--r2d2-options / --nerf-config is not JSON: {exc}") from exc
    out = Path(args.out)
    if out.exists() and not args.resume:
        if not args.overwrite:
            raise InputError(f"output {out} exists; pass --resume to continue it or --overwrite to start afresh")
        shutil.rmtree(out)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    cfg = ExperimentConfig(methods=tuple(args.methods), seeds=args.seeds, test_place=args.test_place,
                           r2d2_weights=args.r2d2_weights, nerf_root=args.nerf, nerf_minutes=args.nerf_minutes,
                           nerf_config=nerf_config,
                           render_scale=args.render_scale, r2d2_steps=args.r2d2_steps, silk_steps=args.silk_steps,
                           batch=args.batch, crop=args.crop, max_keypoints=args.max_keypoints,
                           r2d2_options=r2d2_options, bench_poses=args.bench_poses, threads=args.threads)
    root = Path(args.bags[0]) if len(args.bags) == 1 and Path(args.bags[0]).is_dir() else None
    out.mkdir(parents=True, exist_ok=True)
    report = Experiment(bags, out, cfg, root).run()
    logger.info("experiment → %s/report.md (%.0f s)", out, report["elapsed_s"])
    return 0


__all__ = ["METHODS", "ExperimentConfig", "Experiment", "evaluate_method", "gap_reduction", "assign_gap_reductions",
           "methods_tables", "mean_spread", "run",
           "add_arguments"]
