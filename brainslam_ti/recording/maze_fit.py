"""A maze skeleton fitted to positions: occupancy image -> thinning -> corridor graph -> robust refinement.

1. Occupancy: the positions binned at `pixel_m`, blurred by `blur_m`; a pixel is track where the blurred count
   reaches `min_fraction` of the median over visited pixels; holes smaller than `close_m` are closed and the
   largest connected part is kept.
2. Thinning to a one-pixel skeleton (Zhang & Suen 1984, Commun. ACM 27:236, vectorised).
3. Graph: skeleton pixels with other than two neighbours are nodes (touching junction pixels merge into one);
   the chains of pixels between them are corridors. Spurs shorter than `spur_m` and loops shorter than twice
   that are pruned, junctions closer
   than `merge_m` merged, nodes of degree two dissolved, and each corridor simplified to a polyline
   (Ramer-Douglas-Peucker at `rdp_tolerance_m`), whose vertices become nodes.
4. Refinement: nodes move to minimise the robust (soft-L1, scale `robust_scale_m`) distance of the positions to
   the skeleton, under a weak prior (`prior_scale_m`) to their start, by alternating projection and reweighted
   linear least squares.
Units: metres, in the positions' own frame. Deterministic (no random numbers).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import convolve, gaussian_filter, gaussian_filter1d

from .maze import Maze, MazeError, travel_direction_speed
from .session import Session


class MazeFitError(MazeError):
    """The positions do not describe a track (too few, not finite, or no corridor left after pruning)."""


@dataclass(frozen=True)
class MazeFitConfig:
    """Parameters of `fit_maze` (metres unless named otherwise).

    pixel_m: occupancy pixel (0.01); blur_m: Gaussian blur s.d. of the occupancy (0.02); min_fraction: track
    threshold as a fraction of the median blurred count over visited pixels (0.2); close_m: morphological
    closing diameter that fills gaps between samples (0.04); spur_m: dead ends shorter than this are pruned
    (0.12: longer than a track's half-width, shorter than any arm); merge_m: junctions closer than this are one
    (0.06); rdp_tolerance_m: corridor polyline tolerance (0.03); robust_scale_m / prior_scale_m: refinement's
    soft-L1 scale and node prior s.d. (0.02 / 0.02: a weaker prior lets vertices slide along the track and fold); tolerance_m and max_iterations end the refinement (1e-4,
    100); min_points: fewest positions accepted (200); refine_points: the refinement uses every k-th position so
    that at most about this many remain (5000)."""

    pixel_m: float = 0.01
    blur_m: float = 0.02
    min_fraction: float = 0.2
    close_m: float = 0.04
    spur_m: float = 0.12
    merge_m: float = 0.06
    rdp_tolerance_m: float = 0.03
    robust_scale_m: float = 0.02
    prior_scale_m: float = 0.02
    tolerance_m: float = 1e-4
    max_iterations: int = 100
    min_points: int = 200
    refine_points: int = 5000

    def __post_init__(self) -> None:
        for name in ("pixel_m", "blur_m", "min_fraction", "close_m", "spur_m", "merge_m", "rdp_tolerance_m",
                     "robust_scale_m", "prior_scale_m", "tolerance_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"MazeFitConfig.{name} must be a finite number > 0, got {value}")


@dataclass(frozen=True)
class MazeFit:
    """A fitted maze and how well it fits: distances (m) of the positions to it, junction count, iterations."""

    maze: Maze
    distance_m: np.ndarray
    iterations: int

    def report(self) -> dict:
        """JSON-ready summary: nodes, edges, junctions, track length (m), distance percentiles (cm), shares."""
        d = self.distance_m
        degree = self.maze.degree()
        return {"nodes": int(len(self.maze.nodes)), "edges": int(len(self.maze.edges)),
                "junctions": int(np.sum(degree >= 3)), "dead_ends": int(np.sum(degree == 1)),
                "track_length_m": round(float(self.maze.length), 4), "positions": int(len(d)),
                "median_cm": round(100 * float(np.median(d)), 2), "p90_cm": round(100 * float(np.percentile(d, 90)), 2),
                "within_5cm": round(float(np.mean(d <= 0.05)), 4), "iterations": self.iterations}


def rdp(points: np.ndarray, tolerance: float) -> np.ndarray:
    """Indices of the (N, 2) polyline's vertices kept by Ramer-Douglas-Peucker at `tolerance` (m)."""
    if len(points) < 3:
        return np.arange(len(points))
    a, b = points[0], points[-1]
    d, rel = b - a, points - a
    span = np.linalg.norm(d)
    dist = np.abs(d[0] * rel[:, 1] - d[1] * rel[:, 0]) / span if span > 1e-12 else np.linalg.norm(rel, axis=1)
    i = int(np.argmax(dist))
    if dist[i] <= tolerance:
        return np.array([0, len(points) - 1])
    left, right = rdp(points[: i + 1], tolerance), rdp(points[i:], tolerance)
    return np.concatenate([left, right[1:] + i])


def thin(mask: np.ndarray) -> np.ndarray:
    """One-pixel-wide skeleton of a boolean image (Zhang-Suen thinning); the image border must be False."""
    img = mask.astype(np.uint8).copy()
    while True:
        changed = False
        for step in (0, 1):
            p = [np.roll(np.roll(img, -dy, 0), -dx, 1) for dy, dx in
                 ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))]  # P2..P9 clockwise
            b = sum(p)
            a = sum(((p[k] == 0) & (p[(k + 1) % 8] == 1)).astype(np.uint8) for k in range(8))
            if step == 0:
                c, d = p[0] * p[2] * p[4], p[2] * p[4] * p[6]
            else:
                c, d = p[0] * p[2] * p[6], p[0] * p[4] * p[6]
            remove = (img == 1) & (b >= 2) & (b <= 6) & (a == 1) & (c == 0) & (d == 0)
            if remove.any():
                img[remove] = 0
                changed = True
        if not changed:
            return img.astype(bool)


