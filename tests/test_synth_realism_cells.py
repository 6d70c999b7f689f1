"""Non-stationary place-cell physiology (synth/cells.py) measured from the saved session alone, and the rate-map
tools (brainslam_ti/decoders/spikes/ratemaps.py) against analytic cases."""

from dataclasses import replace

import numpy as np
import pytest

from brainslam_ti.decoders.spikes.ratemaps import (bin_edges, pass_counts, pass_fano_factor, population_vector_correlation, rate_maps,
                                                   window_pv_correlation)
from brainslam_ti.recording.session import Session
from synth.cells import CellConfig, place_cell_spikes
from synth.generate import GeneratorConfig, SessionPlan, write_session


def _track(duration_s=2000.0, fs=100.0, length=4.0, speed=0.5):
    t = np.arange(0.0, duration_s, 1.0 / fs)
    return t, (speed * t) % length, np.full(len(t), speed)


def test_constant_rate_unit_gives_its_rate_everywhere():
    t, linear, speed = _track()
    rng = np.random.default_rng(0)
    spikes = np.sort(rng.uniform(0, t[-1], int(5.0 * t[-1])))
    maps = rate_maps(spikes, np.zeros(len(spikes), int), 2, t, linear, 4.0, 0.1, speed_m_s=speed, min_speed=0.05)
    assert maps.shape == (2, len(bin_edges(4.0, 0.1)) - 1) == (2, 40)
    assert np.nanmean(maps[0]) == pytest.approx(5.0, rel=0.02)
    assert np.all(maps[1] == 0)
    # time range and speed filter: nothing runs slower than 1 m/s, so no bin is visited
    late = rate_maps(spikes, np.zeros(len(spikes), int), 1, t, linear, 4.0, 0.1, t_range=(1000.0, 2000.0))
    assert np.nanmean(late) == pytest.approx(5.0, rel=0.03)
    assert np.all(np.isnan(rate_maps(spikes, np.zeros(len(spikes), int), 1, t, linear, 4.0, 0.1, speed_m_s=speed,
                                     min_speed=1.0)))


def test_population_vector_correlation_analytic():
    rng = np.random.default_rng(1)
    a = rng.random((30, 50))
    assert population_vector_correlation(a, a) == pytest.approx(1.0)
    assert population_vector_correlation(a, 3 * a + 1) == pytest.approx(1.0)  # Pearson: scale and offset free
    assert population_vector_correlation(a, -a) == pytest.approx(-1.0)
    assert abs(population_vector_correlation(a, rng.random((30, 50)))) < 0.1
    b = a.copy()
    b[:, :10] = np.nan  # unvisited bins are skipped
    assert population_vector_correlation(a, b) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="one shape"):
        population_vector_correlation(a, a[:, :5])


