"""NeRF directory layout (docs/design.md §5) and its files.

``NERF_DIR/<traj>/blocks.json``: the trajectory's partition (blocks, frame identities, designated block
per frame, held-out frames, provenance). ``NERF_DIR/<traj>/block_<k>.json``: one block's manifest
(bounds, scene transform, training/designated/held-out frames, keypoint depth error, status
trained|abandoned + reason, provenance, config). ``NERF_DIR/<traj>/block_<k>.pt``: its weights, a dict of
tensors only (fp16 field parameters, packed occupancy bits), read with ``icdc_ros.utils.load_weights_only``.
``block_<k>.ckpt.pt``: the resumable training checkpoint (removed when the block is done).
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
from pathlib import Path
from typing import Iterator

import torch

from icdc_ros.nerf.config import NerfConfig
from icdc_ros.utils import InputError, atomic_write_bytes, atomic_write_text

FORMAT = "icdc_ros.nerf/1"


def traj_dir(nerf_dir: Path, traj: str) -> Path:
    return Path(nerf_dir) / traj


def write_json(path: Path, obj: dict) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1) + "\n")


def read_json(path: Path, what: str) -> dict:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} {path} does not exist")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{what} {path} is not valid JSON: {exc}") from exc


@contextlib.contextmanager
def reading(path: Path, what: str) -> Iterator[None]:
    """Turn a missing entry or a wrong-typed value met while using the content of ``path`` (a
    manifest, a partition, a weights dict) into one InputError naming the file."""
    try:
        yield
    except InputError:
        raise
    except KeyError as exc:
        raise InputError(f"{what} {path} has no entry {exc} (damaged, or written by another version)") from exc
    except (TypeError, ValueError, AttributeError, IndexError) as exc:
        raise InputError(f"{what} {path} is malformed: {exc}") from exc


def save_tensors(path: Path, obj: dict) -> str:
    """torch.save a dict of tensors / plain values atomically; returns the file's sha256."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    data = buf.getvalue()
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_partition(nerf_dir: Path, traj: str) -> dict:
    path = traj_dir(nerf_dir, traj) / "blocks.json"
    part = read_json(path, f"NeRF partition of {traj}")
    if not isinstance(part, dict):
        raise InputError(f"NeRF partition of {traj} {path} is not a JSON object")
    return part


def config_of(manifest: dict) -> NerfConfig:
    return NerfConfig.from_dict(manifest["config"])


def check_block_manifest(man: dict, path: Path) -> None:
    if man.get("format") != FORMAT:
        raise InputError(f"{path}: not an {FORMAT} block manifest (format {man.get('format')!r})")
    cfg = config_of(man)
    if man.get("field_hash") != cfg.field_hash():
        raise InputError(f"{path}: field hash {man.get('field_hash')} does not match its config "
                         f"({cfg.field_hash()}); the block comes from an incompatible version")
