"""Reader for the 4Seasons recording layout (real sequences and our synthetic ones).

Layout of a recording directory (TUM/Artisense 4Seasons, https://www.4seasons-dataset.com/documentation)::

    undistorted_images/cam0/<ns>.png   rectified left images (cam1: right), 8-bit
    times.txt                          `ns seconds exposure_ms` per frame (space separated)
    GNSSPoses.txt                      `# header` + CSV rows: ns, t_xyz, q_xyzw, scale, fusion_quality
    result.txt                         VIO pose of every frame: `ts_s tx ty tz qx qy qz qw` (space separated)
    Transformations.txt                `# name: …` comment + CSV `t_xyz, q_xyzw` (or one value) per block
    ground_truth/, domain.json         only in synthetic recordings (see ``GroundTruth``)

and of the calibration folder: ``undistorted_calib_0.txt`` (``Pinhole fx fy cx cy 0 0 0 0``, ``W H``,
optionally ``crop`` and the output size), optional ``undistorted_calib_1.txt`` (same, right camera;
``undistorted_calib_0.txt`` serves both when absent), ``undistorted_calib_stereo.txt`` (optional
header lines like the above, then the rectified 4×4 ``T_c1_c0``: identity rotation, ``T[0,3] = −B``)
and ``camchain.yaml`` (Kalibr: distorted intrinsics, ``T_cam_imu``; parsed when present).

Frames, poses and scale — the decisions (also in bench/NOTES_4seasons.md):

* A *frame* is a ``times.txt`` stamp with a cam0 image. Stamps without an image are skipped and
  counted in one warning (the real sample lists ten stamps but ships two images); images that
  ``times.txt`` does not list are ignored, also counted.
* ``GNSSPoses.txt`` holds the 7-DoF globally optimised (GNSS-fused, loop-closed) poses of the VIO
  keyframes: ``T_w_c`` of cam0 in the recording's fused world frame, quaternion x, y, z, w,
  translation in VIO units, and a per-row ``scale`` from VIO units to metres (the official tools,
  libartipy, multiply positions by it on the way to ENU, and scale VIO relative motion by it).
  Its header names one column more than the rows carry (``…, fusion_quality, v3``): rows are parsed
  by position (0 stamp, 1–3 t, 4–7 q, 8 scale, 9 fusion_quality if present), never by header name.
  A missing ``#`` header, a NaN/inf value or a zero-norm quaternion is an ``InputError`` naming
  file and line (libartipy silently drops NaN rows; we refuse, so that a broken export is noticed).
* ``camera/pose`` is in frame ``map`` = that fused world frame made **metric**: the anchor pose is
  the file's rotation with translation ``scale · t`` (per row). ``map`` is then a rigid transform of
  the recording's ENU frame (``transform_w_gpsw`` in Transformations.txt). With scale 1 (synthetic
  recordings) the anchor pose is the file's pose bit for bit.
* Frames with a GNSS row are *anchors* and keep that pose. Every other frame with a VIO pose
  (``result.txt``, matched to the nearest stamp within 2 ms) is placed by its VIO motion relative to
  the two bracketing anchors — T_a · S(T_vio_a⁻¹ T_vio_f) from the anchor before and the same from
  the anchor after, blended by time (slerp + lerp) as in the official ``framewise_gnss_poses.py``;
  before the first / after the last anchor only the nearest anchor is used. S scales the relative
  translation by the local VIO→map scale: a similarity alignment (Umeyama) of the VIO positions of
  the ``LOCAL_SCALE_ANCHORS`` anchors nearest in time onto their map positions (so result.txt may be
  in any frame and unit); when those anchors do not span ``MIN_SPREAD_M`` the file's scale column is
  used (VIO in file units). Such frames are flagged ``is_anchor = False``. Frames with neither a
  GNSS nor a VIO pose are skipped with one warning giving their count.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import interpolate_poses, invert, pose_from_tq, umeyama_alignment
from icdc_ros.utils import InputError, logger

CAMS = ("cam0", "cam1")
VIO_MATCH_TOL_NS = 2_000_000  # result.txt stamps are float seconds; the official tools accept 2 ms
LOCAL_SCALE_ANCHORS = 10
MIN_SPREAD_M = 0.5
GNSS_COLUMNS = ("timestamp_ns", "tran_x", "tran_y", "tran_z", "quat_x", "quat_y", "quat_z", "quat_w",
                "scale", "fusion_quality")


# --- small typed records -------------------------------------------------------------------------

@dataclass(frozen=True)
class Calibration:
    """Rectified stereo calibration. ``T_c1_c0`` maps cam0 points into cam1 (x_c1 = T x_c0)."""
    cam0: PinholeCamera
    cam1: PinholeCamera | None = None
    T_c1_c0: np.ndarray | None = None
    camchain: dict | None = None

    @property
    def baseline_m(self) -> float:
        return 0.0 if self.T_c1_c0 is None else float(np.linalg.norm(self.T_c1_c0[:3, 3]))


@dataclass(frozen=True)
class GnssPoses:
    """Rows of GNSSPoses.txt: ``T_w_c`` in the file's units (translation not yet scaled)."""
    stamps_ns: np.ndarray   # (M,) int64
    T_w_c: np.ndarray       # (M, 4, 4)
    scale: np.ndarray       # (M,) VIO/file units → metres
    fusion_quality: np.ndarray  # (M,) int: 0 not fused, 1 interpolated, 2 fused (libartipy); −1 absent

    def metric(self) -> np.ndarray:
        """Poses in ``map`` (translation × scale, rotation unchanged)."""
        T = self.T_w_c.copy()
        T[:, :3, 3] *= self.scale[:, None]
        return T