def occupancy_mask(points: np.ndarray, cfg: MazeFitConfig) -> tuple[np.ndarray, np.ndarray]:
    """Track mask (H, W) bool (row = y) and the world position (2,) m of pixel (0, 0)'s centre."""
    pad = 3 * (cfg.blur_m + cfg.close_m)
    lo = points.min(axis=0) - pad
    shape = np.ceil((points.max(axis=0) + pad - lo) / cfg.pixel_m).astype(int) + 1
    col, row = np.floor((points - lo) / cfg.pixel_m).astype(int).T
    counts = np.zeros((shape[1], shape[0]))
    np.add.at(counts, (row, col), 1.0)
    blurred = gaussian_filter(counts, cfg.blur_m / cfg.pixel_m)
    mask = (blurred >= cfg.min_fraction * np.median(blurred[counts > 0])).astype(np.uint8)
    size = max(int(round(cfg.close_m / cfg.pixel_m)) | 1, 3)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n < 2:
        raise MazeFitError("no track found in the positions' occupancy")
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    mask = labels == largest
    mask[[0, -1], :] = False
    mask[:, [0, -1]] = False
    return mask, lo + cfg.pixel_m / 2


_OFFSETS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def skeleton_corridors(skeleton: np.ndarray) -> tuple[np.ndarray, list[tuple[int, int, list[tuple[int, int]]]]]:
    """Nodes (V, 2) (row, col) pixel centroids and corridors (node a, node b, the pixels between them) of a
    one-pixel skeleton. Node pixels have other than two neighbours; touching node pixels are one node."""
    degree = convolve(skeleton.astype(np.int32), np.ones((3, 3), np.int32), mode="constant") - 1
    node_mask = skeleton & (degree != 2)
    if not node_mask.any():  # a closed loop: any pixel will do as its node
        node_mask = np.zeros_like(skeleton)
        node_mask[tuple(np.argwhere(skeleton)[0])] = True
    _, cluster = cv2.connectedComponents(node_mask.astype(np.uint8), connectivity=8)
    cluster = cluster - 1  # -1 off the node pixels
    n_nodes = int(cluster.max()) + 1
    centroids = np.array([np.argwhere(cluster == k).mean(axis=0) for k in range(n_nodes)])
    visited = np.zeros_like(skeleton)
    corridors, direct = [], set()

    def neighbours(r: int, c: int) -> list[tuple[int, int]]:
        return [(r + dr, c + dc) for dr, dc in _OFFSETS if skeleton[r + dr, c + dc]]

    for r, c in map(tuple, np.argwhere(node_mask)):
        k = int(cluster[r, c])
        for q in neighbours(r, c):
            j = int(cluster[q])
            if j == k:
                continue
            if j >= 0:
                if (min(j, k), max(j, k)) not in direct:
                    direct.add((min(j, k), max(j, k)))
                    corridors.append((k, j, []))
                continue
            if visited[q]:
                continue
            path, previous, current = [q], (r, c), q
            visited[q] = True
            end = None
            while end is None:
                options = [n for n in neighbours(*current) if n != previous and not visited[n]
                           and not (len(path) == 1 and cluster[n] == k)]
                ends = [n for n in options if cluster[n] >= 0]
                if ends:
                    end = int(cluster[ends[0]])
                elif options:
                    previous, current = current, options[0]
                    visited[current] = True
                    path.append(current)
                else:  # the chain closed on itself or on a visited pixel next to the start
                    back = [n for n in neighbours(*current) if n != previous and cluster[n] >= 0]
                    end = int(cluster[back[0]]) if back else k
            corridors.append((k, end, path))
    return centroids, corridors


