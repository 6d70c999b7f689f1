"""Oracle decode stream and the OpenCV map raster."""

import cv2
import numpy as np
import pytest

from brainslam_ti.recording.maze import Maze
from brainslam_ti.decoders.oracle import OracleConfig, oracle_decodes, oracle_stream
from brainslam_ti.decoders.perturb import CNN_LIKE, CNN_STEP_S, parse_noise, perturb
from brainslam_ti.outputs.render import BASELINE_COLOUR, RenderConfig, render_map, render_report, running_mean
from brainslam_ti.recording.session import Session


def truth_session(seconds=60.0, fs=1000.0):
    n = int(seconds * fs)
    t = np.arange(n) / fs
    y = 0.85 + 0.8 * np.sin(2 * np.pi * t / 20)  # up and down the stem
    vy = 0.8 * 2 * np.pi / 20 * np.cos(2 * np.pi * t / 20)
    truth = {"pos": np.c_[np.full(n, 0.65), y], "speed": np.abs(vy), "direction": np.where(vy >= 0, np.pi / 2, 3 * np.pi / 2)}
    return Session(lfp=np.zeros((n, 1), np.float32), fs=fs, maze=Maze.default(), truth=truth)


def test_clean_oracle_is_the_truth_at_the_cnn_step():
    d = oracle_decodes(truth_session())
    assert CNN_STEP_S == 0.125 and len(d) == int(60 / 0.125)
    np.testing.assert_allclose(np.diff(d.t), 0.125)
    # the truth at each window end, computed here from the formulas the session was made with
    np.testing.assert_allclose(d.y, 0.85 + 0.8 * np.sin(2 * np.pi * d.t / 20), atol=1e-3)
    np.testing.assert_array_equal(d.x, np.full(len(d), 0.65))
    vy = np.cos(2 * np.pi * d.t / 20)
    np.testing.assert_allclose(d.speed, 0.8 * 2 * np.pi / 20 * np.abs(vy), atol=1e-3)
    steady = np.abs(vy) > 0.01  # away from the turning points the direction is unambiguous
    np.testing.assert_array_equal(d.direction[steady], np.where(vy >= 0, np.pi / 2, 3 * np.pi / 2)[steady])
    for k in ("x", "y", "speed", "direction"):
        np.testing.assert_array_equal(getattr(d, k), getattr(d, f"ref_{k}"))


def test_oracle_stream_applies_the_error_model():
    s = truth_session()
    assert OracleConfig().noise == CNN_LIKE and OracleConfig().step_s == 0.125
    cfg = OracleConfig(noise=parse_noise("white:pos=0.05,speed=0.01,dir=20"), step_s=0.032, seed=3)
    d = oracle_stream(s, cfg)
    assert len(d) == int(60 / 0.032)
    err = np.r_[d.x - d.ref_x, d.y - d.ref_y]
    assert err.std() == pytest.approx(0.05, rel=0.05) and abs(err.mean()) < 0.005
    dir_err = np.angle(np.exp(1j * (d.direction - d.ref_direction)))
    assert np.degrees(dir_err.std()) == pytest.approx(20, rel=0.05)
    assert (d.speed >= 0).all()
    np.testing.assert_allclose(d.ref_y, 0.85 + 0.8 * np.sin(2 * np.pi * d.t / 20), atol=1e-3)
    # the same construction as perturbing the clean stream, deterministic for a seed
    same = perturb(oracle_decodes(s, 0.032), cfg.noise, s.maze, 3)
    assert np.array_equal(same.x, d.x) and np.array_equal(oracle_stream(s, cfg).direction, d.direction)
    cnn = oracle_stream(s)  # the default: cnn-like errors at the CNN's step
    assert len(cnn) == 480 and np.hypot(cnn.x - cnn.ref_x, cnn.y - cnn.ref_y).mean() > 0.05


def test_oracle_needs_truth():
    s = Session(lfp=np.zeros((100, 1), np.float32), fs=100.0)
    with pytest.raises(ValueError, match="Truth/pos"):
        oracle_decodes(s)


def test_render_map_draws_skeleton_links_and_nodes(tmp_path):
    maze = Maze.default()
    cfg = RenderConfig(px_per_m=200)
    nodes = np.array([[0.65, 0.2], [0.65, 1.0], [0.65, 1.6]])
    img = render_map(tmp_path / "map.png", nodes, [0, 1], [1, 2], path_xy=nodes, maze=maze, cfg=cfg)
    back = cv2.imread(str(tmp_path / "map.png"))
    assert np.array_equal(back, img)
    h, w, _ = img.shape
    assert w == int(np.ceil((1.3 + 0.3) * 200)) + 1 and h == int(np.ceil((1.7 + 0.3) * 200)) + 40
    def px(x, y):
        return img[int(round((1.7 + 0.15 - y) * 200)), int(round((x + 0.15) * 200))]
    assert (px(0.0, 0.8) == (200, 200, 200)).all()  # side arm: skeleton only
    assert (px(0.65, 0.6) < 100).all()  # on a link (anti-aliased dark grey)
    node = px(0.65, 1.0)
    assert node[2] > 150 and node[0] < 80  # red node
    assert (px(1.0, 1.0) == 255).all()  # empty floor
    assert (img[h - 15, 12] == 0).all()  # scale bar


