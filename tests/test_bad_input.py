"""Bad inputs through the command line: each is refused with a message that names the problem and the exit
code of its kind (2 usage, 3 bad data, 130 interrupted, 143 terminated; 1 only for bugs), writing nothing."""

import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from brainslam_ti.cli import main
from brainslam_ti.recording.maze import Maze
from brainslam_ti.recording.session import Session, Tracking


def raw_session(path, timestamps=None, fs=None):
    """A file in the authors' layout: 1 s of 4-channel LFP at 1 kHz."""
    with h5py.File(path, "w") as f:
        f["Data/LFP"] = np.zeros((1000, 4), np.float32)
        if timestamps is not None:
            f["Data/Timestamps"] = timestamps
        if fs is not None:
            f.attrs["fs"] = fs
    return str(path)


def run(capsys, *argv):
    code = main(list(argv))
    return code, capsys.readouterr().err


@pytest.mark.parametrize("fs", [1000.0, None])
def test_non_monotonic_timestamps_are_refused_even_with_an_fs_attribute(tmp_path, capsys, fs):
    t = np.arange(1000) / 1000.0
    t[700] = t[600]
    code, err = run(capsys, "info", raw_session(tmp_path / "s.h5", timestamps=t, fs=fs))
    assert code == 3
    assert "Data/Timestamps is not strictly increasing" in err and "sample 700" in err


def test_nan_timestamps_are_refused(tmp_path, capsys):
    t = np.arange(1000) / 1000.0
    t[3] = np.nan
    code, err = run(capsys, "info", raw_session(tmp_path / "s.h5", timestamps=t, fs=1000.0))
    assert code == 3 and "Data/Timestamps holds NaN" in err and "sample 3" in err


@pytest.mark.parametrize("kind", ["attribute", "timestamps"])
def test_fs_that_conflicts_with_the_files_rate_is_refused(tmp_path, capsys, kind):
    path = (raw_session(tmp_path / "s.h5", fs=1000.0) if kind == "attribute"
            else raw_session(tmp_path / "s.h5", timestamps=np.arange(1000) / 1000.0))
    code, err = run(capsys, "info", path, "--fs", "2000")
    assert code == 3 and "--fs 2000 Hz conflicts" in err and "1000 Hz" in err
    code, _ = run(capsys, "info", path, "--fs", "1000")  # agreeing is fine: the file's rate is used
    assert code == 0


def test_fs_fills_in_for_a_file_without_a_rate(tmp_path, capsys):
    path = raw_session(tmp_path / "s.h5")
    code, err = run(capsys, "info", path)
    assert code == 3 and "--fs" in err
    assert main(["info", path, "--fs", "500"]) == 0
    assert "2.0 s" in capsys.readouterr().out  # 1000 samples at 500 Hz


