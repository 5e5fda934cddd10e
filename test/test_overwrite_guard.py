"""``--overwrite`` replaces only what we wrote: our marker or the format's own files qualify; a foreign
directory, ``/``, ``$HOME``, the current directory's git repository root (and any directory above the
current one) are refused with a reason, before anything is written, and left intact."""
from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from icdc_ros.cli import main as icdc
from icdc_ros.utils import (OUTPUT_KINDS, OUTPUT_MARKER, InputError, atomic_path, check_output_path,
                            replace_refusal, write_output_marker)

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "P1" / "P1_dusk"


def foreign(root: Path) -> Path:
    root.mkdir(parents=True)
    (root / "thesis.tex").write_text("years of work")
    return root


def test_marker_written_by_atomic_path_qualifies_for_its_kind(tmp_path):
    out = tmp_path / "data"
    with atomic_path(out, "correspondences") as tmp:
        tmp.mkdir()
        (tmp / "x.txt").write_text("1")
    assert (out / OUTPUT_MARKER).read_text().splitlines()[0] == "correspondences"
    check_output_path(out, True, "correspondences")
    check_output_path(out, True)  # any kind of ours
    with pytest.raises(InputError, match=r"marker says it is a 'correspondences' output, not a benchmark result"):
        check_output_path(out, True, "benchmark")
    # a file output carries no marker; a second atomic_path replaces the directory and keeps the marker
    with atomic_path(tmp_path / "f.bin") as tmp:
        tmp.write_bytes(b"1")
    assert (tmp_path / "f.bin").read_bytes() == b"1"
    with atomic_path(out, "correspondences") as tmp:
        tmp.mkdir()
    assert sorted(p.name for p in out.iterdir()) == [OUTPUT_MARKER]
    with pytest.raises(ValueError, match="unknown output kind 'corr'"):
        check_output_path(out, True, "corr")


@pytest.mark.parametrize("kind, rel, data", [
    ("import-4seasons", "metadata.yaml", b"rosbag2_bagfile_information:\n  version: 9\n"),
    ("correspondences", "manifest.jsonl", b'{"pair": "a"}\n'),
    ("refine-map", "joint/poses.txt", b"P1_dusk/cam0/1 0 0 0 0 0 0 1\n"),
    ("localize", "poses.txt", b"P1_dusk/cam0/1 0 0 0 0 0 0 1\n"),
    ("train-nerf", "P1_dusk/blocks.json", b'{"blocks": []}'),
    ("render-depth", "P1_dusk/cam0/intrinsics.json", b'{"fx": 1}'),
    ("render-depth", "cam0/123.npy", b"\x93NUMPY\x01\x00"),
    ("benchmark", "results.json", b"{}"),
    ("experiment", "run.json", b"{}"),
    ("experiment", "report.json", b"{}"),
    ("nerf-export", "transforms.json", b"{}"),
])
def test_format_files_qualify_without_marker(tmp_path, kind, rel, data):
    out = foreign(tmp_path / "out")
    (out / rel).parent.mkdir(parents=True, exist_ok=True)
    (out / rel).write_bytes(data)
    check_output_path(out, True, kind)
    check_output_path(out, True)
    other = "benchmark" if kind != "benchmark" else "correspondences"
    assert replace_refusal(out, other).startswith(f"not {OUTPUT_KINDS[other].what}")


def test_features_h5_file_qualifies_other_files_do_not(tmp_path):
    h5 = tmp_path / "features.h5"
    with h5py.File(h5, "w") as f:
        f.create_dataset("img.png/keypoints", data=np.zeros((1, 2), np.float32))
    check_output_path(h5, True, "extract")
    txt = tmp_path / "notes.h5"
    txt.write_text("not hdf5")
    with pytest.raises(InputError, match=r"refusing to overwrite .*notes.h5: not an HDF5 features file"):
        check_output_path(txt, True, "extract")
    with pytest.raises(InputError, match="it is a file, not a correspondence dataset"):
        check_output_path(h5, True, "correspondences")
    with pytest.raises(InputError, match="no .icdc_output marker, no manifest.jsonl"):
        check_output_path(foreign(tmp_path / "d"), True, "correspondences")


