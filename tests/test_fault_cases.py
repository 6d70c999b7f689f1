"""Issue 26's fault cases through the command line: an output over an input, unwritable outputs and log files,
corrupt inputs named with the exit code of their kind (2 usage, 3 bad data), size guards, folder locks and
signals. Each test failed before its fix."""

import hashlib
import os

import numpy as np
import pytest

from brainslam_ti.cli import main
from brainslam_ti.recording.session import Session


def small_session(path):
    return Session(lfp=np.zeros((100, 2), np.float32), fs=100.0).save(path)


def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err


# ---- defect 1: an output that resolves to an input ----------------------------------------------------
def over_input_cases(tmp):
    """(argv, the input that --out / --table / --log-file names) for every command that writes."""
    s = tmp / "s.h5"
    link = tmp / "link.h5"  # a hard link: another path, the same inode
    m = tmp / "map"
    rec = tmp / "R1"
    return [
        (["train", s, "--out", s], s),
        (["train-odometry", s, "--out", link], s),
        (["decode", s, "--model", tmp / "m.pt", "--out", s], s),
        (["decode", s, "--model", tmp / "m.pt", "--out", tmp / "d.csv", "--table", tmp / "m.pt"], tmp / "m.pt"),
        (["decode-bayes", s, "--out", link], s),
        (["export-trajectory", s, "--out", s], s),
        (["map", s, "--out", s, "--decoder", "oracle"], s),
        (["stress", s, "--out", s], s),
        (["batch", s, "--out", s], s),
        (["import-nwb", tmp / "x.nwb", "--out", tmp / "x.nwb"], tmp / "x.nwb"),
        (["export-nwb", s, "--map", m, "--out", s], s),
        (["export-nwb", s, "--map", m, "--into", tmp / "x.nwb", "--out", tmp / "x.nwb"], tmp / "x.nwb"),
        (["export-nwb", s, "--map", m, "--out", m / "decodes.csv"], m / "decodes.csv"),
        (["import-neuralynx", rec, "--out", rec / "R1-VT1.zip"], rec / "R1-VT1.zip"),
        (["info", s, "--log-file", link], s),
    ]


@pytest.mark.parametrize("case", range(15))
def test_an_output_over_an_input_is_refused_before_any_work(tmp_path, capsys, case):
    s = small_session(tmp_path / "s.h5")
    os.link(s, tmp_path / "link.h5")
    (tmp_path / "m.pt").write_bytes(b"a checkpoint")
    (tmp_path / "x.nwb").write_bytes(b"an nwb file")
    (tmp_path / "map").mkdir()
    (tmp_path / "map" / "decodes.csv").write_text("t,x,y\n")
    (tmp_path / "R1").mkdir()
    (tmp_path / "R1" / "R1-VT1.zip").write_bytes(b"a video")
    argv, victim = over_input_cases(tmp_path)[case]
    before = {p: digest(p) for p in tmp_path.rglob("*") if p.is_file()}
    code, err = run(capsys, *argv)
    assert code == 2, err
    assert "overwrite that input" in err or "would replace a file inside" in err
    assert str(victim) in err or "link.h5" in err
    assert {p: digest(p) for p in tmp_path.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.rglob("*") if p.name.startswith(".")) == []


def test_a_log_file_may_be_appended_to_inside_an_input_folder(tmp_path, capsys):
    s = small_session(tmp_path / "s.h5")
    (tmp_path / "map").mkdir()
    log_file = tmp_path / "map" / "run.log"
    log_file.write_text("earlier run\n")
    code, err = run(capsys, "export-nwb", s, "--map", tmp_path / "map", "--out", tmp_path / "o.nwb", "--log-file", log_file)
    assert "decodes.csv does not exist" in err and "would replace" not in err  # got past the output rule
    assert log_file.read_text().startswith("earlier run\n")  # appended to, not replaced
    code, err = run(capsys, "info", s, "--log-file", s)  # but never into an input itself
    assert code == 2 and "overwrite that input" in err


