"""Reading correspondence datasets (docs/design.md §5) for extractor training, offline and online.

``CorrespondenceDataset`` follows one or more ``DATA_DIR/manifest.jsonl`` files (only complete lines
are read; ``refresh()`` picks up lines appended since), loads a pair's ``pairs/<id>.npz`` and both
frames' ``frames/<identity>.npz`` on demand (frames are cached, bounded), and counts what it skips:
unreadable manifest lines, pairs whose file is missing or broken, empty pairs. The held-out split is
a deterministic function of the pair id, so it is the same offline, online and on every DDP rank.

Correspondences are sparse ``x_i y_i x_j y_j`` rows (docs/design.md §3 pixels); ``aflow_to_matches`` /
``matches_to_aflow`` convert from / to R2D2's dense absolute flow (H×W×2, NaN holes).
"""
from __future__ import annotations

import hashlib
import json
import zipfile
from collections import Counter, OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from icdc_ros.correspondence.dataset import MANIFEST
from icdc_ros.utils import InputError, logger


@dataclass
class PairSample:
    """One training pair: both images (uint8, H×W or H×W×3), matches N×4 float32, domain flag."""

    pair_id: str
    frame_i: str
    frame_j: str
    image_i: np.ndarray
    image_j: np.ndarray
    matches: np.ndarray
    intra: bool
    source: str


def aflow_to_matches(aflow: np.ndarray, step: int = 1) -> np.ndarray:
    """Absolute flow H×W×2 (NaN = no correspondence) → N×4 ``x_i y_i x_j y_j`` on every ``step``-th pixel."""
    aflow = np.asarray(aflow, np.float32)[::step, ::step]
    ys, xs = np.mgrid[0:aflow.shape[0], 0:aflow.shape[1]]
    ok = np.isfinite(aflow).all(-1)
    return np.stack([xs[ok] * step, ys[ok] * step, aflow[ok][:, 0], aflow[ok][:, 1]], -1).astype(np.float32)


def matches_to_aflow(matches: np.ndarray, height: int, width: int) -> np.ndarray:
    """N×4 matches → H×W×2 absolute flow at the nearest source pixels (NaN elsewhere; last match wins)."""
    aflow = np.full((height, width, 2), np.nan, np.float32)
    m = np.asarray(matches, np.float32).reshape(-1, 4)
    xi, yi = np.rint(m[:, 0]).astype(int), np.rint(m[:, 1]).astype(int)
    ok = (xi >= 0) & (xi < width) & (yi >= 0) & (yi < height)
    aflow[yi[ok], xi[ok]] = m[ok, 2:4]
    return aflow


def is_held_out(pair_id: str, fraction: float) -> bool:
    """Deterministic split: the pair is held out iff a hash of its id falls below ``fraction``."""
    h = int.from_bytes(hashlib.sha1(pair_id.encode()).digest()[:4], "little") / 2 ** 32
    return h < fraction


class CorrespondenceDataset:
    """The pairs listed by the manifests of ``data_dirs`` (see module docstring)."""

    def __init__(self, data_dirs: list[str | Path], frame_cache: int = 128, require: bool = True):
        self.data_dirs = [Path(d) for d in data_dirs]
        for d in self.data_dirs:
            if require and not (d / MANIFEST).is_file():
                raise InputError(f"correspondence dataset {d}: no {MANIFEST} (docs/design.md §5 layout expected)")
        self.entries: list[tuple[Path, dict]] = []
        self.skipped: Counter = Counter()
        self._offsets = {d: 0 for d in self.data_dirs}
        self._seen: set[tuple[Path, str]] = set()
        self._frames: OrderedDict[Path, np.ndarray] = OrderedDict()
        self._frame_cache = frame_cache
        self.refresh()

    def add_dir(self, data_dir: str | Path) -> None:
        d = Path(data_dir)
        if d not in self._offsets:
            self.data_dirs.append(d)
            self._offsets[d] = 0

    def refresh(self) -> list[int]:
        """Read manifest lines appended since the last call; returns the indices of the new entries."""
        new = []
        for d in self.data_dirs:
            path = d / MANIFEST
            if not path.is_file():
                continue
            with open(path, "rb") as f:
                f.seek(self._offsets[d])
                chunk = f.read()
            end = chunk.rfind(b"\n") + 1  # only complete lines; a line being appended waits
            self._offsets[d] += end
            for lineno, line in enumerate(chunk[:end].splitlines()):
                if not line.strip():
                    continue
                try:
                    entry = json.loads(line)
                    entry.setdefault("path", f"pairs/{entry['pair_id']}.npz")
                    entry.setdefault("pair_id", Path(entry["path"]).stem)
                except (json.JSONDecodeError, KeyError, TypeError):
                    self.skipped["bad_manifest_line"] += 1
                    logger.warning("%s: unreadable manifest line skipped: %.80r", path, line)
                    continue
                if (d, entry["pair_id"]) in self._seen:
                    continue
                self._seen.add((d, entry["pair_id"]))
                self.entries.append((d, entry))
                new.append(len(self.entries) - 1)
        return new

    def __len__(self) -> int:
        return len(self.entries)

    def split(self, held_out_fraction: float) -> tuple[list[int], list[int]]:
        """(training indices, held-out indices), by ``is_held_out`` on the pair ids."""
        val = [i for i, (_, e) in enumerate(self.entries) if is_held_out(e["pair_id"], held_out_fraction)]
        vs = set(val)
        return [i for i in range(len(self.entries)) if i not in vs], val

    def _image(self, data_dir: Path, frame: str) -> np.ndarray:
        path = data_dir / "frames" / f"{frame}.npz"
        if path in self._frames:
            self._frames.move_to_end(path)
            return self._frames[path]
        with np.load(path) as z:
            image = np.asarray(z["image"])
        if image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise ValueError(f"{path}: image must be uint8 H×W or H×W×3, got {image.dtype} {image.shape}")
        self._frames[path] = image
        if len(self._frames) > self._frame_cache:
            self._frames.popitem(last=False)
        return image

    def load(self, index: int) -> PairSample | None:
        """The pair at ``index``; None (and counted in ``skipped``) if its files are missing or broken."""
        d, entry = self.entries[index]
        path = d / entry["path"]
        try:
            with np.load(path) as z:
                fi, fj = str(z["frame_i"]), str(z["frame_j"])
                matches = np.asarray(z["matches"], np.float32).reshape(-1, 4)
                intra, source = bool(z["intra"]), str(z["source"])
            image_i, image_j = self._image(d, fi), self._image(d, fj)
        except FileNotFoundError as exc:
            self.skipped["missing_file"] += 1
            logger.warning("pair %s skipped: %s", entry["pair_id"], exc)
            return None
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
            self.skipped["broken_file"] += 1
            logger.warning("pair %s skipped: %s", entry["pair_id"], exc)
            return None
        matches = matches[np.isfinite(matches).all(1)]
        if not len(matches):
            self.skipped["empty_pair"] += 1
            return None
        return PairSample(entry["pair_id"], fi, fj, image_i, image_j, matches, intra, source)


def identity_matches(height: int, width: int, step: int = 4) -> np.ndarray:
    """N×4 matches of an image with itself on a ``step`` grid: a homography-source pair (the random
    warp of the augmentation is then the whole supervision)."""
    ys, xs = np.mgrid[0:height:step, 0:width:step]
    xy = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float32)
    return np.concatenate([xy, xy], 1)
