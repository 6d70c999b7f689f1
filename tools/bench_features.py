"""Benchmark: wavelet feature preprocessing of a 25-min, 16-channel, 2 kHz session (target <= 60 s, <= 4 GB).

    .venv/bin/python tools/bench_features.py [--session S.h5] [--presets mindmap,paper]

Without --session a default `realistic` 25-min session is generated into a temporary folder. Each preset
runs in a fresh child process (no cache) so that its peak resident memory is its own. Times are noisy on
shared machines, so the script also times the bare Morlet transform of 60 s of the same session in the same
child and prints the pipeline's time as a multiple of that reference.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGET_S = 60.0
TARGET_GB = 4.0


def child(session: str, preset: str) -> None:
    import numpy as np

    from brainslam_ti.features.compute import FeatureConfig, compute_features
    from brainslam_ti.recording.session import Session
    from brainslam_ti.features.wavelets import band_frequencies, morlet_power

    cfg = FeatureConfig.preset(preset)
    t0 = time.perf_counter()
    feats = compute_features(session, cfg, cache=False, progress=False)
    wall = time.perf_counter() - t0
    peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    with Session.load(session, validate_values=False) as s:
        block = np.asarray(s.lfp[: int(60 * s.fs)])
        fs, minutes = s.fs, s.duration_s / 60
    t0 = time.perf_counter()
    morlet_power(block, fs, band_frequencies(fs))
    ref = time.perf_counter() - t0
    print(json.dumps({
        "preset": preset, "wall_s": wall, "peak_gb": peak_gb, "windows": len(feats), "frames": list(feats.frames.shape),
        "store_gb": feats.frames.nbytes / 2**30, "ref_s_per_min": ref, "minutes": minutes,
    }))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, default=None)
    ap.add_argument("--presets", default="mindmap,paper")
    ap.add_argument("--child", nargs=2, metavar=("SESSION", "PRESET"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        session = args.session
        if session is None:
            from synth.generate import GeneratorConfig, generate_session

            session = Path(tmp) / "realistic25.h5"
            print("generating a 25-min realistic session ...", flush=True)
            generate_session(GeneratorConfig(minutes=25.0, seed=0), progress=False).save(session)
        ok = True
        print(f"{'preset':<9}{'minutes':>8}{'windows':>9}{'wall s':>9}{'peak GB':>9}{'store GB':>10}{'x bare CWT':>12}   target")
        for preset in args.presets.split(","):
            out = subprocess.run([sys.executable, __file__, "--child", str(session), preset], capture_output=True, text=True)
            if out.returncode != 0:
                print(out.stderr)
                return 1
            r = json.loads(out.stdout.strip().splitlines()[-1])
            ratio = r["wall_s"] / (r["ref_s_per_min"] * r["minutes"])
            passed = r["wall_s"] <= TARGET_S and r["peak_gb"] <= TARGET_GB
            ok &= passed
            print(
                f"{preset:<9}{r['minutes']:>8.1f}{r['windows']:>9}{r['wall_s']:>9.1f}{r['peak_gb']:>9.2f}{r['store_gb']:>10.2f}"
                f"{ratio:>12.2f}   <= {TARGET_S:.0f} s, <= {TARGET_GB:.0f} GB: {'PASS' if passed else 'FAIL'}"
            )
        print("(x bare CWT: pipeline time / (minutes x time of the bare Morlet transform of 60 s, same process))")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
