"""A git revision checked out beside the working tree, for the benchmarks' ``--compare REV`` modes."""
from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import tempfile
from typing import Iterator

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@contextlib.contextmanager
def checkout(rev: str) -> Iterator[str]:
    """``git worktree add --detach`` of ``rev`` in a temporary folder (removed afterwards); yields its path."""
    tmp = tempfile.mkdtemp(prefix="torchact-compare-")
    path = os.path.join(tmp, "rev")
    try:
        subprocess.run(["git", "-C", HERE, "worktree", "add", "--detach", path, rev], check=True, capture_output=True)
        yield path
    finally:
        subprocess.run(["git", "-C", HERE, "worktree", "remove", "--force", path], capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