def test_an_output_under_a_file_is_refused_before_any_work(tmp_path, capsys):
    s = small_session(tmp_path / "s.h5")
    (tmp_path / "file").write_text("")
    code, err = run(capsys, "export-trajectory", s, "--out", tmp_path / "file" / "t.csv")
    assert code == 2 and "--out" in err and "is a file, not a folder" in err


# ---- defect 4: --log-file that cannot be opened -----------------------------------------------------------
@pytest.mark.parametrize("where", ["folder", "under a file"])
def test_an_unusable_log_file_is_a_usage_error(tmp_path, capsys, where):
    s = small_session(tmp_path / "s.h5")
    (tmp_path / "folder").mkdir()
    (tmp_path / "file").write_text("")
    log_file = tmp_path / "folder" if where == "folder" else tmp_path / "file" / "run.log"
    code, err = run(capsys, "info", s, "--log-file", log_file)
    assert code == 2 and f"--log-file {log_file}" in err and "Traceback" not in err


@pytest.mark.parametrize("flag", ["--trajectory", "--maze"])
def test_the_generator_refuses_an_output_over_its_inputs(tmp_path, capsys, flag):
    from synth.generate import main as generate

    source = tmp_path / "input"
    source.write_text("t,x,y\n0,0,0\n1,0.1,0\n" if flag == "--trajectory" else
                      '{"name": "l", "nodes": [[0, 0], [1, 0]], "edges": [[0, 1]]}')
    before = digest(source)
    assert generate(["--out", str(source), flag, str(source), "--quiet", "--minutes", "0.05"]) == 2
    assert "overwrite that input" in capsys.readouterr().err and digest(source) == before