def test_render_refuses_empty_input(tmp_path):
    with pytest.raises(ValueError, match="nothing to draw"):
        render_map(tmp_path / "m.png", np.zeros((0, 2)), [], [])


def test_running_mean_leaves_nans_out_and_matches_a_direct_window_average():
    values = np.array([1.0, np.nan, 3.0, 5.0, np.nan, np.nan, np.nan, 2.0])
    got = running_mean(values, 3)
    want = [np.nanmean(values[max(i - 1, 0) : i + 2]) if np.isfinite(values[max(i - 1, 0) : i + 2]).any() else np.nan
            for i in range(len(values))]
    np.testing.assert_allclose(got, want)
    assert np.isnan(got[5])


def test_report_of_a_stream_shorter_than_the_error_smoothing_window(tmp_path):
    """10 decodes at 0.125 s: 1.25 s, under the 2 s running mean of the error panel."""
    t = np.arange(10) * 0.125
    xy = np.column_stack([np.full(10, 0.65), np.linspace(0.2, 0.4, 10)])
    err = np.full(10, 0.02)
    pr = {"full": {"precision": [1.0, 0.5], "recall": [0.0, 0.5], "recall_at_full_precision": 0.0}}
    out = tmp_path / "report.png"
    render_report(out, t, xy, xy, {"full": err}, (np.full(10, 0.2), np.full(10, 0.2)), (np.zeros(10), np.zeros(10)),
                  np.array([], dtype=int), pr, Maze.default())
    assert cv2.imread(str(out)) is not None


def test_render_map_draws_camera_axes_with_y_down(tmp_path):
    """A node at y = 1 m is drawn above a path along y = 0 by default, below it with y_down (camera axes)."""
    node, path = np.array([[0.25, 1.0]]), np.array([[0.0, 0.0], [0.5, 0.0]])
    rows = {}
    for y_down in (False, True):
        image = render_map(tmp_path / f"{y_down}.png", node, np.array([], int), np.array([], int), path_xy=path,
                           cfg=RenderConfig(y_down=y_down))
        node_rows = np.argwhere((image[:, :, 2] > 150) & (image[:, :, 0] < 80))[:, 0]  # BGR (30, 30, 200)
        path_rows = np.argwhere((image[:, :, 0] > 180) & (image[:, :, 2] < 100))[:, 0]  # BGR (230, 160, 60)
        rows[y_down] = (np.median(node_rows), np.median(path_rows))
    assert rows[False][0] < rows[False][1] - 300  # 1 m at 400 px/m: the node well above the path
    assert rows[True][0] > rows[True][1] + 300  # and well below it in camera axes


def test_render_map_draws_a_baseline_path_with_its_legend_row(tmp_path):
    """A baseline along y = 0.2 m beside a path along y = 1.0 m: its colour lies on that line and in the legend
    swatch, and nowhere without it; each legend row adds its height above the map."""
    cfg = RenderConfig(px_per_m=200)
    x = np.linspace(0.0, 1.0, 50)
    path, base = np.c_[x, np.full(50, 1.0)], np.c_[x, np.full(50, 0.2)]
    nodes = np.array([[0.0, 0.2], [1.0, 1.0]])  # the same extent with and without the baseline
    plain = render_map(tmp_path / "plain.png", nodes, [], [], path_xy=path, cfg=cfg)
    shown = render_map(tmp_path / "shown.png", nodes, [], [], path_xy=path, cfg=cfg, legend="SLAM",
                       baseline=(base, "best baseline"))
    assert shown.shape[0] == plain.shape[0] + 2 * 22 and shown.shape[1] == plain.shape[1]
    green = np.all(shown == BASELINE_COLOUR, axis=2)
    assert not np.all(plain == BASELINE_COLOUR, axis=2).any()
    rows, cols = np.nonzero(green)
    below = rows > 2 * 22 + 30  # under the title and the legend
    line_row = 2 * 22 + (1.0 + 0.15 - 0.2) * 200  # y = 0.2 m on a picture spanning y 0.05-1.15 m
    assert np.all(np.abs(rows[below] - line_row) <= 1.5)
    assert below.sum() >= 0.9 * 200  # the whole 1 m of the baseline
    assert (~below).sum() == 31 * 5  # the legend swatch, 31 x 5 px of the exact colour
