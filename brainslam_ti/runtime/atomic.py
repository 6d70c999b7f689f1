"""Atomic file writes: produce a file under a temporary name beside its target, rename it into place at the end;
SIGTERM turned into an exception so that the temporary files are removed on that exit path too.

A signal's exception can be lost: raised inside a library call that swallows exceptions (a bare `except`, a
weakref callback). So the signal is also recorded, and `check_interrupted` raises it again at safe points (the
long loops, every atomic rename, the end of a command): an interrupted run never completes a write nor reports
success.
"""

from __future__ import annotations

import os
import signal
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp", interruptible: bool = True) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it over `path` when the block succeeds, delete it
    when the block raises. A reader of `path` sees the old file or the complete new one, never half of one.
    interruptible: a signal received before the rename stops it (`check_interrupted`); False for a record that
    an interrupted run must still leave (the stream's summary of how it ended)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    os.chmod(tmp, default_mode())  # mkstemp makes 0600; give the file the permissions of a normal open()
    try:
        yield Path(tmp)
        if interruptible:
            check_interrupted()
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def default_mode() -> int:
    """Permissions a newly created file gets from open() under the current umask (0o666 & ~umask)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


class Terminated(BaseException):
    """SIGTERM (or SIGHUP) received: raised in the main thread by `signals_as_exceptions`, so that `finally`
    blocks and `atomic_path` clean up as on Ctrl-C. A BaseException, so `except Exception` does not swallow it."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"terminated by {signal.Signals(signum).name}")
        self.signum = signum


#: Signals received inside `signals_as_exceptions` blocks, first first (cleared when the outermost block ends).
_RECEIVED: list[int] = []
_DEPTH = [0]


def _exception(signum: int) -> BaseException:
    return KeyboardInterrupt() if signum == signal.SIGINT else Terminated(signum)


def check_interrupted() -> None:
    """Raise again the first signal received within `signals_as_exceptions` (KeyboardInterrupt for SIGINT,
    else Terminated), in case the exception its handler raised was swallowed; a safe point of a long loop."""
    if _RECEIVED:
        raise _exception(_RECEIVED[0])


@contextmanager
def signals_as_exceptions() -> Iterator[None]:
    """Within the block, SIGTERM and SIGHUP raise `Terminated` in the main thread (Python's default for them
    is to die at once, leaving temporary files behind) and SIGINT KeyboardInterrupt, each recorded for
    `check_interrupted`; the previous handlers are restored afterwards. Outside the main thread (where Python
    allows no handlers) the block runs unchanged."""
    def handler(signum, frame):
        _RECEIVED.append(signum)
        raise _exception(signum)

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)}
    _DEPTH[0] += 1
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
        _DEPTH[0] -= 1
        if not _DEPTH[0]:
            _RECEIVED.clear()
