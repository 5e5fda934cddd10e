"""The experiment's stages (maps, NeRF blocks, depth, datasets, training, benchmarks), each cached under the
run directory, and the run over every method × seed."""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict
from datetime import datetime, timezone
from pathlib import Path

from icdc_ros.data import bagio
from icdc_ros.experiment.config import METHODS, UNAVAILABLE, ExperimentConfig
from icdc_ros.experiment.plots import plot_dataset_pair, plot_run_cdf
from icdc_ros.experiment.report import (assign_gap_reductions, mean_spread, summarize_absolute, summarize_relative,
                                        write_report)
from icdc_ros.utils import OUTPUT_MARKER, InputError, atomic_path, atomic_write_text, cpu_model, logger


BENCHMARKS = ("relative", "absolute", "absolute_global")  # each run's benchmarks, bench/<method>/seed<k>/<kind>/


def finished_seeds(run_dir: Path, method: str, seeds: int) -> list[int]:
    """The seeds of ``method`` in ``run_dir`` whose benchmarks are all written (their report needs no work)."""
    return [s for s in range(seeds)
            if all((Path(run_dir) / "bench" / method / f"seed{s}" / k / "results.json").is_file() for k in BENCHMARKS)]


def places_of(bags: list[Path]) -> dict[str, list[Path]]:
    """Place → its trajectory bags (the bag's domain label ``place``, else its parent folder's name)."""
    out: dict[str, list[Path]] = {}
    for b in bags:
        place = str(bagio.domain_labels(b).get("place") or Path(b).parent.name)
        out.setdefault(place, []).append(Path(b))
    return dict(sorted(out.items()))


def has_truth(bag: Path) -> bool:
    """Whether the bag carries ``ground_truth/pose`` (then the benchmarks can use the true poses)."""
    reader = bagio.open_bag(bag)
    try:
        return bagio.topic(bagio.bag_trajectory(bag), "ground_truth/pose") in reader.topics
    finally:
        reader.close()


def evaluate_method(name: str, extractor: str, weights: str | Path | None, test_bags: list[Path], poses: str,
                    out: Path, seed: int, max_keypoints: int = 1024, extractor_options: dict | None = None,
                    resume: bool = True, ex=None, keypoint_rule: str = "top-k", max_frames: int = 0) -> dict:
    """Relative + absolute benchmarks of one network on the test place → ``out/{relative,absolute,
    absolute_global}/`` and the per-method summary of report.json. Absolute pose runs twice on the same
    reference maps: ``absolute`` retrieves by the query's true pose (an oracle), ``absolute_global`` by the
    global descriptor (the headline, as the paper's NetVLAD). Every network keeps ``max_keypoints`` under
    ``keypoint_rule`` (``features.registry.KEYPOINT_RULES``). Features are extracted once for all three;
    pass a ``CachedExtractor`` as ``ex`` to share them across seeds of the same weights (it must have been
    built with ``benchmark_options(extractor, options, keypoint_rule)``). ``max_frames`` > 0: only each test
    trajectory's first that many frames (the main job's budget; the experiment benchmarks every frame)."""
    from icdc_ros.benchmark import absolute, relative
    from icdc_ros.features.registry import CachedExtractor, make_extractor

    out = Path(out)
    opts = benchmark_options(extractor, extractor_options, keypoint_rule)
    results, maps = {}, {}
    for kind in BENCHMARKS:
        f = out / kind / "results.json"
        if not (resume and f.is_file()):
            if ex is None:
                ex = CachedExtractor(make_extractor(extractor, weights, max_keypoints, opts))
            t0 = time.time()
            w = str(weights) if weights else None
            if kind == "relative":
                relative.main(test_bags, poses, out / kind, extractor, w, max_keypoints, seed=seed, overwrite=True,
                              extractor_options=opts, ex=ex, max_frames=max_frames)
            else:
                absolute.main(test_bags, poses, out / kind, extractor, w, max_keypoints=max_keypoints, overwrite=True,
                              retrieval="truth" if kind == "absolute" else "global", extractor_options=opts, ex=ex,
                              cfg=_pose_config(seed), reference_maps=maps, max_frames=max_frames)
            logger.info("%s seed %d: %s benchmark in %.0f s", name, seed, kind, time.time() - t0)
        results[kind] = json.loads(f.read_text())
    return {"relative": summarize_relative(results["relative"]), "absolute": summarize_absolute(results["absolute"]),
            "absolute_global": summarize_absolute(results["absolute_global"]), "keypoint_rule": keypoint_rule,
            "max_keypoints": max_keypoints, **({"max_frames": max_frames} if max_frames else {})}


