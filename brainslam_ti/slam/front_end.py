"""The decode front end: what the view cells, the pose cells and the map see, computed from the decode
stream in one vectorised pass (causal: step i uses decodes up to i only), the way OpenRatSLAM keeps visual
odometry apart from the pose cells.

Stages (dt = t[i] - t[i-1], 0 for the first step):
  still         decoded speed < `still_speed_mps`: no translation, heading held;
  heading       the decoded direction low-passed (`filter_heading`, time constant `heading_filter_s`);
  position      the decoded position (median of the last `match_median` decodes), stray decodes replaced
                (`reject_outliers`, `outlier_gate_m`);
  calibration   the speed scaled by the causal gain that best maps odometry onto decoded displacement
                (`calibrate_odometry`, windows of `speed_calibration_s`);
  fusion        the position fused with the calibrated odometry (`fuse_positions`, time constant
                `position_fusion_s`, per step scaled by the decoder's own s.d. where the stream has one,
                `fusion_gains`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.signal import lfilter

from ..decoders.decodes import Decodes
from .config import RatSLAMConfig


def causal_median(values: np.ndarray, window: int) -> np.ndarray:
    """(N,) median of each value and the window - 1 before it (the first ones use what exists)."""
    if window <= 1:
        return values
    padded = np.concatenate([np.full(window - 1, np.nan), values])
    return np.nanmedian(sliding_window_view(padded, window), axis=1)


def first_order_gain(step_s: float, time_constant_s: float) -> float:
    """Per-step gain 1 - exp(-step_s / time_constant_s) of a first-order filter (1, no filtering, for a time
    constant of 0)."""
    return 1.0 if time_constant_s <= 0 else float(-np.expm1(-step_s / time_constant_s))


def step_gain(t: np.ndarray, time_constant_s: float) -> float:
    """`first_order_gain` at the median step (s) of the (evenly spaced) decodes t; 1 for a single decode."""
    return 1.0 if len(t) < 2 else first_order_gain(float(np.median(np.diff(t))), time_constant_s)


def _exponential(values: np.ndarray, gain: float, initial) -> np.ndarray:
    """y[i] = y[i-1] + gain * (values[i] - y[i-1]) along axis 0, starting from y[-1] = initial."""
    zi = (1.0 - gain) * np.asarray(initial, dtype=np.float64)[None]
    return lfilter([gain], [1.0, gain - 1.0], values, axis=0, zi=zi)[0]


def filter_heading(direction: np.ndarray, moving: np.ndarray, gain: float) -> np.ndarray:
    """(N,) heading (rad, [-pi, pi]): the unit vector of `direction` (N,) rad low-passed with a per-step gain,
    advanced on moving steps only and held on the others (before the first moving step: direction[0])."""
    unit = np.column_stack([np.cos(direction), np.sin(direction)])
    moving = np.asarray(moving, dtype=bool)
    if not moving.any():
        return np.full(len(direction), np.arctan2(unit[0, 1], unit[0, 0]))
    smooth = _exponential(unit[moving], gain, unit[moving][0])
    latest = np.cumsum(moving) - 1  # index into smooth of the last moving step so far (-1: none yet)
    heading = np.arctan2(smooth[latest, 1], smooth[latest, 0])
    heading[latest < 0] = np.arctan2(unit[0, 1], unit[0, 0])
    return heading


def reject_outliers(xy: np.ndarray, step_xy: np.ndarray, window: int, gate_m: float) -> np.ndarray:
    """(N, 2) decoded positions xy (N, 2) m with each one further than gate_m (m) from the odometry-compensated
    causal median of the last `window` decodes replaced by that median. The median is taken over the decodes
    moved forward by the odometry steps step_xy (N, 2) m since them, so it does not lag a running rat; it
    ignores fewer than window / 2 stray decodes. A window of 1 or a gate of 0 returns xy."""
    xy = np.asarray(xy, dtype=np.float64)
    if window <= 1 or gate_m <= 0 or len(xy) < 2:
        return xy.copy()
    travelled = np.cumsum(step_xy, axis=0)
    reference = travelled + np.column_stack([causal_median(v, window) for v in (xy - travelled).T])
    far = np.hypot(*(xy - reference).T) > gate_m
    return np.where(far[:, None], reference, xy)


#: Prior of the odometry-gain calibration: a gain of 1 counts as this much summed squared odometry (m^2),
#: about three 2 s windows of running.
CALIBRATION_PRIOR_M2 = 1.0
#: The calibrated gain is kept within [1 / this, this]: a decoder whose speed is off by more is broken.
CALIBRATION_LIMIT = 2.0


def calibrate_odometry(xy: np.ndarray, step_xy: np.ndarray, window: int) -> np.ndarray:
    """(N,) causal odometry gain: the least-squares factor k with dxy = k * dodo over every window of
    `window` steps ending so far (dxy: decoded displacement (N, 2) m over the window, dodo: the summed
    odometry steps step_xy (N, 2) m over it), each window weighted 1 / window so overlapping windows count
    once, with the prior CALIBRATION_PRIOR_M2 at k = 1, clipped to [1 / CALIBRATION_LIMIT, CALIBRATION_LIMIT].

    Decode noise projects onto the odometry with zero mean, so a speed decoder's gain error (or the
    shortening that heading noise causes) is measured against the unbiased decoded positions."""
    n = len(xy)
    gain = np.ones(n)
    if window < 1 or n <= window:
        return gain
    travelled = np.cumsum(step_xy, axis=0)
    dxy = xy[window:] - xy[:-window]
    dodo = travelled[window:] - travelled[:-window]
    num = np.cumsum(np.sum(dxy * dodo, axis=1)) / window
    den = np.cumsum(np.sum(dodo * dodo, axis=1)) / window
    gain[window:] = (CALIBRATION_PRIOR_M2 + num) / (CALIBRATION_PRIOR_M2 + den)
    return np.clip(gain, 1.0 / CALIBRATION_LIMIT, CALIBRATION_LIMIT)


class FusionGain:
    """The position fusion's gain where decodes come with the decoder's s.d.: a Kalman filter of the position
    per axis, its process noise per step q chosen so that at a constant decode s.d. of fusion_sd_m its
    steady-state gain is the complementary filter's 1 - exp(-step_s / time_constant_s) (k): q = k^2 r0 / (1 - k),
    r0 = fusion_sd_m^2. Each decode of s.d. sd then has gain p / (p + sd^2), p = the estimate's variance
    predicted by the odometry (grows by q per step, shrinks with each decode); the first decode is taken as it
    is (variance sd^2). A confident decode pulls the estimate more, an uncertain one less, and after a run of
    uncertain decodes the next confident one pulls it most."""

    def __init__(self, step_s: float, time_constant_s: float, fusion_sd_m: float) -> None:
        k = first_order_gain(step_s, time_constant_s)
        self.q = k * k * fusion_sd_m**2 / (1.0 - k)
        self.p = None

    def __call__(self, sd_m: float) -> float:
        """The gain (0, 1] of the next decode of s.d. sd_m (m)."""
        r = sd_m * sd_m
        if self.p is None:
            self.p = r
            return 1.0
        predicted = self.p + self.q
        gain = predicted / (predicted + r)
        self.p = (1.0 - gain) * predicted
        return gain


def fusion_gains(step_s: float, time_constant_s: float, sd_m=None, fusion_sd_m: float = 0.0):
    """The position fusion's gain: 1 - exp(-step_s / time_constant_s) for every step (1 for a time constant of
    0), or with the decoder's s.d.s sd_m (N,) m and fusion_sd_m > 0 one per step (N,) (`FusionGain`)."""
    if time_constant_s <= 0 or sd_m is None or fusion_sd_m <= 0:
        return first_order_gain(step_s, time_constant_s)
    gain = FusionGain(step_s, time_constant_s, fusion_sd_m)
    return np.array([gain(float(s)) for s in sd_m])


