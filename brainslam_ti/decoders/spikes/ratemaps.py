"""Rate maps on the linearised track, their population-vector correlation, and the over-dispersion of passes.

Inputs are plain arrays: spike times (S,) s with their unit index (S,), and a regularly sampled position
stream `t_s` (N,) s, `linear_m` (N,) m (linear position along the track, `Maze.project(...).linear`, or
`Session.truth["linear"]`), optionally `speed_m_s` (N,) to keep only running samples. A spike takes the
position of the sample nearest its time. Used by the synthetic generator's summary, by the Bayesian decoder and
by the real-vs-synthetic comparison; nothing here knows about `synth/`.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components


def bin_edges(length_m: float, bin_m: float) -> np.ndarray:
    """(B + 1,) bin edges (m) covering [0, length_m] with bins of about bin_m (B = ceil(length / bin))."""
    if not (length_m > 0 and bin_m > 0):
        raise ValueError(f"length_m and bin_m must be positive, got {length_m} and {bin_m}")
    return np.linspace(0.0, length_m, max(int(np.ceil(length_m / bin_m - 1e-9)), 1) + 1)


def _sample_bins(t_s, linear_m, edges, t_range, speed_m_s, min_speed) -> tuple[np.ndarray, np.ndarray, float]:
    """Bin index (N,) of every sample (-1 where unused) and the sample interval (s)."""
    t = np.asarray(t_s, dtype=float)
    linear = np.asarray(linear_m, dtype=float)
    if t.ndim != 1 or linear.shape != t.shape or len(t) < 2:
        raise ValueError(f"t_s and linear_m must be 1-D of one length >= 2, got {t.shape} and {linear.shape}")
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        raise ValueError("t_s must increase")
    use = np.isfinite(linear) & (linear >= edges[0]) & (linear <= edges[-1])
    if t_range is not None:
        use &= (t >= t_range[0]) & (t < t_range[1])
    if min_speed is not None:
        if speed_m_s is None:
            raise ValueError("min_speed needs speed_m_s")
        speed = np.asarray(speed_m_s, dtype=float)
        if speed.shape != t.shape:
            raise ValueError(f"speed_m_s must have the shape of t_s {t.shape}, got {speed.shape}")
        use &= speed > min_speed
    b = np.clip(np.searchsorted(edges, linear, side="right") - 1, 0, len(edges) - 2)
    return np.where(use, b, -1), use, dt


def _spike_samples(spike_times_s, spike_unit, n_units, t_s) -> tuple[np.ndarray, np.ndarray]:
    times = np.asarray(spike_times_s, dtype=float)
    unit = np.asarray(spike_unit, dtype=np.int64)
    if times.shape != unit.shape or times.ndim != 1:
        raise ValueError(f"spike_times_s and spike_unit must be 1-D of one length, got {times.shape} and {unit.shape}")
    if len(unit) and (unit.min() < 0 or unit.max() >= n_units):
        raise ValueError(f"spike_unit must lie in [0, n_units={n_units}), got {unit.min()}..{unit.max()}")
    t = np.asarray(t_s, dtype=float)
    i = np.clip(np.searchsorted(t, times), 1, len(t) - 1)
    i -= (times - t[i - 1]) < (t[i] - times)
    inside = (times >= t[0]) & (times <= t[-1])
    return i[inside], unit[inside]


def rate_maps(spike_times_s, spike_unit, n_units: int, t_s, linear_m, length_m: float, bin_m: float = 0.05,
              t_range: tuple[float, float] | None = None, speed_m_s=None, min_speed: float | None = None,
              ) -> np.ndarray:
    """(n_units, B) firing rate (Hz) per linear-position bin (`bin_edges(length_m, bin_m)`): spike count over
    occupancy time, over the samples inside t_range [t0, t1) s and, if min_speed (m/s) is given, faster than it.
    Unvisited bins are NaN."""
    occupancy, counts = occupancy_and_counts(spike_times_s, spike_unit, n_units, t_s, linear_m, bin_edges(length_m, bin_m),
                                             t_range, speed_m_s, min_speed)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(occupancy > 0, counts / occupancy, np.nan)


def occupancy_and_counts(spike_times_s, spike_unit, n_units: int, t_s, linear_m, edges: np.ndarray,
                         t_range: tuple[float, float] | None = None, speed_m_s=None, min_speed: float | None = None,
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy (B,) s and spike counts (n_units, B) per bin of the given increasing linear bin `edges` (B + 1,) m
    (e.g. bins that end at the maze's edge boundaries), with the sample selection of `rate_maps`."""
    b, _, dt = _sample_bins(t_s, linear_m, np.asarray(edges, dtype=float), t_range, speed_m_s, min_speed)
    n_bins = len(edges) - 1
    occupancy = np.bincount(b[b >= 0], minlength=n_bins) * dt
    sample, unit = _spike_samples(spike_times_s, spike_unit, n_units, t_s)
    sb = b[sample]
    ok = sb >= 0
    counts = np.bincount(unit[ok] * n_bins + sb[ok], minlength=n_units * n_bins).reshape(n_units, n_bins)
    return occupancy, counts


