"""Ridge regression with the penalty of each output chosen on held-out rows: the one linear fit behind the
ridge baseline of the decoder table and the cortical odometry model."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RidgeFit:
    """y = ((x - mean) / sd) @ weights + offset; mean, sd (P,), weights (P, K), offset (K,); alphas (K,): the
    penalty chosen for each output (times the number of rows)."""

    mean: np.ndarray
    sd: np.ndarray
    weights: np.ndarray
    offset: np.ndarray
    alphas: np.ndarray

    def predict(self, x: np.ndarray) -> np.ndarray:
        """(N, K) outputs of (N, P) inputs."""
        return ((x - self.mean) / self.sd) @ self.weights + self.offset


def ridge_solutions(x: np.ndarray, y: np.ndarray, alphas: np.ndarray) -> np.ndarray:
    """Ridge weights of centred y (N, K) on x (N, P) for every alpha (scaled by N): (len(alphas), P, K)."""
    evals, evecs = np.linalg.eigh(x.T @ x)
    xty = evecs.T @ (x.T @ y)
    return np.stack([evecs @ (xty / (evals + a * len(x))[:, None]) for a in alphas])


def fit_ridge(x: np.ndarray, y: np.ndarray, fit: np.ndarray | slice, val: np.ndarray | slice, alphas: np.ndarray) -> RidgeFit:
    """Standardise x (N, P) over all rows, choose each output's penalty among `alphas` by the squared error on
    rows `val` of a fit on rows `fit` (index arrays, masks or slices), then refit every output on all rows."""
    mean, sd = x.mean(axis=0), x.std(axis=0) + 1e-9
    x = (x - mean) / sd
    y_fit_mean = y[fit].mean(axis=0)
    w = ridge_solutions(x[fit], y[fit] - y_fit_mean, alphas)
    val_err = ((x[val] @ w + y_fit_mean - y[val]) ** 2).mean(axis=1)  # (alphas, K)
    best = np.argmin(val_err, axis=0)
    offset = y.mean(axis=0)
    weights = ridge_solutions(x, y - offset, alphas)[best, :, np.arange(y.shape[1])].T  # (P, K)
    return RidgeFit(mean, sd, weights, offset, np.asarray(alphas)[best])