# ---- defects 5, 6, 12, 13: files validated where they are opened -----------------------------------------
def test_a_byte_flipped_video_zip_is_bad_data_named(tmp_path):
    import zipfile
    from pathlib import Path

    from brainslam_ti.recording.neuralynx import NLX_HEADER_BYTES, NVT_RECORD, NeuralynxError, read_nvt

    with zipfile.ZipFile(Path(__file__).parents[1] / "data/R042/R042-2013-08-18-VT1.zip") as z, z.open("VT1.nvt") as f:
        raw = f.read(NLX_HEADER_BYTES + 2000 * NVT_RECORD.itemsize)
    zipped = tmp_path / "VT1.zip"
    with zipfile.ZipFile(zipped, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("VT1.nvt", raw)
    good = zipped.read_bytes()
    for offset in range(100, len(good) - 200, 499):  # some flips break the deflate stream (zlib.error), some the CRC
        flipped = bytearray(good)
        flipped[offset:offset + 8] = bytes(b ^ 0xFF for b in flipped[offset:offset + 8])
        zipped.write_bytes(bytes(flipped))
        with pytest.raises(NeuralynxError, match="VT1.zip"):
            read_nvt(zipped)


def odometry_file(path, **arrays):
    """An odometry .npz with a valid model's arrays, `arrays` replacing (None: leaving out) some."""
    import json

    content = {"mean": np.zeros(8), "sd": np.ones(8), "weights": np.zeros((8, 3)), "offset": np.zeros(3),
               "meta": np.array(json.dumps({"channels": ["pfc0", "pc0"], "config": {"regions": ["pfc", "pc"],
                                                                                   "block_frames": 4, "blocks": 2}}))}
    content.update(arrays)
    with open(path, "wb") as fh:
        np.savez(fh, **{k: v for k, v in content.items() if v is not None})
    return path


@pytest.mark.parametrize("content, reason", [
    (b"", "not an odometry model"),
    (b"\x89PNG\r\n\x1a\n" + bytes(64), "not an odometry model"),
    ({"meta": None}, "no meta in it"),
    ({"weights": None}, "no weights in it"),
    ({"mean": np.array([object()] * 8, dtype=object)}, "not an odometry model"),
    ({"weights": np.zeros((8, 2))}, "are not (P,), (P,), (P, 3), (3,)"),
    ({"sd": np.zeros(8)}, "non-positive sd"),
    ({"mean": np.full(8, np.nan)}, "NaN or inf"),
    ({"meta": np.array('{"channels": []}')}, "missing 'config'"),
])
def test_a_bad_odometry_file_is_refused_by_name(tmp_path, content, reason):
    from brainslam_ti.decoders.odometry import OdometryError, OdometryModel

    path = tmp_path / "odo.npz"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        odometry_file(path, **content)
    with pytest.raises(OdometryError) as exc:
        OdometryModel.load(path)
    assert str(path) in str(exc.value) and reason in str(exc.value)
    model = OdometryModel.load(odometry_file(tmp_path / "good.npz"))  # the valid one loads
    assert model.channels == ["pfc0", "pc0"] and model.weights.shape == (8, 3)


def test_map_refuses_a_bad_odometry_file_before_decoding(tmp_path, capsys):
    s = small_session(tmp_path / "s.h5")
    (tmp_path / "m.pt").write_bytes(b"not read: the odometry file is checked first")
    (tmp_path / "odo.npz").write_bytes(b"")
    code, err = run(capsys, "map", s, "--view-cells", "lfp", "--model", tmp_path / "m.pt", "--odometry",
                    tmp_path / "odo.npz", "--out", tmp_path / "map", "--quiet")
    assert code == 3 and "odo.npz" in err and "not an odometry model" in err and "Traceback" not in err


def test_a_saved_odometry_model_loads_back(tmp_path):
    from brainslam_ti.decoders.odometry import OdometryConfig, OdometryModel

    rng = np.random.default_rng(0)
    model = OdometryModel(["pfc0"], rng.normal(size=6), rng.uniform(1, 2, 6), rng.normal(size=(6, 3)), rng.normal(size=3),
                          OdometryConfig(block_frames=3, blocks=2))
    back = OdometryModel.load(model.save(tmp_path / "odo.npz"))
    assert back.channels == ["pfc0"] and back.config == model.config
    np.testing.assert_array_equal(back.weights, model.weights)


def test_damaged_nwb_files_are_bad_data(tmp_path, capsys):
    """Flipped bytes anywhere in an NWB file either go unnoticed (inside the data) or are bad data (exit 3),
    never a usage error (2) or a traceback (1); nothing is written when refused."""
    pytest.importorskip("pynwb")
    from test_nwb import original_session, write_nwb

    session, bits = original_session()
    write_nwb(tmp_path / "rat.nwb", bits, session.tracking)
    good = (tmp_path / "rat.nwb").read_bytes()
    codes = set()
    for offset in range(0, len(good), len(good) // 40):
        flipped = bytearray(good)
        flipped[offset:offset + 16] = bytes(b ^ 0xFF for b in flipped[offset:offset + 16])
        (tmp_path / "bad.nwb").write_bytes(bytes(flipped))
        out = tmp_path / f"s{offset}.h5"
        code, err = run(capsys, "import-nwb", tmp_path / "bad.nwb", "--out", out)
        codes.add(code)
        assert code in (0, 3) and "Traceback" not in err, (offset, err)
        assert code == 0 or ("bad.nwb" in err and not out.exists())
    assert 3 in codes


@pytest.mark.parametrize("window, fragment", [("1e-9", "--bayes-window 1e-09: BayesConfig.window_s"),
                                              ("1e9", "argument --bayes-window: must be a positive number of seconds up to 60")])
def test_a_bayes_window_out_of_range_is_a_usage_error(tmp_path, capsys, window, fragment):
    s = small_session(tmp_path / "s.h5")
    try:
        code, err = run(capsys, "decode-bayes", s, "--out", tmp_path / "d.csv", "--bayes-window", window)
    except SystemExit as exc:
        code, err = exc.code, capsys.readouterr().err
    assert code == 2 and fragment in err and not (tmp_path / "d.csv").exists()


def test_train_odometry_without_cortical_channels_is_bad_data(tmp_path, capsys):
    from test_decoder import _session

    path = _session(fs=2000.0, channels=2, seconds=60.0).save(tmp_path / "hpc_only.h5")
    code, err = run(capsys, "train-odometry", path, "--out", tmp_path / "odo.npz", "--quiet")
    assert code == 3 and "hpc_only.h5: no channel of the regions ('pfc', 'pc')" in err
    assert not (tmp_path / "odo.npz").exists()


def test_a_feature_cache_with_nan_frames_is_rebuilt(tmp_path, caplog, monkeypatch):
    import h5py

    from brainslam_ti.features.compute import CACHE_DIR_ENV, FeatureConfig, compute_features
    from test_decoder import _session

    monkeypatch.delenv(CACHE_DIR_ENV, raising=False)
    path = _session(fs=2000.0, channels=2, seconds=40.0).save(tmp_path / "rat.h5")
    cfg = FeatureConfig.mindmap(average_samples=250, hop_samples=250, window_frames=8)
    first = compute_features(path, cfg, progress=False)
    (cache,) = tmp_path.glob("rat.h5.features-*.h5")
    with h5py.File(cache, "a") as f:
        f["frames"][3] = np.nan
    with caplog.at_level("WARNING"):
        again = compute_features(path, cfg, progress=False)
    assert np.isfinite(again.frames).all()
    np.testing.assert_array_equal(again.frames, first.frames)
    assert "holds NaN or inf in frames" in caplog.text and str(cache) in caplog.text
    with h5py.File(cache, "r") as f:  # written again, whole
        assert np.isfinite(f["frames"][()]).all()


@pytest.mark.parametrize("text, reason", [
    ("", "lacks column(s)"),
    ("t,x,y,speed,direction\n0,0,0,0,0\n0,1,1,0,0\n", "Decodes.t must be strictly increasing"),
    ("t,x,y,speed,direction\n0,0,0,0,0\n1,abc,1,0,0\n", "Decodes.x contains NaN or inf"),
])
def test_a_bad_decodes_csv_is_bad_data_named(tmp_path, text, reason):
    from brainslam_ti.cli import exit_code
    from brainslam_ti.decoders.decodes import Decodes

    (tmp_path / "decodes.csv").write_text(text)
    with pytest.raises(ValueError) as exc:
        Decodes.from_csv(tmp_path / "decodes.csv")
    assert str(tmp_path / "decodes.csv") in str(exc.value) and reason in str(exc.value)
    assert exit_code(exc.value) == 3


# ---- defects 7, 10, 15: written files checked before the rename; generator options ------------------------
@pytest.mark.parametrize("edit, reason", [
    (lambda rows: rows.__setitem__(2, "2,abc" + rows[2][rows[2].index(",", 2):]), "column t holds NaN, inf or text at row 2"),
    (lambda rows: rows.__setitem__(slice(2, 4), rows[3:1:-1]), "t must be strictly increasing; row 3"),
    (lambda rows: rows.__setitem__(3, rows[2]), "t must be strictly increasing; row 3"),
])
def test_export_nwb_refuses_an_unordered_or_nan_trajectory(tmp_path, capsys, edit, reason):
    pytest.importorskip("pynwb")
    from brainslam_ti.decoders.decodes import Decodes

    s = small_session(tmp_path / "s.h5")
    t = np.arange(0.125, 0.9, 0.125)
    (tmp_path / "map").mkdir()
    Decodes(t=t, x=t, y=t, speed=t, direction=t).to_csv(tmp_path / "map" / "decodes.csv")
    rows = ["step,t,x,y,theta,online_x,online_y,aligned_x,aligned_y,ref_x,ref_y"]
    rows += [f"{i},{v:.6f},{v},{v},0,{v},{v},,,," for i, v in enumerate(t)]
    edit(rows)
    (tmp_path / "map" / "trajectory.csv").write_text("\n".join(rows) + "\n")
    code, err = run(capsys, "export-nwb", s, "--map", tmp_path / "map", "--out", tmp_path / "o.nwb", "--no-lfp")
    assert code == 3 and "trajectory.csv" in err and reason in err, err
    assert not (tmp_path / "o.nwb").exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("argv, message", [
    (["--mains", "nan"], "mains_hz must be a finite number >= 0"),
    (["--chunk-s", "inf"], "chunk_s (inf) must be a finite number"),
    (["--seed", "12345678901234567890123"], "seed must be an integer from 0 to 2**32 - 1"),
    (["--seed", "-1"], "seed must be an integer from 0 to 2**32 - 1"),
    (["--cells-seed", str(2**32)], "cells_seed must be an integer from 0 to 2**32 - 1"),
    (["--minutes", "inf"], "minutes must be positive and finite"),
    (["--fs", "inf"], "fs must be at least 1000 Hz and finite"),
])
def test_the_generator_refuses_non_finite_and_huge_options(tmp_path, capsys, argv, message):
    from synth.generate import main as generate

    assert generate(["--out", str(tmp_path / "s.h5"), "--quiet", "--minutes", "0.05", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and not (tmp_path / "s.h5").exists()


# ---- defects 9, 11: size guards computed from the inputs ------------------------------------------------
def test_the_generator_guards_session_length_and_channels(tmp_path, capsys, monkeypatch):
    import synth.generate as gen

    traj = tmp_path / "path.csv"
    t = np.arange(0, 60, 0.04)
    rows = [f"{v:.2f},{0.5 + 0.3 * np.cos(v / 5):.4f},{0.5 + 0.3 * np.sin(v / 5):.4f}" for v in t]
    traj.write_text("t,x,y\n" + "\n".join(rows + ["100000,0.5,0.5"]) + "\n")  # one stray row at t = 1e5 s
    assert gen.main(["--out", str(tmp_path / "s.h5"), "--trajectory", str(traj), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "more than the limit of 240 min" in err and "--allow-large" in err
    assert f"largest gap is {100000 - 59.96:g} s, after t = 59.96 s on line {len(t) + 1}" in err
    assert gen.main(["--out", str(tmp_path / "s.h5"), "--tetrodes", "hpc=100000", "--minutes", "0.05", "--quiet"]) == 2
    assert "100000 channels, more than the limit of 128" in capsys.readouterr().err
    assert not (tmp_path / "s.h5").exists()

    class Generating(Exception):
        pass

    def generating(*args, **kwargs):
        raise Generating

    monkeypatch.setattr(gen, "write_session", generating)  # --allow-large lifts the guards
    monkeypatch.setattr(gen, "MAX_CHANNELS", 2)
    argv = ["--out", str(tmp_path / "s.h5"), "--tetrodes", "hpc=3", "--minutes", "0.05", "--quiet"]
    assert gen.main(argv) == 2 and "3 channels, more than the limit of 2" in capsys.readouterr().err
    with pytest.raises(Generating):
        gen.main([*argv, "--allow-large"])


def test_a_maze_wider_than_the_limit_is_refused_by_name(tmp_path, capsys):
    from brainslam_ti.recording.maze import Maze, MazeError

    with pytest.raises(MazeError, match=r"maze 'far' spans 1e\+09 m, more than the limit of 1000 m"):
        Maze("far", np.array([[0.0, 0.0], [1e9, 0.0], [1e9, 1.0]]), np.array([[0, 1], [1, 2]]))
    Maze("hall", np.array([[0.0, 0.0], [40.0, 0.0]]), np.array([[0, 1]]))  # a 40 m linear track is fine
    maze = tmp_path / "far.json"
    maze.write_text('{"name": "far", "nodes": [[0, 0], [1e9, 0]], "edges": [[0, 1]]}')
    code, err = run(capsys, "map", small_session(tmp_path / "s.h5"), "--maze", maze, "--out", tmp_path / "map",
                    "--decoder", "oracle", "--quiet")
    assert code == 3 and "spans 1e+09 m" in err and not (tmp_path / "map" / "metrics.json").exists()
    from synth.generate import main as generate

    assert generate(["--out", str(tmp_path / "g.h5"), "--maze", str(maze), "--minutes", "0.05", "--quiet"]) == 2
    assert "spans 1e+09 m" in capsys.readouterr().err and not (tmp_path / "g.h5").exists()


def test_a_stress_pose_grid_over_the_limit_is_refused(tmp_path, capsys):
    from brainslam_ti.benches.stress import GridError, read_grid

    with pytest.raises(GridError, match=r"sweep 'big': grid takes a whole number of pose cells >= 3, got 20000 \(at most 500"):
        read_grid('[[sweep]]\nname = "big"\ngrid = [21, 20000]\n')
    assert len(read_grid('[[sweep]]\nname = "ok"\ngrid = [21, 500]\n').sweeps) == 1
    grid = tmp_path / "grid.toml"
    grid.write_text('[[sweep]]\nname = "big"\ngrid = [20000]\n')
    code, err = run(capsys, "stress", small_session(tmp_path / "s.h5"), "--grid", grid, "--out", tmp_path / "out")
    assert code == 3 and "20000" in err and not (tmp_path / "out").exists()


def test_a_sequence_length_over_the_limit_is_a_usage_error(tmp_path, capsys):
    from brainslam_ti.decoders.familiarity import FamiliarityConfig

    assert FamiliarityConfig(sequence_length=201).sequence_length == 201  # 10 m at 5 cm
    (tmp_path / "m.pt").write_bytes(b"never read")
    code, err = run(capsys, "map", small_session(tmp_path / "s.h5"), "--view-cells", "lfp", "--model", tmp_path / "m.pt",
                    "--sequence-length", "100000000", "--out", tmp_path / "map")
    assert code == 2 and "--sequence-length" in err and "more than the limit of 10 m" in err
    assert not (tmp_path / "map").exists()


# ---- defect 8: one writer per output folder ----------------------------------------------------------------
@pytest.mark.parametrize("command", ["map", "stress", "batch"])
def test_a_second_run_on_a_busy_output_folder_is_refused_by_name(tmp_path, capsys, command):
    import subprocess
    import sys

    s = small_session(tmp_path / "s.h5")
    out = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom brainslam_ti.runtime.lock import folder_lock\n"
                               f"with folder_lock({str(out)!r}, 'stress'):\n    print('held', flush=True)\n    time.sleep(60)"],
                              stdout=subprocess.PIPE, text=True, cwd=os.getcwd())
    try:
        assert holder.stdout.readline().strip() == "held"
        code, err = run(capsys, command, s, "--out", out, *(["--decoder", "oracle"] if command != "stress" else []))
        assert code == 2 and f"--out {out} is being written by another run (pid {holder.pid}: brainslam-ti stress" in err
        assert not out.exists()
    finally:
        holder.kill()
        holder.wait()
    from brainslam_ti.runtime.lock import folder_lock, lock_path

    assert lock_path(out).exists()  # left by the killed holder, whose lock the system dropped: taken over
    with folder_lock(out, "map"):
        assert lock_path(out).exists()
    assert not lock_path(out).exists()


# ---- defects 2, 3, 14: signals -----------------------------------------------------------------------------
def _catches(pid, signum):
    """Whether process pid has a handler for signum (Linux: the SigCgt mask of /proc/PID/status)."""
    from pathlib import Path

    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signum - 1) & 1)
    return False


def _wait_for(condition, what, timeout_s=120.0):
    import time

    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)


@pytest.fixture(scope="module")
def map_session(tmp_path_factory):
    """40 s of a circling rat with ground truth and a square maze: `map --decoder oracle` runs in seconds."""
    from brainslam_ti.recording.maze import Maze
    from brainslam_ti.recording.session import Tracking

    n, fs = 8000, 200.0
    t = np.arange(n) / fs
    xy = np.c_[0.5 + 0.4 * np.cos(t / 3), 0.5 + 0.4 * np.sin(t / 3)]
    truth = {"pos": xy, "speed": np.full(n, 0.4 / 3), "direction": t / 3 + np.pi / 2}
    maze = Maze("square", np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]]), np.array([[0, 1], [1, 2], [2, 3], [3, 0]]))
    path = tmp_path_factory.mktemp("signals") / "s.h5"
    return Session(lfp=np.zeros((n, 2), np.float32), fs=fs, tracking=Tracking(t[::8], xy[::8]), truth=truth, maze=maze).save(path)


