"""Map outputs in standard formats: TUM trajectories (for evo and other SLAM tools) and a g2o pose graph.

TUM: one line per step, `t x y z qx qy qz qw` (s, m, unit quaternion), z = 0 and the quaternion a rotation by
the heading about z. `write_map_exports` keeps in every trajectory file only the steps that have a reference
position, so the files pair up line by line (evo associates them by time).

g2o: `VERTEX_SE2 id x y theta` for every experience (m, rad, map frame as built) and `EDGE_SE2 i j dx dy dtheta
I11 I12 I13 I22 I23 I33` for every link i -> j: j's position in i's frame (dx ahead, dy to the left of i's
facing, m) and the facing change (rad), then the upper triangle of the information matrix. The information is
count * I3 (1/m^2, 1/m^2, 1/rad^2), count being the measurements averaged into the link (1 without
`link_averaging`): the relative weights RatSLAM's own relaxation gives the links, which corrects metres and
radians alike; the absolute scale (1 m and 1 rad s.d. for one measurement) is arbitrary. The position priors
of the modes that have them are not in the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..runtime.atomic import atomic_path
from ..decoders.decodes import Decodes
from ..recording.maze import hold_last
from ..slam.ratslam import SlamResult

TUM_HEADER = "# t x y z qx qy qz qw (s, m, m, m, unit quaternion of the heading about z)"


def yaw_quaternions(theta: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (qx, qy, qz, qw) of rotations by theta (N,) rad about the z axis."""
    half = 0.5 * np.asarray(theta, dtype=np.float64)
    zero = np.zeros_like(half)
    return np.column_stack([zero, zero, np.sin(half), np.cos(half)])


def tum_text(t: np.ndarray, xy: np.ndarray, theta: np.ndarray) -> str:
    """A TUM trajectory of times t (N,) s, positions xy (N, 2) m in the plane z = 0 and headings theta (N,) rad."""
    t = np.asarray(t, dtype=np.float64)
    xy = np.asarray(xy, dtype=np.float64)
    rows = np.column_stack([t, xy, np.zeros(len(t)), yaw_quaternions(theta)])
    if not np.all(np.isfinite(rows)):
        raise ValueError("a TUM trajectory needs finite times, positions and headings")
    lines = [" ".join(f"{v:.9f}" for v in row) for row in rows]
    return "\n".join([TUM_HEADER, *lines]) + "\n"


def write_tum(path: str | Path, t: np.ndarray, xy: np.ndarray, theta: np.ndarray) -> Path:
    """Write `tum_text(t, xy, theta)` to path atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(tum_text(t, xy, theta))
    return Path(path)


def link_offsets(distance: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(L, 2) link targets in their sources' frames (m) from SlamResult's link_distance (m) and link_heading
    (rad, relative to the source's facing)."""
    distance = np.asarray(distance, dtype=np.float64)
    heading = np.asarray(heading, dtype=np.float64)
    return np.column_stack([distance * np.cos(heading), distance * np.sin(heading)])


def _numbers(values) -> str:
    """Floats as the shortest text that reads back to the same value, space-separated."""
    return " ".join(repr(float(v)) for v in values)


def g2o_text(node_xy: np.ndarray, node_theta: np.ndarray, source: np.ndarray, target: np.ndarray,
             offset: np.ndarray, facing: np.ndarray, count: np.ndarray) -> str:
    """A g2o SE2 graph (see the module doc): nodes at node_xy (K, 2) m facing node_theta (K,) rad; links
    source -> target (L,) ids with target offsets (L, 2) m in the source's frame, facing changes (L,) rad and
    measurement counts (L,) (the information weights)."""
    lines = ["# VERTEX_SE2 id x y theta (m, rad, map frame as built)",
             "# EDGE_SE2 i j dx dy dtheta (j in i's frame, m, rad) I11 I12 I13 I22 I23 I33 (count * identity)"]
    nodes = np.column_stack([node_xy, node_theta])
    lines += [f"VERTEX_SE2 {i} {_numbers(node)}" for i, node in enumerate(nodes)]
    edges = np.column_stack([offset, facing])
    for a, b, edge, w in zip(source, target, edges, count):
        lines.append(f"EDGE_SE2 {int(a)} {int(b)} {_numbers(edge)} {_numbers((w, 0, 0, w, 0, w))}")
    return "\n".join(lines) + "\n"


def write_g2o(path: str | Path, result: SlamResult) -> Path:
    """Write a SLAM run's experience map as a g2o SE2 graph (`g2o_text`) to path atomically."""
    text = g2o_text(result.node_xy, result.exp_theta, result.link_source, result.link_target,
                    link_offsets(result.link_distance, result.link_heading), result.link_facing, result.link_count)
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def held_heading(direction: np.ndarray) -> np.ndarray:
    """(N,) rad: direction (N,) with each NaN replaced by the last finite value before it (the first finite one
    before that; 0 when none is finite), as a heading for steps whose travel direction is undefined."""
    direction = np.asarray(direction, dtype=np.float64)
    return hold_last(direction, np.isfinite(direction))


def write_map_exports(folder: str | Path, result: SlamResult, decodes: Decodes) -> list[Path]:
    """Write a SLAM run's standard files into folder: trajectory.tum (final map: map_xy, map_theta),
    trajectory_online.tum (map_xy_online, map_theta_online), with the decodes' reference reference.tum
    (ref_x, ref_y, heading `held_heading(ref_direction)`), all three over the steps that have a reference
    position (every step without a reference), and experience_map.g2o. Returns the paths written."""
    folder = Path(folder)
    keep = np.ones(len(result.t), dtype=bool)
    if decodes.has_reference:
        ref = np.column_stack([decodes.ref_x, decodes.ref_y])
        keep = np.all(np.isfinite(ref), axis=1)
    t = result.t[keep]
    paths = [write_tum(folder / "trajectory.tum", t, result.map_xy[keep], result.map_theta[keep]),
             write_tum(folder / "trajectory_online.tum", t, result.map_xy_online[keep], result.map_theta_online[keep])]
    if decodes.has_reference:
        direction = decodes.ref_direction if decodes.ref_direction is not None else np.full(len(decodes), np.nan)
        paths.append(write_tum(folder / "reference.tum", t, ref[keep], held_heading(direction)[keep]))
    paths.append(write_g2o(folder / "experience_map.g2o", result))
    return paths


def experience_map_json(result: SlamResult) -> dict:
    r = result
    return {
        "units": {"x": "m", "y": "m", "theta": "rad", "distance": "m", "heading": "rad", "facing": "rad", "t": "s",
                  "count": "measurements averaged into the link"},
        "frame": "map frame as SLAM built it, no alignment: it starts at the first decoded position and heading "
                 "(with position priors it is held to the decoded positions' world frame)",
        "nodes": [
            {"id": i, "x": float(r.exp_x[i]), "y": float(r.exp_y[i]), "theta": float(r.exp_theta[i]),
             "view_cell": int(r.exp_view_cell[i]), "step": int(r.exp_step[i]), "t": float(r.t[r.exp_step[i]])}
            for i in range(len(r.exp_x))
        ],
        "links": [
            {"source": int(r.link_source[k]), "target": int(r.link_target[k]), "distance": float(r.link_distance[k]),
             "heading": float(r.link_heading[k]), "facing": float(r.link_facing[k]), "t": float(r.link_time[k]),
             "count": int(r.link_count[k])}
            for k in range(len(r.link_source))
        ],
    }