@pytest.mark.parametrize("flag", ["--metres-per-unit", "--fs"])
@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "abc"])
def test_non_positive_scales_are_refused(tmp_path, capsys, flag, value):
    path = raw_session(tmp_path / "s.h5", fs=1000.0)
    with pytest.raises(SystemExit) as exc:
        main(["info", path, f"{flag}={value}"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}" in err and value in err


@pytest.mark.parametrize("value", [0.0, -1.0, float("nan")])
def test_library_refuses_non_positive_metres_per_unit(tmp_path, value):
    from brainslam_ti.recording.session import SessionError

    with pytest.raises(SessionError, match="metres_per_unit"):
        Session.load(raw_session(tmp_path / "s.h5", fs=1000.0), metres_per_unit=value)


def test_maze_option_overrides_the_file(tmp_path, capsys):
    path = Session(lfp=np.zeros((100, 2), np.float32), fs=100.0).save(tmp_path / "s.h5")
    maze = tmp_path / "plus.json"
    maze.write_text('{"name": "plus", "nodes": [[0, 0], [1, 0], [-1, 0], [0, 1]], "edges": [[0, 1], [0, 2], [0, 3]]}')
    assert main(["info", str(path), "--maze", str(maze)]) == 0
    assert "maze         plus: 3.00 m of track" in capsys.readouterr().out
    maze.write_text('{"name": "bad", "nodes": [[0, 0]], "edges": [[0, 4]]}')
    code, err = run(capsys, "info", str(path), "--maze", str(maze))
    assert code == 3 and "bad" in err
    code, err = run(capsys, "info", str(path), "--maze", str(tmp_path / "none.json"))
    assert code == 2 and "none.json" in err


def test_stress_without_a_maze_says_why_and_runs_nothing(tmp_path, capsys):
    path = Session(lfp=np.zeros((100, 2), np.float32), fs=100.0).save(tmp_path / "s.h5")
    code, err = run(capsys, "stress", str(path), "--out", str(tmp_path / "out"))
    assert code == 2 and "no maze skeleton" in err and "--maze FILE.json" in err
    assert not (tmp_path / "out").exists()


def test_map_without_a_maze_says_what_it_skips(tmp_path, caplog):
    n, fs = 4000, 200.0
    t = np.arange(n) / fs
    xy = np.c_[0.5 + 0.4 * np.cos(t / 3), 0.5 + 0.4 * np.sin(t / 3)]
    truth = {"pos": xy, "speed": np.full(n, 0.4 / 3), "direction": t / 3 + np.pi / 2}
    path = Session(lfp=np.zeros((n, 2), np.float32), fs=fs, tracking=Tracking(t[::8], xy[::8]), truth=truth).save(tmp_path / "s.h5")
    with caplog.at_level("WARNING"):
        code = main(["map", str(path), "--out", str(tmp_path / "map"), "--decoder", "oracle", "--oracle-noise", "white", "--quiet"])
    assert code == 0
    message = " ".join(r.getMessage() for r in caplog.records)
    assert "no maze skeleton" in message and "map-shape score" in message and "--maze" in message
    assert (tmp_path / "map" / "trajectory.csv").exists()
    with caplog.at_level("WARNING"):
        caplog.clear()
        maze = tmp_path / "square.json"
        maze.write_text(Maze("square", np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]]),
                             np.array([[0, 1], [1, 2], [2, 3], [3, 0]])).to_json())
        code = main(["map", str(path), "--out", str(tmp_path / "map2"), "--decoder", "oracle", "--maze", str(maze), "--quiet"])
    assert code == 0 and not [r for r in caplog.records if "no maze" in r.getMessage()]


# ---- exit codes, messages, interrupts ---------------------------------------------------------------
def small_session(path):
    return str(Session(lfp=np.zeros((100, 2), np.float32), fs=100.0).save(path))


@pytest.mark.parametrize("attr, value, message", [
    ("channel_names", "[broken", "root attribute 'channel_names' must be a JSON list of strings"),
    ("channel_names", '{"a": 1}', "root attribute 'channel_names' must be a JSON list of strings"),
    ("regions", "7", "root attribute 'regions' must be a JSON list of strings"),
    ("fs", "abc", "root attribute 'fs' must be a number"),
    ("format_version", "x", "unknown format_version x"),
])
def test_corrupt_metadata_is_bad_data_named(tmp_path, capsys, attr, value, message):
    path = small_session(tmp_path / "s.h5")
    with h5py.File(path, "a") as f:
        f.attrs[attr] = value
    code, err = run(capsys, "info", path)
    assert code == 3 and message in err and "Traceback" not in err


def test_outputs_of_the_wrong_kind_are_usage_errors(tmp_path, capsys):
    path = small_session(tmp_path / "s.h5")
    (tmp_path / "folder").mkdir()
    code, err = run(capsys, "decode", path, "--model", path, "--out", str(tmp_path / "folder"))
    assert code == 2 and "--out" in err and "is a folder" in err
    code, err = run(capsys, "map", path, "--out", path, "--decoder", "oracle")
    assert code == 2 and "--out" in err and "is a file, not a folder" in err
    code, err = run(capsys, "info", str(tmp_path / "missing.h5"))
    assert code == 2 and "missing.h5 does not exist" in err


