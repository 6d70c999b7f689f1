"""The R042 calibration (issue 16): generator defaults moved to a real rat's measured values.

`python tools/compare_real.py` measures the same statistics on R042 (van der Meer lab, right dorsal CA1, task
epoch of a T-maze) and on a synthetic session; the knobs below moved the rows that differed by more than R042's
own spread (lap time, share of cells with a field, out-of-field rate) and, with the speeds, the time at the choice
point and the fast end of the running speeds. Each config field holds the calibrated value; the generator before the
calibration used the value in `BEFORE`. `calibrated(config, k)` blends the two with the realism factor k,
linearly from the old value at k = 0 (so realism 0 reproduces the old generator) to the config's at
k >= 1; beyond 1 the value stays (a measured value is not an effect size that `hard` doubles).

| knob | before -> calibrated | R042 (synthetic before, seed 0, 25 min realistic) |
|---|---|---|
| BehaviourConfig.speed_mean_m_s | 0.30 -> 0.40 m/s | lap time median 7.84 s (9.54), speed median 23.3 cm/s (23.9) |
| BehaviourConfig.speed_log_sd | 0.25 -> 0.55 | running speed 90 % 44.1 cm/s (34.3) |
| BehaviourConfig.choice_speed_fraction | 0.3 -> 0.5 | time at the choice point per lap 1.01 s (1.92) |
| CellConfig.place_active_fraction | 1.0 -> 0.6 | fraction of cells with a place field 0.597 (1.0) |
| CellConfig.place_baseline_hz | (0.1, 0.8) -> (0.03, 0.23) Hz | out-of-field rate median 0.134 Hz (0.459) |

Sources: each target is R042's own measured value (its spread is in the README table). The values stay in
published ranges: the running-speed median is still 24 cm/s (rats run tracks at 20-40 cm/s); many CA1 pyramidal
cells have no field in a given environment and fire only sparsely there (Thompson & Best 1989, J Neurosci
9:2382), and a cell active in one environment is often silent in another (global remapping, Leutgeb et al. 2005,
Science 309:619), hence the activity draw per environment in `synth.cells`. Trial time is not moved: R042's
trials are one run each (the rat is carried back), the synthetic ones a forced and a choice run out and back.
"""

from __future__ import annotations

from dataclasses import replace

#: config class name -> {knob: its value before the R042 calibration}
BEFORE = {
    "BehaviourConfig": {"speed_mean_m_s": 0.30, "speed_log_sd": 0.25, "choice_speed_fraction": 0.3},
    "CellConfig": {"place_active_fraction": 1.0, "place_baseline_hz": (0.1, 0.8)},
}


def calibrated(config, k: float):
    """`config` with each calibrated knob at realism k >= 0: (1 - w) x its value in BEFORE + w x the config's,
    w = min(k, 1) (exactly the old value at k = 0 and the config's at k >= 1)."""
    w = min(float(k), 1.0)

    def blend(old, new):
        if isinstance(new, tuple):
            return tuple(blend(a, b) for a, b in zip(old, new))
        return (1.0 - w) * old + w * new

    return replace(config, **{name: blend(old, getattr(config, name))
                              for name, old in BEFORE[type(config).__name__].items()})