def _length(line: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(line, axis=0), axis=1)))


def simplify_corridors(nodes: np.ndarray, lines: list[tuple[int, int, np.ndarray]], cfg: MazeFitConfig
                       ) -> tuple[np.ndarray, list[tuple[int, int, np.ndarray]]]:
    """Prune spurs shorter than `spur_m`, merge junctions closer than `merge_m`, dissolve degree-2 nodes.
    lines: (a, b, polyline (K, 2) m from node a to node b). Returns the surviving nodes (m) and lines."""
    nodes = [np.asarray(n, float) for n in nodes]
    lines = [(a, b, np.asarray(line, float)) for a, b, line in lines]
    changed = True
    while changed:
        changed = False
        degree = np.bincount([n for a, b, _ in lines for n in (a, b)], minlength=len(nodes))
        for i, (a, b, line) in enumerate(lines):
            spur = (degree[a] == 1) != (degree[b] == 1) and max(degree[a], degree[b]) >= 3
            knot = a == b and _length(line) < 2 * cfg.spur_m  # a small loop the thinning left at a corner
            if (spur and _length(line) < cfg.spur_m) or knot:
                del lines[i]
                changed = True
                break
            if a != b and degree[a] >= 3 and degree[b] >= 3 and _length(line) < cfg.merge_m:
                nodes[a] = (nodes[a] + nodes[b]) / 2
                del lines[i]
                lines = [(a if x == b else x, a if y == b else y, l) for x, y, l in lines]
                changed = True
                break
        if changed:
            continue
        degree = np.bincount([n for a, b, _ in lines for n in (a, b)], minlength=len(nodes))
        for n in np.flatnonzero(degree == 2):
            touching = [i for i, (a, b, _) in enumerate(lines) if n in (a, b)]
            if len(touching) != 2:
                continue  # a loop through n alone
            (a1, b1, l1), (a2, b2, l2) = (lines[i] for i in touching)
            first = l1 if b1 == n else l1[::-1]
            second = l2 if a2 == n else l2[::-1]
            start, stop = (a1 if b1 == n else b1), (b2 if a2 == n else a2)
            lines = [line for i, line in enumerate(lines) if i not in touching] + [
                (start, stop, np.vstack([first, second[1:]]))]
            changed = True
            break
    used = sorted({n for a, b, _ in lines for n in (a, b)})
    index = {n: i for i, n in enumerate(used)}
    out = [(index[a], index[b], np.vstack([nodes[a], line[1:-1], nodes[b]])) for a, b, line in lines]
    return np.array([nodes[n] for n in used]), out


