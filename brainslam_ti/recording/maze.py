"""Maze skeleton: a graph of nodes (x, y in metres) joined by straight edges.

Positions are projected onto the skeleton (nearest point on the nearest edge), which is how head-tracking
noise off the track is removed and how travel is reduced to the directions the skeleton allows.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from ..geometry import angle_error, direction_of

#: Travel-direction classes (the four directions of the BrainSLAM paper, Freud et al., AAMAS 2024): index -> name.
DIRECTION_NAMES = ("east", "north", "west", "south")
#: Tolerance of a cardinal direction class (the paper's +-10 degrees), rad.
DIRECTION_TOLERANCE = np.deg2rad(10.0)

_PROJECT_CHUNK = 65536


class MazeError(ValueError):
    """A maze description that cannot be used (bad JSON, bad indices, zero-length edges, disconnected)."""


@dataclass(frozen=True)
class Projection:
    """Points projected onto the skeleton, all of length N.

    xy: (N, 2) projected point (m); edge: (N,) edge index; offset: (N,) distance along the edge from its first
    node (m); linear: (N,) cumulative length of all earlier edges plus offset (m); distance: (N,) distance from
    the original point to the skeleton (m).
    """

    xy: np.ndarray
    edge: np.ndarray
    offset: np.ndarray
    linear: np.ndarray
    distance: np.ndarray


@dataclass(frozen=True, eq=False)
class Maze:
    """An undirected graph of straight edges. nodes: (V, 2) float64 metres; edges: (E, 2) int node indices."""

    name: str
    nodes: np.ndarray
    edges: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        nodes = np.asarray(self.nodes, dtype=np.float64)
        edges = np.asarray(self.edges)
        if nodes.ndim != 2 or nodes.shape[1] != 2 or len(nodes) < 2:
            raise MazeError(f"maze '{self.name}': nodes must be a list of at least two [x, y] pairs, got shape {nodes.shape}")
        if not np.all(np.isfinite(nodes)):
            raise MazeError(f"maze '{self.name}': node coordinates must be finite numbers")
        if edges.ndim != 2 or edges.shape[1] != 2 or len(edges) < 1:
            raise MazeError(f"maze '{self.name}': edges must be a list of at least one [i, j] pair, got shape {edges.shape}")
        if not np.issubdtype(edges.dtype, np.integer):
            if not np.all(np.equal(np.mod(edges, 1), 0)):
                raise MazeError(f"maze '{self.name}': edge node indices must be integers")
        edges = edges.astype(np.int64)
        bad = np.flatnonzero((edges < 0).any(axis=1) | (edges >= len(nodes)).any(axis=1))
        if bad.size:
            raise MazeError(
                f"maze '{self.name}': edge {int(bad[0])} {edges[bad[0]].tolist()} names an unknown node "
                f"(nodes are 0..{len(nodes) - 1})"
            )
        _, first, counts = np.unique(np.sort(edges, axis=1), axis=0, return_index=True, return_counts=True)
        if (counts > 1).any():
            k = int(np.argmax(counts > 1))
            raise MazeError(f"maze '{self.name}': edge {edges[first[k]].tolist()} is listed {int(counts[k])} times "
                            "(either direction); list each edge once")
        lengths = np.linalg.norm(nodes[edges[:, 1]] - nodes[edges[:, 0]], axis=1)
        short = np.flatnonzero(lengths <= 1e-9)
        if short.size:
            raise MazeError(f"maze '{self.name}': edge {int(short[0])} {edges[short[0]].tolist()} has zero length")
        graph = coo_matrix((lengths, (edges[:, 0], edges[:, 1])), shape=(len(nodes), len(nodes)))
        n_parts, labels = connected_components(graph, directed=False)
        if n_parts != 1:
            lonely = np.flatnonzero(labels != labels[edges[0, 0]])
            raise MazeError(
                f"maze '{self.name}': the graph is disconnected ({n_parts} parts; node {int(lonely[0])} cannot be "
                "reached from edge 0)"
            )
        nodes.setflags(write=False)
        edges.setflags(write=False)
        lengths.setflags(write=False)
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "edges", edges)
        self._cache["lengths"] = lengths
        self._cache["graph"] = graph

    # ---- construction -------------------------------------------------------------------------------
    @classmethod
    def default(cls) -> "Maze":
        """A figure-8 (continuous alternation) skeleton that fits the BrainSLAM paper's 1.3 m x 1.7 m maze (Freud et al., AAMAS 2024), every segment axis-aligned.

        Nodes: 0 (0, 0), 1 (0.65, 0) stem base, 2 (1.3, 0), 3 (0, 1.7), 4 (0.65, 1.7) choice point, 5 (1.3, 1.7).
        Edges: 0 stem 1-4, 1/2 top arms 4-3 and 4-5, 3/4 outer side arms 3-0 and 5-2, 5/6 return arms 0-1 and 2-1.
        """
        nodes = [[0.0, 0.0], [0.65, 0.0], [1.3, 0.0], [0.0, 1.7], [0.65, 1.7], [1.3, 1.7]]
        edges = [[1, 4], [4, 3], [4, 5], [3, 0], [5, 2], [0, 1], [2, 1]]
        return cls("figure8_1.3x1.7m", np.array(nodes), np.array(edges))

    @classmethod
    def from_dict(cls, d: dict) -> "Maze":
        """From `{"name": str, "nodes": [[x, y], ...], "edges": [[i, j], ...]}` (metres)."""
        if not isinstance(d, dict):
            raise MazeError("maze JSON must be an object with keys 'name', 'nodes', 'edges'")
        missing = [k for k in ("name", "nodes", "edges") if k not in d]
        if missing:
            raise MazeError(f"maze JSON is missing key(s) {missing}")
        try:
            nodes = np.array(d["nodes"], dtype=np.float64)
            edges = np.array(d["edges"], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise MazeError(f"maze '{d.get('name')}': nodes and edges must be lists of number pairs ({exc})") from exc
        return cls(str(d["name"]), nodes, edges)

    @classmethod
    def from_json(cls, path: str | Path) -> "Maze":
        """Load a maze JSON file (see `from_dict`)."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise MazeError(f"cannot read maze file {path}: {exc.strerror}") from exc
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MazeError(f"maze file {path} is not valid JSON: {exc}") from exc
        return cls.from_dict(d)

    def to_dict(self) -> dict:
        return {"name": self.name, "nodes": self.nodes.tolist(), "edges": self.edges.tolist()}

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, Maze)
            and self.name == other.name
            and np.array_equal(self.nodes, other.nodes)
            and np.array_equal(self.edges, other.edges)
        )

    __hash__ = None  # type: ignore[assignment]

    # ---- geometry -----------------------------------------------------------------------------------
    @property
    def edge_lengths(self) -> np.ndarray:
        """(E,) edge lengths in metres."""
        return self._cache["lengths"]

    @property
    def edge_units(self) -> np.ndarray:
        """(E, 2) unit vector of each edge, from its first node to its second."""
        return (self.nodes[self.edges[:, 1]] - self.nodes[self.edges[:, 0]]) / self.edge_lengths[:, None]

    @property
    def edge_headings(self) -> np.ndarray:
        """(E,) direction (rad in [0, 2 pi)) of each edge, from its first node to its second."""
        unit = self.edge_units
        return direction_of(unit[:, 0], unit[:, 1])

    @property
    def length(self) -> float:
        """Total skeleton length in metres."""
        return float(self.edge_lengths.sum())

    @property
    def bbox(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) in metres."""
        lo, hi = self.nodes.min(axis=0), self.nodes.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    @property
    def edge_start_linear(self) -> np.ndarray:
        """(E,) linear position (m) at which each edge starts (cumulative length of earlier edges)."""
        return np.concatenate([[0.0], np.cumsum(self.edge_lengths)[:-1]])

    def project(self, points: np.ndarray) -> Projection:
        """Nearest point on the skeleton for each of (N, 2) points (m). NaN rows give NaN outputs (edge -1)."""
        edge, offset, dist = _nearest_on_segments(self.nodes[self.edges[:, 0]], self.nodes[self.edges[:, 1]], points)
        ok = edge >= 0
        xy = np.full((len(edge), 2), np.nan)
        xy[ok] = self.point_at(edge[ok], offset[ok])
        linear = np.full(len(edge), np.nan)
        linear[ok] = self.edge_start_linear[edge[ok]] + offset[ok]
        return Projection(xy=xy, edge=edge, offset=offset, linear=linear, distance=dist)

    def point_at(self, edge: np.ndarray, offset: np.ndarray) -> np.ndarray:
        """(N, 2) points at `offset` metres along each `edge` from its first node."""
        edge = np.asarray(edge, dtype=np.int64)
        offset = np.asarray(offset, dtype=np.float64)
        a = self.nodes[self.edges[edge, 0]]
        b = self.nodes[self.edges[edge, 1]]
        frac = offset / self.edge_lengths[edge]
        return a + frac[..., None] * (b - a)

    # ---- topology -----------------------------------------------------------------------------------
    def neighbours(self, node: int) -> list[tuple[int, int]]:
        """(edge id, other node) for every edge touching `node`, in edge order."""
        out = []
        for e, (i, j) in enumerate(self.edges.tolist()):
            if i == node:
                out.append((e, j))
            elif j == node:
                out.append((e, i))
        return out

    def degree(self) -> np.ndarray:
        """(V,) number of edges at each node."""
        return np.bincount(self.edges.ravel(), minlength=len(self.nodes))

    def leaves(self) -> list[int]:
        """Nodes of degree 1 (dead ends: reward sites and start boxes on open mazes)."""
        return np.flatnonzero(self.degree() == 1).tolist()

    def edge_between(self, i: int, j: int) -> int:
        """Index of the edge joining nodes i and j (either order); KeyError if none."""
        hit = np.flatnonzero(
            ((self.edges[:, 0] == i) & (self.edges[:, 1] == j)) | ((self.edges[:, 0] == j) & (self.edges[:, 1] == i))
        )
        if hit.size == 0:
            raise KeyError(f"no edge between nodes {i} and {j}")
        return int(hit[0])

    def distances(self, a: int, avoid: int | None = None) -> np.ndarray:
        """(V,) length (m) of the shortest path along the skeleton from node a to every node, never entering
        node `avoid` (inf where that cuts a node off; a path may not start at `avoid`)."""
        if avoid is not None and a == avoid:
            raise MazeError(f"maze '{self.name}': a path from node {a} cannot avoid node {a}")
        return dijkstra(self._graph(avoid), directed=False, indices=a)

    def shortest_path(self, a: int, b: int, avoid: int | None = None) -> list[int]:
        """Nodes of the shortest path from node a to node b (inclusive) that never enters node `avoid`."""
        if avoid is not None and avoid in (a, b):
            raise MazeError(f"maze '{self.name}': a path from node {a} to node {b} cannot avoid node {avoid}")
        _, pred = dijkstra(self._graph(avoid), directed=False, indices=a, return_predecessors=True)
        if a != b and pred[b] < 0:
            raise MazeError(f"maze '{self.name}': no path from node {a} to node {b}"
                            + ("" if avoid is None else f" that avoids node {avoid}"))
        path = [b]
        while path[-1] != a:
            path.append(int(pred[path[-1]]))
        return path[::-1]

    def _graph(self, avoid: int | None) -> coo_matrix:
        """Sparse (V, V) edge-length graph, without the edges touching node `avoid`."""
        if avoid is None:
            return self._cache["graph"]
        keep = ~(self.edges == avoid).any(axis=1)
        e = self.edges[keep]
        return coo_matrix((self.edge_lengths[keep], (e[:, 0], e[:, 1])), shape=(len(self.nodes),) * 2)

    def route_position(self, route: Sequence[int], points: np.ndarray) -> np.ndarray:
        """Linear position (m) along a route of nodes for each of (N, 2) points.

        Points are projected onto the route's own edges; the answer is the length of the route up to the
        projected point. Use it for position along one run (e.g. stem base -> left arm end).
        """
        route = [int(r) for r in route]
        if len(route) < 2:
            raise ValueError("a route needs at least two nodes")
        edge_ids = np.array([self.edge_between(i, j) for i, j in zip(route[:-1], route[1:])])
        starts = self.nodes[route[:-1]]
        ends = self.nodes[route[1:]]
        k, along, _ = _nearest_on_segments(starts, ends, points)
        lengths = self.edge_lengths[edge_ids]
        before = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        out = np.full(len(k), np.nan)
        ok = k >= 0
        out[ok] = before[k[ok]] + along[ok]
        return out


def _nearest_on_segments(a: np.ndarray, b: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For (N, 2) points and segments a[k]->b[k] ((K, 2) each): nearest segment (N,) int (-1 for NaN points),
    distance along it from a (N,) m, and distance to it (N,) m. Ties go to the lower segment index."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {pts.shape}")
    ab = b - a
    lengths = np.linalg.norm(ab, axis=1)
    unit = ab / lengths[:, None]
    n = len(pts)
    seg = np.full(n, -1, dtype=np.int64)
    along = np.full(n, np.nan)
    dist = np.full(n, np.nan)
    idx = np.flatnonzero(np.all(np.isfinite(pts), axis=1))
    for start in range(0, len(idx), _PROJECT_CHUNK):
        sel = idx[start : start + _PROJECT_CHUNK]
        rel = pts[sel, None, :] - a[None, :, :]
        t = np.clip(np.einsum("nek,ek->ne", rel, unit), 0.0, lengths[None, :])
        perp = rel - t[..., None] * unit[None, :, :]
        d2 = np.einsum("nek,nek->ne", perp, perp)
        best = np.argmin(d2, axis=1)
        rows = np.arange(len(sel))
        seg[sel] = best
        along[sel] = t[rows, best]
        dist[sel] = np.sqrt(d2[rows, best])
    return seg, along, dist


def hold_last(value: np.ndarray, defined: np.ndarray) -> np.ndarray:
    """(N,) value where `defined` (N,) bool, else the last defined value before it (the first defined one before
    any); zeros when nothing is defined. How a direction is carried through steps where it is undefined."""
    value = np.asarray(value)
    if not np.any(defined):
        return np.zeros_like(value)
    idx = np.where(defined, np.arange(len(value)), -1)
    np.maximum.accumulate(idx, out=idx)
    idx[idx < 0] = np.flatnonzero(defined)[0]
    return value[idx]


def travel_direction_speed(xy: np.ndarray, t: np.ndarray, min_speed: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Travel direction (rad in [0, 2 pi)) and speed (m/s) from a sequence of (N, 2) positions at times t (s).

    Uses central differences (np.gradient with the real time steps). While the speed is below `min_speed`
    (m/s) the direction is undefined and the last defined direction is carried forward (backward at the start).
    """
    xy = np.asarray(xy, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(t) != len(xy):
        raise ValueError(f"xy must be (N, 2) and t (N,), got {xy.shape} and {t.shape}")
    if len(t) < 2:
        raise ValueError("need at least two positions to compute a travel direction")
    if np.any(np.diff(t) <= 0):
        raise ValueError("t must be strictly increasing")
    vx = np.gradient(xy[:, 0], t)
    vy = np.gradient(xy[:, 1], t)
    speed = np.hypot(vx, vy)
    return hold_last(direction_of(vx, vy), speed >= min_speed), speed


def direction_class(direction: np.ndarray, tolerance: float = DIRECTION_TOLERANCE) -> np.ndarray:
    """Cardinal class of each direction (rad): 0 east, 1 north, 2 west, 3 south, -1 if not within `tolerance`."""
    d = np.mod(np.asarray(direction, dtype=np.float64), 2 * np.pi)
    k = np.rint(d / (np.pi / 2)).astype(np.int64) % 4
    err = angle_error(d, k * np.pi / 2)
    out = np.where(err <= tolerance + 1e-12, k, -1).astype(np.int8)
    out[~np.isfinite(d)] = -1
    return out
