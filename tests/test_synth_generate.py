"""The session generator end to end: files, determinism, CLI, plots, presets and chunk seams."""

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import synth
from brainslam_ti.recording.maze import Maze
from brainslam_ti.recording.session import TRUTH_PER_SAMPLE, Session
from synth.behaviour import BehaviourConfig
from synth.fingerprint import compare, fingerprint
from synth.generate import DIFFICULTIES, GeneratorConfig, build_parser, generate_session, main

TINY = GeneratorConfig(minutes=0.4, seed=3, tetrodes={"hpc": 2, "pfc": 1, "pc": 1}, chunk_s=10.0)
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
from pin_sessions import PINNED_FILE, pinned_fingerprint  # noqa: E402

#: fingerprints (synth.fingerprint) of three 1-min sessions on the generator's default path at --realism 0, the
#: path that must never change (old benchmarks depend on it), written by tools/pin_sessions.py; on the host that
#: wrote them, the generator of commit ba41801 (before environments, days and the non-stationary effects existed)
#: gave these sessions' arrays byte for byte.
PINS = json.loads(PINNED_FILE.read_text())
PINNED = dict(PINS["sessions"])
PINNED["--seed 11 --cells-seed 11 --environment 0 --day 0"] = PINNED["--seed 11"]  # the defaults, spelt out


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    d = tmp_path_factory.mktemp("synth")
    a = generate_session(TINY, progress=False).save(d / "a.h5")
    b = generate_session(TINY, progress=False).save(d / "b.h5")
    c = generate_session(replace(TINY, seed=4), progress=False).save(d / "c.h5")
    return a, b, c


def test_same_seed_same_file_different_seed_different_file(saved):
    a, b, c = saved
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()
    with Session.load(a) as sa, Session.load(c) as sc:
        assert not np.array_equal(sa.lfp[:1000], sc.lfp[:1000])


@pytest.mark.parametrize("args", sorted(PINNED))
def test_default_path_reproduces_the_pinned_sessions(tmp_path, args):
    """Across hosts the pinned path agrees within the fingerprint's tolerance (not bit for bit: NumPy's SIMD code
    paths differ between CPUs in the last bit of transcendental functions)."""
    assert compare(PINNED[args], pinned_fingerprint(args, PINS["mazes"], tmp_path)) == []


def test_pinned_path_agrees_at_numpys_baseline_simd_level(tmp_path):
    """The host dependence shows on one machine: the generator run with NumPy's run-time dispatched SIMD
    extensions switched off (NPY_DISABLE_CPU_FEATURES) still matches the pins within tolerance."""
    from numpy._core import _multiarray_umath as npy

    disabled = " ".join(npy.__cpu_dispatch__)
    code = ("import json, sys, tempfile; from pathlib import Path; sys.path.insert(0, sys.argv[1]); "
            "from pin_sessions import PINNED_FILE, pinned_fingerprint; "
            "m = json.loads(PINNED_FILE.read_text())['mazes']; "
            "print(json.dumps(pinned_fingerprint(sys.argv[2], m, Path(sys.argv[3]))))")
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": disabled}
    run = subprocess.run([sys.executable, "-c", code, str(ROOT / "tools"), "--seed 11", str(tmp_path)], env=env,
                         capture_output=True, text=True, check=True, cwd=ROOT)
    assert compare(PINNED["--seed 11"], json.loads(run.stdout.strip().splitlines()[-1])) == []