def polyline_graph(nodes: np.ndarray, lines: list[tuple[int, int, np.ndarray]], tolerance: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Nodes (V, 2) and edges (E, 2) of the corridors, each simplified by RDP at `tolerance` (m), its kept
    vertices added as nodes; a corridor that would repeat an edge keeps its middle vertex."""
    all_nodes, edges, seen = [np.asarray(n) for n in nodes], [], set()
    for a, b, line in lines:
        keep = list(rdp(line, tolerance))
        if len(keep) == 2 and ((min(a, b), max(a, b)) in seen or a == b):
            keep = [0, len(line) // 2, len(line) - 1]
        if a == b and len(keep) == 3:
            keep = [0, len(line) // 3, 2 * len(line) // 3, len(line) - 1]
        chain = [a]
        for k in keep[1:-1]:
            all_nodes.append(line[k])
            chain.append(len(all_nodes) - 1)
        chain.append(b)
        for i, j in zip(chain[:-1], chain[1:]):
            seen.add((min(i, j), max(i, j)))
            edges.append([i, j])
    return np.array(all_nodes), np.array(edges, dtype=np.int64)


def refine(nodes0: np.ndarray, edges: np.ndarray, points: np.ndarray, cfg: MazeFitConfig) -> tuple[np.ndarray, int]:
    """Nodes (V, 2) m minimising the soft-L1 distance of (N, 2) `points` to the skeleton under a prior to
    `nodes0`, and the iterations used."""
    nodes, prior = nodes0.copy(), (cfg.robust_scale_m / cfg.prior_scale_m) ** 2
    rows = np.arange(len(points))
    iteration = 0
    for iteration in range(1, cfg.max_iterations + 1):
        maze = Maze("fit", nodes, edges)
        proj = maze.project(points)
        share = np.clip(proj.offset / maze.edge_lengths[proj.edge], 0.0, 1.0)
        blend = np.zeros((len(points), len(nodes)))  # each projected point = blend @ nodes
        np.add.at(blend, (rows, edges[proj.edge, 0]), 1.0 - share)
        np.add.at(blend, (rows, edges[proj.edge, 1]), share)
        weight = 1.0 / np.sqrt(1.0 + (proj.distance / cfg.robust_scale_m) ** 2)
        lhs = blend.T @ (weight[:, None] * blend) + prior * np.eye(len(nodes))
        new = np.linalg.solve(lhs, blend.T @ (weight[:, None] * points) + prior * nodes0)
        moved = float(np.max(np.linalg.norm(new - nodes, axis=1)))
        nodes = new
        if moved < cfg.tolerance_m:
            break
    return nodes, iteration


def fit_maze(points: np.ndarray, cfg: MazeFitConfig = MazeFitConfig(), name: str = "fitted") -> MazeFit:
    """A maze skeleton fitted to (N, 2) positions (m; NaN rows ignored), e.g. a rat's positions while running."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise MazeFitError(f"positions must be an (N, 2) array of metres, got shape {points.shape}")
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points) < cfg.min_points:
        raise MazeFitError(f"{len(points)} finite positions; a maze fit needs at least {cfg.min_points}")
    mask, origin = occupancy_mask(points, cfg)
    skeleton = thin(mask)
    if not skeleton.any():
        raise MazeFitError("the occupied area thins to no skeleton (an open field rather than a track?)")
    centroids, corridors = skeleton_corridors(skeleton)
    to_world = lambda rc: origin + np.asarray(rc, float)[..., ::-1] * cfg.pixel_m  # noqa: E731 (row, col) -> (x, y)
    lines = [(a, b, np.vstack([to_world(centroids[a]), *(to_world(path) if path else []), to_world(centroids[b])]))
             for a, b, path in corridors]
    nodes, lines = simplify_corridors(to_world(centroids), lines, cfg)
    if not lines:
        raise MazeFitError("no corridor left after pruning spurs: the positions cover too little track")
    nodes, edges = polyline_graph(nodes, lines, cfg.rdp_tolerance_m)
    stride = max(1, len(points) // cfg.refine_points)
    nodes, iterations = refine(nodes, edges, points[::stride], cfg)
    maze = Maze(name, nodes, edges)
    return MazeFit(maze, maze.project(points).distance, iterations)


def running_positions(session: Session, min_speed_mps: float = 0.05, smooth_s: float = 0.2) -> np.ndarray:
    """(M, 2) m tracked positions while the rat runs: finite frames whose speed (positions smoothed over
    `smooth_s`) exceeds `min_speed_mps`, inside the session's run intervals (attribute `runs_s`) where it has
    them. A stuck tracker (a constant position) has no speed, so it never counts."""
    if session.tracking is None:
        raise MazeFitError("the session has no tracking to fit a maze to")
    t, xy = np.asarray(session.tracking.t, float), np.asarray(session.tracking.xy, float)
    ok = np.all(np.isfinite(xy), axis=1)
    if ok.sum() < 2:
        raise MazeFitError("the session's tracking has fewer than two finite positions")
    filled = np.c_[np.interp(t, t[ok], xy[ok, 0]), np.interp(t, t[ok], xy[ok, 1])]
    smooth = gaussian_filter1d(filled, max(smooth_s * session.tracking.fs, 1e-3), axis=0)
    _, speed = travel_direction_speed(smooth, t)
    keep = ok & (speed > min_speed_mps)
    runs = session.attrs.get("runs_s") if session.attrs else None
    if runs is not None and len(runs):
        inside = np.zeros(len(t), dtype=bool)
        for a, b in runs:
            inside |= (t >= a) & (t < b)
        keep &= inside
    return xy[keep]


def corridors(maze: Maze) -> list[tuple[int, int, float]]:
    """The maze's corridors: chains of edges between nodes of degree other than two, as (node a, node b, length m);
    a maze that is one closed loop is one corridor from its node 0 to itself."""
    degree = maze.degree()
    ends = [n for n in range(len(maze.nodes)) if degree[n] != 2] or [0]
    out, used = [], set()
    for start in ends:
        for edge, node in maze.neighbours(start):
            if edge in used:
                continue
            used.add(edge)
            length = float(maze.edge_lengths[edge])
            while degree[node] == 2 and node != start:
                edge, node = next((e, n) for e, n in maze.neighbours(node) if e not in used)
                used.add(edge)
                length += float(maze.edge_lengths[edge])
            out.append((start, node, length))
    return out


def compare_mazes(fitted: Maze, true: Maze) -> dict:
    """How a fitted skeleton matches a true one: junction and dead-end counts, corridor lengths (sorted, paired
    when the counts agree) and their largest relative error, and distances (cm) between the two skeletons."""
    degree_f, degree_t = fitted.degree(), true.degree()
    length_f = sorted(c[2] for c in corridors(fitted))
    length_t = sorted(c[2] for c in corridors(true))
    same = len(length_f) == len(length_t)
    errors = [abs(f - t) / t for f, t in zip(length_f, length_t)] if same else []
    samples_t = true.point_at(*_along(true, 0.01))
    samples_f = fitted.point_at(*_along(fitted, 0.01))
    return {"junctions": int(np.sum(degree_f >= 3)), "true_junctions": int(np.sum(degree_t >= 3)),
            "dead_ends": int(np.sum(degree_f == 1)), "true_dead_ends": int(np.sum(degree_t == 1)),
            "corridor_lengths_m": [round(v, 4) for v in length_f], "true_corridor_lengths_m": [round(v, 4) for v in length_t],
            "max_corridor_length_error": round(max(errors), 4) if errors else None,
            "track_length_error": round(abs(fitted.length - true.length) / true.length, 4),
            "true_to_fitted_p90_cm": round(100 * float(np.percentile(fitted.project(samples_t).distance, 90)), 2),
            "fitted_to_true_p90_cm": round(100 * float(np.percentile(true.project(samples_f).distance, 90)), 2)}


def _along(maze: Maze, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(edge, offset) of points every `step_m` along every edge."""
    edge, offset = [], []
    for e, length in enumerate(maze.edge_lengths):
        o = np.arange(0.0, length, step_m)
        edge.append(np.full(len(o), e))
        offset.append(o)
    return np.concatenate(edge), np.concatenate(offset)
