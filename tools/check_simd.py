"""Run the test suite (or the pytest arguments given) with NumPy's run-time dispatched SIMD extensions switched
off, so that a result that holds on one CPU only shows on this one before it lands.

NumPy compiles its loops for a baseline (X86_V2 on x86-64 wheels) and dispatches at run time to wider paths
(X86_V3 = AVX2 + FMA3, X86_V4 = AVX-512, ...) when the CPU has them; float results of transcendental functions
can differ in the last bit between paths. This sets NPY_DISABLE_CPU_FEATURES to every dispatch target of the
installed NumPy, so the suite runs on the baseline path, as on a CPU without those extensions, and holds PyTorch's
own kernels (ATen, oneDNN, MKL) to their lowest levels the same way.

    .venv/bin/python tools/check_simd.py                  # the whole suite at the baseline path
    .venv/bin/python tools/check_simd.py tests/test_synth_generate.py -k pinned
"""

from __future__ import annotations

import os
import subprocess
import sys


def reduced_simd_env() -> dict[str, str]:
    """The environment with every NumPy dispatch target switched off and PyTorch's CPU kernels at their lowest
    instruction sets."""
    from numpy._core import _multiarray_umath as npy

    return {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(npy.__cpu_dispatch__), "ATEN_CPU_CAPABILITY": "default",
            "ONEDNN_MAX_CPU_ISA": "SSE41", "MKL_ENABLE_INSTRUCTIONS": "SSE4_2"}


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args[:1] in (["-h"], ["--help"]):
        print(__doc__)
        return 0
    env = reduced_simd_env()
    probe = ("from numpy._core import _multiarray_umath as m; "
             "print(' '.join(f'{k}={m.__cpu_features__.get(k)}' for k in m.__cpu_baseline__ + m.__cpu_dispatch__))")
    targets = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    for key in ("NPY_DISABLE_CPU_FEATURES", "ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS"):
        print(f"{key}={env[key]!r}")
    print(f"NumPy targets now: {targets.stdout.strip()}", flush=True)
    return subprocess.call([sys.executable, "-m", "pytest", "-q", *args], env=env)


if __name__ == "__main__":
    raise SystemExit(main())
