"""The decode stream handed from a decoder (CNN, oracle, perturbation) to the SLAM back end."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Decodes:
    """One decode per SLAM step, all arrays of shape (N,).

    t: window-end time (s); x, y: decoded position (m); speed: decoded speed (m/s);
    direction: decoded travel direction (rad, 0 = +x, counter-clockwise).
    ref_*: the reference (ground truth or projected tracking) at the same times, or None.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    speed: np.ndarray
    direction: np.ndarray
    ref_x: np.ndarray | None = None
    ref_y: np.ndarray | None = None
    ref_speed: np.ndarray | None = None
    ref_direction: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.t)
        for name in ("x", "y", "speed", "direction", "ref_x", "ref_y", "ref_speed", "ref_direction"):
            value = getattr(self, name)
            if value is None:
                continue
            value = np.asarray(value, dtype=np.float64)
            if value.shape != (n,):
                raise ValueError(f"Decodes.{name} has shape {value.shape}, expected ({n},) like Decodes.t")
            setattr(self, name, value)
        self.t = np.asarray(self.t, dtype=np.float64)
        for name in ("t", "x", "y", "speed", "direction"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"Decodes.{name} contains NaN or inf")
        if n > 1 and np.any(np.diff(self.t) <= 0):
            raise ValueError("Decodes.t must be strictly increasing")

    def __len__(self) -> int:
        return len(self.t)

    @property
    def has_reference(self) -> bool:
        return self.ref_x is not None and self.ref_y is not None

    def slice(self, start: int, stop: int) -> "Decodes":
        """The steps [start, stop) as a new Decodes."""
        sl = slice(start, stop)
        return Decodes(**{k: (None if v is None else v[sl]) for k, v in self.__dict__.items()})