def training_of(checkpoint: Path) -> dict:
    """A trained checkpoint's ``training`` entry of the report: {steps, batch, crop, lr, pairs_seen, sampler}
    from the checkpoint's own config, step and world size (the experiment's runs and the main job's online
    trainer alike; pairs_seen = steps × batch per rank × ranks)."""
    from icdc_ros.utils import load_weights_only

    ck = load_weights_only(checkpoint, "training checkpoint")
    cfg, step = ck.get("config", {}), int(ck["step"])
    batch = int(cfg.get("batch") or 0)
    return {"steps": step, "batch": batch, "crop": cfg.get("crop"), "lr": cfg.get("lr"),
            "pairs_seen": step * batch * int(ck.get("world", 1)),
            "sampler": cfg.get("sampler") if ck.get("extractor") == "r2d2" else ck.get("extractor")}


def benchmark_options(extractor: str, options: dict | None, keypoint_rule: str) -> dict:
    """The extractor options every benchmark of the experiment and the main job uses: ``options`` (R2D2's
    pyramid only; other families take none) under ``keypoint_rule``."""
    from icdc_ros.features.registry import keypoint_rule_options

    return keypoint_rule_options(extractor, options if extractor == "r2d2" else {}, keypoint_rule)


def _pose_config(seed: int):
    from icdc_ros.localization.pose import PoseConfig

    return PoseConfig(seed=seed)