def _loaded(pid, library):
    """Whether process pid has mapped a shared library whose path contains `library` (Linux: /proc/PID/maps)."""
    from pathlib import Path

    return library in Path(f"/proc/{pid}/maps").read_text()


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="watches the process through /proc")
@pytest.mark.parametrize("point", ["numpy loading", "decodes staged", "maps rendering"])
@pytest.mark.parametrize("signame, code", [("SIGTERM", 143), ("SIGINT", 130)])
def test_a_signal_at_any_point_of_map_ends_it_with_its_code_and_no_output(tmp_path, map_session, point, signame, code):
    """SIGTERM / SIGINT while the first heavy library loads (numpy, imported by the parser), when the staging
    folder's decodes.csv appears and when its map.png appears: exit 143 / 130, nothing in the output folder, no
    staging folder, temporary or lock file; a rerun then succeeds."""
    import signal
    import subprocess
    import sys

    out = tmp_path / "out"
    argv = [sys.executable, "-m", "brainslam_ti.cli", "map", str(map_session), "--out", str(out), "--decoder", "oracle",
            "--oracle-noise", "white", "--quiet"]
    env = {**os.environ, "TI_SKIP_VERSION_CHECK": "ON"}
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        if point == "numpy loading":
            _wait_for(lambda: _loaded(proc.pid, "_multiarray_umath"), "numpy")
        else:
            staged = {"decodes staged": "decodes.csv", "maps rendering": "map.png"}[point]
            _wait_for(lambda: list(out.glob(f".staging-*/{staged}")) or proc.poll() is not None, staged)
        os.kill(proc.pid, getattr(signal, signame))
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == code, stderr
    assert "map written" not in stdout and "Traceback" not in stderr
    assert ("interrupted" if code == 130 else "terminated by SIGTERM") in stderr
    assert not out.exists() or list(out.iterdir()) == []
    assert [p.name for p in tmp_path.iterdir() if p.name != "out"] == []  # no lock or temporary file beside it
    if point == "decodes staged":
        done = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=300)
        assert done.returncode == 0 and (out / "metrics.json").exists() and "map written" in done.stdout


