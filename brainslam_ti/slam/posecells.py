"""Pose cells: the 3D (x, y, theta) continuous attractor of RatSLAM, in OpenRatSLAM's semantics.

One step (`PoseCells.step`), all axes wrapping:
  1. optional view-cell injection: `energy` added to one cell;
  2. excitation E = W_E * P (exc_size^3 Gaussian, normalised);
  3. local inhibition from the excited state and global inhibition: P = max(E - W_I * E - psi, 0);
  4. normalisation to sum 1; if nothing survived, re-seed one cell at the last centre (counted);
  5. path integration: rotate every layer by vrot, then move each layer by vtrans cells along its own
     heading (the layer's theta);
  6. activity centre: arg-max cell, then a circular mean per axis over a window around it.
Rotation comes before translation so a step moves the bump along the heading decoded for that step (the
order OpenRatSLAM's experience map also uses). Two backends share these semantics: `NumpyPoseCells` (dense,
vectorised reference) and `TaichiPoseCells` (kernels that only touch the active region).

Sub-cell motion: a moving grid frame. OpenRatSLAM shifts every layer by its fractional move with
four-neighbour weights (and theta by floor / ceil weights), which makes the bump a mixture of itself and a
one-cell-shifted copy; the next excite / inhibit / clamp re-sharpens that mixture towards its mode, so part
of every sub-cell move is lost: at 0.05-0.25 cell/step the bump covered only 84-94 % of the odometry, and
turns at 0.05-0.25 theta cell/step 86-95 % of theirs. Here the grid lives in a frame that moves
continuously: grid cell i on axis a stands for the continuous pose-cell coordinate i + offset[a], with
offset in [-0.5, 0.5) per axis.
  - Rotation is a pure frame shift: every layer turns by the same vrot and the dynamics are invariant to a
    shift along theta, so offset[2] takes vrot and the grid content is rolled by whole cells only when
    the offset crosses half a cell. Grid layer k then heads (k + offset[2]) * 2 pi / ntheta.
  - Translation splits each layer's move vtrans * (cos, sin)(heading_k) into a common move along the
    bump's heading (the last centre's theta after this step's rotation), which goes into offset[0:2] the
    same way (whole-cell rolls when it crosses half a cell; a shift in x, y is a symmetry of the dynamics
    too), and the layer's residual (its own move minus the common one), applied with OpenRatSLAM's
    four-neighbour weights. Every layer still moves by exactly its own odometry in total, so a second bump
    with another heading still goes its own way (its larger residual blurred as in OpenRatSLAM); within
    the leading bump the residuals are small and symmetric about its heading, so the re-sharpening no
    longer eats the move.
  - The reported centre is the circular-mean centre of the grid plus the offset; `cell_of` maps a
    continuous pose to the grid cell that stands nearest to it, so injections land where asked (to the
    nearest cell, as in OpenRatSLAM); the re-seed cell is the grid centre rounded.
Measured over 12 and 60 cells: the centre moves n * v within 1 % at 0.05-1.7 cell/step on axis and
diagonal layers (what is left, a constant ~0.04 cell at 0.05 cell/step and ~0.9 % of the distance at 1
cell/step, is the bump's side layers, heading up to 30 deg off, holding it back), and rotation is exact.
Zero odometry moves nothing, and the excite / inhibit / normalise phases are untouched: the frame only
relabels cells.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import correlate1d

from .config import RatSLAMConfig


def gaussian_kernel_1d(size: int, sigma: float) -> np.ndarray:
    """(size,) Gaussian weights normalised to sum 1; the outer product of three is the 3D kernel."""
    offsets = np.arange(size) - size // 2
    weights = np.exp(-(offsets**2) / (2.0 * sigma**2))
    return weights / weights.sum()


# |cos|, |sin| and per-layer residual moves below this (cells) are rounding residue and count as 0, so that
# axis-aligned headings and the leading layer move by exact whole cells (the Taichi kernel uses the same)
SNAP = 1e-12


def _snap(values: np.ndarray) -> np.ndarray:
    return np.where(np.abs(values) < SNAP, 0.0, values)


def wrap_cells(values: np.ndarray, shape) -> np.ndarray:
    """Continuous cell coordinates (3,) wrapped into [0, n) per axis (a tiny negative value would round to n)."""
    wrapped = np.mod(values, shape)
    return np.where(wrapped >= shape, 0.0, wrapped)


def circular_distance(a: np.ndarray, b: np.ndarray, n: int | np.ndarray) -> np.ndarray:
    """Signed shortest difference a - b on a circle of n cells, in [-n/2, n/2)."""
    return (np.asarray(a) - np.asarray(b) + 0.5 * n) % n - 0.5 * n


class PoseCells:
    """Shared set-up and interface of the pose-cell backends.

    `start`: initial pose (x, y, theta) in cells, continuous (the bump's cell is the nearest one and the
    frame offset holds the rest, so the centre starts exactly there). Attributes after each step: `centre`
    (3,) float cells in [0, n) per axis, `offset` (3,) the grid frame's sub-cell offset in [-0.5, 0.5)
    (see the module doc), `n_reseeds` (how often all activity died and was re-seeded).
    """

    def __init__(self, config: RatSLAMConfig, start=(0, 0, 0)) -> None:
        self.config = config
        self.shape = (config.nx, config.ny, config.ntheta)
        self.w_exc = gaussian_kernel_1d(config.exc_size, config.exc_sigma)
        self.w_inh = gaussian_kernel_1d(config.inh_size, config.inh_sigma)
        # cos/sin of each cell's angle on its own axis, for the circular-mean centre
        self.axis_cos = [_snap(np.cos(2.0 * np.pi * np.arange(n) / n)) for n in self.shape]
        self.axis_sin = [_snap(np.sin(2.0 * np.pi * np.arange(n) / n)) for n in self.shape]
        start = np.asarray(start, dtype=np.float64)
        if start.shape != (3,) or not np.all(np.isfinite(start)):
            raise ValueError(f"pose-cell start must be 3 finite numbers (x, y, theta cells), got {start}")
        nearest = np.floor(start + 0.5)
        self.offset = start - nearest
        self.start_cell = tuple(int(v) for v in np.mod(nearest.astype(np.int64), self.shape))
        self.centre = wrap_cells(start, self.shape)
        self.n_reseeds = 0

    @property
    def dtheta(self) -> float:
        """Angular size of one theta cell (rad)."""
        return 2.0 * np.pi / self.config.ntheta

    @property
    def theta_rad(self) -> float:
        """Heading of the current centre (rad, in [0, 2 pi))."""
        return float(self.centre[2] * self.dtheta)

    def cell_of(self, position) -> tuple[int, int, int]:
        """Grid cell standing nearest to a continuous pose-cell position (x, y, theta) in cells (wrapped;
        halves round up): the cell to inject at for that pose."""
        rounded = np.floor(np.asarray(position, dtype=np.float64) - self.offset + 0.5).astype(np.int64)
        return tuple(int(v) for v in np.mod(rounded, self.shape))

    def step(self, vtrans: float, vrot: float, inject: tuple[int, int, int] | None = None,
             energy: float = 0.0) -> np.ndarray:
        """Advance one step; vtrans in cells (signed), vrot in rad (counter-clockwise), `inject` a grid cell
        from `cell_of`. Returns the centre (3,)."""
        vtrans, vrot, energy = float(vtrans), float(vrot), float(energy)
        if not (math.isfinite(vtrans) and math.isfinite(vrot) and math.isfinite(energy)):
            raise ValueError(f"non-finite pose-cell input: vtrans={vtrans}, vrot={vrot}, energy={energy}")
        if inject is not None and energy > 0:
            nx, ny, nt = self.shape
            inject = (int(inject[0]) % nx, int(inject[1]) % ny, int(inject[2]) % nt)
        else:
            inject = None
        self.centre = self._step(vtrans, vrot / self.dtheta, inject, energy)
        return self.centre

    def _step(self, vtrans: float, vrot_cells: float, inject, energy: float) -> np.ndarray:
        raise NotImplementedError

    def activity(self) -> np.ndarray:
        """Dense copy of the activity (nx, ny, ntheta) on the grid (cell i stands for i + offset)."""
        raise NotImplementedError

    def _circular_centre(self, projections) -> np.ndarray:
        """Grid centre (3,) from per-axis window sums: projections[a] = (cells (w,), weights (w,))."""
        centre = np.empty(3)
        for axis, (cells, weights) in enumerate(projections):
            n = self.shape[axis]
            s = np.dot(weights, self.axis_sin[axis][cells])
            c = np.dot(weights, self.axis_cos[axis][cells])
            centre[axis] = np.arctan2(s, c) * n / (2.0 * np.pi)
        return centre


class NumpyPoseCells(PoseCells):
    """Dense vectorised reference: separable wrapped convolutions over the whole grid."""

    def __init__(self, config: RatSLAMConfig, start=(0, 0, 0)) -> None:
        super().__init__(config, start)
        self.P = np.zeros(self.shape)
        self.P[self.start_cell] = 1.0
        self._seed = self.start_cell
        nx, ny, nt = self.shape
        self._x = np.arange(nx)[:, None, None]
        self._y = np.arange(ny)[None, :, None]
        self._k = np.arange(nt)[None, None, :]

    def activity(self) -> np.ndarray:
        return self.P.copy()

    def _step(self, vtrans, vrot_cells, inject, energy):
        P = self.P
        if inject is not None:
            P[inject] += energy
        E = P
        for axis in range(3):
            E = correlate1d(E, self.w_exc, axis=axis, mode="wrap")
        inh = E
        for axis in range(3):
            inh = correlate1d(inh, self.w_inh, axis=axis, mode="wrap")
        P = np.maximum(E - inh - self.config.global_inhibition, 0.0)
        total = P.sum()
        if total > 0:
            P /= total
        else:
            P[self._seed] = 1.0
            self.n_reseeds += 1
        roll_theta, dx, dy = self._plan_motion(vtrans, vrot_cells)
        P = self._translate(np.roll(P, roll_theta, axis=2), dx, dy)
        self.P = P
        grid = self._centre(P)
        self._seed = tuple(int(v) for v in np.mod(np.floor(grid + 0.5).astype(np.int64), self.shape))
        return wrap_cells(grid + self.offset, self.shape)

    def _plan_motion(self, vtrans, vrot_cells):
        """Advance the frame offset; return the whole-cell theta roll and per-layer grid moves dx, dy (nt,)."""
        offset = self.offset
        turned = offset[2] + vrot_cells
        roll_theta = math.floor(turned + 0.5)
        offset[2] = turned - roll_theta
        heading = (self.centre[2] + vrot_cells) * self.dtheta
        common = vtrans * _snap(np.array([math.cos(heading), math.sin(heading)]))
        moved = offset[:2] + common
        whole = np.floor(moved + 0.5)
        offset[:2] = moved - whole
        layer = (np.arange(self.shape[2]) + offset[2]) * self.dtheta
        dx = whole[0] + _snap(vtrans * _snap(np.cos(layer)) - common[0])
        dy = whole[1] + _snap(vtrans * _snap(np.sin(layer)) - common[1])
        return roll_theta, dx, dy

    def _translate(self, P, dx, dy):
        """Move layer k by (dx[k], dy[k]) cells: whole-cell index shift plus four-neighbour weights."""
        nx, ny, _ = self.shape
        ix = np.floor(dx)
        iy = np.floor(dy)
        fx = (dx - ix)[None, None, :]
        fy = (dy - iy)[None, None, :]
        # source of a destination cell for the (a, b) neighbour is (x - ix - a, y - iy - b)
        src_x = [(self._x - ix.astype(np.int64)[None, None, :] - a) % nx for a in (0, 1)]
        src_y = [(self._y - iy.astype(np.int64)[None, None, :] - b) % ny for b in (0, 1)]
        wx = (1.0 - fx, fx)
        wy = (1.0 - fy, fy)
        out = np.zeros_like(P)
        for a in (0, 1):
            for b in (0, 1):
                out += wx[a] * wy[b] * P[src_x[a], src_y[b], self._k]
        return out

    def _centre(self, P):
        peak = np.unravel_index(np.argmax(P), self.shape)
        h = self.config.centre_window
        cells = [(peak[a] + np.arange(-h, h + 1)) % self.shape[a] for a in range(3)]
        window = P[np.ix_(*cells)]
        sums = (window.sum(axis=(1, 2)), window.sum(axis=(0, 2)), window.sum(axis=(0, 1)))
        return self._circular_centre(list(zip(cells, sums)))


class TaichiPoseCells(PoseCells):
    """Active-region Taichi kernels (`_taichi.posecell_step`): the step costs what the bump costs.

    Only the smallest wrapped box holding the non-zero cells, grown by the kernel radius, is touched, so
    the cost does not grow with the grid. `n_active` and `box` describe the last step. Per step Python
    only writes the inputs into the state array, launches (`_taichi.launcher`) and reads the outputs.
    """

    def __init__(self, config: RatSLAMConfig, start=(0, 0, 0)) -> None:
        super().__init__(config, start)
        from . import _taichi

        self._ti = _taichi
        self._S = S = _taichi.allocate(
            self.shape, self.w_exc, self.w_inh, config.centre_window, self.axis_cos, self.axis_sin,
            config.global_inhibition, self.start_cell, self.offset, self.centre)
        self._launch = _taichi.launcher(S)
        par = int(S[_taichi.H_FPAR])
        self._state = int(S[_taichi.H_ISTATE])
        self._box = int(S[_taichi.H_IBOX])
        self._vtrans, self._vrot, self._energy = par + _taichi.P_VTRANS, par + _taichi.P_VROT, par + _taichi.P_ENERGY
        self._centre = slice(par + _taichi.P_CX, par + _taichi.P_CT + 1)
        self._offset = slice(par + _taichi.P_OX, par + _taichi.P_OT + 1)
        self._inject = self._state + _taichi.S_INJECT
        self._cell = slice(self._state + _taichi.S_IX, self._state + _taichi.S_IT + 1)
        self._reseeds = self._state + _taichi.S_RESEEDS
        self._n = int(np.prod(self.shape))
        self.offset = S[self._offset]  # a view: the kernel advances it

    def _step(self, vtrans, vrot_cells, inject, energy):
        S = self._S
        S[self._vtrans] = vtrans
        S[self._vrot] = vrot_cells
        if inject is None:
            S[self._inject] = 0
        else:
            S[self._inject] = 1
            S[self._cell] = inject
            S[self._energy] = energy
        self._launch()
        self.n_reseeds = int(S[self._reseeds])
        return S[self._centre].copy()

    @property
    def n_active(self) -> int:
        """Number of non-zero cells after the last step."""
        return int(self._S[self._state + self._ti.S_ACTIVE])

    @property
    def box(self) -> np.ndarray:
        """Active box after the last step: (3, 2) start cell and width per axis."""
        return self._S[self._box:self._box + 6].reshape(3, 2).astype(np.int64)

    def activity(self) -> np.ndarray:
        p0 = self._ti.P0
        return self._S[p0:p0 + self._n].reshape(self.shape).copy()


def make_pose_cells(config: RatSLAMConfig, start=(0, 0, 0)) -> PoseCells:
    """The backend named by `config.backend`."""
    if config.backend == "numpy":
        return NumpyPoseCells(config, start)
    return TaichiPoseCells(config, start)
