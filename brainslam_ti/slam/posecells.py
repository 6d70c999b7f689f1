"""Pose cells: the 3D (x, y, theta) continuous attractor of RatSLAM, in OpenRatSLAM's semantics.

One step (`PoseCells.step`), all axes wrapping:
  1. optional view-cell injection: `energy` added to one cell;
  2. excitation E = W_E * P (exc_size^3 Gaussian, normalised);
  3. local inhibition from the excited state and global inhibition: P = max(E - W_I * E - psi, 0);
  4. normalisation to sum 1; if nothing survived, re-seed one cell at the last centre (counted);
  5. path integration: rotate every layer by vrot (fractional shift along theta), then move layer k by
     vtrans cells in its own heading k * 2 pi / ntheta (whole-cell index shift plus four-neighbour weights
     for the sub-cell remainder, so moves of more than one cell per step are exact);
  6. activity centre: arg-max cell, then a circular mean per axis over a window around it.
Rotation comes before translation so a step moves the bump along the heading decoded for that step (the
order OpenRatSLAM's experience map also uses). Two backends share these semantics: `NumpyPoseCells` (dense,
vectorised reference) and `TaichiPoseCells` (kernels that only touch the active region).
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


def _clean_trig(values: np.ndarray) -> np.ndarray:
    """Zero the rounding residue of cos/sin at multiples of pi/2 so axis-aligned layers move exactly."""
    return np.where(np.abs(values) < 1e-12, 0.0, values)


def circular_distance(a: np.ndarray, b: np.ndarray, n: int | np.ndarray) -> np.ndarray:
    """Signed shortest difference a - b on a circle of n cells, in [-n/2, n/2)."""
    return (np.asarray(a) - np.asarray(b) + 0.5 * n) % n - 0.5 * n


class PoseCells:
    """Shared set-up and interface of the pose-cell backends.

    `start`: initial bump cell (x, y, theta) in cells (rounded). Attributes after each step: `centre`
    (3,) float cells in [0, n) per axis, `n_reseeds` (how often all activity died and was re-seeded).
    """

    def __init__(self, config: RatSLAMConfig, start=(0, 0, 0)) -> None:
        self.config = config
        self.shape = (config.nx, config.ny, config.ntheta)
        self.w_exc = gaussian_kernel_1d(config.exc_size, config.exc_sigma)
        self.w_inh = gaussian_kernel_1d(config.inh_size, config.inh_sigma)
        headings = np.arange(config.ntheta) * (2.0 * np.pi / config.ntheta)
        self.layer_cos = _clean_trig(np.cos(headings))
        self.layer_sin = _clean_trig(np.sin(headings))
        # cos/sin of each cell's angle on its own axis, for the circular-mean centre
        self.axis_cos = [_clean_trig(np.cos(2.0 * np.pi * np.arange(n) / n)) for n in self.shape]
        self.axis_sin = [_clean_trig(np.sin(2.0 * np.pi * np.arange(n) / n)) for n in self.shape]
        self.centre = np.asarray(self.cell_of(start), dtype=np.float64)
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
        """Nearest cell (wrapped; halves round up) to a continuous pose-cell position (x, y, theta) in cells."""
        rounded = np.floor(np.asarray(position, dtype=np.float64) + 0.5).astype(np.int64)
        return tuple(int(v) for v in np.mod(rounded, self.shape))

    def step(self, vtrans: float, vrot: float, inject: tuple[int, int, int] | None = None,
             energy: float = 0.0) -> np.ndarray:
        """Advance one step; vtrans in cells (signed), vrot in rad (counter-clockwise). Returns the centre (3,)."""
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
        """Dense copy of the activity (nx, ny, ntheta)."""
        raise NotImplementedError

    def _circular_centre(self, projections) -> np.ndarray:
        """Centre (3,) from per-axis window sums: projections[a] = (cells (w,), weights (w,))."""
        centre = np.empty(3)
        for axis, (cells, weights) in enumerate(projections):
            n = self.shape[axis]
            s = np.dot(weights, self.axis_sin[axis][cells])
            c = np.dot(weights, self.axis_cos[axis][cells])
            centre[axis] = (np.arctan2(s, c) * n / (2.0 * np.pi)) % n
        return np.where(centre >= self.shape, 0.0, centre)  # a tiny negative angle rounds to n


class NumpyPoseCells(PoseCells):
    """Dense vectorised reference: separable wrapped convolutions over the whole grid."""

    def __init__(self, config: RatSLAMConfig, start=(0, 0, 0)) -> None:
        super().__init__(config, start)
        self.P = np.zeros(self.shape)
        self.P[self.cell_of(start)] = 1.0
        nx, ny, _ = self.shape
        self._x = np.arange(nx)[:, None, None]
        self._y = np.arange(ny)[None, :, None]
        self._k = np.arange(self.shape[2])[None, None, :]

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
            P[self.cell_of(self.centre)] = 1.0
            self.n_reseeds += 1
        P = self._rotate(P, vrot_cells)
        P = self._translate(P, vtrans)
        self.P = P
        return self._centre(P)

    @staticmethod
    def _rotate(P, shift):
        whole = int(np.floor(shift))
        frac = shift - whole
        rotated = (1.0 - frac) * np.roll(P, whole, axis=2)
        if frac > 0:
            rotated += frac * np.roll(P, whole + 1, axis=2)
        return rotated

    def _translate(self, P, vtrans):
        nx, ny, _ = self.shape
        dx = vtrans * self.layer_cos
        dy = vtrans * self.layer_sin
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
    the cost does not grow with the grid. `n_active` and `box` describe the last step.
    """

    def __init__(self, config: RatSLAMConfig, start=(0, 0, 0)) -> None:
        super().__init__(config, start)
        from . import _taichi

        self._ti = _taichi
        self._S = _taichi.allocate(
            self.shape, self.w_exc, self.w_inh, config.centre_window, self.layer_cos, self.layer_sin,
            self.axis_cos, self.axis_sin, config.global_inhibition, self.cell_of(start))
        par = int(self._S[_taichi.H_FPAR])
        self._state = int(self._S[_taichi.H_ISTATE])
        self._box = int(self._S[_taichi.H_IBOX])
        self._vtrans, self._vrot, self._energy = par + _taichi.P_VTRANS, par + _taichi.P_VROT, par + _taichi.P_ENERGY
        self._centre = slice(par + _taichi.P_CX, par + _taichi.P_CT + 1)
        self._inject = self._state + _taichi.S_INJECT
        self._cell = slice(self._state + _taichi.S_IX, self._state + _taichi.S_IT + 1)
        self._n = int(np.prod(self.shape))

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
        self._ti.posecell_step(S)
        self.n_reseeds = int(S[self._state + self._ti.S_RESEEDS])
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
