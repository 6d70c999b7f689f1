"""Logging set-up of the command line: the library logs to module loggers ("brainslam_ti.*", "synth.*") and
never prints; `configure` shows warnings (info with -v, debug with -vv) on stderr and everything from debug up in
an optional log file."""

from __future__ import annotations

import logging
from pathlib import Path

#: The loggers `configure` attaches handlers to.
PACKAGES = ("brainslam_ti", "synth")
_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def configure(verbosity: int = 0, log_file: str | Path | None = None) -> list[logging.Handler]:
    """Attach a stderr handler (WARNING, INFO for verbosity 1, DEBUG for 2 or more) and, with log_file, a file
    handler (DEBUG, appended) to the package loggers. Returns the handlers, for `unconfigure`."""
    console = logging.StreamHandler()
    console.setLevel(logging.WARNING if verbosity <= 0 else logging.INFO if verbosity == 1 else logging.DEBUG)
    console.setFormatter(logging.Formatter("%(levelname)s: %(message)s"))
    handlers: list[logging.Handler] = [console]
    if log_file is not None:
        handler = _file_handler(Path(log_file))
        handler.setLevel(logging.DEBUG)
        handler.setFormatter(logging.Formatter(_FORMAT))
        handlers.append(handler)
    for name in PACKAGES:
        logger = logging.getLogger(name)
        logger.setLevel(min(h.level for h in handlers))
        for h in handlers:
            logger.addHandler(h)
    return handlers


def _file_handler(path: Path) -> logging.FileHandler:
    """A handler appending to `path` (its folder created); ValueError naming --log-file when it cannot be opened
    (a folder, a path under a file, no permission)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return logging.FileHandler(path, encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"--log-file {path}: cannot be opened for appending ({exc.strerror or exc})") from None


def unconfigure(handlers: list[logging.Handler]) -> None:
    """Detach and close handlers returned by `configure` (the CLI's main does so on return)."""
    for name in PACKAGES:
        for h in handlers:
            logging.getLogger(name).removeHandler(h)
    for h in handlers:
        h.close()
