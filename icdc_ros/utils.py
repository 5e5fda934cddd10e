"""Small shared helpers: the one logger, atomic writes, output-directory policy, report paths, weights-only
loading."""
from __future__ import annotations

import contextlib
import glob
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

logger = logging.getLogger("icdc_ros")
_UMASK = os.umask(0)
os.umask(_UMASK)


def setup_logging(level: int = logging.INFO) -> None:
    """Configure the package logger once (CLI entry points call this)."""
    if not logger.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("[%(asctime)s %(name)s %(levelname)s] %(message)s", "%H:%M:%S"))
        logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False


class InputError(ValueError):
    """Bad user input (file, argument, data): the message names what is wrong and where."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers never see a partial file (write + fsync + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp creates 0600; give the file the mode open() would
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


# --- output-directory policy: what --overwrite may replace ---------------------------------------

OUTPUT_MARKER = ".icdc_output"  # written into every directory output by atomic_path; first line: its kind


@dataclass(frozen=True)
class OutputKind:
    """One kind of output and how to recognise an existing one that carries no marker (written before
    the marker existed, or by another tool: a bag recorded with ``ros2 bag``)."""

    what: str
    files: tuple[tuple[str, bytes], ...] = ()  # (glob relative to the directory, leading bytes of that file)
    magic: bytes | None = None  # a file output: its leading bytes


# kind (the verb that writes it) -> OutputKind; docs/design.md §5 names the files
OUTPUT_KINDS: dict[str, OutputKind] = {
    "import-4seasons": OutputKind("a bag directory", (("metadata.yaml", b"rosbag2_bagfile_information"),)),
    "synth": OutputKind("a synthetic data directory", (("bags/*/*/metadata.yaml", b"rosbag2_bagfile_information"),
                                                        ("recordings/calibration/*", b""))),
    "refine-map": OutputKind("a map directory", (("joint/poses.txt", b""), ("joint/model/*.bin", b""))),
    "train-nerf": OutputKind("a NeRF directory", (("*/blocks.json", b"{"), ("blocks.json", b"{"))),
    "render-depth": OutputKind("a rendered-depth directory",  # DIR (render-depth --out) or DIR/<traj>
                               (("*/cam*/intrinsics.json", b"{"), ("cam*/intrinsics.json", b"{"),
                                ("*/cam*/*.npy", b"\x93NUMPY"), ("cam*/*.npy", b"\x93NUMPY"))),
    "eval-depth": OutputKind("a depth-quality report", (("report.json", b"{"),)),
    "nerf-export": OutputKind("a NeRF export", (("transforms.json", b"{"),)),
    "correspondences": OutputKind("a correspondence dataset", (("manifest.jsonl", b""),)),
    "extract": OutputKind("an HDF5 features file", magic=b"\x89HDF\r\n\x1a\n"),
    "localize": OutputKind("a localization result", (("poses.txt", b""), ("summary.json", b"{"))),
    "benchmark": OutputKind("a benchmark result", (("results.json", b"{"),)),
    "experiment": OutputKind("an experiment run directory", (("run.json", b"{"), ("report.json", b"{"))),
    "pipeline": OutputKind("an online-pipeline run directory", (("poses_train.txt", b""),)),
}
_ANY_OUTPUT = OutputKind("an icdc_ros output", tuple(dict.fromkeys(f for k in OUTPUT_KINDS.values() for f in k.files)),
                         magic=OUTPUT_KINDS["extract"].magic)


def _output_kind(kind: str | None) -> OutputKind:
    if kind is None:
        return _ANY_OUTPUT
    if kind not in OUTPUT_KINDS:
        raise ValueError(f"unknown output kind {kind!r}; known: {', '.join(OUTPUT_KINDS)}")
    return OUTPUT_KINDS[kind]


def _starts_with(path: Path, prefix: bytes) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(prefix)) == prefix
    except OSError:
        return False


def _protected_reason(path: Path) -> str | None:
    """Why ``path`` may never be replaced (the root, $HOME, the current directory or one above it, a git
    repository), or None."""
    p = path.resolve()
    if p.parent == p:
        return "it is the filesystem root"
    home = Path(os.path.expanduser("~")).resolve()
    if p == home:
        return "it is $HOME"
    cwd = Path.cwd().resolve()
    if (p / ".git").exists() and p in (cwd, *cwd.parents):
        return "it is the git repository root of the current directory"
    if p == cwd:
        return "it is the current directory"
    if p in cwd.parents:
        return "it holds the current directory"
    if p in home.parents:
        return "it holds $HOME"
    if (p / ".git").exists():
        return "it is a git repository"
    return None


def replace_refusal(path: Path, kind: str | None = None) -> str | None:
    """Why the existing ``path`` must not be replaced by an output of ``kind`` (None: any of ours), or
    None when it may: it is ours (our marker of that kind, or that kind's own files), or an empty
    directory. A protected directory (:func:`_protected_reason`) is always refused."""
    path = Path(path)
    spec = _output_kind(kind)
    reason = _protected_reason(path)
    if reason:
        return reason
    if not path.is_dir():
        if spec.magic is not None and path.is_file() and _starts_with(path, spec.magic):
            return None
        if spec.magic is None:
            return f"it is a file, not {spec.what}"
        return f"not {spec.what} (the only files --overwrite replaces are HDF5 features files)"
    marker = path / OUTPUT_MARKER
    if marker.is_file():
        try:
            wrote = marker.read_text(encoding="utf-8", errors="replace").split("\n", 1)[0].strip()
        except OSError as exc:
            return f"cannot read its {OUTPUT_MARKER} marker ({exc})"
        if kind is None or wrote == kind or wrote not in OUTPUT_KINDS:
            return None
        return f"its {OUTPUT_MARKER} marker says it is a {wrote!r} output, not {spec.what} ({kind!r})"
    for pattern, prefix in spec.files:
        if any(f.is_file() and _starts_with(f, prefix) for f in path.glob(pattern)):
            return None
    try:
        if next(path.iterdir(), None) is None:
            return None  # an empty directory: nothing to lose
    except OSError as exc:
        return f"cannot list it ({exc})"
    names = ", ".join(dict.fromkeys(p for p, _ in spec.files))
    return f"not {spec.what} (no {OUTPUT_MARKER} marker" + (f", no {names})" if names else ")")


def check_replaceable(path: Path, kind: str | None = None) -> None:
    """Raise InputError naming ``path`` and the reason unless it may be replaced (:func:`replace_refusal`)."""
    reason = replace_refusal(path, kind)
    if reason:
        full = Path(path).resolve()
        shown = f"{path}" if str(full) == str(path) else f"{path} ({full})"
        raise InputError(f"refusing to overwrite {shown}: {reason}")


def write_output_marker(directory: Path, kind: str | None = None) -> None:
    """Mark ``directory`` as an icdc_ros output of ``kind``, so that ``--overwrite`` may replace it later."""
    _output_kind(kind)
    (Path(directory) / OUTPUT_MARKER).write_text(
        f"{kind or 'icdc_ros'}\nwritten by icdc_ros; `--overwrite` may replace this directory\n", encoding="utf-8")


def remove_leftovers(directory: Path, pattern: str) -> None:
    """Remove the files matching ``pattern`` in ``directory`` that an interrupted writer left (e.g. hidden
    ``atomic_write_bytes`` temporaries), for callers that own the directory, so none is being written."""
    for p in Path(directory).glob(pattern):
        p.unlink(missing_ok=True)
        logger.info("removed %s (left by an interrupted run)", p)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def remove_dead_temporaries(path: Path) -> list[Path]:
    """Remove the temporaries of ``path`` (``.NAME.tmp-<pid>-*``, ``.NAME.old-<pid>``) whose writer process is
    gone — a killed run's leftovers; a live writer's are kept. Returns what was removed."""
    path = Path(path)
    removed = []
    for p in path.parent.glob(f".{glob.escape(path.name)}.*"):
        rest = p.name[len(path.name) + 2:]
        kind, _, tail = rest.partition("-")
        pid = tail.split("-", 1)[0]
        if kind not in ("tmp", "old") or not pid.isdigit() or _pid_alive(int(pid)):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        removed.append(p)
        logger.info("removed %s (left by an interrupted run)", p)
    return removed


@contextlib.contextmanager
def atomic_path(path: Path, kind: str | None = None) -> Iterator[Path]:
    """Yield a temporary sibling path (file or directory) that is renamed onto ``path`` on success.

    On an exception the temporary is removed and ``path`` is untouched. For a directory target the
    caller creates it at the yielded path; it gets our marker (``kind``: the verb writing it). An
    existing ``path`` is replaced only after success, and an existing directory only if it may be
    (:func:`check_replaceable`; the caller's :func:`check_output_path` refused it up front).
    """
    path = Path(path)
    _output_kind(kind)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_dead_temporaries(path)
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{next(tempfile._get_candidate_names())}"
    try:
        yield tmp
        if tmp.is_dir():
            write_output_marker(tmp, kind)
        if path.is_dir() and not path.is_symlink():
            check_replaceable(path, kind)
            old = path.parent / f".{path.name}.old-{os.getpid()}"
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()


def check_output_path(path: Path, overwrite: bool, kind: str | None = None) -> None:
    """Refuse an existing output unless ``overwrite``, and even then unless it is one of ours of ``kind``
    (None: of any kind) and not a protected directory (:func:`replace_refusal`). Callers run it before
    they read, write or delete anything; the existing output is left untouched."""
    path = Path(path)
    if not (path.exists() or path.is_symlink()):
        return
    if not overwrite:
        raise InputError(f"output {path} exists; pass --overwrite to replace it")
    check_replaceable(path, kind)


def _relative_to_bases(p: Path, run_dir: Path | str | None) -> str | None:
    """Absolute ``p`` relative to the working directory, else to ``run_dir``; None when under neither."""
    p = Path(os.path.abspath(p))
    for base in (Path.cwd(), run_dir):
        if base is None:
            continue
        base = Path(os.path.abspath(base))
        for cand, root in ((p, base), (p.resolve(), base.resolve())):
            if cand.is_relative_to(root):
                return str(cand.relative_to(root))
    return None


def display_path(path: Path | str, run_dir: Path | str | None = None) -> str:
    """``path`` as a report shows it, never an absolute machine path: relative to the working directory when
    inside it, else relative to ``run_dir`` when inside that, else the file name alone. A relative path is
    returned as it is."""
    p = Path(path)
    if not p.is_absolute():
        return str(p)
    rel = _relative_to_bases(p, run_dir)
    return rel if rel is not None else (p.name or str(p))


def display_paths(obj, run_dir: Path | str | None = None):
    """A JSON-able copy of ``obj`` whose absolute paths (``Path`` objects, and strings that name an existing
    path or one under the working directory or ``run_dir``) are :func:`display_path`'s; other strings
    (topic names such as ``/clock``, messages) stay as they are."""
    if isinstance(obj, dict):
        return {k: display_paths(v, run_dir) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [display_paths(v, run_dir) for v in obj]
    if isinstance(obj, Path):
        return display_path(obj, run_dir)
    if isinstance(obj, str) and os.path.isabs(obj) and "\n" not in obj:
        if os.path.exists(obj) or _relative_to_bases(Path(obj), run_dir) is not None:
            return display_path(obj, run_dir)
    return obj


def median_ms(fn, repeat: int) -> float:
    """Median wall time of ``fn()`` in milliseconds over ``repeat`` calls, after one warm-up call (benchmarks)."""
    import statistics
    import time

    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo), for the machine line of reports and benchmarks."""
    import platform

    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def load_weights_only(path: Path | str, what: str):
    """``torch.load(path, map_location="cpu", weights_only=True)``: tensors and plain containers only, so a
    file can never run code while it loads. Every checkpoint and weights file of the package loads here.

    Raises ``InputError`` naming ``what`` (e.g. "R2D2 weights") and the file: not found; refused because it
    is no plain weights file (torch's weights-only unpickler rejected it: pickled objects that need code
    execution to rebuild); or unreadable (damaged, truncated, not a torch file)."""
    import pickle

    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} {path} not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise InputError(f"refusing to load {what} {path}: it needs pickle code execution, not a plain weights "
                         f"file (torch.load(weights_only=True) failed: {_load_error(exc)})") from exc
    except Exception as exc:  # not a torch file at all, or a damaged one
        raise InputError(f"cannot read {what} {path} with torch.load(weights_only=True): {_load_error(exc)}") from exc


def _load_error(exc: Exception) -> str:
    """The informative line of a torch.load error: the weights-only unpickler's reason when it gives one."""
    text = str(exc)
    marker = "WeightsUnpickler error:"
    if marker in text:
        reason = text.split(marker, 1)[1].strip().split("\n\n", 1)[0].strip()
        if reason:
            return reason.splitlines()[0]
    lines = [line for line in text.splitlines() if line.strip()]
    return lines[0] if lines else type(exc).__name__