def _swallowing(function, signum):
    """`function`, made to receive `signum` while it runs inside a library-style bare `except` that swallows the
    handler's exception (what a lazily imported library did to `map`, and a weakref callback to NWB I/O)."""
    import signal

    def wrapped(*args, **kwargs):
        try:
            os.kill(os.getpid(), signum)
        except BaseException:  # noqa: B036 - the fault being injected
            pass
        return function(*args, **kwargs)

    return wrapped


@pytest.mark.parametrize("signame, code", [("SIGTERM", 143), ("SIGINT", 130)])
def test_a_swallowed_signal_still_stops_map_before_its_output(tmp_path, capsys, monkeypatch, map_session, signame, code):
    import signal

    from brainslam_ti.pipelines import map as pipeline

    monkeypatch.setattr(pipeline, "render_map", _swallowing(pipeline.render_map, getattr(signal, signame)))
    out = tmp_path / "out"
    result = main(["map", str(map_session), "--out", str(out), "--decoder", "oracle", "--oracle-noise", "white", "--quiet"])
    printed = capsys.readouterr()
    assert result == code and "map written" not in printed.out
    assert not out.exists() and list(tmp_path.iterdir()) == []  # not even the output folder the run created


@pytest.mark.parametrize("signame, code", [("SIGTERM", 143), ("SIGINT", 130)])
def test_a_swallowed_signal_stops_nwb_import_and_export_before_the_rename(tmp_path, capsys, monkeypatch, signame, code):
    pytest.importorskip("pynwb")
    import signal

    from brainslam_ti.decoders.decodes import Decodes
    from brainslam_ti.outputs import nwb as export
    from brainslam_ti.recording.session import SessionWriter
    from test_nwb import original_session, write_nwb

    session, bits = original_session()
    write_nwb(tmp_path / "rat.nwb", bits, session.tracking)
    signum = getattr(signal, signame)
    with monkeypatch.context() as patch:
        patch.setattr(SessionWriter, "write_lfp", _swallowing(SessionWriter.write_lfp, signum))
        assert main(["import-nwb", str(tmp_path / "rat.nwb"), "--out", str(tmp_path / "s.h5")]) == code
    assert "session written" not in capsys.readouterr().out and sorted(p.name for p in tmp_path.iterdir()) == ["rat.nwb"]
    assert main(["import-nwb", str(tmp_path / "rat.nwb"), "--out", str(tmp_path / "s.h5")]) == 0  # the clean rerun
    t = np.arange(0.125, 2.0, 0.125)
    (tmp_path / "map").mkdir()
    Decodes(t=t, x=t, y=t, speed=t, direction=t).to_csv(tmp_path / "map" / "decodes.csv")
    rows = [f"{i},{v:.6f},{v},{v},0,{v},{v},,,," for i, v in enumerate(t)]
    (tmp_path / "map" / "trajectory.csv").write_text("step,t,x,y,theta,online_x,online_y,aligned_x,aligned_y,ref_x,ref_y\n"
                                                     + "\n".join(rows) + "\n")
    argv = ["export-nwb", str(tmp_path / "s.h5"), "--map", str(tmp_path / "map"), "--out", str(tmp_path / "o.nwb")]
    with monkeypatch.context() as patch:
        patch.setattr(export, "_check_series", _swallowing(export._check_series, signum))
        assert main(argv) == code
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map", "rat.nwb", "s.h5"]
    assert main(argv) == 0 and (tmp_path / "o.nwb").exists()