def decode_sd(x_sd, y_sd):
    """The root mean square over the axes of a decoder's per-axis s.d.s (m; scalars or (N,) arrays)."""
    return np.sqrt(0.5 * (np.asarray(x_sd, dtype=np.float64) ** 2 + np.asarray(y_sd, dtype=np.float64) ** 2))


def fuse_positions(xy: np.ndarray, step_xy: np.ndarray, gain) -> np.ndarray:
    """(N, 2) complementary filter of decoded positions xy (N, 2) m with odometry steps step_xy (N, 2) m (the
    displacement into each step): p[i] = p[i-1] + step_xy[i] + gain * (xy[i] - p[i-1] - step_xy[i]),
    p[0] = xy[0]; gain a scalar or one per step (N,). A gain of 1 returns the decodes."""
    xy = np.asarray(xy, dtype=np.float64)
    if np.ndim(gain):
        fused = xy.copy()
        for i in range(1, len(xy)):
            u = gain[i] * xy[i] + (1.0 - gain[i]) * step_xy[i]
            fused[i] = u + -(gain[i] - 1.0) * fused[i - 1]
        return fused
    if gain >= 1.0 or len(xy) < 2:
        return xy.copy()
    # p[i] = (1 - gain) p[i-1] + u[i], u = gain * xy + (1 - gain) * step_xy: a first-order recursive filter
    u = gain * xy[1:] + (1.0 - gain) * step_xy[1:]
    rest = lfilter([1.0], [1.0, gain - 1.0], u, axis=0, zi=(1.0 - gain) * xy[:1])[0]
    return np.concatenate([xy[:1], rest])


@dataclass
class FrontEnd:
    """What the back end sees per step (N,): vtrans (m), heading (rad), x, y (m), and the odometry gain
    that vtrans includes."""

    vtrans: np.ndarray
    heading: np.ndarray
    x: np.ndarray
    y: np.ndarray
    odometry_gain: np.ndarray


def front_end(decodes: Decodes, cfg: RatSLAMConfig) -> FrontEnd:
    """Still detection, heading filter, outlier rejection, odometry calibration and position fusion (see the
    module docstring)."""
    dt = np.diff(decodes.t, prepend=decodes.t[0])
    moving = decodes.speed >= cfg.still_speed_mps if cfg.still_speed_mps > 0 else np.ones(len(decodes), dtype=bool)
    vtrans = np.where(moving, decodes.speed, 0.0) * dt
    heading = filter_heading(decodes.direction, moving, step_gain(decodes.t, cfg.heading_filter_s))
    xy = np.column_stack([causal_median(decodes.x, cfg.match_median), causal_median(decodes.y, cfg.match_median)])
    steps = vtrans[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
    step_s = float(np.median(dt[1:])) if len(dt) > 1 else 1.0
    xy = reject_outliers(xy, steps, 2 * int(round(cfg.outlier_window_s / (2 * step_s))) + 1, cfg.outlier_gate_m)
    gain = calibrate_odometry(xy, steps, int(round(cfg.speed_calibration_s / step_s)))
    sd = decode_sd(decodes.x_sd, decodes.y_sd) if decodes.has_sd else None
    fused = fuse_positions(xy, steps * gain[:, None], fusion_gains(step_s, cfg.position_fusion_s, sd, cfg.fusion_sd_m))
    return FrontEnd(vtrans * gain, heading, fused[:, 0], fused[:, 1], gain)