def test_fingerprint_comparison_catches_a_changed_session(saved):
    """The tolerance is not so wide that a real change passes: one LFP sample moved by 1 uV, one spike dropped
    from a cell twice, a shifted trajectory - each is reported."""
    with Session.load(saved[0]) as s:
        reference = fingerprint(s)
        lfp = np.array(s.lfp)
        n = lfp.shape[0] * lfp.shape[1]
        lfp[np.unravel_index(np.linspace(0, n - 1, 32).round().astype(np.int64)[5], lfp.shape)] += 1.0
        cell = np.asarray(s.truth["spike_cell"])
        keep = np.ones(len(cell), bool)
        keep[np.flatnonzero(cell == 0)[:2]] = False
        fewer = {**s.truth, "spike_cell": cell[keep], "spike_sample": np.asarray(s.truth["spike_sample"])[keep]}
        moved = replace(s.tracking, t=np.asarray(s.tracking.t), xy=np.asarray(s.tracking.xy) + 0.001)
        assert compare(reference, reference) == []
        problems = {"lfp": compare(reference, fingerprint(replace(s, lfp=lfp))),
                    "spikes": compare(reference, fingerprint(replace(s, truth=fewer))),
                    "tracking": compare(reference, fingerprint(replace(s, tracking=moved)))}
    assert any(p.startswith("lfp: sample 5") for p in problems["lfp"])
    assert any(p.startswith("spike counts per cell") for p in problems["spikes"])
    assert any(p.startswith("tracking/xy") for p in problems["tracking"])


def test_saved_session_holds_labels_tracking_truth_and_provenance(saved):
    with Session.load(saved[0]) as s:
        n = int(round(TINY.minutes * 60 * 2000))
        assert s.fs == 2000 and s.n_samples == n and s.n_channels == 4
        assert s.regions == ["hpc", "hpc", "pfc", "pc"]
        assert s.channel_names == ["hpc01", "hpc02", "pfc01", "pc01"]
        assert s.missing == []
        np.testing.assert_allclose(np.asarray(s.timestamps), np.arange(n) / 2000.0)
        assert s.attrs["generator_version"] == synth.__version__
        assert s.attrs["seed"] == 3
        assert (s.attrs["cells_seed"], s.attrs["environment"], s.attrs["day"]) == (3, 0, 0)
        assert s.attrs["params"] == TINY.to_dict()
        assert s.maze == Maze.default()
        for key in TRUTH_PER_SAMPLE:
            assert s.truth[key].shape[0] == n
        assert abs(s.tracking.fs - 25.0) < 1e-6
        edge = np.asarray(s.truth["edge"])
        skeleton = s.maze.point_at(edge, np.asarray(s.truth["linear"]) - s.maze.edge_start_linear[edge])
        lab_pos = np.asarray(s.pos)
        err = np.linalg.norm(lab_pos - skeleton, axis=1)
        assert 0 < np.median(err) < 0.02  # the lab's estimate of the skeleton point, not the truth
        assert np.all(np.asarray(s.speed) >= 0)
        for key in ("direction", "head_direction"):
            v = np.asarray(getattr(s, key))
            assert np.all((v >= 0) & (v < 2 * np.pi))


def test_chunk_seams_leave_no_trace():
    session = generate_session(replace(TINY, minutes=1.0), progress=False)
    lfp = np.asarray(session.lfp, dtype=np.float64)
    step = np.abs(np.diff(lfp, axis=0))
    seams = np.arange(1, 6) * int(TINY.chunk_s * 2000) - 1
    typical = np.median(step, axis=0)
    flags = np.asarray(session.truth["electrode_flags"])
    clean = (flags[seams] == 0) & (flags[seams + 1] == 0)  # an electrode artefact over a seam is signal
    assert clean.sum() >= 10
    assert np.all((step[seams] < 6 * typical[None, :]) | ~clean)
    # phase of theta carries on across seams: the band-passed HPC signal has no jump either
    from scipy.signal import butter, sosfiltfilt

    theta = sosfiltfilt(butter(3, [5, 11], "bandpass", fs=2000, output="sos"), lfp[:, 0])
    d = np.abs(np.diff(theta))
    assert np.all(d[seams[clean[:, 0]]] < 4 * np.percentile(d, 99))


