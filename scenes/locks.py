"""Advisory locks on outputs: one writer per run folder or predictions file.

``fcntl.flock`` on a hidden lock file beside the output, taken without waiting: a
second writer gets one clear line naming the holder's PID instead of interleaving its
lines with the first. The kernel drops the lock when the holder dies (kill -9
included), so a stale lock file never blocks a resumed run.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from scenes.errors import OutputLockedError


def lock_path(target: str | Path) -> Path:
    """The lock file of ``target``: ``.<name>.lock`` beside a file, ``.udav.lock`` inside a folder."""
    target = Path(target)
    if target.is_dir():
        return target / ".udav.lock"
    return target.parent / f".{target.name}.lock"


@contextmanager
def output_lock(target: str | Path) -> Iterator[Path]:
    """Hold the advisory lock of ``target`` for the duration of the block."""
    path = lock_path(target)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or None
            raise OutputLockedError(target, holder and f"PID {holder}") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        try:
            yield path
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