def test_import_neuralynx_names_a_missing_or_misplaced_input(tmp_path, capsys):
    out = tmp_path / "out.h5"
    code, err = run(capsys, "import-neuralynx", str(tmp_path / "R999"), "--out", str(out))
    assert code == 2 and "recording folder" in err and "R999 does not exist" in err
    (tmp_path / "file.nvt").write_bytes(b"")
    code, err = run(capsys, "import-neuralynx", str(tmp_path / "file.nvt"), "--out", str(out))
    assert code == 2 and "file.nvt is a file, not a folder" in err
    (tmp_path / "empty").mkdir()
    code, err = run(capsys, "import-neuralynx", str(tmp_path / "empty"), "--out", str(out), "--maze", str(tmp_path / "none.json"))
    assert code == 2 and "--maze" in err and "none.json does not exist" in err
    code, err = run(capsys, "import-neuralynx", str(tmp_path / "empty"), "--out", str(out))
    assert code == 3 and "empty: no zipped video file" in err  # a folder that holds no recording: bad data
    assert not out.exists()


def test_interrupt_terminate_and_bugs_have_their_own_codes(tmp_path, capsys, monkeypatch):
    import os
    import signal

    path = small_session(tmp_path / "s.h5")
    monkeypatch.setattr(Session, "summary", lambda self: (_ for _ in ()).throw(KeyboardInterrupt()))
    code, err = run(capsys, "info", path)
    assert code == 130 and "interrupted" in err
    monkeypatch.setattr(Session, "summary", lambda self: os.kill(os.getpid(), signal.SIGTERM))
    code, err = run(capsys, "info", path)
    assert code == 143 and "terminated by SIGTERM" in err
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # the handler is gone after main
    monkeypatch.setattr(Session, "summary", lambda self: {}["no such key"])
    code, err = run(capsys, "info", path)
    assert code == 1 and "internal error" in err and "KeyError" in err and "Traceback" in err


def test_sigterm_inside_an_atomic_write_removes_the_temporary_file(tmp_path):
    import os
    import signal

    from brainslam_ti.runtime.atomic import Terminated, atomic_path, signals_as_exceptions

    target = tmp_path / "out.bin"
    with pytest.raises(Terminated, match="SIGTERM"):
        with signals_as_exceptions(), atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            os.kill(os.getpid(), signal.SIGTERM)
    assert list(tmp_path.iterdir()) == []


def test_negative_seed_is_refused_by_name(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", small_session(tmp_path / "s.h5"), "--out", str(tmp_path / "m.pt"), "--seed", "-1"])
    assert exc.value.code == 2 and "argument --seed" in capsys.readouterr().err


def test_duplicate_maze_edges_are_refused(tmp_path, capsys):
    maze = tmp_path / "m.json"
    maze.write_text('{"name": "twice", "nodes": [[0, 0], [1, 0], [1, 1]], "edges": [[0, 1], [1, 2], [1, 0]]}')
    code, err = run(capsys, "info", small_session(tmp_path / "s.h5"), "--maze", str(maze))
    assert code == 3 and "edge [0, 1] is listed 2 times" in err


# ---- logging ----------------------------------------------------------------------------------------
def test_the_library_does_not_print():
    import ast
    from pathlib import Path

    import brainslam_ti

    printing = []
    for path in Path(brainslam_ti.__file__).parent.rglob("*.py"):
        if path.name == "cli.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "print":
                printing.append(f"{path.name}:{node.lineno}")
    assert printing == []


def test_log_file_and_verbosity(tmp_path, capsys):
    import logging

    path = small_session(tmp_path / "s.h5")
    log_file = tmp_path / "logs" / "run.log"
    assert main(["info", path, "--log-file", str(log_file), "-v"]) == 0
    logging.getLogger("brainslam_ti.test").info("an info line")  # after main: its handlers are gone
    assert main(["info", path, "--log-file", str(log_file)]) == 0
    assert log_file.exists() and "an info line" not in log_file.read_text()
    from brainslam_ti.runtime import log

    handlers = log.configure(1, log_file)
    try:
        logging.getLogger("brainslam_ti.test").info("shown with -v")
        logging.getLogger("brainslam_ti.test").debug("file only")
    finally:
        log.unconfigure(handlers)
    err = capsys.readouterr().err
    assert "shown with -v" in err and "file only" not in err
    text = log_file.read_text()
    assert "shown with -v" in text and "file only" in text and "brainslam_ti.test" in text


# ---- device -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("cuda, mps, expected", [(True, True, "cuda"), (False, True, "mps"), (False, False, "cpu")])
def test_auto_device_prefers_cuda_then_mps_then_cpu(monkeypatch, cuda, mps, expected):
    import torch

    from brainslam_ti.decoders.cnn.device import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: mps)
    assert resolve_device("auto") == torch.device(expected)
    assert resolve_device("cpu") == torch.device("cpu")
    for name in ("cuda", "mps"):
        if name != expected and not {"cuda": cuda, "mps": mps}[name]:
            with pytest.raises(ValueError, match=f"--device {name}: no {name} device"):
                resolve_device(name)


