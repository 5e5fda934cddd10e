"""Where the official R2D2 weights come from: a user's path, the environment, the user cache, else a download.

    weights = resolve_r2d2_weights(args.weights)   # a Path to an existing r2d2_WASF_N16.pt

naver/r2d2 publishes ``r2d2_WASF_N16.pt`` under CC BY-NC-SA 3.0, so this package never ships it. The
order, first match wins:

1. the explicit path (``--weights`` / ``--r2d2-weights``); a missing file is an error;
2. ``$ICDC_R2D2_WEIGHTS``; a missing file is an error;
3. the user cache ``$XDG_CACHE_HOME/icdc_ros/r2d2_WASF_N16.pt`` (default ``~/.cache/icdc_ros/``),
   trusted when its sha256 is the published file's;
4. a download of the published file (``$ICDC_R2D2_WEIGHTS_URL`` overrides the URL, for mirrors) into
   that cache: streamed to a temporary file in the cache folder, fsynced, checked against the sha256,
   and only then renamed, so the cache never holds a partial or wrong file.

An explicit or environment path that does not exist is never skipped silently: it names a file the
user meant. Nothing here runs at import time.
"""
from __future__ import annotations

import contextlib
import hashlib
import http.client
import os
import tempfile
import urllib.error
import urllib.request
from pathlib import Path

from tqdm import tqdm

from icdc_ros.utils import InputError, logger

R2D2_WEIGHTS_NAME = "r2d2_WASF_N16.pt"
R2D2_WEIGHTS_URL = "https://github.com/naver/r2d2/raw/master/models/r2d2_WASF_N16.pt"
R2D2_WEIGHTS_SHA256 = "9ae90e02a9a133d100ca7aeaa32f4d4d7736a6dd222a530a25c8f7da5e508528"
R2D2_LICENCE = "CC BY-NC-SA 3.0 (naver/r2d2; non-commercial use only)"
ENV_WEIGHTS = "ICDC_R2D2_WEIGHTS"
ENV_URL = "ICDC_R2D2_WEIGHTS_URL"
# for the --weights help of every verb that builds an extractor
WEIGHTS_HELP = (f"R2D2 default: the official weights from ${ENV_WEIGHTS}, else the user cache "
                f"(~/.cache/icdc_ros/{R2D2_WEIGHTS_NAME}), else downloaded there")
DOWNLOAD_TIMEOUT_S = 60.0  # per socket operation (connect, each read), not for the whole download
_CHUNK = 1 << 16

# (path, size, mtime_ns, sha256) of files whose sha256 was checked in this process: each is hashed once
_VERIFIED: set[tuple[str, int, int, str]] = set()


class WeightsUnavailable(InputError):
    """The weights are neither given, cached nor downloadable; the message says where each was looked for."""


