"""The command line as a user runs it."""

import json
import subprocess
import sys

import numpy as np

from brainslam_ti.cli import main
from brainslam_ti.recording.maze import Maze
from brainslam_ti.recording.session import Session, Tracking


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "brainslam_ti.cli", "--help"], capture_output=True, text=True, check=True).stdout
    for command in ("info", "train", "decode", "map", "stress", "import-nwb", "export-nwb"):
        assert command in out
        sub = subprocess.run([sys.executable, "-m", "brainslam_ti.cli", command, "--help"], capture_output=True, text=True)
        assert sub.returncode == 0 and "--help" in sub.stdout, sub.stderr


def test_train_passes_threads_through():
    from brainslam_ti.cli import build_parser

    args = build_parser().parse_args(["train", "s.h5", "--out", "m.pt", "--threads", "1"])
    assert args.threads == 1 and args.func.__name__ == "cmd_train"


def test_info_on_a_session(tmp_path, capsys):
    n, fs = 6000, 2000.0
    frames = np.arange(0, n / fs, 0.04)
    xy = np.zeros((len(frames), 2))
    xy[:15] = np.nan
    s = Session(
        lfp=np.zeros((n, 3), np.float32),
        fs=fs,
        regions=["hpc", "hpc", "pfc"],
        tracking=Tracking(frames, xy),
        maze=Maze.default(),
        attrs={"seed": 7},
    )
    path = s.save(tmp_path / "s.h5")
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "3.0 s" in out and "hpc 2, pfc 1" in out and "25.00 Hz" in out and "20.0 % dropouts" in out
    assert "figure8" in out and "ground truth no" in out and "seed" in out
    assert main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["channels_by_region"] == {"hpc": 2, "pfc": 1} and info["seed"] == 7


def test_info_errors_are_readable(tmp_path, capsys):
    assert main(["info", str(tmp_path / "nope.h5")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_help_imports_no_heavy_library():
    """`--help` starts without torch, taichi, OpenCV, SciPy's signal and ndimage, matplotlib, h5py or gtsam: the
    parser reads its defaults from light config modules (start-up time itself: tools/bench_startup.py)."""
    code = ("import sys, runpy; sys.argv = ['brainslam-ti', '--help']\n"
            "try:\n    runpy.run_module('brainslam_ti.cli', run_name='__main__')\n"
            "except SystemExit:\n    pass\n"
            "heavy = ('torch', 'taichi', 'cv2', 'scipy.signal', 'scipy.ndimage', 'matplotlib', 'h5py', 'gtsam')\n"
            "print(sorted(m for m in heavy if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"