def test_pass_fano_factor_poisson_vs_gamma_gain():
    t, linear, speed = _track()
    fs = 100.0
    rate = 10.0 * np.exp(-0.5 * ((linear - 2.0) / 0.15) ** 2)
    rng = np.random.default_rng(2)
    lap = (0.5 * t // 4.0).astype(int)
    gain = rng.gamma(4.0, 0.25, lap.max() + 1)[lap]  # CV 0.5 per lap: Fano = 1 + mean count x 0.25
    spikes = []
    for r in (rate, rate * gain):
        spikes.append(np.repeat(t, rng.poisson(r / fs)))
    times = np.concatenate(spikes)
    unit = np.repeat([0, 1], [len(s) for s in spikes])
    fano = pass_fano_factor(times, unit, 2, t, linear, 4.0, speed)
    observed, expected = pass_counts(times, unit, 2, t, linear, 4.0, speed)[0]
    assert len(observed) == 250 and np.all(expected > 0)
    assert fano[0] == pytest.approx(1.0, abs=0.2)
    mean_count = float(np.mean(pass_counts(times, unit, 2, t, linear, 4.0, speed)[1][1]))
    assert fano[1] == pytest.approx(1.0 + 0.25 * mean_count, rel=0.3)


# --- the generator's within-session place-cell effects, measured from the saved file -------------------------------

MINUTES = 8.0
SHORT = GeneratorConfig(minutes=MINUTES, seed=0, fs=1000.0, tetrodes={"hpc": 4})
DRIFT_ONLY = replace(CellConfig(), pass_gain_cv=0.0, pass_silence_prob=0.0)
STILL = replace(DRIFT_ONLY, drift_centre_m=0.0, drift_rate_log_sd=0.0)


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """Realism 0, 1 and 2, realism 2 with the drift alone or with no cell effect (the other stages' effects on,
    so that only the drift tells these two apart), and realism 1 with no cell effect (the calibrated cells of
    realism 1, synth.calibration, without drift or pass variability), saved and read back."""
    out = {}
    for name, config in (("r0", replace(SHORT, realism=0.0)), ("r1", replace(SHORT, realism=1.0)),
                         ("r2", replace(SHORT, realism=2.0)), ("drift2", replace(SHORT, realism=2.0, cells=DRIFT_ONLY)),
                         ("still2", replace(SHORT, realism=2.0, cells=STILL)),
                         ("still1", replace(SHORT, realism=1.0, cells=STILL))):
        path = write_session(config, tmp_path_factory.mktemp(name) / "s.h5", progress=False)
        with Session.load(path) as s:
            out[name] = _measure(s)
    return out


def _measure(s: Session) -> dict:
    truth = s.truth
    times, unit, n = place_cell_spikes(truth, s.fs)
    t = np.arange(s.n_samples) / s.fs
    linear, speed = np.asarray(truth["linear"]), np.asarray(truth["speed"])
    _, last, _ = window_pv_correlation(times, unit, n, t, linear, s.maze.length, speed, window_s=MINUTES * 20)
    _, coarse, _ = window_pv_correlation(times, unit, n, t, linear, s.maze.length, speed, window_s=MINUTES * 20,
                                         bin_m=0.1)
    passes = pass_counts(times, unit, n, t, linear, s.maze.length, speed)
    observed = np.concatenate([o for o, _ in passes])
    expected = np.concatenate([e for _, e in passes])
    fano = pass_fano_factor(times, unit, n, t, linear, s.maze.length, speed)
    busy = expected > 2  # a Poisson pass this busy is empty with probability < e^-2
    return {"pv": last, "pv_10cm": coarse, "fano": float(np.nanmedian(fano)), "passes": len(observed),
            "silent": int(np.sum(observed[busy] == 0)), "poisson_silent": float(np.sum(np.exp(-expected[busy])))}


def test_drift_lowers_the_first_vs_last_pv_correlation(sessions):
    pv = {k: v["pv"] for k, v in sessions.items()}
    assert pv["r0"] > 0.4 and pv["still1"] > 0.4  # sampling noise of 2.7-min windows alone (measured 0.49, 0.59)
    # drift and pass variability together (measured 0.37, 0.54), against the same calibrated cells without them
    # (not realism 0: its cells differ, all active with higher out-of-field rates)
    assert pv["r2"] < pv["r1"] - 0.04 < pv["still1"] - 0.08
    # the drift alone, with the same behaviour and sampling: 10 cm bins, where its 11 cm (s.d. after 8 min) tells
    still, drift = sessions["still2"]["pv_10cm"], sessions["drift2"]["pv_10cm"]
    assert still > 0.6 and drift < still - 0.1


def test_pass_counts_are_over_dispersed_at_realism_only(sessions):
    fano = {k: v["fano"] for k, v in sessions.items()}
    assert all(v["passes"] > 200 for v in sessions.values())
    assert 0.7 < fano["r0"] < 1.3  # Poisson
    assert fano["r1"] > 1.8
    assert fano["r2"] > 1.5 * fano["r1"]


def test_lap_long_silences_appear_at_realism_only(sessions):
    r0, r1, r2 = (sessions[k] for k in ("r0", "r1", "r2"))
    assert r0["silent"] <= r0["poisson_silent"] + 3
    assert r1["silent"] > r1["poisson_silent"] + 5
    assert r2["silent"] > r1["silent"]


def test_realism_scales_the_cell_knobs_and_the_hum_follows_the_dynamics():
    c = CellConfig()
    assert c.with_realism(0.0).nonstationary is False and c.nonstationary
    two = c.with_realism(2.0)
    assert (two.drift_centre_m, two.drift_rate_log_sd, two.pass_gain_cv, two.pass_silence_prob) == pytest.approx(
        (2 * c.drift_centre_m, 2 * c.drift_rate_log_sd, 2 * c.pass_gain_cv, 2 * c.pass_silence_prob))
    assert GeneratorConfig(realism=0.0).resolved_cells().nonstationary is False
    with pytest.raises(ValueError, match="realism"):
        c.with_realism(-1.0)
    # the hum of one stretch of path read at two times of the session: equal without dynamics, not with them
    for realism, differs in ((0.0, False), (1.0, True)):
        plan = SessionPlan(replace(SHORT, minutes=2.0, realism=realism))
        state = plan.behaviour.state_at(np.arange(0.0, 20.0, 1e-3))
        early, late = (plan.population.mua_gain(state, 4, 5, 1000.0, t0) for t0 in (0.0, 90.0))
        assert np.allclose(early, late) != differs
