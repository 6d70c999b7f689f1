"""The one rule for where a command may write: never over one of its inputs, and only into a folder that can be
written. Both are checked before any work, so a refusal costs nothing and leaves every file as it was."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Iterable


class OutputError(ValueError):
    """An output that would replace an input, or that cannot be written where it is asked for (a usage error)."""


def _same(a: Path, b: Path) -> bool:
    """Whether a and b name one file or folder: the same inode (os.path.samefile: hard links, symbolic links)
    or, when either does not exist yet, the same absolute path once resolved."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return a.resolve() == b.resolve()


def refuse_output_over_inputs(out: str | Path, inputs: Iterable[tuple[str, str | Path]], flag: str = "--out",
                              replaces: bool = True) -> None:
    """OutputError when output `out` (given as `flag`) is one of `inputs` ((name, path) pairs, e.g. ('session', p)):
    the same path or the same inode. With `replaces` (an output written anew, not appended to), an existing `out`
    inside an input folder is refused too: writing it would replace a file of that input (a recording folder, a
    map run's folder)."""
    out = Path(out)
    for name, path in inputs:
        path = Path(path)
        if _same(out, path):
            raise OutputError(f"{flag} {out} is the {name} {path}: writing it would overwrite that input; give "
                              "another name")
        if replaces and path.is_dir() and out.exists() and not out.is_dir() and path.resolve() in out.resolve().parents:
            raise OutputError(f"{flag} {out} would replace a file inside the {name} folder {path}; give a name "
                              "outside it (or move that file away first)")


def check_writable_folder(path: str | Path, flag: str = "--out", given: str | Path | None = None) -> Path:
    """The nearest existing folder at or above `path` (where a file or folder `path` would be created), after
    checking that it is a folder this process can create files in; OutputError naming `flag` and `given` (the
    output as given, default `path`) otherwise."""
    path = Path(path)
    given = path if given is None else given
    for p in (path, *path.parents):
        if not p.exists():
            continue
        if not p.is_dir():
            raise OutputError(f"{flag} {given}: {p} is a file, not a folder, so nothing can be written there")
        try:
            with tempfile.TemporaryFile(dir=p):
                pass
        except OSError as exc:
            raise OutputError(f"{flag} {given}: the folder {p} cannot be written ({exc.strerror or exc})") from None
        return p
    raise OutputError(f"{flag} {given}: no existing folder above it")  # unreachable for a relative path (cwd)