class Experiment:
    """One run of the experiment in ``run_dir``: the split, the methods that can run, and each stage's
    cached output (a stage whose output exists is skipped, so ``--resume`` continues a run)."""

    def __init__(self, bags: list[Path], run_dir: Path, cfg: ExperimentConfig, bags_root: Path | None = None):
        from icdc_ros.features.weights import resolve_r2d2_weights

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
        self.unavailable = dict(UNAVAILABLE)
        self.weights: Path | None = None
        if any(METHODS[m].family == "r2d2" for m in cfg.methods):
            try:  # first: a fresh machine downloads them into the user cache (features/weights.py)
                self.weights = resolve_r2d2_weights(cfg.r2d2_weights)
            except InputError as exc:
                for m in cfg.methods:
                    if METHODS[m].family == "r2d2":
                        self.unavailable[m] = f"the official R2D2 weights are unavailable: {exc}"
        self.methods = [m for m in cfg.methods if m not in self.unavailable]
        root = Path(cfg.nerf_root) if cfg.nerf_root else (Path(bags_root) / "nerf" if bags_root else None)
        self.nerf_root = root
        test_bags = self.places[self.test_place]
        poses = cfg.bench_poses
        if poses == "auto":
            poses = "truth" if all(has_truth(b) for b in test_bags) else "map"
        self.bench_poses = poses
        self._default_ex = None
        run_file = self.run_dir / "run.json"  # when the run began and under which protocol (kept by --resume)
        protocol = self.protocol()
        if not run_file.is_file():
            atomic_write_text(run_file, json.dumps({"started_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                                                    "protocol": protocol}))
        run = json.loads(run_file.read_text())
        if run.get("protocol") != protocol:  # every stage's cache is its file: never mix two protocols in one report
            theirs = run.get("protocol") or {}
            diff = "; ".join(f"{k}: {theirs.get(k)!r} there, {v!r} now" for k, v in protocol.items() if theirs.get(k) != v)
            raise InputError(f"{self.run_dir} was made under another protocol ({diff}): resume it with the same "
                             "settings, or start afresh with --overwrite")
        self.started_utc = run["started_utc"]
        self.timings: dict[str, float] = self.load_timings()

    PROTOCOL_VERSION = 2  # raised when a stage's output changes meaning (2: keypoint rule, map poses, r2d2 sampler)

    def protocol(self) -> dict:
        """The settings every cached stage output depends on (``run.json``; ``--resume`` must match them)."""
        c = self.cfg
        return {"version": self.PROTOCOL_VERSION, "keypoint_rule": c.keypoint_rule, "max_keypoints": c.max_keypoints,
                "r2d2_options": dict(c.r2d2_options), "poses": c.poses, "sampler": c.sampler, "lr": c.lr,
                "r2d2_steps": c.r2d2_steps, "silk_steps": c.silk_steps, "batch": c.batch, "crop": c.crop,
                "render_scale": c.render_scale, "bench_poses": c.bench_poses}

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
        out = self.run_dir / "depth"
        for place in self.train_places:
            nd = self.nerf_dir(place)
            for b in self.places[place]:
                traj = bagio.bag_trajectory(b)
                # atomic_path's marker: the trajectory was renamed into place whole (render_bag writes
                # frame by frame, cam0/intrinsics.json after the first: no sign of a finished render)
                if not (out / traj / OUTPUT_MARKER).is_file():
                    self._timed("render_s", _render_whole, nd, b, out / traj, self.cfg.render_scale,
                                self.frame_poses(place))
        return out

    def frame_poses(self, place: str) -> Path | None:
        """The poses depth is rendered at and correspondences reprojected with: the refined map's (the paper's
        and the main job's) unless ``cfg.poses`` is ``bag`` (the bags' GNSS + VIO poses)."""
        if self.cfg.poses not in ("map", "bag"):
            raise InputError(f"poses must be map or bag, not {self.cfg.poses!r}")
        return self.map_dir(place) / "joint" / "poses.txt" if self.cfg.poses == "map" else None

    def dataset(self, source: str, place: str) -> Path:
        from icdc_ros.correspondence.generate import generate_dataset

        out = self.run_dir / "data" / source / place
        if (out / "report.json").is_file():
            return out
        spec = {"homography": lambda: "homography", "oracle": lambda: "truth",
                "sparse": lambda: f"sparse:{self.map_dir(place)}", "icdc": lambda: f"depth:{self.depth_dir()}"}[source]()
        # the map's poses where the source's depth came from the map (sparse) or was rendered at them (icdc); the
        # oracle keeps the true poses its true depth belongs to, homography needs none
        poses = self.frame_poses(place) if source in ("sparse", "icdc") else None
        self._timed("correspondences_s", generate_dataset, self.places[place], spec, out, overwrite=True, poses=poses)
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
                         batch=self.cfg.batch, crop=self.cfg.crop, lr=self.cfg.lr, seed=seed, sampler=self.cfg.sampler,
                         checkpoint_every=max(steps, 1), val_every=max(steps, 1))
        res = self._timed("train_s", train, tc, data, out, overwrite=True)
        atomic_write_text(out / "done.json", json.dumps({"step": res["step"], "initial_val": res["initial_val"],
                                                         "final_val": res["final_val"],
                                                         "training": training_of(out / "latest.pt"),
                                                         "counters": res["counters"]}, default=float))
        return out / "latest.pt"

    def evaluate(self, method: str, seed: int) -> dict:
        m = METHODS[method]
        weights = self.weights if m.source is None else self.checkpoint(method, seed)
        extractor = "r2d2" if m.family == "r2d2" else "silk"
        poses = "truth" if self.bench_poses == "truth" else str(self.map_dir(self.test_place) / "joint")
        out = self.run_dir / "bench" / method / f"seed{seed}"
        ex = None
        cached = all((out / kind / "results.json").is_file() for kind in BENCHMARKS)
        if m.source is None and not cached:  # the same weights for every seed: extract the test images once
            from icdc_ros.features.registry import CachedExtractor, make_extractor

            if self._default_ex is None:
                self._default_ex = CachedExtractor(make_extractor(
                    extractor, weights, self.cfg.max_keypoints,
                    benchmark_options(extractor, self.cfg.r2d2_options, self.cfg.keypoint_rule)))
            ex = self._default_ex
        args = (method, extractor, weights, self.places[self.test_place], poses, out, seed, self.cfg.max_keypoints,
                self.cfg.r2d2_options)
        kw = dict(ex=ex, keypoint_rule=self.cfg.keypoint_rule)
        if cached:
            return evaluate_method(*args, **kw)   # cached: reading results is not benchmark time (--report-only)
        return self._timed("benchmark_s", evaluate_method, *args, **kw)

    def shared_stages(self, split: list[str] = ()) -> None:
        """The stages several runs use, run once before ``--jobs`` workers split the rest: the refined maps (the
        sparse source's points, the poses iCDC renders at, the benchmark's poses without truth), and the
        training set (with the depth it is made from) of each method in ``split``, whose seeds several workers
        run."""
        if {METHODS[m].source for m in self.methods} & {"sparse", "icdc"}:
            for place in self.train_places:
                self.map_dir(place)
        if self.bench_poses != "truth":
            self.map_dir(self.test_place)
        for source in dict.fromkeys(METHODS[m].source for m in split if METHODS[m].source is not None):
            for place in self.train_places:
                self.dataset(source, place)

    def run(self, only_finished: bool = False, t0: float | None = None, share: dict[str, set[int]] | None = None) -> dict:
        """Every method × seed; the report is rewritten after each method (pending ones are listed), so an
        interrupted run still has a valid report of what finished, and ``--resume`` completes it. With
        ``only_finished`` (the ``--jobs`` parent assembling its workers' stages, ``--report-only``) nothing is
        computed: a method is reported over its finished seeds (``seeds_done`` says how many of how many when
        not all) and listed as pending when none has finished. ``share`` ({method: seeds}, a ``--jobs``
        worker's share): only those are computed; the report takes the other seeds that are already finished.
        ``t0``: when this invocation began (its ``elapsed_s``; default now)."""
        t0 = time.time() if t0 is None else t0
        done: dict[str, dict] = {}
        order = sorted(self.methods, key=lambda m: METHODS[m].source == "icdc")  # NeRF-depth methods last
        report = {}
        partial: dict[str, str] = {}
        for method in order:
            if only_finished:
                seeds = finished_seeds(self.run_dir, method, self.cfg.seeds)
            elif share is not None:
                seeds = sorted(set(share.get(method, ())) | set(finished_seeds(self.run_dir, method, self.cfg.seeds)))
            else:
                seeds = list(range(self.cfg.seeds))
            if not seeds:
                continue
            runs = []
            for seed in seeds:
                logger.info("experiment: %s seed %d", method, seed)
                runs.append(self.evaluate(method, seed))
            done[method] = {"note": METHODS[method].note, "family": METHODS[method].family,
                            "source": METHODS[method].source, "seeds": runs, **mean_spread(runs)}
            if len(seeds) < self.cfg.seeds:
                done[method]["seeds_done"] = partial[method] = f"{len(seeds)} of {self.cfg.seeds} seeds ({', '.join(map(str, seeds))})"
            trained = self.run_dir / "train" / method / "seed0" / "done.json"
            if METHODS[method].source is not None and trained.is_file():
                done[method]["training"] = json.loads(trained.read_text()).get("training")
            report = self.report(done, [m for m in order if m not in done], t0, partial)
        if not done:  # nothing ran (e.g. no weights, or no seed finished yet): the report still says why
            report = self.report(done, list(order), t0, partial)
        return report

    def report(self, done: dict[str, dict], pending: list[str], t0: float, partial: dict | None = None) -> dict:
        per_method = {m: dict(done[m]) for m in METHODS if m in done}  # the paper's order
        assign_gap_reductions(per_method)
        for method in pending:
            per_method[method] = {"unavailable": "pending: not run yet (the run was interrupted; --resume finishes it)"}
        for method, why in self.unavailable.items():
            per_method.setdefault(method, {"unavailable": why})
        self.timings = self.load_timings()   # every process's stage times so far (--jobs workers, earlier runs)
        report = {
            "command": "icdc experiment", "started_utc": self.started_utc,
            "invocation_utc": datetime.fromtimestamp(t0, timezone.utc).isoformat(timespec="seconds"),
            "machine": f"{cpu_model()}, torch {_torch_version()}", "config": asdict(self.cfg) | {"methods": list(self.cfg.methods)},
            "places": {p: [str(b) for b in bs] for p, bs in self.places.items()}, "train_places": self.train_places,
            "test_place": self.test_place, "bench_poses": self.bench_poses, "r2d2_weights": str(self.weights),
            "complete": not pending and not partial, "partial": dict(partial or {}), "pending": list(pending),
            "methods": per_method,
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
            if f.parent.name.startswith(".") or f.parent.parent.name.startswith("."):
                continue  # a dataset still (or never again) being written: its temporary sibling
            r = json.loads(f.read_text())
            out[f"{f.parent.parent.name}/{f.parent.name}"] = {k: r.get(k) for k in ("pairs", "intra", "cross", "drops")}
        return out

    def figures(self, per_method: dict) -> None:
        plot_run_cdf(self.run_dir, [m for m in per_method if "unavailable" not in per_method[m]],
                     f"relative pose on {self.test_place} (seed 0)")
        d = self.run_dir / "data" / "icdc"
        # not a dataset's temporary sibling (hidden: one being written, or a killed writer's)
        datasets = sorted(p for p in d.iterdir() if not p.name.startswith(".")) if d.is_dir() else []
        if datasets:
            plot_dataset_pair(datasets[0], self.run_dir / "correspondences.png")


def _render_whole(nerf_dir: Path, bag: Path, out: Path, scale: float, poses: Path | None = None) -> dict:
    """Every frame's depth of ``bag`` rendered into a temporary sibling of ``out`` (DIR/<traj>), renamed
    onto ``out`` when the last frame is written: a killed render leaves only a dead writer's temporary."""
    from icdc_ros.nerf.render import render_bag

    with atomic_path(out, "render-depth") as tmp:
        tmp.mkdir()
        res = render_bag(nerf_dir, bag, tmp, "all", scale, overwrite=True, poses=poses)  # → tmp/<traj>/<cam>/...
        for p in (tmp / out.name).iterdir():
            p.rename(tmp / p.name)
        (tmp / out.name).rmdir()
    return res


def _torch_version() -> str:
    import torch

    return torch.__version__
