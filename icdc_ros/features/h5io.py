"""hloc-layout feature and match files (docs/design.md §5), read and written in one place.

``features.h5``: one group per image name (a ``/`` in a name nests groups, as in hloc) holding
``keypoints`` (N×2 float32, x = column, y = row, pixel centres at integers), ``descriptors``
(D×N), ``scores`` (N), ``image_size`` (W, H) and any extra per-keypoint arrays (R2D2: ``scales``).
``matches.h5``: one group per pair, named like hloc's ``names_to_pair`` (``name0/name1`` with each
name's ``/`` replaced by ``-``), holding ``matches0`` (N0, −1 = unmatched) and ``matching_scores0``.
Readers also accept the reversed pair and hloc's older ``name0_name1`` naming.
"""
from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from icdc_ros.utils import InputError


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def write_features(path: Path | h5py.File, name: str, feats: dict[str, np.ndarray]) -> None:
    """Write (or replace) image ``name``'s features into an open h5 file or a path (appended)."""
    if not isinstance(path, h5py.File):
        with h5py.File(path, "a") as f:
            return write_features(f, name, feats)
    if name in path:
        del path[name]
    grp = path.create_group(name)
    for key, value in feats.items():
        value = np.asarray(value)
        if key == "keypoints":
            value = value.astype(np.float32)
        grp.create_dataset(key, data=value)


def open_h5(path: Path, what: str = "features file") -> h5py.File:
    """An h5 file opened for reading; a missing or unreadable (truncated, not HDF5) file raises
    InputError naming it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} {path} does not exist")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"cannot read {what} {path}: not a readable HDF5 file ({exc})") from exc


def _read(path: Path, grp: h5py.Group, key: str) -> np.ndarray:
    try:
        return grp[key][()]
    except OSError as exc:  # a damaged dataset in an h5 file that opened
        raise InputError(f"cannot read {grp.name}/{key} of {path}: {exc}") from exc


def read_features(path: Path, name: str, keys: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """The arrays of image ``name``: all of its group, or exactly ``keys`` (a missing one raises
    InputError naming file, image and key)."""
    with open_h5(path) as f:
        if name not in f or not isinstance(f[name], h5py.Group):
            raise InputError(f"{path} holds no features for image {name!r}")
        grp = f[name]
        if keys is not None:
            missing = [k for k in keys if not isinstance(grp.get(k), h5py.Dataset)]
            if missing:
                raise InputError(f"{path}: the features of image {name!r} have no {', '.join(missing)}")
        return {k: _read(path, grp, k) for k in (keys or grp.keys()) if isinstance(grp.get(k), h5py.Dataset)}


def list_names(path: Path) -> list[str]:
    """Image names in a features file (groups that hold ``keypoints``)."""
    names: list[str] = []
    with open_h5(path) as f:
        f.visititems(lambda n, obj: names.append(n) if isinstance(obj, h5py.Group) and "keypoints" in obj else None)
    return names


def write_matches(path: Path | h5py.File, name0: str, name1: str, matches0: np.ndarray, scores0: np.ndarray) -> None:
    if not isinstance(path, h5py.File):
        with h5py.File(path, "a") as f:
            return write_matches(f, name0, name1, matches0, scores0)
    pair = names_to_pair(name0, name1)
    if pair in path:
        del path[pair]
    grp = path.create_group(pair)
    grp.create_dataset("matches0", data=np.asarray(matches0, dtype=np.int32))
    grp.create_dataset("matching_scores0", data=np.asarray(scores0, dtype=np.float32))


def _find_pair(f: h5py.File, name0: str, name1: str) -> tuple[str, bool]:
    for sep in ("/", "_"):
        for a, b, rev in ((name0, name1, False), (name1, name0, True)):
            pair = names_to_pair(a, b, sep)
            if pair in f and "matches0" in f[pair]:
                return pair, rev
    raise InputError(f"no matches for pair ({name0}, {name1}) in {f.filename}")


def read_matches(path: Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """Matched index pairs (M×2, into name0's and name1's keypoints) and their scores (M)."""
    with open_h5(path, "matches file") as f:
        pair, reverse = _find_pair(f, name0, name1)
        if "matching_scores0" not in f[pair]:
            raise InputError(f"{path}: pair {pair!r} has no matching_scores0")
        m0, s0 = _read(path, f[pair], "matches0"), _read(path, f[pair], "matching_scores0")
    idx = np.where(m0 != -1)[0]
    matches = np.stack([idx, m0[idx]], -1).astype(np.int64)
    if reverse:
        matches = matches[:, ::-1].copy()
    return matches, s0[idx]
