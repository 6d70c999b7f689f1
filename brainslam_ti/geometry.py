"""Plane geometry shared by the stages: angles (wrapping, directions of vectors) and the least-squares rigid /
similarity fit of one point set onto another. Angles in radians, positions in metres."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * np.pi


def wrap_angle(a):
    """Angle(s) (rad) wrapped to [-pi, pi] by subtracting the nearest whole turn (rounding, not %, which is slow
    on large arrays; a float stays a float). The SLAM back end's form."""
    if isinstance(a, float):
        return a - TWO_PI * round(a / TWO_PI)
    a = np.asarray(a)
    return a - TWO_PI * np.round(a / TWO_PI)


def phase_angle(a) -> np.ndarray:
    """Angle(s) (rad) wrapped to [-pi, pi] as the argument of the unit phasor exp(i a).

    The same interval as `wrap_angle`, computed through sin and cos, so it can differ from it in the last bit;
    the decoder tables, the error models and the synthetic generator (whose sessions are pinned by hash) use
    this form.
    """
    return np.angle(np.exp(1j * a))


def angle_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| wrapped to [0, pi] (rad), elementwise."""
    return np.abs(phase_angle(np.asarray(a) - np.asarray(b)))


def direction_of(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Direction (rad, [0, 2 pi), counter-clockwise from +x) of the vector(s) (dx, dy)."""
    return np.mod(np.arctan2(dy, dx), 2 * np.pi)


@dataclass(frozen=True)
class Alignment:
    """x_aligned = scale * R @ x + t; R (2, 2) rotation, t (2,) m."""

    rotation: np.ndarray
    translation: np.ndarray
    scale: float

    def apply(self, xy: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(xy) @ self.rotation.T + self.translation


def align(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> Alignment:
    """Least-squares rotation + translation (+ scale if asked) taking src (N, 2) onto dst (N, 2) (Umeyama).

    Reflections are not allowed: a mirrored map is a wrong map.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2 or len(src) < 2:
        raise ValueError(f"align needs two (N >= 2, 2) arrays of equal shape, got {src.shape} and {dst.shape}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("align got NaN or inf positions (a diverged map or a gap in the reference)")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, sing, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    fix = np.diag([1.0, d])
    rotation = u @ fix @ vt
    var_s = np.mean(np.sum(a * a, axis=1))
    scale = float(np.sum(sing * np.diag(fix)) / var_s) if with_scale and var_s > 0 else 1.0
    translation = mu_d - scale * rotation @ mu_s
    return Alignment(rotation, translation, scale)
