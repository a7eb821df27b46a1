"""Locks across processes: the runners that share an evidence root, and the report rewriting its tables."""

from __future__ import annotations

import fcntl
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` across processes (and threads, each opening it anew);
    released when the file closes, or when the process dies."""
    with open(path, "w") as guard:
        fcntl.flock(guard, fcntl.LOCK_EX)
        yield


def root_lock(root: Path):
    """Hold an exclusive lock on an evidence root's rows across processes: the runners that share a
    root, and ``benchmarks.harness.report`` rewriting its tables, take turns."""
    return file_lock(root / ".results.lock")
