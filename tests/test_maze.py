"""Skeleton projection, routes and direction classes against hand-computed answers."""

import json
import time

import numpy as np
import pytest

from brainslam_ti.recording.maze import Maze, MazeError, direction_class, travel_direction_speed


@pytest.fixture(scope="module")
def maze():
    return Maze.default()


def test_default_maze_geometry(maze):
    assert maze.bbox == (0.0, 0.0, 1.3, 1.7)
    # stem 1.7 + two top arms 0.65 + two side arms 1.7 + two return arms 0.65
    assert maze.length == pytest.approx(1.7 * 3 + 0.65 * 4)
    assert sorted(maze.degree().tolist()) == [2, 2, 2, 2, 3, 3]
    assert maze.leaves() == []


@pytest.mark.parametrize(
    "point, xy, edge, distance",
    [
        ((0.70, 0.50), (0.65, 0.50), 0, 0.05),  # right of the stem
        ((0.60, 1.20), (0.65, 1.20), 0, 0.05),  # left of the stem
        ((0.30, 1.75), (0.30, 1.70), 1, 0.05),  # above the left top arm
        ((1.00, 1.65), (1.00, 1.70), 2, 0.05),  # below the right top arm
        ((-0.04, 0.80), (0.00, 0.80), 3, 0.04),  # outside the left side arm
        ((1.36, 0.90), (1.30, 0.90), 4, 0.06),  # outside the right side arm
        ((0.20, -0.03), (0.20, 0.00), 5, 0.03),  # below the left return arm
        ((1.00, 0.02), (1.00, 0.00), 6, 0.02),  # above the right return arm
        ((-0.03, -0.04), (0.00, 0.00), 3, 0.05),  # outside a corner: nearest point is the corner node
        ((0.65, 1.80), (0.65, 1.70), 0, 0.10),  # beyond the choice-point junction
    ],
)
def test_projection_hand_computed(maze, point, xy, edge, distance):
    p = maze.project(np.array([point]))
    np.testing.assert_allclose(p.xy[0], xy, atol=1e-12)
    assert p.distance[0] == pytest.approx(distance)
    if edge is not None:
        # at a corner node both touching edges are equally near; the point must lie on the reported edge
        a, b = maze.nodes[maze.edges[p.edge[0]]]
        (ux, uy), (vx, vy) = b - a, p.xy[0] - a
        assert ux * vy - uy * vx == pytest.approx(0.0, abs=1e-12)
        if point != (-0.03, -0.04):
            assert p.edge[0] == edge


def test_offsets_and_linear_position(maze):
    p = maze.project(np.array([[0.65, 0.4], [0.2, 1.7], [0.0, 1.2]]))
    # stem 1->4 from (0.65,0): offset 0.4; top arm 4->3 from (0.65,1.7): 0.45; side arm 3->0 from (0,1.7): 0.5
    np.testing.assert_allclose(p.offset, [0.4, 0.45, 0.5])
    np.testing.assert_allclose(p.linear, [0.4, 1.7 + 0.45, 1.7 + 0.65 + 0.65 + 0.5])
    np.testing.assert_allclose(maze.point_at(p.edge, p.offset), p.xy)


def test_nan_points_propagate(maze):
    p = maze.project(np.array([[np.nan, 0.3], [0.65, 0.3]]))
    assert p.edge.tolist() == [-1, 0]
    assert np.isnan(p.xy[0]).all() and np.isnan(p.linear[0])


def test_route_position_and_shortest_path(maze):
    assert maze.shortest_path(1, 3) == [1, 0, 3]
    assert maze.shortest_path(1, 5) == [1, 2, 5]
    pts = np.array([[0.65, 0.3], [0.66, 1.7], [0.2, 1.72], [0.0, 1.0]])
    np.testing.assert_allclose(maze.route_position([1, 4, 3, 0], pts), [0.3, 1.7, 1.7 + 0.45, 1.7 + 0.65 + 0.7], atol=1e-9)
    with pytest.raises(KeyError):
        maze.route_position([1, 3], pts)


def test_shortest_path_avoid_on_a_hand_made_maze():
    # a ring 0 (0,0) - 1 (1,0) - 2 (1,1) - 3 (0,1.5) - 0 (2 m from 0 to 2 by 1, 2.62 m by 3) with a short cut
    # 0 - 4 (0.5, 0.2) - 2 through node 4 (0.54 + 0.94 = 1.48 m), and a dead end 5 (2, 1) off node 2
    nodes = [[0, 0], [1, 0], [1, 1], [0, 1.5], [0.5, 0.2], [2, 1]]
    edges = [[0, 1], [1, 2], [2, 3], [3, 0], [0, 4], [4, 2], [2, 5]]
    m = Maze("square", np.array(nodes, dtype=float), np.array(edges))
    assert m.shortest_path(0, 2) == [0, 4, 2]
    assert m.shortest_path(0, 2, avoid=4) == [0, 1, 2]
    assert m.shortest_path(0, 2, avoid=4) == m.shortest_path(2, 0, avoid=4)[::-1]
    assert m.shortest_path(0, 2, avoid=1) == [0, 4, 2]  # avoiding a node off the best path changes nothing
    assert m.shortest_path(1, 3, avoid=0) == [1, 2, 3]
    assert m.shortest_path(0, 5, avoid=4) == [0, 1, 2, 5]
    np.testing.assert_allclose(m.distances(0, avoid=4), [0, 1, 2, 1.5, np.inf, 3])
    assert m.distances(0)[4] == pytest.approx(np.hypot(0.5, 0.2))
    with pytest.raises(MazeError, match="avoids node 2"):
        m.shortest_path(0, 5, avoid=2)  # node 2 is the only way to the dead end
    for a, b in ((2, 5), (5, 2)):
        with pytest.raises(MazeError, match="cannot avoid node 2"):
            m.shortest_path(a, b, avoid=2)
    with pytest.raises(MazeError, match="cannot avoid node 2"):
        m.distances(2, avoid=2)