def _children(pid):
    """Process ids of pid's children, started by any of its threads (Linux: /proc/PID/task/*/children)."""
    from pathlib import Path

    found = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            found += (task / "children").read_text().split()
        except OSError:  # a thread that has just ended
            pass
    return found


@pytest.mark.skipif(not os.path.exists(f"/proc/{os.getpid()}/task/{os.getpid()}/children"), reason="watches /proc")
def test_ctrl_c_on_stress_is_quiet_in_the_workers_and_the_rerun_resumes(tmp_path, map_session):
    """Ctrl-C reaches every process of the terminal's group: the workers must not print tracebacks; the caller
    exits 130 with the finished rows kept, and the rerun does only the rest."""
    import csv
    import signal
    import subprocess
    import sys
    import time

    grid = tmp_path / "grid.toml"
    grid.write_text('repeats = 1\n[baseline]\nnoise = "white"\n[[sweep]]\nname = "pos"\npos_noise_m = [0.0, 0.1]\n')
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "brainslam_ti.cli", "stress", str(map_session), "--grid", str(grid), "--out", str(out),
            "--jobs", "5", "--quiet"]  # more workers than the 4 runs: some idle, as at the end of every sweep
    env = {**os.environ, "TI_SKIP_VERSION_CHECK": "ON"}

    def rows():
        try:
            return len(list(csv.DictReader(open(out / "results.csv"))))
        except FileNotFoundError:
            return 0

    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)  # its own group, as a terminal's foreground job
    try:
        _wait_for(lambda: len(_children(proc.pid)) >= 5 or proc.poll() is not None, "the workers")
        time.sleep(1.0)  # starting up or idle, none done
        os.killpg(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        os.killpg(proc.pid, signal.SIGKILL) if proc.poll() is None else None
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr and "interrupted" in stderr
    assert rows() < 4 and not list(out.glob(".*")) and [p.name for p in tmp_path.iterdir()] == ["grid.toml", "out"]
    done = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr
    assert rows() == 4  # the two baselines and two cells, each once


def test_odometry_is_not_fitted_on_nan_features(tmp_path):
    import dataclasses

    from brainslam_ti.decoders.odometry import OdometryError, fit_odometry
    from brainslam_ti.features.compute import FeatureConfig, compute_features
    from test_decoder import _session

    session = dataclasses.replace(_session(fs=2000.0, channels=2, seconds=40.0), regions=["hpc", "pfc"])
    feats = compute_features(session, FeatureConfig.mindmap(average_samples=250, hop_samples=250, window_frames=8),
                             cache=False, progress=False)
    assert np.isfinite(fit_odometry(feats, ["hpc", "pfc"]).weights).all()
    frames = feats.frames.copy()
    frames[len(frames) // 4, :, 1] = np.nan  # one frame of the pfc channel in the training part
    with pytest.raises(OdometryError, match="band power of channels .* holds NaN or inf"):
        fit_odometry(dataclasses.replace(feats, frames=frames), ["hpc", "pfc"])