def test_cli_writes_file_plots_and_summary(tmp_path, capsys):
    maze = tmp_path / "t.json"
    maze.write_text(json.dumps({"name": "tee", "nodes": [[0.5, 0], [0.5, 1.0], [0, 1.0], [1.0, 1.0]],
                                "edges": [[0, 1], [1, 2], [1, 3]]}))
    out = tmp_path / "s.h5"
    rc = main(["--out", str(out), "--minutes", "0.4", "--seed", "1", "--maze", str(maze), "--tetrodes",
               "hpc=2,pc=1", "--difficulty", "hard", "--mains", "50", "--plot", str(tmp_path / "plots"), "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    for word in ("trials", "distance", "mean running speed", "spikes", "MiB", "tee",
                 "cells seed 1, environment 0, day 0"):
        assert word in text
    assert len(text.splitlines()) <= 24
    names = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert names == ["lfp_traces.png", "rate_maps.png", "spectra.png", "theta_vs_speed.png", "trajectory.png"]
    with Session.load(out) as s:
        assert s.maze.name == "tee" and s.regions == ["hpc", "hpc", "pc"]
        assert s.attrs["difficulty"] == "hard" and s.attrs["params"]["mains_hz"] == 50.0
        tee = Maze.from_json(maze)
        head = tee.project(np.asarray(s.truth["pos"])).distance  # the head, off the skeleton line
        assert 0 < head.max() <= BehaviourConfig().track_half_width_m + 1e-6
        edge = np.asarray(s.truth["edge"])
        skeleton = tee.point_at(edge, np.asarray(s.truth["linear"]) - tee.edge_start_linear[edge])
        assert np.linalg.norm(skeleton - [0.5, 1.0], axis=1).min() < 1e-3  # passes the junction


def test_cli_help_documents_every_option_with_units():
    text = build_parser().format_help()
    for option in ("--out", "--minutes", "--seed", "--cells-seed", "--environment", "--day", "--maze", "--fs",
                   "--tetrodes", "--difficulty", "--plot", "--mains", "--chunk-s"):
        assert option in text
    for unit in ("minutes", "Hz", "seconds", "m]"):
        assert unit in text


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--fs", "500"], "fs must be at least 1000"),
        (["--tetrodes", "hpc=2,cortex=1"], "unknown region"),
        (["--minutes", "-1"], "minutes must be positive"),
        (["--maze", "/nonexistent/maze.json"], "cannot read maze file"),
    ],
)
def test_cli_reports_bad_input(tmp_path, capsys, argv, message):
    assert main(["--out", str(tmp_path / "x.h5"), "--quiet", *argv]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x.h5").exists()


def test_cli_rejects_malformed_tetrodes_and_difficulty(tmp_path):
    for argv in (["--tetrodes", "hpc:8"], ["--difficulty", "brutal"]):
        with pytest.raises(SystemExit) as exc:
            main(["--out", str(tmp_path / "x.h5"), *argv])
        assert exc.value.code == 2


def test_defaults_reproduce_the_paper_setting():
    cfg = GeneratorConfig()
    assert cfg.minutes == 25 and cfg.fs == 2000 and cfg.difficulty == "realistic"
    assert cfg.tetrodes == {"hpc": 8, "pfc": 4, "pc": 4}
    xmin, ymin, xmax, ymax = Maze.default().bbox
    assert (xmax - xmin, ymax - ymin) == (1.3, 1.7)


def test_difficulty_changes_cells_spikes_and_tracking_noise():
    out = {}
    for name in ("easy", "hard"):
        s = generate_session(replace(TINY, difficulty=name, minutes=1.0), progress=False)
        kind = np.asarray(s.truth["cell_kind"])
        channel = np.asarray(s.truth["cell_channel"])
        amp = np.asarray(s.truth["cell_amplitude_uv"])
        ok = np.all(np.isfinite(s.tracking.xy), axis=1)
        truth_xy = np.array([np.interp(s.tracking.t, s.time(), np.asarray(s.truth["pos"])[:, k]) for k in range(2)]).T
        out[name] = {
            "place_per_tetrode": np.sum((kind == 0) & (channel == 0)),
            "amp": np.median(amp[kind == 0]),
            "led_err": np.median(np.linalg.norm(s.tracking.xy[ok] - truth_xy[ok], axis=1)),
        }
    assert out["easy"]["place_per_tetrode"] == round(10 * DIFFICULTIES["easy"].cells_scale)
    assert out["hard"]["place_per_tetrode"] == round(10 * DIFFICULTIES["hard"].cells_scale)
    assert out["easy"]["amp"] > 1.5 * out["hard"]["amp"]
    assert out["hard"]["led_err"] > 2 * out["easy"]["led_err"]