@dataclass(frozen=True)
class GroundTruth:
    """Truth of a synthetic recording, per frame (same order as ``Recording.stamps_ns``)."""
    T_w_c: np.ndarray                 # (N, 4, 4) cam0
    T_w_c1: np.ndarray | None         # (N, 4, 4) when ground_truth/poses_cam1.txt exists
    depth_paths: list[Path] | None    # float32 z-depth .npy (NaN invalid) of cam0


@dataclass
class Recording:
    """One 4Seasons recording, ready to import: per-frame stamps, images, poses in ``map``."""
    path: Path
    calibration: Calibration
    stamps_ns: np.ndarray                  # (N,) int64, ascending
    image_paths: dict[str, list[Path | None]]  # cam → per-frame path (cam1 entries may be None)
    T_w_c: np.ndarray                      # (N, 4, 4) cam0 pose in map (metres)
    is_anchor: np.ndarray                  # (N,) bool: GNSS pose (True) or VIO-placed (False)
    exposure_ms: np.ndarray                # (N,)
    domain: dict = field(default_factory=dict)
    transformations: dict = field(default_factory=dict)
    ground_truth: GroundTruth | None = None

    @property
    def stereo(self) -> bool:
        return self.calibration.cam1 is not None and any(p is not None for p in self.image_paths.get("cam1", []))

    @property
    def T_w_c1(self) -> np.ndarray:
        """cam1 poses: T_w_c0 · T_c0_c1."""
        if self.calibration.T_c1_c0 is None:
            raise InputError(f"{self.path}: no stereo calibration, so no cam1 pose")
        return self.T_w_c @ invert(self.calibration.T_c1_c0)

    def __len__(self) -> int:
        return len(self.stamps_ns)


# --- line-oriented parsing helpers ---------------------------------------------------------------

def _lines(path: Path) -> list[tuple[int, str]]:
    """(1-based line number, stripped text) of the non-empty lines of a text file."""
    if not path.is_file():
        raise InputError(f"missing file {path}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {path}: {exc}") from exc
    return [(i, s.strip()) for i, s in enumerate(text.splitlines(), 1) if s.strip()]


def _floats(path: Path, lineno: int, fields: list[str], names: tuple[str, ...] | None = None) -> np.ndarray:
    try:
        vals = np.array([float(f) for f in fields])
    except ValueError as exc:
        raise InputError(f"{path}:{lineno}: not a number ({exc})") from exc
    bad = np.flatnonzero(~np.isfinite(vals))
    if len(bad):
        col = names[bad[0]] if names and bad[0] < len(names) else f"column {bad[0]}"
        raise InputError(f"{path}:{lineno}: NaN/inf in {col}")
    return vals


def _int_stamp(path: Path, lineno: int, text: str) -> int:
    if not re.fullmatch(r"\d+", text):
        raise InputError(f"{path}:{lineno}: timestamp {text!r} is not an integer number of nanoseconds")
    return int(text)


