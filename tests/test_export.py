"""Standard map files: TUM trajectories scored by evo agree with the project's ATE; the g2o graph reads back
into the experience map; steps without a reference are left out of every trajectory file alike."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from brainslam_ti.cli import main
from brainslam_ti.decoders.decodes import Decodes
from brainslam_ti.evaluation.trajectory import trajectory_scores
from brainslam_ti.outputs.export import held_heading, tum_text, write_map_exports, yaw_quaternions
from brainslam_ti.slam.config import PRESETS
from brainslam_ti.slam.ratslam import RatSLAM
from lap_session import lap_session

TRAJECTORIES = ("trajectory.tum", "trajectory_online.tum", "reference.tum")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """`brainslam-ti map` output folders (oracle decodes, 90 s of figure-8 laps, every step) drawing `full`
    (relaxed with position priors) and `paper` (never relaxed, loop closures snap)."""
    tmp = tmp_path_factory.mktemp("export")
    lap_session(minutes=1.5).save(tmp / "lap.h5")
    out = {}
    for mode in ("full", "paper"):
        out[mode] = tmp / mode
        assert main(["map", str(tmp / "lap.h5"), "--out", str(out[mode]), "--decoder", "oracle", "--segment", "all",
                     "--mode", mode, "--quiet"]) == 0
    return out


def _read_tum(path):
    """(t (N,), xy (N, 2), theta (N,)) of a TUM file, checking z = 0 and a rotation about z only."""
    rows = np.loadtxt(path, comments="#", ndmin=2)
    assert rows.shape[1] == 8 and np.all(rows[:, 3] == 0) and np.all(rows[:, 4:6] == 0)
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-8)
    return rows[:, 0], rows[:, 1:3], 2 * np.arctan2(rows[:, 6], rows[:, 7])


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a)))


def test_yaw_quaternions_rotate_about_z_by_the_heading():
    theta = np.array([0.0, 0.3, np.pi / 2, -2.5, 3.1])
    q = yaw_quaternions(theta)
    np.testing.assert_allclose(Rotation.from_quat(q).as_euler("zyx")[:, 0], theta, atol=1e-12)  # scipy: (x, y, z, w)
    np.testing.assert_allclose(Rotation.from_quat(q).apply([1.0, 0.0, 0.0]), np.c_[np.cos(theta), np.sin(theta), 0 * theta], atol=1e-12)
    with pytest.raises(ValueError, match="finite"):
        tum_text(np.arange(2.0), np.array([[0.0, 0.0], [np.nan, 1.0]]), np.zeros(2))


def test_held_heading_fills_undefined_directions_from_the_last_defined_one():
    np.testing.assert_array_equal(held_heading(np.array([np.nan, 1.0, np.nan, np.nan, 2.0, np.nan])), [1.0, 1.0, 1.0, 1.0, 2.0, 2.0])
    np.testing.assert_array_equal(held_heading(np.full(3, np.nan)), np.zeros(3))


def test_tum_files_match_the_map_outputs(runs):
    out = runs["full"]
    with open(out / "trajectory.csv") as f:
        header = f.readline().strip().split(",")
    csv = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    col = {name: csv[:, i] for i, name in enumerate(header)}
    t, xy, theta = _read_tum(out / "trajectory.tum")
    assert len(t) == len(csv) == json.loads((out / "metrics.json").read_text())["steps"]  # the oracle has every reference
    np.testing.assert_allclose(t, col["t"], atol=1e-6)
    np.testing.assert_allclose(xy, np.c_[col["x"], col["y"]], atol=1e-6)
    np.testing.assert_allclose(_wrap(theta - col["theta"]), 0.0, atol=1e-6)
    np.testing.assert_allclose(_read_tum(out / "trajectory_online.tum")[1], np.c_[col["online_x"], col["online_y"]], atol=1e-6)
    t_ref, ref, heading = _read_tum(out / "reference.tum")
    np.testing.assert_array_equal(t_ref, t)
    np.testing.assert_allclose(ref, np.c_[col["ref_x"], col["ref_y"]], atol=1e-6)
    decodes = Decodes.from_csv(out / "decodes.csv")
    np.testing.assert_allclose(_wrap(heading - decodes.ref_direction), 0.0, atol=1e-6)


@pytest.mark.parametrize("mode", ["full", "paper"])
@pytest.mark.parametrize("name, key", [("trajectory.tum", "final"), ("trajectory_online.tum", "online")])
def test_ate_equals_evo_ape_with_se3_umeyama_alignment(runs, mode, name, key):
    """evo's Python API on the written files: file_interface.read_tum_trajectory_file for both, then
    sync.associate_trajectories(ref, est) (nearest time, max_diff 0.01 s), est.align(ref, correct_scale=False)
    (SE(3) Umeyama) and metrics.APE(PoseRelation.translation_part) -> StatisticsType.rmse. On planar data
    SE(3) could also flip the plane over (a mirror image in 2-D, which the project's fit forbids), so the
    test checks that evo's rotation keeps z up; then the two rigid fits are the same least-squares problem."""
    pytest.importorskip("evo", reason="evo (the test extra) is not installed")
    from evo.core import metrics, sync
    from evo.tools import file_interface

    out = runs[mode]
    ref = file_interface.read_tum_trajectory_file(str(out / "reference.tum"))
    est = file_interface.read_tum_trajectory_file(str(out / name))
    ref, est = sync.associate_trajectories(ref, est)
    rotation, _, scale = est.align(ref, correct_scale=False)
    assert scale == 1.0 and rotation[2, 2] == pytest.approx(1.0, abs=1e-12)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    evo_rmse_m = ape.get_statistic(metrics.StatisticsType.rmse)
    t, est_xy, _ = _read_tum(out / name)
    ours_m = trajectory_scores(t, est_xy, _read_tum(out / "reference.tum")[1])["rigid_rmse_cm"] / 100
    assert abs(ours_m - evo_rmse_m) < 1e-6
    written_m = json.loads((out / "metrics.json").read_text())["modes"][mode][key]["rigid_rmse_cm"] / 100
    assert abs(written_m - evo_rmse_m) < 1e-6 and 1e-3 < evo_rmse_m < 1.0  # a fit with errors to compare


def _read_g2o(path):
    """{id: (x, y, theta)} and [(i, j, (dx, dy, dtheta), information upper triangle (6,))] of a g2o SE2 file."""
    nodes, edges = {}, []
    for line in path.read_text().splitlines():
        if line.startswith("#"):
            continue
        kind, *fields = line.split()
        if kind == "VERTEX_SE2":
            nodes[int(fields[0])] = np.array(fields[1:], dtype=float)
        else:
            assert kind == "EDGE_SE2" and len(fields) == 11
            edges.append((int(fields[0]), int(fields[1]), np.array(fields[2:5], dtype=float), np.array(fields[5:], dtype=float)))
    return nodes, edges


def _compose(pose, step):
    """pose (x, y, theta) followed by step (dx, dy, dtheta) in its own frame."""
    x, y, th = pose
    c, s = np.cos(th), np.sin(th)
    return np.array([x + c * step[0] - s * step[1], y + s * step[0] + c * step[1], _wrap(th + step[2])])


def test_g2o_graph_chained_along_its_creation_tree_rebuilds_the_unrelaxed_map(runs):
    """The paper mode never relaxes its map, so each node sits exactly where the link that created it puts it.
    A node's creating link is the first link, in file order, that reaches it (links are written in the order
    SLAM made them); chaining those from node 0 must give every VERTEX_SE2 pose. The other links close loops
    and disagree with the poses by the drift the paper mode leaves uncorrected."""
    out = runs["paper"]
    nodes, edges = _read_g2o(out / "experience_map.g2o")
    emap = json.loads((out / "experience_map.json").read_text())
    assert sorted(nodes) == list(range(len(emap["nodes"])))
    for node in emap["nodes"]:
        np.testing.assert_array_equal(nodes[node["id"]], [node["x"], node["y"], node["theta"]])
    assert len(edges) == len(emap["links"])
    for (a, b, step, info), link in zip(edges, emap["links"]):
        assert (a, b) == (link["source"], link["target"])
        np.testing.assert_allclose(step, [link["distance"] * np.cos(link["heading"]), link["distance"] * np.sin(link["heading"]),
                                          link["facing"]], rtol=0, atol=1e-15)
        np.testing.assert_array_equal(info, link["count"] * np.array([1.0, 0, 0, 1, 0, 1]))
    placed = {0: nodes[0]}
    loop_residual = []
    for a, b, step, _ in edges:
        assert a in placed  # every link leaves a node that already exists
        if b in placed:
            loop_residual.append(np.linalg.norm(_compose(placed[a], step)[:2] - nodes[b][:2]))
        else:
            placed[b] = _compose(placed[a], step)
    assert len(placed) == len(nodes) and len(loop_residual) > 20
    rebuilt = np.array([placed[i] for i in range(len(nodes))])
    written = np.array([nodes[i] for i in range(len(nodes))])
    np.testing.assert_allclose(rebuilt[:, :2], written[:, :2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(_wrap(rebuilt[:, 2] - written[:, 2]), 0.0, atol=1e-9)
    assert max(loop_residual) > 0.01


def _circle_decodes(n=400, step_s=0.125, with_reference=True):
    """A rat running anticlockwise round a 0.5-m circle at 0.3 m/s, decoded without error."""
    t = step_s * np.arange(1, n + 1)
    phase = 0.3 * t / 0.5
    x, y = 1.0 + 0.5 * np.cos(phase), 1.0 + 0.5 * np.sin(phase)
    direction = np.mod(phase + np.pi / 2, 2 * np.pi)
    ref = dict(ref_x=x.copy(), ref_y=y.copy(), ref_speed=np.full(n, 0.3), ref_direction=direction.copy()) if with_reference else {}
    return Decodes(t=t, x=x, y=y, speed=np.full(n, 0.3), direction=direction, **ref)


def test_steps_without_a_reference_are_left_out_of_every_trajectory(tmp_path):
    decodes = _circle_decodes()
    decodes.ref_x[50:60] = np.nan  # tracking lost for 1.25 s
    decodes.ref_y[50:60] = np.nan
    decodes.ref_direction[100:105] = np.nan  # direction undefined, position known
    result = RatSLAM(PRESETS["odometry_only"]).run(decodes, progress=False)
    written = write_map_exports(tmp_path, result, decodes)
    assert sorted(p.name for p in written) == sorted([*TRAJECTORIES, "experience_map.g2o"])
    keep = np.ones(len(decodes), bool)
    keep[50:60] = False
    files = {name: _read_tum(tmp_path / name) for name in TRAJECTORIES}
    for t, xy, _ in files.values():
        np.testing.assert_allclose(t, decodes.t[keep], atol=1e-9)
        assert np.all(np.isfinite(xy))
    np.testing.assert_allclose(files["trajectory.tum"][1], result.map_xy[keep], atol=1e-9)
    np.testing.assert_allclose(files["trajectory_online.tum"][1], result.map_xy_online[keep], atol=1e-9)
    heading = files["reference.tum"][2]
    expected = np.where(np.isnan(decodes.ref_direction), decodes.ref_direction[99], decodes.ref_direction)[keep]
    np.testing.assert_allclose(_wrap(heading - expected), 0.0, atol=1e-8)


def test_without_a_reference_every_step_is_written_and_no_reference_file(tmp_path):
    decodes = _circle_decodes(n=80, with_reference=False)
    result = RatSLAM(PRESETS["odometry_only"]).run(decodes, progress=False)
    names = sorted(p.name for p in write_map_exports(tmp_path, result, decodes))
    assert names == ["experience_map.g2o", "trajectory.tum", "trajectory_online.tum"]
    assert sorted(p.name for p in tmp_path.iterdir()) == names
    np.testing.assert_allclose(_read_tum(tmp_path / "trajectory.tum")[0], decodes.t, atol=1e-9)