@pytest.mark.parametrize("command", ["train", "decode", "map"])
def test_unavailable_device_is_a_usage_error(tmp_path, capsys, monkeypatch, command):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    path = Session(lfp=np.zeros((100, 2), np.float32), fs=100.0).save(tmp_path / "s.h5")
    extra = {"train": ["--out", str(tmp_path / "m.pt")], "decode": ["--model", str(path), "--out", str(tmp_path / "d.csv")],
             "map": ["--out", str(tmp_path / "map"), "--model", str(path)]}[command]
    code, err = run(capsys, command, str(path), *extra, "--device", "cuda", "--quiet")
    assert code == 2 and "--device cuda: no cuda device" in err
    assert not (tmp_path / "m.pt").exists() and not (tmp_path / "d.csv").exists()


# ---- training, caching, map ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cli_session(tmp_path_factory):
    """120 s at 2 kHz with tracking (the CLI's mindmap windows are 8 s): a session the train and map commands accept."""
    from test_decoder import _session

    path = tmp_path_factory.mktemp("cli") / "rat.h5"
    _session(fs=2000.0, channels=2, seconds=120.0).save(path)
    return path


def interrupt_training(monkeypatch):
    """Make training raise KeyboardInterrupt at its first step (after the features are computed and cached)."""
    from brainslam_ti.decoders.cnn import train

    def stop(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "losses", stop)