def test_projection_is_fast(maze):
    pts = np.random.default_rng(0).uniform([0, 0], [1.3, 1.7], (45_000, 2))
    t0 = time.perf_counter()
    p = maze.project(pts)
    assert time.perf_counter() - t0 < 1.0
    # brute-force check on a subset: no edge is nearer than the reported one
    a = maze.nodes[maze.edges[:, 0]]
    b = maze.nodes[maze.edges[:, 1]]
    for q, d in zip(pts[:200], p.distance[:200]):
        t = np.clip(np.einsum("ek,ek->e", q - a, b - a) / np.einsum("ek,ek->e", b - a, b - a), 0, 1)
        assert d == pytest.approx(np.min(np.linalg.norm(a + t[:, None] * (b - a) - q, axis=1)))


def test_direction_classes():
    deg = np.array([0, 9.9, 10.1, 90, 95, 180, 189, 270, 281, 359, 45])
    assert direction_class(np.deg2rad(deg)).tolist() == [0, 0, -1, 1, 1, 2, 2, 3, -1, 0, -1]


def test_travel_direction_speed_on_a_square_run():
    # 0.25 m/s east for 2 s, then north for 2 s, sampled at 25 Hz
    t = np.arange(100) / 25.0
    x = np.where(t < 2, 0.25 * t, 0.5)
    y = np.where(t < 2, 0.0, 0.25 * (t - 2))
    direction, speed = travel_direction_speed(np.c_[x, y], t)
    cls = direction_class(direction)
    assert (cls[2:48] == 0).all() and (cls[52:98] == 1).all()
    np.testing.assert_allclose(speed[2:48], 0.25, rtol=1e-9)


def test_direction_held_while_still():
    t = np.arange(50) / 25.0
    x = np.minimum(t, 1.0) * -0.3  # west, then stop at t = 1 s
    direction, speed = travel_direction_speed(np.c_[x, np.zeros_like(x)], t)
    assert speed[-1] == 0.0
    np.testing.assert_allclose(direction[30:], np.pi)


@pytest.mark.parametrize(
    "doc, message",
    [
        ({"name": "m", "nodes": [[0, 0], [1, 0]], "edges": [[0, 2]]}, "unknown node"),
        ({"name": "m", "nodes": [[0, 0], [0, 0]], "edges": [[0, 1]]}, "zero length"),
        ({"name": "m", "nodes": [[0, 0], [1, 0], [5, 5], [6, 5]], "edges": [[0, 1], [2, 3]]}, "disconnected"),
        ({"name": "m", "nodes": [[0, 0], [1, 0]]}, "missing key"),
        ({"name": "m", "nodes": [[0, 0], [1, 0]], "edges": [[0, 0.5]]}, "integers"),
    ],
)
def test_json_maze_errors(tmp_path, doc, message):
    path = tmp_path / "maze.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(MazeError, match=message):
        Maze.from_json(path)


def test_json_maze_round_trip_and_bad_json(tmp_path):
    path = tmp_path / "maze.json"
    path.write_text(json.dumps({"name": "plus", "nodes": [[0, 0], [1, 0], [-1, 0], [0, 1]], "edges": [[0, 1], [0, 2], [0, 3]]}))
    m = Maze.from_json(path)
    assert m.leaves() == [1, 2, 3] and m.length == pytest.approx(3.0)
    assert Maze.from_dict(m.to_dict()) == m
    path.write_text("{not json")
    with pytest.raises(MazeError, match="not valid JSON"):
        Maze.from_json(path)


def test_hold_last_carries_the_last_defined_value_and_the_first_one_backwards():
    from brainslam_ti.recording.maze import hold_last

    value = np.array([9.0, 1.0, 7.0, 2.0, 8.0, 3.0])
    defined = np.array([False, True, False, True, False, False])
    np.testing.assert_array_equal(hold_last(value, defined), [1.0, 1.0, 1.0, 2.0, 2.0, 2.0])
    np.testing.assert_array_equal(hold_last(value, np.zeros(6, dtype=bool)), np.zeros(6))


def test_edge_units_and_headings_point_from_the_first_node_to_the_second():
    maze = Maze("L", np.array([[0.0, 0.0], [0.0, 2.0], [-3.0, 2.0]]), np.array([[0, 1], [1, 2]]))
    np.testing.assert_allclose(maze.edge_units, [[0.0, 1.0], [-1.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(maze.edge_headings, [np.pi / 2, np.pi])