def _poses(path: Path, linenos: list[int], t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Poses from t (M×3), q xyzw (M×4); a zero-norm quaternion is an InputError naming its line."""
    norms = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(norms < 1e-8)
    if len(bad):
        raise InputError(f"{path}:{linenos[bad[0]]}: zero-norm quaternion {q[bad[0]].tolist()}")
    return pose_from_tq(t, q).reshape(-1, 4, 4)


def _check_ascending(path: Path, stamps: np.ndarray, linenos: list[int]) -> None:
    bad = np.flatnonzero(np.diff(stamps) <= 0)
    if len(bad):
        raise InputError(f"{path}:{linenos[bad[0] + 1]}: timestamps not strictly increasing")


# --- file readers ---------------------------------------------------------------------------------

def read_pinhole(path: Path) -> PinholeCamera:
    """``undistorted_calib_*.txt``: ``Pinhole fx fy cx cy 0 0 0 0`` / ``W H`` [/ ``crop`` / ``W H``].

    Absolute pixel values use OpenCV's pixel-centre convention (as Kalibr); relative values (all
    < 1, DSO style) are converted with DSO's rule (fx·W, cx·W − 0.5). The output size (after
    ``crop``) is the image size when present.
    """
    lines = _lines(path)
    if len(lines) < 2:
        raise InputError(f"{path}: expected a 'Pinhole fx fy cx cy …' line and a 'W H' line")
    (n0, first), (n1, size) = lines[0], lines[1]
    parts = first.split()
    if parts[0] != "Pinhole":
        raise InputError(f"{path}:{n0}: camera model {parts[0]!r}; need the rectified 'Pinhole' model")
    if len(parts) < 5:
        raise InputError(f"{path}:{n0}: 'Pinhole' needs fx fy cx cy")
    fx, fy, cx, cy = _floats(path, n0, parts[1:5], ("fx", "fy", "cx", "cy"))
    wh = size.split()
    if len(wh) != 2 or not all(s.isdigit() for s in wh):
        raise InputError(f"{path}:{n1}: expected the image size 'W H', got {size!r}")
    w, h = int(wh[0]), int(wh[1])
    if len(lines) >= 4 and len(lines[3][1].split()) == 2 and all(s.isdigit() for s in lines[3][1].split()):
        w, h = (int(s) for s in lines[3][1].split())
    if max(fx, fy, cx, cy) < 1.0:
        fx, fy, cx, cy = fx * w, fy * h, cx * w - 0.5, cy * h - 0.5
    try:
        return PinholeCamera(w, h, fx, fy, cx, cy)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from exc


def read_stereo_extrinsics(path: Path) -> np.ndarray:
    """Rectified ``T_c1_c0`` from ``undistorted_calib_stereo.txt``: the last four 4-number lines.

    Any header lines before (a Pinhole line, size, crop) are skipped. Checks a rigid matrix with
    bottom row 0 0 0 1 and a non-zero baseline.
    """
    rows = [(n, s.split()) for n, s in _lines(path)]
    rows4 = [(n, p) for n, p in rows if len(p) == 4]
    if len(rows4) < 4:
        raise InputError(f"{path}: expected a 4×4 matrix (four lines of four numbers)")
    T = np.stack([_floats(path, n, p) for n, p in rows4[-4:]])
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
        raise InputError(f"{path}: not a rigid 4×4 transform: {T.tolist()}")
    if np.linalg.norm(T[:3, 3]) < 1e-6:
        raise InputError(f"{path}: zero stereo baseline")
    return T


def read_calibration(calib_dir: Path) -> Calibration:
    """The calibration folder; cam1 and stereo extrinsics when ``undistorted_calib_stereo.txt`` exists."""
    calib_dir = Path(calib_dir)
    if not calib_dir.is_dir():
        raise InputError(f"calibration folder {calib_dir} does not exist")
    cam0 = read_pinhole(calib_dir / "undistorted_calib_0.txt")
    cam1 = T = None
    if (calib_dir / "undistorted_calib_stereo.txt").exists():
        T = read_stereo_extrinsics(calib_dir / "undistorted_calib_stereo.txt")
        p1 = calib_dir / "undistorted_calib_1.txt"
        cam1 = read_pinhole(p1) if p1.exists() else cam0
    camchain = None
    if (calib_dir / "camchain.yaml").exists():
        import yaml

        try:
            camchain = yaml.safe_load((calib_dir / "camchain.yaml").read_text())
        except yaml.YAMLError as exc:
            raise InputError(f"{calib_dir / 'camchain.yaml'}: garbled YAML: {exc}") from exc
        if not isinstance(camchain, dict) or "cam0" not in camchain:
            raise InputError(f"{calib_dir / 'camchain.yaml'}: no 'cam0' entry")
    return Calibration(cam0, cam1, T, camchain)


def read_times(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``times.txt``: (stamps_ns int64, exposure_ms) from ``ns seconds exposure_ms`` rows."""
    stamps, exposure, linenos = [], [], []
    for n, s in _lines(path):
        if s.startswith("#"):
            continue
        p = s.split()
        if len(p) != 3:
            raise InputError(f"{path}:{n}: expected 'ns seconds exposure', got {s!r}")
        stamps.append(_int_stamp(path, n, p[0]))
        exposure.append(_floats(path, n, p[2:3], ("exposure",))[0])
        linenos.append(n)
    if not stamps:
        raise InputError(f"{path}: no timestamps")
    st = np.array(stamps, dtype=np.int64)
    _check_ascending(path, st, linenos)
    return st, np.array(exposure)


