"""Every result names the code it came from: ``versions()['kth_commit']`` is the checkout's git commit."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GIT = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-c", "init.defaultBranch=main"]


def _commit_of(tree: Path) -> str:
    """``code_commit()`` of a ``protocol/versions.py`` copied into ``tree``, in a fresh interpreter."""
    code = "from protocol.versions import code_commit; print(code_commit())"
    r = subprocess.run([sys.executable, "-c", code], cwd=tree, capture_output=True, text=True, timeout=60,
                       env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(tree)})
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def test_the_commit_is_the_checkouts_head_and_dirty_when_a_tracked_file_changed(tmp_path):
    (tmp_path / "protocol").mkdir()
    shutil.copy(ROOT / "protocol" / "versions.py", tmp_path / "protocol" / "versions.py")
    assert _commit_of(tmp_path) == "unknown"  # not a git checkout
    for args in (["init", "-q"], ["add", "protocol/versions.py"], ["commit", "-q", "-m", "x"]):
        subprocess.run([*GIT, *args], cwd=tmp_path, check=True)
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True, text=True,
                          check=True).stdout.strip()
    assert _commit_of(tmp_path) == head and len(head) == 40
    (tmp_path / "untracked.txt").write_text("x")  # untracked files do not make the code differ
    assert _commit_of(tmp_path) == head
    with open(tmp_path / "protocol" / "versions.py", "a") as f:
        f.write("# changed\n")
    assert _commit_of(tmp_path) == head + "+dirty"