def test_feature_cache_falls_back_to_the_user_cache_folder(cli_session, tmp_path, monkeypatch):
    from brainslam_ti.features import compute as features
    from brainslam_ti.features.compute import CACHE_DIR_ENV, compute_features

    monkeypatch.delenv(CACHE_DIR_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    save = features.save_features

    def read_only_session_folder(feats, path):
        if path.parent == cli_session.parent:
            raise PermissionError(13, "Permission denied", str(path))
        return save(feats, path)

    monkeypatch.setattr(features, "save_features", read_only_session_folder)
    cfg = features.FeatureConfig.mindmap(average_samples=250, hop_samples=250, window_frames=8)
    first = compute_features(cli_session, cfg, progress=False)
    cached = list((tmp_path / "xdg" / "brainslam-ti").glob("rat.h5.features-*.h5"))
    assert len(cached) == 1 and not list(cli_session.parent.glob("rat.h5.features-*"))
    monkeypatch.setattr(features, "build_features", lambda *a, **k: pytest.fail("the fallback cache was not reused"))
    np.testing.assert_array_equal(compute_features(cli_session, cfg, progress=False).frames, first.frames)


def test_ctrl_c_before_the_first_epoch_claims_no_model_and_cache_dir_is_for_the_command_only(cli_session, tmp_path, capsys, monkeypatch):
    import os

    from brainslam_ti.features.compute import CACHE_DIR_ENV

    monkeypatch.delenv(CACHE_DIR_ENV, raising=False)
    interrupt_training(monkeypatch)
    out, cache, log_file = tmp_path / "m.pt", tmp_path / "cache", tmp_path / "train.log"
    code = main(["train", str(cli_session), "--out", str(out), "--quiet", "--cache-dir", str(cache), "--log-file", str(log_file)])
    printed = capsys.readouterr()
    assert code == 130 and not out.exists()
    assert "no model was written" in printed.err and "model written" not in printed.out and "holds the state" not in printed.err
    assert len(list(cache.glob("rat.h5.features-*.h5"))) == 1 and CACHE_DIR_ENV not in os.environ
    text = log_file.read_text()  # the library's info lines too, not shown on stderr without -v
    assert f"features cached in {cache}" in text and "interrupted before its first epoch" in text
    assert "features cached" not in printed.err
    (tmp_path / "file").write_text("")
    code = main(["train", str(cli_session), "--out", str(out), "--cache-dir", str(tmp_path / "file")])
    assert code == 2 and "--cache-dir" in capsys.readouterr().err


def test_map_uses_the_decoders_stream_and_still_writes_decodes_csv(cli_session, tmp_path, capsys, monkeypatch):
    import csv

    from brainslam_ti.decoders.decodes import Decodes

    from test_decoder import FAST, ONE, TINY

    from brainslam_ti.decoders.cnn.train import fit
    from brainslam_ti.features.compute import FeatureConfig, compute_features

    feats = compute_features(cli_session, FeatureConfig.mindmap(average_samples=250, hop_samples=250, window_frames=8), progress=False)
    fit(feats, tmp_path / "m.pt", TINY, FAST, epochs=1, progress=False, threads=ONE)
    monkeypatch.setattr(Decodes, "from_csv", classmethod(lambda cls, path: pytest.fail(f"map read {path} back")))
    out = tmp_path / "map"
    assert main(["map", str(cli_session), "--model", str(tmp_path / "m.pt"), "--out", str(out), "--quiet"]) == 0
    with open(out / "decodes.csv") as f:
        rows = list(csv.DictReader(f))
    metrics = __import__("json").loads((out / "metrics.json").read_text())
    assert len(rows) == metrics["steps"] > 0


def test_huge_decode_errors_do_not_grow_memory_and_stale_staging_goes(tmp_path, capsys):
    import subprocess
    import sys
    import time

    from brainslam_ti.evaluation.config import EvalConfig
    from brainslam_ti.evaluation.map_graph import map_shape
    from brainslam_ti.outputs.run_folder import STAGING_PREFIX, remove_stale_staging

    maze = Maze.default()
    rng = np.random.default_rng(0)
    nodes = rng.normal(0, 1e6, (200, 2))  # links of ~1000 km: 1e8 points each at the 1 cm sampling step
    started = time.perf_counter()
    shape = map_shape(nodes, np.arange(199), np.arange(1, 200), maze, EvalConfig())
    assert time.perf_counter() - started < 5 and shape["link_to_skeleton_cm"] > 1e7 and shape["skeleton_coverage"] == 0
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True).stdout.strip()
    stale, live, other = tmp_path / f"{STAGING_PREFIX}{dead}-abc", tmp_path / f"{STAGING_PREFIX}{__import__('os').getpid()}-x", tmp_path / f"{STAGING_PREFIX}old"
    for folder in (stale, live, other):
        folder.mkdir()
        (folder / "metrics.json").write_text("{}")
    assert sorted(remove_stale_staging(tmp_path)) == sorted([stale, other]) and live.exists()


