"""Write the fingerprints of the pinned sessions (tests/data/pinned_sessions.json) that
tests/test_synth_generate.py compares every host's generator against.

The pinned sessions are 1-min sessions written by the generator CLI with `--minutes 1 --tetrodes hpc=2,pfc=1,pc=1
--realism 0` (the default path before environments, days and the non-stationary effects existed) and the extra
arguments of each key; "PLUS" in a key stands for the plus maze stored in the same file. Re-pin only when that
path is meant to change, and say why in the commit.

    .venv/bin/python tools/pin_sessions.py [--out tests/data/pinned_sessions.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from brainslam_ti.runtime.atomic import atomic_path  # noqa: E402
from brainslam_ti.recording.session import Session  # noqa: E402
from synth import __version__  # noqa: E402
from synth.fingerprint import fingerprint  # noqa: E402
from synth.generate import main as generate  # noqa: E402

PINNED_FILE = ROOT / "tests" / "data" / "pinned_sessions.json"
BASE_ARGS = ["--minutes", "1", "--tetrodes", "hpc=2,pfc=1,pc=1", "--realism", "0", "--quiet"]
PINNED_ARGS = ["--seed 5 --chunk-s 20", "--seed 2 --maze PLUS --difficulty hard", "--seed 11"]
PLUS = {"name": "plus", "nodes": [[0.6, 0.6], [0.6, 0], [1.2, 0.6], [0.6, 1.2], [0, 0.6]],
        "edges": [[0, 1], [0, 2], [0, 3], [0, 4]]}


def pinned_fingerprint(args: str, mazes: dict, workdir: Path) -> dict:
    """Generate the pinned session of `args` in `workdir` and return its fingerprint."""
    argv = args.split()
    for name, maze in mazes.items():
        if name in argv:
            path = workdir / f"{name}.json"
            path.write_text(json.dumps(maze))
            argv = [str(path) if a == name else a for a in argv]
    out = workdir / "session.h5"
    if generate(["--out", str(out), *BASE_ARGS, *argv]) != 0:
        raise RuntimeError(f"the generator failed on {args!r}")
    with Session.load(out) as s:
        return fingerprint(s)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=PINNED_FILE, help="output JSON (default %(default)s)")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        pins = {a: pinned_fingerprint(a, {"PLUS": PLUS}, Path(tmp)) for a in PINNED_ARGS}
    doc = {"generator_version": __version__, "base_args": BASE_ARGS, "mazes": {"PLUS": PLUS}, "sessions": pins}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out) as tmp_out:
        tmp_out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"pinned {len(pins)} sessions -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
