"""Extractor registry: a name -> a factory building an ``Extractor`` (R2D2 now; SIFT etc. plug in here).

    extractor = build_extractor("r2d2", weights=None, max_keypoints=5000, device=None)
    feats = extractor.extract(image)            # keypoints N×2, descriptors D×N, scores N (+ extras)
    desc = extractor.describe(image, keypoints)  # D×N at given keypoints, no detection

A new extractor registers with ``register("name", help=..., resolve_weights=...)(factory)``, the factory
taking ``(weights, max_keypoints, device, **options)``. ``resolve_weights`` maps the user's weights (or
None) to the checkpoint to load; it runs when an extractor is built, never at import. R2D2's finds the
official weights (``icdc_ros.features.weights``: ``--weights``, ``$ICDC_R2D2_WEIGHTS``, the user cache,
else a download).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from icdc_ros.features.weights import expected_r2d2_weights, resolve_r2d2_weights
from icdc_ros.utils import InputError


def __getattr__(name: str):
    """``R2D2_DEFAULT_WEIGHTS`` for existing callers, computed when read and never downloading:
    ``expected_r2d2_weights()`` (the file may be absent). Code that needs the weights calls
    ``resolve_r2d2_weights()``, which downloads them when missing."""
    if name == "R2D2_DEFAULT_WEIGHTS":
        return expected_r2d2_weights()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@runtime_checkable
class Extractor(Protocol):
    name: str
    descriptor_dim: int

    def extract(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """uint8 HxW or HxWx3 (RGB) -> dict(keypoints N×2 float32 [ours, docs/design.md §3], descriptors D×N, scores N, ...)."""

    def describe(self, image: np.ndarray, keypoints: np.ndarray, scales: np.ndarray | None = None) -> np.ndarray:
        """Descriptors D×N at the given keypoints (N×2), without detecting."""


@dataclass(frozen=True)
class Entry:
    factory: Callable[..., Extractor]
    default_weights: Path | None   # a fixed default checkpoint (None: the factory's own, or resolve_weights)
    help: str
    resolve_weights: Callable[[Path | str | None], Path] | None = None  # the user's weights → the file to load


REGISTRY: dict[str, Entry] = {}


def register(name: str, default_weights: Path | None = None, help: str = "",
             resolve_weights: Callable[[Path | str | None], Path] | None = None) -> Callable:
    def deco(factory):
        REGISTRY[name] = Entry(factory, default_weights, help, resolve_weights)
        return factory
    return deco


def resolve_weights(name: str, weights: str | Path | None = None) -> Path | None:
    """The checkpoint extractor ``name`` loads for the user's ``weights`` (None: its default), resolved
    now (R2D2: may download the official weights into the user cache)."""
    if name not in REGISTRY:
        raise InputError(f"unknown extractor {name!r}; known: {', '.join(sorted(REGISTRY))}")
    entry = REGISTRY[name]
    if entry.resolve_weights is not None:
        return entry.resolve_weights(weights or None)
    return Path(weights) if weights else entry.default_weights


def build_extractor(name: str, weights: str | Path | None = None, max_keypoints: int = 5000,
                    device: str | None = None, **options) -> Extractor:
    weights = resolve_weights(name, weights)
    return REGISTRY[name].factory(weights=weights, max_keypoints=max_keypoints, device=device, **options)


# The benchmarks' keypoint rules (issue: every network the same number of keypoints on the same images).
#   top-k:      each network keeps its k best-scoring local maxima with its detection thresholds at zero,
#               so every network reaches k wherever it has k local maxima (the reports give the mean
#               it reached); networks differ in where they detect, never in how many.
#   thresholds: each network's own detection thresholds (R2D2: reliability and repeatability 0.7),
#               then at most k — the count is the network's (what naver/r2d2's extract.py does).
KEYPOINT_RULES = ("top-k", "thresholds")
_R2D2_ZERO = {"reliability_thr": 0.0, "repeatability_thr": 0.0}
_ZERO_THRESHOLDS = {"r2d2": _R2D2_ZERO, "r2d2_default": _R2D2_ZERO, "silk": {"min_score": 0.0},
                    "sift": {"contrast_threshold": 0.0}}


def keypoint_rule_options(extractor: str, options: dict | None, rule: str = "top-k") -> dict:
    """``options`` of ``extractor`` under a benchmark keypoint rule (``KEYPOINT_RULES``): ``top-k`` sets
    the detection thresholds to zero (an explicit threshold in ``options`` is refused: it would break the
    rule), ``thresholds`` keeps them."""
    if rule not in KEYPOINT_RULES:
        raise InputError(f"unknown keypoint rule {rule!r}; known: {', '.join(KEYPOINT_RULES)}")
    opts = dict(options or {})
    if rule == "thresholds":
        return opts
    zero = _ZERO_THRESHOLDS.get(extractor)
    if zero is None:
        raise InputError(f"keypoint rule top-k: no detection thresholds known for extractor {extractor!r}")
    clash = {k: opts[k] for k in zero if k in opts and opts[k] != zero[k]}
    if clash:
        raise InputError(f"keypoint rule top-k sets the detection thresholds to 0; options {clash} contradict it "
                         "(use --keypoint-rule thresholds to keep a network's own thresholds)")
    return opts | zero


class CachedExtractor:
    """An extractor whose ``extract``/``describe`` results are memoised by image content (and keypoints):
    the experiment's relative and absolute benchmarks see the same test images with the same network."""

    def __init__(self, inner: Extractor):
        self.inner = inner
        self.name, self.descriptor_dim = inner.name, inner.descriptor_dim
        self._extract: dict[str, dict[str, np.ndarray]] = {}
        self._describe: dict[str, np.ndarray] = {}

    @staticmethod
    def _key(*arrays) -> str:
        import hashlib

        h = hashlib.sha1()
        for a in arrays:
            if a is not None:
                a = np.ascontiguousarray(a)
                h.update(str((a.shape, a.dtype.str)).encode())
                h.update(a.tobytes())
        return h.hexdigest()

    def extract(self, image: np.ndarray) -> dict[str, np.ndarray]:
        k = self._key(image)
        if k not in self._extract:
            self._extract[k] = self.inner.extract(image)
        return dict(self._extract[k])

    def describe(self, image: np.ndarray, keypoints: np.ndarray, scales: np.ndarray | None = None) -> np.ndarray:
        k = self._key(image, keypoints, scales)
        if k not in self._describe:
            self._describe[k] = self.inner.describe(image, keypoints, scales)
        return self._describe[k]

    def __getattr__(self, attr):  # everything else (device, conf, ...) from the wrapped extractor
        return getattr(self.inner, attr)