def population_vector_correlation(maps_a: np.ndarray, maps_b: np.ndarray) -> float:
    """Mean over position bins of the Pearson correlation, across units, of two (n_units, B) rate maps' columns
    (the population vectors at one place). Bins where either map is NaN or constant across units are skipped;
    NaN if none is left. 1 for identical maps, about 0 for unrelated ones."""
    a, b = np.asarray(maps_a, dtype=float), np.asarray(maps_b, dtype=float)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"maps must be two (n_units, B) arrays of one shape, got {a.shape} and {b.shape}")
    ok = np.all(np.isfinite(a) & np.isfinite(b), axis=0)
    a, b = a[:, ok] - a[:, ok].mean(axis=0), b[:, ok] - b[:, ok].mean(axis=0)
    norm = np.sqrt((a**2).sum(axis=0) * (b**2).sum(axis=0))
    good = norm > 0
    if not good.any():
        return float("nan")
    return float(np.mean((a * b).sum(axis=0)[good] / norm[good]))


def pass_counts(spike_times_s, spike_unit, n_units: int, t_s, linear_m, length_m: float, speed_m_s,
                bin_m: float = 0.05, min_speed: float = 0.05, field_fraction: float = 0.5,
                min_pass_s: float = 0.2) -> list[tuple[np.ndarray, np.ndarray]]:
    """Spike counts of each unit's passes through its field. Per unit, the field is the set of bins whose rate
    (running samples, `rate_maps`) is at least field_fraction of the unit's peak; a pass is a run of consecutive
    running samples inside it lasting at least min_pass_s (s). The rate maps are made separately for passes
    that go up and down the linear coordinate (fields are directional), and a pass's expected count is the sum over
    its samples of its direction's map made from the other passes (leave-one-out, so that a pass does not predict
    itself). Returns per unit (observed (P,), expected (P,)) spike counts."""
    edges = bin_edges(length_m, bin_m)
    b, _, dt = _sample_bins(t_s, linear_m, edges, None, speed_m_s, min_speed)
    linear = np.asarray(linear_m, dtype=float)
    step = np.diff(linear, prepend=linear[0])
    step[~np.isfinite(step) | (np.abs(step) > bin_m)] = 0.0  # jumps between edges say nothing of the direction
    sample, unit = _spike_samples(spike_times_s, spike_unit, n_units, t_s)
    running = b >= 0
    n_bins = len(edges) - 1
    occupancy = np.bincount(b[running], minlength=n_bins) * dt
    counts = np.bincount(unit[running[sample]] * n_bins + b[sample][running[sample]],
                         minlength=n_units * n_bins).reshape(n_units, n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        maps = np.where(occupancy > 0, counts / occupancy, 0.0)
    out = []
    for u in range(n_units):
        peak = maps[u].max()
        if not peak > 0:
            out.append((np.zeros(0), np.zeros(0)))
            continue
        inside = running & (maps[u][np.maximum(b, 0)] >= field_fraction * peak)
        start = inside & ~np.concatenate([[False], inside[:-1]])
        pid = np.where(inside, np.cumsum(start) - 1, -1)
        n_pass = int(start.sum())
        at = pid >= 0
        length = np.bincount(pid[at], minlength=n_pass) * dt
        up = np.bincount(pid[at], weights=step[at], minlength=n_pass) >= 0
        spiking = sample[(unit == u) & at[sample]]
        observed = np.bincount(pid[spiking], minlength=n_pass).astype(float)
        expected = np.zeros(n_pass)
        for direction in (True, False):  # leave-one-out: each pass's expectation from the other passes' map
            sel = at & (up[np.maximum(pid, 0)] == direction)
            fired = spiking[sel[spiking]]
            occ = np.bincount(pid[sel] * n_bins + b[sel], minlength=n_pass * n_bins).reshape(n_pass, n_bins) * dt
            cnt = np.bincount(pid[fired] * n_bins + b[fired], minlength=n_pass * n_bins).reshape(n_pass, n_bins)
            rest_occ, rest_cnt = occ.sum(axis=0) - occ, cnt.sum(axis=0) - cnt
            with np.errstate(invalid="ignore", divide="ignore"):
                rate = np.where(rest_occ > 1e-9, rest_cnt / rest_occ, 0.0)
            expected += (occ * rate).sum(axis=1)
        long = length >= min_pass_s
        out.append((observed[long], expected[long]))
    return out


def pass_fano_factor(spike_times_s, spike_unit, n_units: int, t_s, linear_m, length_m: float, speed_m_s,
                     min_passes: int = 10, **kwargs) -> np.ndarray:
    """(n_units,) over-dispersion of in-field spike counts per pass (`pass_counts`, same keyword arguments):
    sum over passes of (observed - expected)^2 over the sum of expected, the Fano factor of the counts with each
    pass's expectation from the rate map removed (as in Fenton & Muller 1998 PNAS). About 1 for an
    inhomogeneous Poisson process with a fixed map, > 1 when the rate varies from pass to pass. NaN for units with
    fewer than min_passes passes or no expected spikes."""
    out = np.full(n_units, np.nan)
    for u, (observed, expected) in enumerate(pass_counts(spike_times_s, spike_unit, n_units, t_s, linear_m,
                                                         length_m, speed_m_s, **kwargs)):
        if len(observed) >= min_passes and expected.sum() > 0:
            out[u] = float(np.sum((observed - expected) ** 2) / expected.sum())
    return out


def window_pv_correlation(spike_times_s, spike_unit, n_units: int, t_s, linear_m, length_m: float, speed_m_s,
                          window_s: float = 300.0, bin_m: float = 0.05,
                          min_speed: float = 0.05) -> tuple[float, float, float]:
    """Drift of rate maps over a recording: (window (s), PV correlation of the first and the last window, PV
    correlation of the first and the next window). The window is window_s, or a third of the recording if shorter
    (so first, next and last are three different windows); the
    second figure has the same sampling noise and less elapsed time, so the gap between the two is the drift."""
    t = np.asarray(t_s, dtype=float)
    t0, t1 = float(t[0]), float(t[-1])
    w = min(window_s, (t1 - t0) / 3)
    args = (spike_times_s, spike_unit, n_units, t_s, linear_m, length_m, bin_m)
    first, next_, last = (rate_maps(*args, (a, a + w), speed_m_s, min_speed) for a in (t0, t0 + w, t1 - w))
    return w, population_vector_correlation(first, last), population_vector_correlation(first, next_)



def place_fields(rate_map_hz, bin_m, fraction: float = 0.2, min_peak_hz: float = 1.0, min_bins: int = 2,
                 neighbours=None) -> list[tuple[np.ndarray, float, float]]:
    """Place fields of one (B,) rate map (Hz; NaN = unvisited) in bins of bin_m (m; or (B,) bin widths):
    connected sets of visited bins at or above `fraction` of the map's peak, at least min_bins large, whose own
    peak reaches min_peak_hz. neighbours: (B, B) bool, which bins touch (e.g. bins one bin apart along a maze
    graph, so that a field runs through a junction); None = consecutive bins. Returns per field (its bin
    indices, size (m): the sum of its bin widths, peak (Hz)); none when the map's peak is under min_peak_hz
    (the 20 % of peak and 1 Hz defaults are a common convention for CA1 place fields)."""
    rate = np.asarray(rate_map_hz, dtype=float)
    if rate.ndim != 1:
        raise ValueError(f"rate_map_hz must be 1-D, got shape {rate.shape}")
    n = len(rate)
    width = np.broadcast_to(np.asarray(bin_m, dtype=float), (n,))
    if not np.all(width > 0):
        raise ValueError("bin_m must be positive")
    if neighbours is None:
        neighbours = np.eye(n, k=1, dtype=bool)
    neighbours = np.asarray(neighbours, dtype=bool)
    if neighbours.shape != (n, n):
        raise ValueError(f"neighbours must be ({n}, {n}) for a map of {n} bins, got {neighbours.shape}")
    finite = np.isfinite(rate)
    if not finite.any() or np.nanmax(rate) < min_peak_hz:
        return []
    above = finite & (np.where(finite, rate, 0.0) >= fraction * np.nanmax(rate))
    idx = np.flatnonzero(above)
    _, label = connected_components(csr_matrix(neighbours[np.ix_(idx, idx)]), directed=False)
    fields = [idx[label == k] for k in range(label.max() + 1)]
    return [(f, float(width[f].sum()), float(rate[f].max())) for f in fields
            if len(f) >= min_bins and rate[f].max() >= min_peak_hz]