def read_gnss_poses(path: Path) -> GnssPoses:
    """``GNSSPoses.txt``. The real header names 11 columns (``…, fusion_quality, v3``) while the rows
    carry 10: we parse by position — stamp, t xyz, q xyzw, scale[, fusion_quality] — and only require
    that a ``#`` header is there (it tells this format from the old one without stamps)."""
    lines = _lines(path)
    if not lines or not lines[0][1].startswith("#") or "timestamp" not in lines[0][1]:
        raise InputError(f"{path}: missing the '# timestamp_ns, tran_x, …' header line")
    stamps, vals, quality, linenos = [], [], [], []
    for n, s in lines[1:]:
        if s.startswith("#"):
            continue
        p = [f.strip() for f in s.split(",")]
        if len(p) < 9:
            raise InputError(f"{path}:{n}: {len(p)} columns; expected stamp, 3 translation, 4 quaternion, scale")
        stamps.append(_int_stamp(path, n, p[0]))
        v = _floats(path, n, p[1:10], GNSS_COLUMNS[1:])
        vals.append(v[:8])
        quality.append(int(v[8]) if len(v) > 8 else -1)
        linenos.append(n)
    if not stamps:
        raise InputError(f"{path}: no pose rows")
    st = np.array(stamps, dtype=np.int64)
    order = np.argsort(st, kind="stable")
    v = np.array(vals)
    T = _poses(path, linenos, v[:, :3], v[:, 3:7])
    if np.any(v[:, 7] <= 0):
        raise InputError(f"{path}:{linenos[int(np.argmax(v[:, 7] <= 0))]}: scale must be positive")
    _check_ascending(path, st[order], [linenos[i] for i in order])
    return GnssPoses(st[order], T[order], v[order, 7], np.array(quality)[order])


