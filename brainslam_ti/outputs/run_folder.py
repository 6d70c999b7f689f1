"""The one writer of run outputs: strict JSON files written atomically, and run folders written as a whole.

A `RunFolder` stages every file of a run in a hidden folder inside the output folder (`STAGING_PREFIX` + the
process id) and moves them in only when the whole run has succeeded, so nothing is half-written there; the
staging folders of runs that died are removed by the next run into the same folder.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ..runtime.atomic import atomic_path, check_interrupted

#: Name prefix of the staging folders inside an output folder: .staging-<pid>-<random>.
STAGING_PREFIX = ".staging-"


def strict_json(obj):
    """obj with every non-finite float replaced by None, so the JSON written is strict (no bare NaN)."""
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def json_text(obj, indent: int = 2) -> str:
    """Strict JSON text of obj (non-finite floats as null, numpy scalars as numbers)."""
    return json.dumps(strict_json(obj), indent=indent, allow_nan=False)


def write_json(obj, path: str | Path, indent: int = 2, interruptible: bool = True) -> Path:
    """Write obj as strict JSON (`json_text`) to path atomically (interruptible: see `atomic_path`)."""
    with atomic_path(path, interruptible=interruptible) as tmp:
        tmp.write_text(json_text(obj, indent))
    return Path(path)


def write_csv(path: str | Path, header: str, rows: np.ndarray) -> None:
    """rows (N, K) as CSV with a header line, 6 decimals."""
    np.savetxt(path, rows, delimiter=",", header=header, comments="", fmt="%.6f")


def remove_stale_staging(out_dir: Path) -> list[Path]:
    """Delete the staging folders in out_dir left by runs that died without cleaning up (killed, e.g. by the
    kernel for memory): those whose process id is no longer running. Returns the folders removed."""
    removed = []
    for folder in out_dir.glob(f"{STAGING_PREFIX}*"):
        pid = folder.name[len(STAGING_PREFIX):].split("-")[0]
        if folder.is_dir() and not (pid.isdigit() and _running(int(pid))):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        pass
    return True


class RunFolder:
    """`with RunFolder(out_dir) as run:` write files under `run.stage` (or with `run.json`, `run.csv`), then
    `run.commit()` moves them all into out_dir; leaving the block removes the staging folder either way, and
    out_dir too when this run created it and leaves it empty (a failed run leaves no empty folder behind)."""

    def __init__(self, out_dir: str | Path):
        self.out_dir = Path(out_dir)
        self.stage: Path | None = None
        self.created = False

    def __enter__(self) -> "RunFolder":
        self.created = not self.out_dir.exists()
        self.out_dir.mkdir(parents=True, exist_ok=True)
        remove_stale_staging(self.out_dir)
        self.stage = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{os.getpid()}-", dir=self.out_dir))
        return self

    def __exit__(self, *exc) -> None:
        shutil.rmtree(self.stage, ignore_errors=True)
        if self.created and not any(self.out_dir.iterdir()):
            self.out_dir.rmdir()

    def json(self, name: str, obj, indent: int = 2) -> Path:
        """Stage obj as strict JSON file `name`."""
        path = self.stage / name
        path.write_text(json_text(obj, indent))
        return path

    def csv(self, name: str, header: str, rows: np.ndarray) -> Path:
        """Stage rows (N, K) as CSV file `name` (`write_csv`)."""
        write_csv(self.stage / name, header, rows)
        return self.stage / name

    def commit(self) -> None:
        """Move every staged file into the output folder (not after a signal: `check_interrupted`)."""
        check_interrupted()  # the last point before the output appears
        for item in self.stage.iterdir():
            os.replace(item, self.out_dir / item.name)