# ---- the generator ----------------------------------------------------------------------------------
@pytest.mark.parametrize("argv, message", [
    (["--minutes", "100000"], "would write at least 768.0 GB (the LFP alone) but "),
    (["--mains", "400"], "mains_hz 400: its 3rd harmonic (1200 Hz) must be below the Nyquist frequency fs / 2 = 1000 Hz"),
    (["--plot", "FILE"], "--plot"),
])
def test_generator_refuses_before_writing(tmp_path, capsys, monkeypatch, argv, message):
    import shutil

    from synth.generate import main as generate

    monkeypatch.setattr(shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(10**12, 10**12 - 10**11, 10**11))
    (tmp_path / "FILE").write_text("")
    argv = [str(tmp_path / "FILE") if a == "FILE" else a for a in argv]
    assert generate(["--out", str(tmp_path / "s.h5"), "--quiet", "--minutes", "0.05", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err
    assert not (tmp_path / "s.h5").exists()


def test_generator_names_the_free_disk_space_when_refusing_a_huge_session(tmp_path, capsys, monkeypatch):
    import shutil

    from synth.generate import main as generate

    monkeypatch.setattr(shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(10**12, 10**12 - 10**11, 10**11))
    assert generate(["--out", str(tmp_path / "s.h5"), "--quiet", "--minutes", "100000"]) == 2
    assert "has 100.0 GB free" in capsys.readouterr().err and not (tmp_path / "s.h5").exists()


def test_generator_refuses_duplicate_tetrode_regions(tmp_path, capsys):
    from synth.generate import main as generate

    with pytest.raises(SystemExit) as exc:
        generate(["--out", str(tmp_path / "s.h5"), "--tetrodes", "hpc=2,hpc=3"])
    assert exc.value.code == 2 and "region 'hpc' is given twice" in capsys.readouterr().err


def test_generator_ctrl_c_writes_nothing(tmp_path, capsys, monkeypatch):
    from synth import generate

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(generate, "simulate_behaviour", interrupted)
    assert generate.main(["--out", str(tmp_path / "s.h5"), "--quiet", "--minutes", "0.05"]) == 130
    assert "interrupted; no session written" in capsys.readouterr().err and list(tmp_path.iterdir()) == []


def test_fit_error_model_names_missing_files_bad_data_and_bad_counts(tmp_path, capsys):
    """tools/fit_error_model.py: a missing input or a bad count is a usage error (2), an unreadable session or
    decodes file bad data (3), each named; no JSON is written."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import fit_error_model

    out = tmp_path / "fit.json"
    with pytest.raises(SystemExit) as exc:
        fit_error_model.main([str(tmp_path / "none.h5"), "--decodes", str(tmp_path / "none.csv"), "--json", str(out)])
    assert exc.value.code == 2 and "none.h5" in capsys.readouterr().err
    garbage = tmp_path / "garbage.h5"
    garbage.write_text("not hdf5")
    (tmp_path / "d.csv").write_text("t,x\n0,0\n")
    assert fit_error_model.main([str(garbage), "--decodes", str(tmp_path / "d.csv"), "--json", str(out)]) == 3
    assert "garbage.h5" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        fit_error_model.main([str(garbage), "--decodes", str(tmp_path / "d.csv"), "--check-seeds", "0"])
    assert exc.value.code == 2 and "--check-seeds" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("tool, argv, fragment", [
    ("readme_figure", ["--bench", "{tmp}/none"], "no such folder"),
    ("readme_figure", ["--bench", "{tmp}"], "no bench_slam run of seed 1000"),
    ("bench_bayes", ["--folder", "{tmp}/none", "--out", "{tmp}/out"], "no such folder"),
    ("bench_bayes", ["--window", "0", "--out", "{tmp}/out"], "--window"),
    ("bench_slam", ["--seeds", "0", "--out", "{tmp}/out"], "--seeds"),
    ("bench_bisect", ["--minutes", "0"], "--minutes"),
    ("bench_bisect", ["--jobs", "0"], "--jobs"),
    ("bench_novel", ["--epochs", "0", "--out", "{tmp}/out"], "--epochs"),
    ("bench_novel", ["--realism", "-1", "--out", "{tmp}/out"], "--realism"),
])
def test_benchmark_tools_refuse_bad_arguments_by_name(tmp_path, capsys, tool, argv, fragment):
    """The benchmark and figure tools refuse a missing input or a count out of range as a usage error (exit 2)
    naming it, before they write or compute anything."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    module = __import__(tool)
    with pytest.raises(SystemExit) as exc:
        module.main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert exc.value.code == 2 and fragment in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