def cache_dir() -> Path:
    """``$XDG_CACHE_HOME/icdc_ros`` (an unset, empty or relative value means ``~/.cache``, as the XDG spec says)."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    root = Path(base) if base and os.path.isabs(base) else Path.home() / ".cache"
    return root / "icdc_ros"


def cached_r2d2_weights() -> Path:
    """Where the downloaded weights live (whether or not they are there yet)."""
    return cache_dir() / R2D2_WEIGHTS_NAME


def r2d2_weights_url() -> str:
    return os.environ.get(ENV_URL) or R2D2_WEIGHTS_URL


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _matches(path: Path, sha256: str) -> bool:
    """Whether ``path`` is a file with this sha256 (hashed once per process while its size and mtime stay)."""
    try:
        st = path.stat()
    except OSError:
        return False
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns, sha256)
    if key in _VERIFIED:
        return True
    if sha256_file(path) != sha256:
        return False
    _VERIFIED.add(key)
    return True


def _hint() -> str:
    return (f"pass --weights PATH, set {ENV_WEIGHTS} to a local copy of {R2D2_WEIGHTS_NAME}, "
            f"or set {ENV_URL} to a mirror of it")


def download_file(url: str, dest: Path, sha256: str, *, timeout: float = DOWNLOAD_TIMEOUT_S,
                  hint: str = "") -> Path:
    """Download ``url`` to ``dest`` atomically: a temporary file beside ``dest``, fsynced, renamed only
    once its sha256 equals ``sha256``. Any failure (no network, HTTP error, short read, wrong checksum)
    raises ``WeightsUnavailable`` naming the URL and ``dest`` (plus ``hint``) and leaves nothing behind."""
    dest = Path(dest)

    def failed(reason) -> WeightsUnavailable:
        return WeightsUnavailable(f"cannot download {url} to {dest}: {reason}" + (f"; {hint}" if hint else ""))

    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".part")
    except OSError as exc:
        raise failed(exc) from exc
    try:
        h, got = hashlib.sha256(), 0
        with os.fdopen(fd, "wb") as f:
            request = urllib.request.Request(url, headers={"User-Agent": "icdc_ros"})
            with urllib.request.urlopen(request, timeout=timeout) as response:
                length = response.headers.get("Content-Length")
                total = int(length) if length and length.isdigit() else None
                with tqdm(total=total, unit="B", unit_scale=True, unit_divisor=1024, desc=dest.name,
                          leave=False, disable=None) as bar:
                    for chunk in iter(lambda: response.read(_CHUNK), b""):
                        f.write(chunk)
                        h.update(chunk)
                        got += len(chunk)
                        bar.update(len(chunk))
            if total is not None and got != total:
                raise failed(f"truncated: got {got} of {total} bytes")
            if h.hexdigest() != sha256:
                raise failed(f"wrong sha256 {h.hexdigest()} (expected {sha256}, {got} bytes)")
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, dest)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(exc, WeightsUnavailable):
            raise
        if isinstance(exc, (OSError, ValueError, http.client.HTTPException)):  # URLError, HTTPError: OSErrors
            plain = isinstance(exc, urllib.error.URLError) and not isinstance(exc, urllib.error.HTTPError)
            raise failed(exc.reason if plain else exc) from exc
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable
        dfd = os.open(dest.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    return dest


def download_r2d2_weights(dest: Path | None = None, *, url: str | None = None, sha256: str | None = None,
                          timeout: float = DOWNLOAD_TIMEOUT_S) -> Path:
    """Download naver/r2d2's published weights into the user cache (or ``dest``) and return the path.
    ``url`` defaults to ``$ICDC_R2D2_WEIGHTS_URL`` or the published URL, ``sha256`` to the published file's."""
    dest = Path(dest) if dest is not None else cached_r2d2_weights()
    url = url or r2d2_weights_url()
    logger.info("downloading the official R2D2 weights from %s to %s; licence: %s", url, dest, R2D2_LICENCE)
    download_file(url, dest, sha256 or R2D2_WEIGHTS_SHA256, timeout=timeout, hint=_hint())
    _matches(dest, sha256 or R2D2_WEIGHTS_SHA256)  # remember it as verified
    return dest


def _given(path: Path | str, what: str) -> Path:
    path = Path(path).expanduser()
    if not path.is_file():
        raise InputError(f"R2D2 weights {path} ({what}) not found")
    return path


def expected_r2d2_weights() -> Path:
    """Where the weights are looked for without a download: ``$ICDC_R2D2_WEIGHTS`` when set, else the user
    cache. The file may be absent."""
    env = os.environ.get(ENV_WEIGHTS)
    return Path(env).expanduser() if env else cached_r2d2_weights()


def find_r2d2_weights() -> Path | None:
    """The weights found without downloading (the ``$ICDC_R2D2_WEIGHTS`` file if it exists, else a verified
    cached file), or None. For callers that do without them (test skips, optional checks); never raises."""
    path = expected_r2d2_weights()
    if os.environ.get(ENV_WEIGHTS):
        return path if path.is_file() else None
    return path if path.is_file() and _matches(path, R2D2_WEIGHTS_SHA256) else None


def resolve_r2d2_weights(explicit: Path | str | None = None, *, download: bool = True) -> Path:
    """The official R2D2 weights: ``explicit`` → ``$ICDC_R2D2_WEIGHTS`` → the user cache → a download into
    the cache (only with ``download``). Raises ``InputError`` for a given path that does not exist and
    ``WeightsUnavailable`` when nothing is found and the download fails or is not allowed."""
    if explicit is not None and str(explicit) != "":
        return _given(explicit, "--weights")
    env = os.environ.get(ENV_WEIGHTS)
    if env:
        return _given(env, f"${ENV_WEIGHTS}")
    cached = cached_r2d2_weights()
    if cached.is_file():
        if _matches(cached, R2D2_WEIGHTS_SHA256):
            return cached
        logger.warning("cached R2D2 weights %s do not have the published sha256; %s", cached,
                       "removing them and downloading them again" if download else "ignoring them")
        if download:
            cached.unlink()
    if not download:
        raise WeightsUnavailable(f"the official R2D2 weights are not in the user cache {cached} and downloading "
                                 f"is off; {_hint()} (or allow the download from {r2d2_weights_url()})")
    return download_r2d2_weights(cached)
