"""One writer per run folder and per cache file: an OS file lock.

``fcntl.flock`` on a lock file beside what is written. The operating system
releases the lock when its process ends, however it ends (a crash, SIGKILL),
so a lock file left by a dead process is stale by construction: the next
writer takes it over and says whose it was. The file holds the holder's pid,
so that a refused writer can name it.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from pathlib import Path
from .errors import EpiOrmError


class LockError(EpiOrmError, OSError):
    """Another process holds the lock; the message names the path and its pid."""


def _read_pid(path: Path) -> str:
    try:
        return path.read_text().strip() or "unknown"
    except OSError:
        return "unknown"


@contextlib.contextmanager
def exclusive(path, what: str, log=print):
    """Hold an exclusive lock on ``path`` (created if missing) meanwhile.

    Args:
        path: the lock file (e.g. ``<run-dir>/.lock``, ``<cache>.lock``).
        what: what it protects, for the messages ("run folder runs/x").
        log: where the take-over of a stale lock is reported.

    Raises:
        LockError: another live process holds it (refused at once, not waited for).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise
            raise LockError(f"{what} is in use by process {_read_pid(path)} (lock {path}); "
                            "wait for it to finish or stop it") from None
        previous = _read_pid(path)
        if previous not in ("unknown", str(os.getpid())):
            log(f"{what}: stale lock of process {previous} (no longer running) taken over")
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        try:
            yield
        finally:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)   # releases the lock
