"""The committed docs and reports hold no absolute machine paths (a user's clone has no /work, /tmp run or home
directory of ours), and the report writers write none."""
from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest

from icdc_ros.utils import display_path, display_paths

# an absolute path on a machine: POSIX roots a clone never shares, or a Windows drive. Not preceded by a word
# character, '/', '.', '$' or '~', so URLs (https://host/tmp/x), relative paths (runs/tmp/x, ../shared) and
# placeholders ($TMPDIR/x, ~/.cache) pass.
MACHINE_PATH = re.compile(r"(?<![\w/.$~-])/(?:work|tmp|home|root|Users|mnt|private/var|var/folders)/"
                          r"|(?<![\w\\])[A-Za-z]:\\{1,2}[\w.]")
DOCS = re.compile(r"^(README\.md|docs/.+\.md|bench/.+\.(md|json|csv))$")


def _checked_files(repo: Path) -> list[Path]:
    try:
        out = subprocess.run(["git", "-C", str(repo), "ls-files", "--cached", "--others", "--exclude-standard"],
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [repo / f for f in sorted(set(out.splitlines())) if DOCS.match(f) and (repo / f).is_file()]


def machine_paths(text: str) -> list[tuple[int, str]]:
    """(line number, line) of every line of ``text`` that holds an absolute machine path."""
    return [(i, line.strip()[:160]) for i, line in enumerate(text.splitlines(), 1) if MACHINE_PATH.search(line)]


def test_the_pattern_finds_machine_paths_and_spares_urls():
    bad = ["/work/shared/data/r2d2/r2d2_WASF_N16.pt", "see /tmp/q6/map", '"/home/u/x"', "`/root/a`",
           "/Users/me/icdc", r"C:\Users\me", r'"C:\\data\\x"', "(/mnt/data/x)"]
    good = ["https://github.com/naver/r2d2/raw/master/models/r2d2_WASF_N16.pt", "http://host/tmp/x",
            "bags/P1/P1_sunny", "../shared/data/r2d2", "$TMPDIR/q6/map", "~/.cache/icdc_ros/", "runs/tmp/x",
            "/clock", "camera/image_raw", "a/b: c"]
    assert all(machine_paths(s) for s in bad), [s for s in bad if not machine_paths(s)]
    assert not any(machine_paths(s) for s in good), [s for s in good if machine_paths(s)]


def test_committed_docs_and_reports_hold_no_machine_paths(repo_root):
    files = _checked_files(Path(repo_root))
    assert any(f.name == "README.md" for f in files)
    hits = [f"{f.relative_to(repo_root)}:{i}: {line}" for f in files
            for i, line in machine_paths(f.read_text(encoding="utf-8", errors="replace"))]
    assert not hits, "absolute machine paths (write them repo-relative):\n" + "\n".join(hits)


def test_display_path_is_never_absolute(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bags" / "P1").mkdir(parents=True)
    run = tmp_path.parent / f"{tmp_path.name}_run"
    elsewhere = Path("/nonexistent-icdc/x/r2d2_WASF_N16.pt")
    assert display_path(tmp_path / "bags" / "P1") == "bags/P1"                      # inside the working directory
    assert display_path(run / "online" / "latest.pt", run) == "online/latest.pt"  # inside the run directory
    assert display_path(elsewhere) == "r2d2_WASF_N16.pt"                           # elsewhere: the file name
    assert display_path("bags/P1") == "bags/P1"
    report = {"bags": [str(tmp_path / "bags" / "P1")], "ckpt": str(run / "c.pt"), "topic": "/clock",
              "weights": tmp_path / "bags", "why": "weights /nonexistent-icdc/w.pt not found", "n": 3}
    shown = display_paths(report, run)
    assert shown == {"bags": ["bags/P1"], "ckpt": "c.pt", "topic": "/clock", "weights": "bags",
                     "why": report["why"], "n": 3}
    assert not machine_paths(json.dumps(display_paths({"w": str(Path.home())})))
