"""What the held-out benchmarks in tools/ share: the mean and 95 % t interval of per-seed values, and the cached
synthetic session of a seed."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from synth.generate import main as generate  # noqa: E402


def interval(values) -> tuple[float, float]:
    """Mean and the half-width of its 95 % t interval (nan for fewer than two values)."""
    v = np.asarray(values, dtype=float)
    half = float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else float("nan")
    return float(v.mean()), half


def cached_session(folder: Path, seed: int, minutes: float) -> Path:
    """folder/seed<seed>_<minutes>min.h5: the default synthetic session of `seed`, generated (synth.generate
    writes it atomically) unless already there."""
    path = folder / f"seed{seed}_{minutes:g}min.h5"
    if not path.exists():
        folder.mkdir(parents=True, exist_ok=True)
        code = generate(["--out", str(path), "--minutes", f"{minutes:g}", "--seed", str(seed), "--quiet"])
        if code != 0:
            raise SystemExit(f"synth.generate --seed {seed} exited {code}")
    return path
