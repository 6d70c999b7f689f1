"""One writer per output folder: `folder_lock` holds an exclusive lock (fcntl.flock) on a lock file beside the
folder while a command writes into it, so a second run given the same folder is refused by name instead of
interleaving its rows with the first's. The operating system drops the lock when its holder dies, so a lock
file left by a killed run is taken over, never a reason to refuse."""

from __future__ import annotations

import fcntl
import json
import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from .paths import OutputError


def lock_path(folder: str | Path) -> Path:
    """The lock file of `folder`: a hidden file beside it (`.NAME.lock`), so the folder need not exist yet."""
    folder = Path(folder).resolve()
    return folder.parent / f".{folder.name}.lock"


@contextmanager
def folder_lock(folder: str | Path, command: str, flag: str = "--out") -> Iterator[Path]:
    """Hold the lock of `folder` for the block (OutputError naming the holder's pid and command when another run
    holds it); the lock file is removed when the block ends, however it ends."""
    path = lock_path(folder)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read(fd)
            os.close(fd)
            raise OutputError(f"{flag} {folder} is being written by another run ({holder}); wait for it to end or "
                              f"give another folder (lock file {path})") from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:  # the previous holder removed it between our open and our lock
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": os.getpid(), "command": command,
                                 "since": time.strftime("%Y-%m-%d %H:%M:%S")}).encode())
        yield path
    finally:
        path.unlink(missing_ok=True)
        os.close(fd)


def _read(fd: int) -> str:
    """The holder described by a lock file's content (pid, command, start time), or 'unknown' if unreadable."""
    try:
        info = json.loads(os.pread(fd, 4096, 0) or b"{}")
        return f"pid {info['pid']}: brainslam-ti {info['command']}, since {info['since']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "unknown"
