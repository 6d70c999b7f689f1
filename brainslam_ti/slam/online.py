"""RatSLAM one decode at a time: the front end as a recursion (`OnlineFrontEnd`) and the per-step back end
(`SlamStep`, the loop body of `RatSLAM.run`).

`OnlineFrontEnd` computes what `front_end.front_end` computes over a whole stream, but from the decodes so far
and a few ring buffers (the last `match_median`, outlier-window and calibration-window steps), so its state does
not grow with the stream. The recursions are the ones the vectorised filters evaluate (`scipy.signal.lfilter`'s
y = b0 x + z, z = -a1 y; sequential cumulative sums), so both give the same numbers. The per-step gains use the
nominal step `step_s` where the vectorised front end takes the median step of the whole stream; for evenly spaced
decodes they are the same.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from ..geometry import wrap_angle
from .config import RatSLAMConfig
from .experience_map import ExperienceMap
from .front_end import CALIBRATION_LIMIT, CALIBRATION_PRIOR_M2, FusionGain, decode_sd, first_order_gain
from .posecells import make_pose_cells


@dataclass(frozen=True)
class FrontStep:
    """The front end's output for one decode: vtrans (m, calibrated), heading (rad), x, y (m), odometry gain."""

    vtrans: float
    heading: float
    x: float
    y: float
    odometry_gain: float


