"""Export a block's training frames as nerfstudio's ``transforms.json`` (+ images/ PNGs), so the same block
can be trained with nerfstudio's depth-nerfacto and its depth read back through
``icdc correspondences --source depth:DIR`` (docs/design.md §5 depth files). nerfstudio's camera convention is
OpenGL (x right, y up, z back): transform_matrix = T_w_c · diag(1, −1, −1, 1). Intrinsics: nerfstudio
puts pixel centres at +0.5, so cx, cy get +0.5 here.

``python -m icdc_ros.nerf.export --nerf NERF_DIR --bag BAG --block block_000 --out DIR``
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from icdc_ros.data import bagio
from icdc_ros.nerf import manifest as mf
from icdc_ros.utils import InputError, atomic_path, check_output_path

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def export_transforms(nerf_dir: Path, bag: Path, block: str, out: Path) -> Path:
    from icdc_ros.nerf.inputs import load_frames

    traj = bagio.bag_trajectory(bag)
    man = mf.read_json(mf.traj_dir(nerf_dir, traj) / f"{block}.json", f"block manifest of {traj}")
    wanted = set(man["frames"])
    fr = load_frames(bag)
    idx = [i for i, n in enumerate(fr.names) if n in wanted]
    if not idx:
        raise InputError(f"{bag}: none of {traj}/{block}'s training frames are in this bag")
    cam = fr.cameras[idx[0]]
    with atomic_path(out, "nerf-export") as tmp:
        (tmp / "images").mkdir(parents=True)
        frames = []
        for i in idx:
            _, c, stamp = bagio.parse_frame_identity(fr.names[i])
            rel = f"images/{c}_{stamp}.png"
            cv2.imwrite(str(tmp / rel), fr.images[i] if fr.images[i].ndim == 2 else fr.images[i][..., ::-1])
            frames.append({"file_path": rel, "transform_matrix": (fr.T_w_c[i] @ GL_FROM_CV).tolist(),
                           "icdc_frame": fr.names[i]})
        doc = {"camera_model": "OPENCV", "fl_x": cam.fx, "fl_y": cam.fy, "cx": cam.cx + 0.5, "cy": cam.cy + 0.5,
               "w": cam.width, "h": cam.height, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames,
               "icdc_block": block, "icdc_traj": traj, "icdc_held_out": man.get("held_out", [])}
        (tmp / "transforms.json").write_text(json.dumps(doc, indent=1))
    return out / "transforms.json"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--nerf", required=True, type=Path)
    p.add_argument("--bag", required=True, type=Path)
    p.add_argument("--block", default="block_000")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    check_output_path(a.out, a.overwrite, "nerf-export")
    print(export_transforms(a.nerf, a.bag, a.block, a.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