def read_vio_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``result.txt``: (stamps in float seconds, T_w_c VIO poses) from ``ts_s tx ty tz qx qy qz qw``."""
    ts, vals, linenos = [], [], []
    for n, s in _lines(path):
        if s.startswith("#"):
            continue
        p = s.split()
        if len(p) != 8:
            raise InputError(f"{path}:{n}: expected 'ts_s tx ty tz qx qy qz qw', got {len(p)} columns")
        v = _floats(path, n, p, ("ts_s", "tx", "ty", "tz", "qx", "qy", "qz", "qw"))
        ts.append(v[0])
        vals.append(v[1:])
        linenos.append(n)
    if not ts:
        raise InputError(f"{path}: no poses")
    v = np.array(vals)
    return np.array(ts), _poses(path, linenos, v[:, :3], v[:, 3:])


def read_transformations(path: Path) -> dict[str, np.ndarray | float]:
    """``Transformations.txt``: ``# name: …`` comment, then ``t_xyz, q_xyzw`` (→ 4×4) or one value
    (``GNSS scale``). Old files put blank lines between blocks, newer ones do not; both parse."""
    out: dict[str, np.ndarray | float] = {}
    name = None
    for n, s in _lines(path):
        if s.startswith("#"):
            name = s.lstrip("#").split(":")[0].strip()
            continue
        if name is None:
            raise InputError(f"{path}:{n}: values before any '# name' comment")
        v = _floats(path, n, s.replace(",", " ").split())
        if len(v) == 7:
            out[name] = pose_from_tq(v[:3], v[3:])
        elif len(v) == 1:
            out[name] = float(v[0])
        else:
            raise InputError(f"{path}:{n}: {name}: expected 7 values (t xyz, q xyzw) or 1, got {len(v)}")
        name = None
    return out


def _read_stamped_poses(path: Path) -> dict[int, np.ndarray]:
    """Truth poses ``ns tx ty tz qx qy qz qw`` → {stamp: T_w_c}."""
    stamps, vals, linenos = [], [], []
    for n, s in _lines(path):
        if s.startswith("#"):
            continue
        p = s.split()
        if len(p) != 8:
            raise InputError(f"{path}:{n}: expected 'ns tx ty tz qx qy qz qw'")
        stamps.append(_int_stamp(path, n, p[0]))
        vals.append(_floats(path, n, p[1:]))
        linenos.append(n)
    if not stamps:
        return {}
    v = np.array(vals)
    return dict(zip(stamps, _poses(path, linenos, v[:, :3], v[:, 3:])))


def read_ground_truth(rec_dir: Path, stamps_ns: np.ndarray) -> GroundTruth | None:
    """Synthetic truth (``ground_truth/poses.txt`` [+ ``poses_cam1.txt``], ``depth/cam0/<ns>.npy``)
    for every frame, or None when the recording has no ``ground_truth/`` folder."""
    gt = rec_dir / "ground_truth"
    if not gt.is_dir():
        return None

    def per_frame(path: Path) -> np.ndarray:
        poses = _read_stamped_poses(path)
        missing = [int(s) for s in stamps_ns if int(s) not in poses]
        if missing:
            raise InputError(f"{path}: no truth pose for {len(missing)} frame(s), first {missing[0]}")
        return np.stack([poses[int(s)] for s in stamps_ns])

    T0 = per_frame(gt / "poses.txt")
    T1 = per_frame(gt / "poses_cam1.txt") if (gt / "poses_cam1.txt").exists() else None
    depth = None
    if (gt / "depth" / "cam0").is_dir():
        depth = [gt / "depth" / "cam0" / f"{int(s)}.npy" for s in stamps_ns]
        missing = [p for p in depth if not p.is_file()]
        if missing:
            raise InputError(f"{len(missing)} truth depth file(s) missing, first {missing[0]}")
    return GroundTruth(T0, T1, depth)


def default_domain(rec_dir: Path) -> dict:
    """Domain labels: ``domain.json`` when present (synthetic), else what the folder name tells."""
    p = rec_dir / "domain.json"
    if p.exists():
        try:
            labels = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{p}: not valid JSON: {exc}") from exc
        if not isinstance(labels, dict):
            raise InputError(f"{p}: expected a JSON object of domain labels")
        return labels
    labels = {"dataset": "4seasons", "recording": rec_dir.name}
    m = re.search(r"(\d{4}-\d{2}-\d{2})_(\d{2})-(\d{2})-(\d{2})", rec_dir.name)
    if m:
        labels.update(date=m.group(1), time=f"{m.group(2)}:{m.group(3)}:{m.group(4)}")
    return labels


# --- pose initialisation (the paper's map initialisation) -----------------------------------------

def _match_stamps(query_ns: np.ndarray, ref_ns: np.ndarray, tol_ns: int) -> np.ndarray:
    """Index into ascending ``ref_ns`` of the nearest stamp to each query, −1 beyond ``tol_ns``."""
    i = np.clip(np.searchsorted(ref_ns, query_ns), 1, max(len(ref_ns) - 1, 1))
    lo = np.clip(i - 1, 0, len(ref_ns) - 1)
    hi = np.clip(i, 0, len(ref_ns) - 1)
    best = np.where(np.abs(ref_ns[lo] - query_ns) <= np.abs(ref_ns[hi] - query_ns), lo, hi)
    return np.where(np.abs(ref_ns[best] - query_ns) <= tol_ns, best, -1)


def _local_scale(k: int, anchor_t: np.ndarray, vio_anchor: np.ndarray, map_anchor: np.ndarray,
                 file_scale: np.ndarray) -> float:
    """VIO→map scale around anchor ``k``: Umeyama on the nearest anchors in time, widening the
    window until they span ``MIN_SPREAD_M``; the file's scale column when they never do."""
    n = len(anchor_t)
    for size in (LOCAL_SCALE_ANCHORS, 4 * LOCAL_SCALE_ANCHORS, n):
        idx = np.argsort(np.abs(anchor_t - anchor_t[k]), kind="stable")[: max(3, size)]
        if len(idx) >= 3:
            dst = map_anchor[idx, :3, 3]
            if np.sqrt(dst.var(0).sum()) >= MIN_SPREAD_M:
                s, _, _ = umeyama_alignment(vio_anchor[idx, :3, 3], dst)
                if np.isfinite(s) and s > 0:
                    return s
        if size >= n:
            break
    return float(file_scale[k])


