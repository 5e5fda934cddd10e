"""Finding the official R2D2 weights: the resolution order, and the download into the user cache from a
local HTTP server on 127.0.0.1 (a small fake file with its own sha256; nothing leaves this machine)."""
from __future__ import annotations

import hashlib
import http.server
import logging
import socket
import threading
from pathlib import Path

import pytest

from icdc_ros.features import weights as W
from icdc_ros.utils import InputError, logger

PAYLOAD = bytes(range(256)) * 1000  # 256 kB: several read chunks
PAYLOAD_SHA = hashlib.sha256(PAYLOAD).hexdigest()


class _Handler(http.server.BaseHTTPRequestHandler):
    def do_GET(self):  # noqa: N802 (http.server's name)
        if self.path == "/r2d2_WASF_N16.pt":
            self.send_response(200)
            self.send_header("Content-Length", str(len(PAYLOAD)))
            self.end_headers()
            self.wfile.write(PAYLOAD)
        elif self.path == "/moved.pt":  # github.com/.../raw/... answers with a redirect
            self.send_response(302)
            self.send_header("Location", "/r2d2_WASF_N16.pt")
            self.send_header("Content-Length", "0")
            self.end_headers()
        elif self.path == "/truncated.pt":  # announces the whole file, sends half, closes
            self.send_response(200)
            self.send_header("Content-Length", str(len(PAYLOAD)))
            self.end_headers()
            self.wfile.write(PAYLOAD[: len(PAYLOAD) // 2])
            self.close_connection = True
        else:
            self.send_error(404)

    def log_message(self, *args):  # keep the test output quiet
        pass


@pytest.fixture(scope="module")
def server():
    """Base URL of an HTTP server on 127.0.0.1, a random port, in a daemon thread."""
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    httpd.timeout = 5
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()
    httpd.server_close()
    thread.join(timeout=5)


@pytest.fixture
def closed_url() -> str:
    """A URL on 127.0.0.1 where nothing listens (a port bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"http://127.0.0.1:{port}/r2d2_WASF_N16.pt"


@pytest.fixture
def cache(tmp_path, monkeypatch, closed_url) -> Path:
    """A fresh XDG cache, no $ICDC_R2D2_WEIGHTS, downloads pointed at a closed port; the cache folder."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv(W.ENV_WEIGHTS, raising=False)
    monkeypatch.setenv(W.ENV_URL, closed_url)
    return tmp_path / "xdg" / "icdc_ros"


def _files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir()) if folder.exists() else []


def test_cache_dir_follows_xdg(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert W.cached_r2d2_weights() == tmp_path / "x" / "icdc_ros" / "r2d2_WASF_N16.pt"
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    for unset in ("", "relative/dir"):  # the XDG spec: empty or relative values are ignored
        monkeypatch.setenv("XDG_CACHE_HOME", unset)
        assert W.cache_dir() == tmp_path / "home" / ".cache" / "icdc_ros"


def test_download_from_local_server(server, cache, caplog):
    logger.addHandler(caplog.handler)
    caplog.handler.setLevel(logging.INFO)
    level = logger.level
    logger.setLevel(logging.INFO)
    try:
        path = W.download_r2d2_weights(url=f"{server}/r2d2_WASF_N16.pt", sha256=PAYLOAD_SHA, timeout=10)
    finally:
        logger.removeHandler(caplog.handler)
        logger.setLevel(level)
    assert path == cache / "r2d2_WASF_N16.pt"
    assert path.read_bytes() == PAYLOAD
    assert _files(cache) == ["r2d2_WASF_N16.pt"]  # no temporary left beside it
    assert "CC BY-NC-SA 3.0" in caplog.text and "naver/r2d2" in caplog.text
    assert f"{server}/r2d2_WASF_N16.pt" in caplog.text


def test_download_follows_a_redirect(server, cache):
    path = W.download_r2d2_weights(url=f"{server}/moved.pt", sha256=PAYLOAD_SHA, timeout=10)
    assert path.read_bytes() == PAYLOAD and _files(cache) == ["r2d2_WASF_N16.pt"]


def test_resolve_downloads_once_then_uses_the_cache(server, cache, monkeypatch):
    monkeypatch.setattr(W, "R2D2_WEIGHTS_SHA256", PAYLOAD_SHA)
    monkeypatch.setenv(W.ENV_URL, f"{server}/r2d2_WASF_N16.pt")
    assert W.find_r2d2_weights() is None
    path = W.resolve_r2d2_weights()
    assert path == cache / "r2d2_WASF_N16.pt" and path.read_bytes() == PAYLOAD
    monkeypatch.setenv(W.ENV_URL, f"{server}/absent.pt")  # a second download would now fail
    assert W.resolve_r2d2_weights() == path
    assert W.find_r2d2_weights() == path


def test_corrupt_cached_file_is_replaced(server, cache, monkeypatch):
    monkeypatch.setattr(W, "R2D2_WEIGHTS_SHA256", PAYLOAD_SHA)
    monkeypatch.setenv(W.ENV_URL, f"{server}/r2d2_WASF_N16.pt")
    cache.mkdir(parents=True)
    (cache / "r2d2_WASF_N16.pt").write_bytes(PAYLOAD[:-1] + b"x")
    assert W.find_r2d2_weights() is None  # a file with the wrong checksum is not trusted
    assert W.resolve_r2d2_weights().read_bytes() == PAYLOAD


@pytest.mark.parametrize("name, sha, expected", [
    ("r2d2_WASF_N16.pt", "0" * 64, "wrong sha256"),
    ("truncated.pt", PAYLOAD_SHA, "truncated"),
    ("absent.pt", PAYLOAD_SHA, "404"),
])
def test_failed_download_leaves_nothing(server, cache, name, sha, expected):
    url = f"{server}/{name}"
    with pytest.raises(W.WeightsUnavailable) as err:
        W.download_r2d2_weights(url=url, sha256=sha, timeout=10)
    msg = str(err.value)
    assert expected in msg and url in msg and str(cache / "r2d2_WASF_N16.pt") in msg
    assert W.ENV_WEIGHTS in msg and W.ENV_URL in msg
    assert _files(cache) == []


def test_unreachable_url_names_url_cache_and_variables(cache, closed_url):
    with pytest.raises(InputError) as err:
        W.resolve_r2d2_weights()
    msg = str(err.value)
    assert isinstance(err.value, W.WeightsUnavailable)
    assert closed_url in msg and str(cache / "r2d2_WASF_N16.pt") in msg
    assert "ICDC_R2D2_WEIGHTS " in msg and "ICDC_R2D2_WEIGHTS_URL" in msg
    assert _files(cache) == []


def test_no_download_when_not_allowed(cache):
    with pytest.raises(W.WeightsUnavailable, match="downloading is off"):
        W.resolve_r2d2_weights(download=False)
    assert _files(cache) == []


def test_resolution_order(tmp_path, cache, monkeypatch):
    monkeypatch.setattr(W, "R2D2_WEIGHTS_SHA256", PAYLOAD_SHA)
    explicit, env = tmp_path / "explicit.pt", tmp_path / "env.pt"
    explicit.write_bytes(b"e")
    env.write_bytes(b"v")
    cache.mkdir(parents=True)
    (cache / "r2d2_WASF_N16.pt").write_bytes(PAYLOAD)
    monkeypatch.setenv(W.ENV_WEIGHTS, str(env))
    assert W.resolve_r2d2_weights(explicit) == explicit
    assert W.resolve_r2d2_weights(str(explicit)) == explicit
    assert W.resolve_r2d2_weights() == env
    monkeypatch.delenv(W.ENV_WEIGHTS)
    assert W.resolve_r2d2_weights() == cache / "r2d2_WASF_N16.pt"
    assert W.resolve_r2d2_weights(explicit) == explicit


def test_missing_given_paths_are_errors_not_fallthrough(tmp_path, cache, monkeypatch):
    monkeypatch.setattr(W, "R2D2_WEIGHTS_SHA256", PAYLOAD_SHA)
    cache.mkdir(parents=True)
    (cache / "r2d2_WASF_N16.pt").write_bytes(PAYLOAD)  # a valid cache that must not be used instead
    with pytest.raises(InputError, match=r"absent\.pt \(--weights\) not found"):
        W.resolve_r2d2_weights(tmp_path / "absent.pt")
    monkeypatch.setenv(W.ENV_WEIGHTS, str(tmp_path / "gone.pt"))
    with pytest.raises(InputError, match=r"gone\.pt \(\$ICDC_R2D2_WEIGHTS\) not found"):
        W.resolve_r2d2_weights()
    assert W.find_r2d2_weights() is None


def test_registry_resolves_at_build_time_not_import(cache):
    import subprocess
    import sys

    from icdc_ros.features import registry

    code = "import icdc_ros.features.registry as r, icdc_ros.features.extract; print(r.R2D2_DEFAULT_WEIGHTS)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(cache / "r2d2_WASF_N16.pt")  # compat name: where, not whether
    assert _files(cache) == []  # importing looked nothing up and downloaded nothing
    with pytest.raises(W.WeightsUnavailable):  # building it resolves: here the download fails
        registry.build_extractor("r2d2_default", device="cpu")
    with pytest.raises(InputError, match="not found"):
        registry.build_extractor("r2d2", cache / "nope.pt", device="cpu")
    assert registry.resolve_weights("sift") is None
    assert _files(cache) == []


def test_registry_loads_the_resolved_weights(r2d2_weights, cache, monkeypatch):
    from icdc_ros.features import registry

    monkeypatch.setenv(W.ENV_WEIGHTS, str(r2d2_weights))
    assert registry.R2D2_DEFAULT_WEIGHTS == r2d2_weights
    ex = registry.build_extractor("r2d2_default", max_keypoints=10, device="cpu")
    assert ex.weights == r2d2_weights
    assert W.sha256_file(r2d2_weights) == W.R2D2_WEIGHTS_SHA256  # the published file (CI's copy included)
