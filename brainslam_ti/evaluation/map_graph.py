"""The map as a graph: how its links lie on the true skeleton, its junctions and cycles, its erroneous links.
Units: m (reports cm)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..recording.maze import Maze
from .config import EvalConfig


def _sample_segments(a: np.ndarray, b: np.ndarray, step: float, max_points: int | None = None) -> np.ndarray:
    """Points every `step` m along segments a[k] -> b[k] ((K, 2) each), ends included; a segment that would
    need more than max_points + 1 points gets max_points + 1 evenly spaced ones (a coarser step)."""
    pts = []
    for p, q in zip(a, b):
        n = max(int(np.ceil(np.linalg.norm(q - p) / step)), 1)
        f = np.linspace(0.0, 1.0, (n if max_points is None else min(n, max_points)) + 1)[:, None]
        pts.append(p + f * (q - p))
    return np.concatenate(pts) if pts else np.zeros((0, 2))


def map_shape(node_xy: np.ndarray, link_src: np.ndarray, link_dst: np.ndarray, maze: Maze, cfg: EvalConfig = EvalConfig()) -> dict[str, float]:
    """How well the (already aligned) map's links lie on the true skeleton.

    link_to_skeleton_cm: mean distance from points along the links to the skeleton.
    skeleton_coverage: fraction of skeleton points with a link point within cfg.coverage_m.
    A link longer than the maze's bounding-box diagonal (a map blown up by huge decode errors) is sampled at
    the points that diagonal needs, spread over its length, so the work is bounded by the maze size.
    """
    link_src = np.asarray(link_src, dtype=np.int64)
    link_dst = np.asarray(link_dst, dtype=np.int64)
    if len(link_src) == 0:
        return {"link_to_skeleton_cm": float("nan"), "skeleton_coverage": 0.0}
    x0, y0, x1, y1 = maze.bbox
    max_points = max(int(np.ceil(np.hypot(x1 - x0, y1 - y0) / cfg.sample_step_m)), 1)
    link_pts = _sample_segments(node_xy[link_src], node_xy[link_dst], cfg.sample_step_m, max_points)
    to_skeleton = maze.project(link_pts).distance
    skel_pts = _sample_segments(maze.nodes[maze.edges[:, 0]], maze.nodes[maze.edges[:, 1]], cfg.sample_step_m)
    near, _ = cKDTree(link_pts).query(skel_pts)
    return {
        "link_to_skeleton_cm": 100 * float(to_skeleton.mean()),
        "skeleton_coverage": float(np.mean(near <= cfg.coverage_m)),
    }


def _graph_counts(n_nodes: int, src: np.ndarray, dst: np.ndarray) -> tuple[int, int]:
    """Junctions (nodes of degree >= 3) and independent cycles (edges - nodes + components) of an undirected
    graph without self-loops or repeated edges."""
    pairs = {(min(a, b), max(a, b)) for a, b in zip(src.tolist(), dst.tolist()) if a != b}
    degree = np.zeros(n_nodes, dtype=np.int64)
    for a, b in pairs:
        degree[a] += 1
        degree[b] += 1
    parent = list(range(n_nodes))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in pairs:
        parent[root(a)] = root(b)
    components = len({root(i) for i in range(n_nodes)})
    return int(np.sum(degree >= 3)), len(pairs) - n_nodes + components


def map_topology(node_xy: np.ndarray, link_src: np.ndarray, link_dst: np.ndarray, maze: Maze, merge_m: float = 0.10) -> dict:
    """Junctions and independent cycles of the map graph against the maze's.

    Nodes are merged greedily in creation order: each node joins the first earlier cluster whose seed node lies
    within merge_m (m; default 10 cm) of it, else seeds a new cluster; links then join clusters."""
    node_xy = np.asarray(node_xy, dtype=np.float64)
    cluster = np.full(len(node_xy), -1, dtype=np.int64)
    seeds: list[int] = []
    for i, p in enumerate(node_xy):
        if seeds:
            d = np.linalg.norm(node_xy[seeds] - p, axis=1)
            near = np.flatnonzero(d <= merge_m)
            if len(near):
                cluster[i] = near[0]
                continue
        cluster[i] = len(seeds)
        seeds.append(i)
    src = cluster[np.asarray(link_src, dtype=np.int64)]
    dst = cluster[np.asarray(link_dst, dtype=np.int64)]
    junctions, cycles = _graph_counts(len(seeds), src, dst)
    maze_junctions, maze_cycles = _graph_counts(len(maze.nodes), maze.edges[:, 0], maze.edges[:, 1])
    return {"merge_m": merge_m, "map_nodes_merged": len(seeds), "map_junctions": junctions, "map_cycles": cycles,
            "maze_junctions": maze_junctions, "maze_cycles": maze_cycles,
            "right_topology": bool(junctions == maze_junctions and cycles == maze_cycles)}


def erroneous_links(link_src: np.ndarray, link_dst: np.ndarray, node_ref_xy: np.ndarray, node_step: np.ndarray | None = None,
                    cfg: EvalConfig = EvalConfig()) -> int:
    """Number of map links joining nodes whose true positions (at creation) are > cfg.erroneous_link_m apart.

    With node_step (K,), the SLAM step each node was made at, a link between nodes made at consecutive steps
    is never counted: it is one step of odometry, however far the rat went in it (a gap in the decodes)."""
    link_src = np.asarray(link_src, dtype=np.int64)
    link_dst = np.asarray(link_dst, dtype=np.int64)
    if len(link_src) == 0:
        return 0
    far = np.linalg.norm(node_ref_xy[link_src] - node_ref_xy[link_dst], axis=1) > cfg.erroneous_link_m
    if node_step is not None:
        far &= np.abs(node_step[link_src] - node_step[link_dst]) != 1
    return int(np.sum(far))