def initialise_poses(frame_ns: np.ndarray, anchor_ns: np.ndarray, anchor_T: np.ndarray,
                     anchor_scale: np.ndarray, vio_ns: np.ndarray, vio_T: np.ndarray,
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses in ``map`` for frames (see the module docstring).

    ``anchor_T`` are metric anchor poses (M×4×4, stamps ascending), ``anchor_scale`` the file's scale
    column (fallback VIO→map scale), ``vio_ns``/``vio_T`` the VIO poses matched to stamps (any
    frame/unit). Returns (T_w_c N×4×4, is_anchor N, valid N); invalid frames have neither pose.
    """
    N = len(frame_ns)
    T = np.tile(np.eye(4), (N, 1, 1))
    a_idx = _match_stamps(frame_ns, anchor_ns, 0) if len(anchor_ns) else np.full(N, -1)
    is_anchor = a_idx >= 0
    T[is_anchor] = anchor_T[a_idx[is_anchor]]
    valid = is_anchor.copy()

    def vio_of(ns: np.ndarray) -> np.ndarray:
        return _match_stamps(ns, vio_ns, 0) if len(vio_ns) else np.full(len(ns), -1)

    # anchors usable for placing VIO motion: those with a VIO pose at the same stamp
    av = vio_of(anchor_ns)
    use = av >= 0
    if not use.any():
        return T, is_anchor, valid
    a_ns, a_T, a_V, a_s = anchor_ns[use], anchor_T[use], vio_T[av[use]], anchor_scale[use]
    scale_cache: dict[int, float] = {}

    def place(k: int, V_f: np.ndarray) -> np.ndarray:
        if k not in scale_cache:
            scale_cache[k] = _local_scale(k, a_ns.astype(np.float64), a_V, a_T, a_s)
        rel = invert(a_V[k]) @ V_f
        rel[:3, 3] *= scale_cache[k]
        return a_T[k] @ rel

    fv = vio_of(frame_ns)
    for i in np.flatnonzero(~is_anchor & (fv >= 0)):
        V_f = vio_T[fv[i]]
        after = int(np.searchsorted(a_ns, frame_ns[i]))
        if after == 0 or after == len(a_ns):
            T[i] = place(0 if after == 0 else len(a_ns) - 1, V_f)
        else:
            b = after - 1
            w = (frame_ns[i] - a_ns[b]) / (a_ns[after] - a_ns[b])
            T[i] = interpolate_poses(np.array([0.0, 1.0]), np.stack([place(b, V_f), place(after, V_f)]),
                                     np.array([w]))[0]
        valid[i] = True
    return T, is_anchor, valid


# --- the recording --------------------------------------------------------------------------------

def _image_stamps(cam_dir: Path) -> dict[int, Path]:
    return {int(p.stem): p for p in cam_dir.glob("*.png") if p.stem.isdigit()} if cam_dir.is_dir() else {}


def read_recording(rec_dir: Path, calib_dir: Path) -> Recording:
    """Read and check a whole recording (no image decoding); raises InputError on bad input."""
    rec_dir, calib_dir = Path(rec_dir), Path(calib_dir)
    if not rec_dir.is_dir():
        raise InputError(f"recording {rec_dir} does not exist or is not a directory")
    need = [rec_dir / "times.txt", rec_dir / "undistorted_images" / "cam0"]
    missing = [str(p.relative_to(rec_dir)) for p in need if not p.exists()]
    if missing:
        raise InputError(f"{rec_dir} is not a 4Seasons recording: missing {', '.join(missing)}")
    calib = read_calibration(calib_dir)
    times_ns, exposure = read_times(rec_dir / "times.txt")

    images = {cam: _image_stamps(rec_dir / "undistorted_images" / cam) for cam in CAMS}
    has0 = np.array([int(s) in images["cam0"] for s in times_ns])
    if (~has0).any():
        logger.warning("%s: %d of %d times.txt stamps have no cam0 image: skipped",
                       rec_dir.name, int((~has0).sum()), len(times_ns))
    unlisted = len(set(images["cam0"]) - set(times_ns.tolist()))
    if unlisted:
        logger.warning("%s: %d cam0 images are not in times.txt: ignored", rec_dir.name, unlisted)
    frame_ns, exposure = times_ns[has0], exposure[has0]
    if not len(frame_ns):
        raise InputError(f"{rec_dir}: no times.txt stamp has an image in undistorted_images/cam0")

    gnss_path = rec_dir / "GNSSPoses.txt"
    gnss = read_gnss_poses(gnss_path) if gnss_path.exists() else None
    if gnss is None:
        logger.warning("%s: no GNSSPoses.txt: no anchors", rec_dir.name)
    vio_ns, vio_T = np.zeros(0, np.int64), np.zeros((0, 4, 4))
    if (rec_dir / "result.txt").exists():
        vio_s, vio_T_all = read_vio_poses(rec_dir / "result.txt")
        ref = np.union1d(times_ns, gnss.stamps_ns if gnss is not None else np.zeros(0, np.int64))
        j = _match_stamps(np.round(vio_s * 1e9).astype(np.int64), ref, VIO_MATCH_TOL_NS)
        if (j < 0).any():
            logger.warning("%s: %d result.txt poses match no frame within 2 ms: ignored", rec_dir.name, int((j < 0).sum()))
        vio_ns, keep = np.unique(ref[j[j >= 0]], return_index=True)
        vio_T = vio_T_all[j >= 0][keep]

    if gnss is not None:
        T, is_anchor, valid = initialise_poses(frame_ns, gnss.stamps_ns, gnss.metric(), gnss.scale, vio_ns, vio_T)
    else:
        T, is_anchor, valid = initialise_poses(frame_ns, np.zeros(0, np.int64), np.zeros((0, 4, 4)),
                                               np.zeros(0), vio_ns, vio_T)
    if (~valid).any():
        logger.warning("%s: %d frame(s) have neither a GNSS nor a VIO pose: skipped", rec_dir.name, int((~valid).sum()))
    if not valid.any():
        raise InputError(f"{rec_dir}: no frame has a pose (GNSSPoses.txt / result.txt)")
    frame_ns, exposure, T, is_anchor = frame_ns[valid], exposure[valid], T[valid], is_anchor[valid]

    paths: dict[str, list[Path | None]] = {"cam0": [images["cam0"][int(s)] for s in frame_ns]}
    if calib.cam1 is not None and images["cam1"]:
        paths["cam1"] = [images["cam1"].get(int(s)) for s in frame_ns]
        n_miss = sum(p is None for p in paths["cam1"])
        if n_miss:
            logger.warning("%s: %d frame(s) have no cam1 image: only cam0 imported for them", rec_dir.name, n_miss)
    elif images["cam1"]:
        logger.warning("%s: cam1 images but no undistorted_calib_stereo.txt in %s: cam1 not imported",
                       rec_dir.name, calib_dir)
    transformations = read_transformations(rec_dir / "Transformations.txt") \
        if (rec_dir / "Transformations.txt").exists() else {}
    logger.info("%s: %d frames, %d GNSS anchors, %d placed from VIO", rec_dir.name, len(frame_ns),
                int(is_anchor.sum()), int((~is_anchor).sum()))
    return Recording(rec_dir, calib, frame_ns, paths, T, is_anchor, exposure, default_domain(rec_dir),
                     transformations, read_ground_truth(rec_dir, frame_ns))