def make_extractor(name: str, weights: str | Path | None = None, max_keypoints: int = 2048,
                   options: dict | str | None = None) -> Extractor:
    """``build_extractor`` with JSON-able options (a dict or its JSON text, as the CLIs' and nodes'
    ``--extractor-options``); for R2D2 the keys of ``MultiscaleConfig`` (e.g. ``{"min_size": 96}``
    for the pyramid on small images)."""
    opts = json.loads(options) if isinstance(options, str) and options.strip() else dict(options or {})
    if not isinstance(opts, dict):
        raise InputError(f"extractor options must be a JSON object, got {options!r}")
    return build_extractor(name, weights, max_keypoints=max_keypoints, **opts)


def _r2d2(weights, max_keypoints, device, **options):
    from dataclasses import fields

    from icdc_ros.features.r2d2 import MultiscaleConfig, R2D2Extractor
    if weights is None:
        raise InputError("extractor r2d2 needs weights")
    pyramid = {f.name for f in fields(MultiscaleConfig)}
    conf = {k: options.pop(k) for k in list(options) if k in pyramid}
    if conf:
        if "conf" in options:
            raise InputError("R2D2 options: give either conf or its keys, not both")
        try:
            options["conf"] = MultiscaleConfig(**conf)
        except TypeError as exc:
            raise InputError(f"R2D2 extractor options {conf}: {exc}") from exc
    try:
        return R2D2Extractor(weights, max_keypoints=max_keypoints, device=device, **options)
    except TypeError as exc:  # an option that is neither a pyramid key nor an R2D2Extractor argument
        raise InputError(f"R2D2 extractor options {sorted(options)}: {exc}") from exc


register("r2d2", help="R2D2 multiscale; --weights CKPT (official weights by default)",
         resolve_weights=resolve_r2d2_weights)(_r2d2)
register("r2d2_default", help="R2D2 with the official r2d2_WASF_N16 weights (fetched on first use)",
         resolve_weights=resolve_r2d2_weights)(_r2d2)


def _sift(weights, max_keypoints, device, **options):
    from icdc_ros.features.sift import SiftExtractor
    return SiftExtractor(max_keypoints=max_keypoints, **options)


register("sift", None, "OpenCV SIFT with RootSIFT descriptors (no weights; the embedded default)")(_sift)
DEFAULT_EXTRACTOR = "sift"


def _silk(weights, max_keypoints, device, **options):
    from icdc_ros.features.silk import build_silk
    return build_silk(weights, max_keypoints, device, **options)


register("silk", None, "SiLK-style, trained from scratch (icdc train-extractor --extractor silk); --weights CKPT")(_silk)