def test_foreign_directory_refused_and_left_intact(tmp_path):
    out = foreign(tmp_path / "mine")
    (out / "metadata.yaml").write_text("title: my notes\n")  # a yaml that is no bag's
    with pytest.raises(InputError, match="exists; pass --overwrite"):
        check_output_path(out, False)
    for kind in (None, "import-4seasons"):
        with pytest.raises(InputError, match=rf"refusing to overwrite {out}: not .* \(no \.icdc_output marker, "
                                             r"no metadata\.yaml"):
            check_output_path(out, True, kind)
    # atomic_path refuses too (callers that skipped the check): after the work, before the rename
    with pytest.raises(InputError, match="refusing to overwrite"):
        with atomic_path(out, "correspondences") as tmp:
            tmp.mkdir()
            (tmp / "manifest.jsonl").write_text("")
    assert sorted(p.name for p in out.iterdir()) == ["metadata.yaml", "thesis.tex"]
    assert (out / "thesis.tex").read_text() == "years of work"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]  # no temporary left behind
    # an empty directory holds nothing to lose
    (tmp_path / "empty").mkdir()
    check_output_path(tmp_path / "empty", True, "correspondences")


def test_root_and_home_always_refused(tmp_path, monkeypatch):
    with pytest.raises(InputError, match="refusing to overwrite /: it is the filesystem root"):
        check_output_path(Path("/"), True)
    home = tmp_path / "home" / "me"
    home.mkdir(parents=True)
    write_output_marker(home, "correspondences")  # even when it looks like ours
    (home / "manifest.jsonl").write_text("")
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(InputError, match=r"it is \$HOME"):
        check_output_path(home, True, "correspondences")
    with pytest.raises(InputError, match=r"it holds \$HOME"):
        check_output_path(home.parent, True)
    assert (home / "manifest.jsonl").is_file()


def test_repository_root_and_cwd_ancestors_refused(tmp_path, monkeypatch):
    repo = tmp_path / "repo"
    (repo / ".git").mkdir(parents=True)
    (repo / "src").mkdir()
    for d in (repo, repo / "src"):
        write_output_marker(d)
    monkeypatch.chdir(repo / "src")
    with pytest.raises(InputError, match=r"refusing to overwrite \.\. \(.*repo\): it is the git repository root "
                                         r"of the current directory"):
        check_output_path(Path(".."), True)
    with pytest.raises(InputError, match="it is the current directory"):
        check_output_path(Path("."), True)
    with pytest.raises(InputError, match="it holds the current directory"):
        check_output_path(tmp_path, True)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(InputError, match="it is a git repository"):  # not above the cwd, still refused
        check_output_path(repo, True)
    if (REPO / ".git").exists():  # this project's checkout (a source tarball has no .git)
        with pytest.raises(InputError, match="git repository"):
            check_output_path(REPO, True)
    assert (repo / ".git").is_dir() and (repo / "src").is_dir()


def test_cli_overwrite_refuses_foreign_replaces_own(tmp_path):
    def run(out: Path, *extra: str) -> int:
        return icdc(["correspondences", "--bags", str(BAG), "--source", "homography", "--ref-spacing-m", "12",
                     "--out", str(out), *extra])

    theirs = foreign(tmp_path / "theirs")
    assert run(theirs, "--overwrite") == 2
    assert [p.name for p in theirs.iterdir()] == ["thesis.tex"]
    assert (theirs / "thesis.tex").read_text() == "years of work"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["theirs"]  # nothing written beside it

    ours = tmp_path / "ours"
    assert run(ours) == 0
    assert (ours / OUTPUT_MARKER).read_text().startswith("correspondences\n")
    (ours / "stale.txt").write_text("from the old run")
    first = json.loads((ours / "report.json").read_text())
    assert run(ours, "--overwrite") == 0
    assert not (ours / "stale.txt").exists()  # replaced whole, not merged
    assert json.loads((ours / "report.json").read_text())["pairs"] == first["pairs"] > 0
    assert (ours / "manifest.jsonl").is_file() and (ours / OUTPUT_MARKER).is_file()