class OnlineFrontEnd:
    """`front_end.front_end`, one decode at a time. step_s: the decodes' nominal spacing (s)."""

    def __init__(self, cfg: RatSLAMConfig, step_s: float) -> None:
        self.cfg = cfg
        self.sd_gain = FusionGain(step_s, cfg.position_fusion_s, cfg.fusion_sd_m) if cfg.position_fusion_s > 0 and cfg.fusion_sd_m > 0 else None
        self.heading_gain = first_order_gain(step_s, cfg.heading_filter_s)
        self.fusion_gain = first_order_gain(step_s, cfg.position_fusion_s)
        self.outlier_window = 2 * int(round(cfg.outlier_window_s / (2 * step_s))) + 1
        self.calibration_window = int(round(cfg.speed_calibration_s / step_s))
        self._xs: deque = deque(maxlen=max(1, cfg.match_median))
        self._ys: deque = deque(maxlen=max(1, cfg.match_median))
        self._rel: deque = deque(maxlen=self.outlier_window)  # decoded xy minus distance travelled
        self._hist: deque = deque(maxlen=self.calibration_window + 1)  # (xy, travelled) of the last steps
        self._smooth = None  # low-passed unit heading vector (None before the first moving step)
        self._first_unit = None
        self._t = None
        self._travelled = np.zeros(2)
        self._num = self._den = 0.0
        self._fused = None
        self.steps = 0

    def _median(self, values: deque, new: float) -> float:
        values.append(new)
        return float(np.median(np.asarray(values))) if values.maxlen > 1 else new

    def step(self, t: float, x: float, y: float, speed: float, direction: float, x_sd: float | None = None,
             y_sd: float | None = None) -> FrontStep:
        """The front end's view of one more decode (t s, x y m, speed m/s, direction rad; the decoder's s.d. x_sd,
        y_sd m, or None)."""
        cfg = self.cfg
        dt = 0.0 if self._t is None else t - self._t
        self._t = t
        moving = speed >= cfg.still_speed_mps if cfg.still_speed_mps > 0 else True
        vtrans = (speed if moving else 0.0) * dt
        unit = np.array([np.cos(direction), np.sin(direction)])
        if self._first_unit is None:
            self._first_unit = unit
        if moving:
            previous = unit if self._smooth is None else self._smooth
            self._smooth = self.heading_gain * unit + -(self.heading_gain - 1.0) * previous
        h = self._first_unit if self._smooth is None else self._smooth
        heading = float(np.arctan2(h[1], h[0]))
        xy = np.array([self._median(self._xs, x), self._median(self._ys, y)])
        step_xy = vtrans * np.array([np.cos(heading), np.sin(heading)])
        self._travelled = self._travelled + step_xy
        xy = self._reject(xy)
        gain = self._calibrate(xy)
        g = self.fusion_gain if x_sd is None or self.sd_gain is None else self.sd_gain(float(decode_sd(x_sd, y_sd)))
        fused = self._fuse(xy, step_xy * gain, g)
        self.steps += 1
        return FrontStep(vtrans * gain, heading, float(fused[0]), float(fused[1]), gain)

    def _reject(self, xy: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        if self.outlier_window <= 1 or cfg.outlier_gate_m <= 0:
            return xy
        self._rel.append(xy - self._travelled)
        rel = np.asarray(self._rel)
        reference = self._travelled + np.array([np.median(rel[:, 0]), np.median(rel[:, 1])])
        return reference if np.hypot(*(xy - reference)) > cfg.outlier_gate_m else xy

    def _calibrate(self, xy: np.ndarray) -> float:
        w = self.calibration_window
        if w < 1:
            return 1.0
        self._hist.append((xy, self._travelled))
        if self.steps < w:
            return 1.0
        (xy0, tr0), (xy1, tr1) = self._hist[0], self._hist[-1]
        dxy, dodo = xy1 - xy0, tr1 - tr0
        self._num += np.sum(dxy * dodo)
        self._den += np.sum(dodo * dodo)
        gain = (CALIBRATION_PRIOR_M2 + self._num / w) / (CALIBRATION_PRIOR_M2 + self._den / w)
        return float(np.clip(gain, 1.0 / CALIBRATION_LIMIT, CALIBRATION_LIMIT))

    def _fuse(self, xy: np.ndarray, step_xy: np.ndarray, g: float) -> np.ndarray:
        if g >= 1.0 or self._fused is None:
            self._fused = xy
        else:
            u = g * xy + (1.0 - g) * step_xy
            self._fused = u + -(g - 1.0) * self._fused
        return self._fused


@dataclass(frozen=True)
class SlamStepOutput:
    """One back-end step: centre (3,) pose cells; experience id; online (x m, y m, theta rad) map pose;
    local: odometry since the current experience in its frame; view_cell, created, injected, revisit; closure:
    creation step of a re-activated view cell (-1 when it was created now)."""

    centre: np.ndarray
    experience: int
    online: tuple[float, float, float]
    local: tuple[float, float, float]
    view_cell: int
    created: bool
    injected: bool
    revisit: bool
    closure: int


class SlamStep:
    """The back end's state and its per-step update (view cells, pose cells, experience map, relaxation).

    Started from the first front-end output: the pose bump in the grid centre with its heading, the map at its
    position. vcells: a `ViewCells` or `VectorViewCells`. `spent` accumulates seconds per phase."""

    def __init__(self, cfg: RatSLAMConfig, first: FrontStep, vcells) -> None:
        self.cfg = cfg
        self.vcells = vcells
        self.pc = make_pose_cells(cfg, start=(cfg.nx // 2, cfg.ny // 2, first.heading / (2 * np.pi / cfg.ntheta)))
        self.emap = ExperienceMap(cfg, self.pc.shape, facing=self.pc.theta_rad, origin=(first.x, first.y))
        self.spent = dict.fromkeys(("view_cells_s", "pose_cells_s", "experience_map_s", "relaxation_s"), 0.0)

    def step(self, i: int, t: float, front: FrontStep, tx: float, ty: float, template: np.ndarray | None = None) -> SlamStepOutput:
        """Step i at time t (s): the view cells see (tx, ty) m, or the unit vector `template` when given."""
        cfg, pc, emap = self.cfg, self.pc, self.emap
        t0 = time.perf_counter()
        vrot = float(wrap_angle(front.heading - pc.theta_rad))
        match = self.vcells.observe_template(np.array((tx, ty)) if template is None else template, pc.centre, i, t)
        t1 = time.perf_counter()
        inject = None
        if match.energy > 0:
            inject = pc.cell_of((*match.pose[:2], pc.centre[2]) if cfg.inject_current_heading else match.pose)
        centre = pc.step(front.vtrans / cfg.cell_size_m, vrot, inject, match.energy)
        t2 = time.perf_counter()
        emap.on_odometry(front.vtrans, vrot)
        emap.update(match.cell, centre, i, t, (tx, ty), front.heading)
        emap.observe((front.x, front.y))
        t3 = time.perf_counter()
        emap.relax(cfg.relax_loops)
        t4 = time.perf_counter()
        for name, seconds in zip(self.spent, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            self.spent[name] += seconds
        return SlamStepOutput(centre=centre, experience=emap.current, online=emap.pose(), local=emap.local_offset(),
                              view_cell=match.cell, created=match.created, injected=inject is not None,
                              revisit=match.revisit, closure=-1 if match.created else match.created_step)
