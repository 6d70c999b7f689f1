"""RatSLAM orchestration: decodes in, per-step estimates and the final experience map out.

The front end (`front_end.front_end`, vectorised over the whole stream) turns the decodes into
odometry and the positions the view cells see; see that module.
Per step i:
  odometry      vtrans = calibrated speed * dt (m, 0 when still), vrot = wrap(heading - pose-cell heading)
                (rad), the paper's relative rotation;
  view cells    the front-end position re-activates or creates a view cell (energy to inject, if any, at the
                cell's (x, y) pose in the current heading layer, or at its stored pose);
  pose cells    inject, excite / inhibit / normalise, path-integrate by (vtrans / cell size, vrot);
  map           accumulate odometry, create / link / keep an experience, relax the graph.
The pose bump starts in the grid centre with the first decoded heading; the map starts at the first
front-end position with that heading, so it comes out roughly in the world frame (held there by the
position priors, `position_prior`).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, fields

import numpy as np
from tqdm import tqdm

from ..runtime.atomic import atomic_path
from ..decoders.decodes import Decodes
from .config import RatSLAMConfig
from ..geometry import wrap_angle
from .experience_map import ExperienceMap
from .front_end import front_end
from .posecells import make_pose_cells
from .viewcells import VectorMatch, VectorViewCells, ViewCells


@dataclass
class SlamResult:
    """Everything a RatSLAM run produced, as plain arrays.

    Per step (N,): t (s); pc_centre (N, 3) pose-cell centre in cells (x, y, theta); experience: current
    experience id; map_xy (N, 2) m and map_theta (N,) rad: the current experience's final (relaxed) pose plus
    the odometry accumulated since it; map_xy_online / map_theta_online: the same as known at that step;
    odometry_gain: the calibrated speed gain (`speed_calibration_s`) in that step's odometry;
    front_xy (N, 2) m: the front-end position (causal; the position priors observe it); template_xy (N, 2) m:
    what the view cells matched on and the closure offsets were measured on (front_xy unless `run` was given
    templates);
    view_cell: active view cell; vc_created: that decode created it; vc_injected: its energy was injected;
    loop_closure_step: for a step that re-activated an existing view cell, the step that created the cell
    (else -1; staying in the active cell counts, so filter by time gap or use `revisit`); revisit: the step
    re-activated a cell older than the `exclude_recent` newest that was not active the step before (the
    start of a return to a known place).
    Experience map (K nodes, L links): exp_x, exp_y (m), exp_theta (rad), exp_pc (K, 3) cells,
    exp_view_cell, exp_step (creation step); link_source, link_target (node ids), link_distance (m),
    link_heading (rad, relative to the source's facing), link_facing (rad, facing change), link_time (s),
    link_count (measurements averaged into the link).
    View cells (V): vc_xy (V, 2) template_xy at creation (m), vc_pose (V, 3) pose cells, vc_step (creation step).
    config: the RatSLAMConfig as a dict, plus view_templates ("position" or "vector") and, for vector
    templates, vector_match.
    n_reseeds: pose-cell re-seeds; n_loop_links: links that closed a loop; timings: seconds per phase.
    """

    t: np.ndarray
    pc_centre: np.ndarray
    experience: np.ndarray
    map_xy: np.ndarray
    map_theta: np.ndarray
    map_xy_online: np.ndarray
    map_theta_online: np.ndarray
    odometry_gain: np.ndarray
    front_xy: np.ndarray
    template_xy: np.ndarray
    view_cell: np.ndarray
    vc_created: np.ndarray
    vc_injected: np.ndarray
    loop_closure_step: np.ndarray
    revisit: np.ndarray
    exp_x: np.ndarray
    exp_y: np.ndarray
    exp_theta: np.ndarray
    exp_pc: np.ndarray
    exp_view_cell: np.ndarray
    exp_step: np.ndarray
    link_source: np.ndarray
    link_target: np.ndarray
    link_distance: np.ndarray
    link_heading: np.ndarray
    link_facing: np.ndarray
    link_time: np.ndarray
    link_count: np.ndarray
    vc_xy: np.ndarray
    vc_pose: np.ndarray
    vc_step: np.ndarray
    n_reseeds: int = 0
    n_loop_links: int = 0
    timings: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)

    @property
    def node_xy(self) -> np.ndarray:
        """(K, 2) experience positions (m)."""
        return np.column_stack([self.exp_x, self.exp_y])

    def save(self, path) -> None:
        """Write to an .npz file (via a temporary file and a rename)."""
        arrays = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("timings", "config")}
        arrays["timings_json"] = np.array(_to_json(self.timings))
        arrays["config_json"] = np.array(_to_json(self.config))
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    @classmethod
    def load(cls, path) -> "SlamResult":
        """Read a file written by `save`."""
        with np.load(path, allow_pickle=False) as z:
            values = {k: z[k] for k in z.files}
        timings = json.loads(str(values.pop("timings_json")))
        config = json.loads(str(values.pop("config_json")))
        for name in ("n_reseeds", "n_loop_links"):
            values[name] = int(values[name])
        return cls(**values, timings=timings, config=config)


def _to_json(d: dict) -> str:
    return json.dumps(d, sort_keys=True)


def _checked_templates(n: int, templates: np.ndarray | None, vector_match: VectorMatch | None) -> np.ndarray | None:
    """templates as float64, or ValueError unless they are a finite (n, 2) array ((n, D) with vector_match)."""
    if n == 0:
        raise ValueError("RatSLAM.run needs at least one decode")
    if templates is not None:
        templates = np.asarray(templates, dtype=np.float64)
        width = templates.shape[1] if templates.ndim == 2 and vector_match is not None else 2
        if templates.shape != (n, width) or not np.all(np.isfinite(templates)):
            raise ValueError(f"templates must be a finite ({n}, {'D' if vector_match else 2}) array like the decodes, "
                             f"got shape {templates.shape}")
    elif vector_match is not None:
        raise ValueError("vector_match needs vector templates")
    return templates


def _view_cells(cfg: RatSLAMConfig, front, templates: np.ndarray | None, vector_match: VectorMatch | None):
    """(tx, ty, unit, view cells): the positions the view cells record (the front end's, or position templates),
    the unit-length vector templates (None without vector_match) and the view cells that match them."""
    if vector_match is None:
        tx, ty = (front.x, front.y) if templates is None else templates.T
        return tx, ty, None, ViewCells(cfg)
    norm = np.linalg.norm(templates, axis=1, keepdims=True)
    unit = (templates / np.where(norm > 0, norm, 1.0)).astype(np.float32)
    return front.x, front.y, unit, VectorViewCells(cfg, vector_match, unit.shape[1])


class _Trace:
    """What `RatSLAM.run` keeps of every step i: pose-cell centre, current experience, online pose and local
    offset from the experience (x, y, theta), the view cell matched, whether it was new or injected energy, the
    step that made it (-1 when new) and whether the step is a revisit."""

    def __init__(self, n: int):
        self.pc_centre = np.zeros((n, 3))
        self.experience = np.zeros(n, dtype=np.int64)
        self.online = np.zeros((n, 3))
        self.local = np.zeros((n, 3))
        self.view_cell = np.zeros(n, dtype=np.int64)
        self.created = np.zeros(n, dtype=bool)
        self.injected = np.zeros(n, dtype=bool)
        self.closure = np.full(n, -1, dtype=np.int64)
        self.revisit = np.zeros(n, dtype=bool)

    def record(self, i: int, centre, emap: ExperienceMap, match, injected: bool) -> None:
        self.pc_centre[i] = centre
        self.experience[i] = emap.current
        self.online[i] = emap.pose()
        self.local[i] = emap.local_offset()
        self.view_cell[i] = match.cell
        self.created[i] = match.created
        self.injected[i] = injected
        self.revisit[i] = match.revisit
        if not match.created:
            self.closure[i] = match.created_step


def _final_poses(emap: ExperienceMap, experience: np.ndarray, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) m and (N,) rad: each step's pose in the relaxed map, its experience's pose composed with the step's
    local offset (N, 3) from it."""
    ex, ey, eth = emap.node_xy_theta()
    th = eth[experience]
    c, s = np.cos(th), np.sin(th)
    map_xy = np.column_stack([ex[experience] + c * local[:, 0] - s * local[:, 1],
                              ey[experience] + s * local[:, 0] + c * local[:, 1]])
    return map_xy, wrap_angle(th + local[:, 2])


class RatSLAM:
    """The RatSLAM back end; `run` is stateless between calls."""

    def __init__(self, config: RatSLAMConfig | None = None) -> None:
        self.config = config or RatSLAMConfig()

    def run(self, decodes: Decodes, progress: bool = True, templates: np.ndarray | None = None,
            vector_match: VectorMatch | None = None) -> SlamResult:
        """Run over every decode; see `SlamResult` for the outputs.

        templates (N, 2) m: what the view cells match on (and the closure offsets are measured on) instead of the
        front end's decoded positions, e.g. a familiarity signal whose errors are independent of the position
        decoder's; the position priors keep observing the decoded positions.
        With vector_match, templates are (N, D) vectors (normalised here to unit length) matched by cosine
        similarity (`VectorViewCells`); the closure offsets and template_xy are then the front-end positions."""
        n = len(decodes)
        templates = _checked_templates(n, templates, vector_match)
        cfg = self.config
        t_all = time.perf_counter()
        front = front_end(decodes, cfg)
        vtrans, x, y, heading = front.vtrans, front.x, front.y, front.heading
        tx, ty, unit, vcells = _view_cells(cfg, front, templates, vector_match)
        t = decodes.t
        front_s = time.perf_counter() - t_all
        pc = make_pose_cells(cfg, start=(cfg.nx // 2, cfg.ny // 2, front.heading[0] / (2 * np.pi / cfg.ntheta)))
        emap = ExperienceMap(cfg, pc.shape, facing=pc.theta_rad, origin=(x[0], y[0]))

        trace = _Trace(n)
        spent = dict.fromkeys(("view_cells_s", "pose_cells_s", "experience_map_s", "relaxation_s"), 0.0)
        spent["front_end_s"] = front_s
        relax_loops = cfg.relax_loops

        for i in tqdm(range(n), desc="RatSLAM", unit="step", disable=not progress, mininterval=0.5):
            t0 = time.perf_counter()
            vrot = float(wrap_angle(heading[i] - pc.theta_rad))
            if vector_match is None:
                match = vcells.observe(tx[i], ty[i], pc.centre, i, t[i])
            else:
                match = vcells.observe_template(unit[i], pc.centre, i, t[i])
            t1 = time.perf_counter()
            inject = None
            if match.energy > 0:
                inject = pc.cell_of((*match.pose[:2], pc.centre[2]) if cfg.inject_current_heading else match.pose)
            centre = pc.step(vtrans[i] / cfg.cell_size_m, vrot, inject, match.energy)
            t2 = time.perf_counter()
            emap.on_odometry(vtrans[i], vrot)
            emap.update(match.cell, centre, i, t[i], (tx[i], ty[i]), heading[i])
            emap.observe((x[i], y[i]))
            t3 = time.perf_counter()
            emap.relax(relax_loops)
            t4 = time.perf_counter()
            spent["view_cells_s"] += t1 - t0
            spent["pose_cells_s"] += t2 - t1
            spent["experience_map_s"] += t3 - t2
            spent["relaxation_s"] += t4 - t3
            trace.record(i, centre, emap, match, inject is not None)

        t5 = time.perf_counter()
        if cfg.relax_loops > 0:
            emap.relax(cfg.final_relax_loops, only_if_changed=False)
        spent["relaxation_s"] += time.perf_counter() - t5
        map_xy, map_theta = _final_poses(emap, trace.experience, trace.local)
        spent["total_s"] = time.perf_counter() - t_all
        spent["ms_per_step"] = 1e3 * spent["total_s"] / n
        return SlamResult(
            t=decodes.t.copy(), pc_centre=trace.pc_centre, experience=trace.experience,
            map_xy=map_xy, map_theta=map_theta,
            map_xy_online=trace.online[:, :2].copy(), map_theta_online=trace.online[:, 2].copy(),
            odometry_gain=front.odometry_gain, front_xy=np.column_stack([x, y]),
            template_xy=np.column_stack([tx, ty]),
            view_cell=trace.view_cell, vc_created=trace.created, vc_injected=trace.injected,
            loop_closure_step=trace.closure, revisit=trace.revisit,
            **emap.arrays(),
            vc_xy=np.column_stack([tx, ty])[vcells.created_step], vc_pose=vcells.pose.copy(),
            vc_step=vcells.created_step.copy(), n_reseeds=int(pc.n_reseeds), n_loop_links=int(emap.loop_links),
            timings=spent, config={**cfg.to_dict(), "view_templates": "position" if vector_match is None else "vector",
                                   **({} if vector_match is None else {"vector_match": asdict(vector_match)})},
        )
