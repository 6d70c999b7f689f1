"""Session fingerprints: what must agree between two generations of one session on different hosts.

The same seed, generator version and library versions give identical bytes on one machine. Across machines
they do not: NumPy picks SIMD code paths (AVX2, AVX-512, ...) for its transcendental functions at run time, and
the float results differ in the last bit (measured: about 100 of 480,000 LFP samples differ by 1 ULP, 1.5e-5 uV,
and as many float64 direction deltas by 2e-16 rad). A fingerprint therefore records, for every array of the
session, its dtype and shape, its NaN count, mean and s.d., and its values at fixed indices, plus the statistics
that matter to a user (spike count per cell, theta frequency, trials, ripples); `compare` accepts float
differences up to `RTOL` of the array's s.d. (a thousand times the differences measured above, a millionth of the
signal) and requires integers to be equal, except spike counts, which may move by one per cell (a spike drawn
at a rate that differs in its last bit).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from brainslam_ti.recording.session import Session

#: relative tolerance of float statistics and samples, as a fraction of the array's s.d. (or of |value|).
RTOL = 1e-4
#: values recorded per array, at evenly spaced flat indices.
N_SAMPLES = 32
#: free-length spike tables, summarised by `spikes_per_cell` rather than compared element by element.
SPIKE_TABLES = ("truth/spike_cell", "truth/spike_sample")


def session_arrays(session: Session) -> dict[str, np.ndarray]:
    """Every array of a synthetic session by name: lfp, tracking/*, data/*, truth/*."""
    arrays = {"lfp": session.lfp, "tracking/t": session.tracking.t, "tracking/xy": session.tracking.xy}
    for key in ("timestamps", "pos", "speed", "direction", "direction_delta", "head_direction"):
        arrays[f"data/{key}"] = getattr(session, key)
    arrays.update({f"truth/{key}": value for key, value in session.truth.items()})
    return {key: np.asarray(value) for key, value in arrays.items()}


def _array_summary(a: np.ndarray) -> dict[str, Any]:
    flat = a.reshape(-1)
    index = np.unique(np.linspace(0, flat.size - 1, N_SAMPLES).round().astype(np.int64)) if flat.size else []
    out: dict[str, Any] = {"dtype": a.dtype.str, "shape": list(a.shape)}
    if a.dtype.kind == "f":
        finite = flat[np.isfinite(flat)].astype(np.float64)
        out.update(nan=int(np.isnan(flat).sum()), mean=float(finite.mean()) if finite.size else 0.0,
                   sd=float(finite.std()) if finite.size else 0.0,
                   samples=[None if np.isnan(v) else float(v) for v in flat[index]])
    else:
        out.update(sum=int(flat.astype(np.int64).sum()), samples=[int(v) for v in flat[index]])
    return out


def fingerprint(session: Session) -> dict[str, Any]:
    """The fingerprint of a synthetic session (a JSON-ready dict; see the module docstring)."""
    arrays = session_arrays(session)
    truth = session.truth
    n_cells = len(np.asarray(truth["cell_kind"]))
    phase = np.unwrap(np.asarray(truth["theta_phase"], dtype=np.float64))
    return {
        "arrays": {key: _array_summary(a) for key, a in sorted(arrays.items()) if key not in SPIKE_TABLES},
        "spikes_per_cell": np.bincount(np.asarray(truth["spike_cell"]), minlength=n_cells).tolist(),
        "theta_hz": float((phase[-1] - phase[0]) / (2 * np.pi * (len(phase) - 1) / session.fs)),
        "trials": int(len(np.asarray(truth["trial_start_s"]))),
        "ripples": int(len(np.asarray(truth["ripple_t_s"]))),
    }


def _close(a: float | None, b: float | None, scale: float) -> bool:
    if a is None or b is None:
        return a is b
    return abs(a - b) <= RTOL * max(scale, abs(a), 1e-12)


def compare(expected: dict[str, Any], got: dict[str, Any]) -> list[str]:
    """What differs between two fingerprints beyond the tolerances (an empty list when they agree)."""
    problems = []
    if set(expected["arrays"]) != set(got["arrays"]):
        problems.append(f"array names differ: {sorted(set(expected['arrays']) ^ set(got['arrays']))}")
    for key in sorted(set(expected["arrays"]) & set(got["arrays"])):
        e, g = expected["arrays"][key], got["arrays"][key]
        if (e["dtype"], e["shape"]) != (g["dtype"], g["shape"]):
            problems.append(f"{key}: dtype/shape {e['dtype']} {e['shape']} != {g['dtype']} {g['shape']}")
        elif "sd" in e:
            if e["nan"] != g["nan"]:
                problems.append(f"{key}: {g['nan']} NaN, expected {e['nan']}")
            pairs = [("mean", e["mean"], g["mean"]), ("sd", e["sd"], g["sd"])]
            pairs += [(f"sample {i}", x, y) for i, (x, y) in enumerate(zip(e["samples"], g["samples"]))]
            problems += [f"{key}: {name} {y} != {x}" for name, x, y in pairs if not _close(x, y, e["sd"])]
        elif (e["sum"], e["samples"]) != (g["sum"], g["samples"]):
            problems.append(f"{key}: integer values differ (sum {g['sum']}, expected {e['sum']})")
    e_spikes, g_spikes = np.asarray(expected["spikes_per_cell"]), np.asarray(got["spikes_per_cell"])
    if e_spikes.shape != g_spikes.shape or np.any(np.abs(e_spikes - g_spikes) > 1):
        problems.append(f"spike counts per cell differ by more than 1: {g_spikes.tolist()} != {e_spikes.tolist()}")
    if not _close(expected["theta_hz"], got["theta_hz"], 0.0):
        problems.append(f"theta frequency {got['theta_hz']} Hz != {expected['theta_hz']} Hz")
    problems += [f"{key} {got[key]} != {expected[key]}" for key in ("trials", "ripples") if got[key] != expected[key]]
    return problems
