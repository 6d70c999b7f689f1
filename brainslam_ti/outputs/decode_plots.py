"""Decoder figures (paper Figure 2): decoded-direction histograms per true direction, decoded vs true position."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..runtime.atomic import atomic_path  # noqa: E402
from ..decoders.decodes import Decodes  # noqa: E402
from ..recording.maze import DIRECTION_NAMES, Maze  # noqa: E402
from ..decoders.table import moving_classes  # noqa: E402


def _save(fig: plt.Figure, path: str | Path) -> Path:
    try:
        with atomic_path(path, suffix=".tmp.png") as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)
    return Path(path)


def direction_histograms(decodes: Decodes, path: str | Path, true_class: np.ndarray | None = None, min_speed: float = 0.05, bins: int = 36) -> Path:
    """Polar histograms of decoded direction, one per true direction class (north, east, south, west).

    true_class: (N,) int class per decode (0 E, 1 N, 2 W, 3 S, -1 none); default from the reference direction
    of moving steps.
    """
    if true_class is None:
        if decodes.ref_direction is None or decodes.ref_speed is None:
            raise ValueError("direction histograms need the true direction (ref_direction) or true_class")
        moving = np.nan_to_num(decodes.ref_speed) >= min_speed
        true_class = moving_classes(decodes.ref_direction, moving)
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.6), subplot_kw={"projection": "polar"})
    edges = np.linspace(0, 2 * np.pi, bins + 1)
    for ax, k in zip(axes, (1, 0, 3, 2)):  # north, east, south, west
        sel = true_class == k
        counts, _ = np.histogram(np.mod(decodes.direction[sel], 2 * np.pi), edges)
        ax.bar(edges[:-1], counts, width=edges[1] - edges[0], align="edge", color="tab:blue", alpha=0.8)
        ax.plot([k * np.pi / 2] * 2, [0, max(counts.max(), 1)], color="tab:red", lw=2)
        ax.set_title(f"true {DIRECTION_NAMES[k]} (n={int(sel.sum())})", fontsize=10)
        ax.set_yticklabels([])
    fig.suptitle("decoded travel direction per true direction (red: true)")
    fig.tight_layout()
    return _save(fig, path)


def position_plot(decodes: Decodes, path: str | Path, maze: Maze | None = None) -> Path:
    """Decoded vs true position: the maze with both tracks, and x(t), y(t) over the segment."""
    if decodes.ref_x is None or decodes.ref_y is None:
        raise ValueError("the position plot needs the true position (ref_x, ref_y)")
    fig = plt.figure(figsize=(12, 5))
    ax = fig.add_subplot(1, 2, 1)
    if maze is not None:
        for i, j in maze.edges:
            ax.plot(*maze.nodes[[i, j]].T, color="0.85", lw=8, solid_capstyle="round", zorder=0)
    ax.plot(decodes.ref_x, decodes.ref_y, color="k", lw=1, label="true")
    ax.scatter(decodes.x, decodes.y, s=3, c=decodes.t, cmap="viridis", label="decoded (colour: time)")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize=8)
    for row, (name, dec, ref) in enumerate((("x", decodes.x, decodes.ref_x), ("y", decodes.y, decodes.ref_y))):
        a = fig.add_subplot(2, 2, 2 + 2 * row)
        a.plot(decodes.t, ref, color="k", lw=1, label="true")
        a.plot(decodes.t, dec, color="tab:blue", lw=0.8, alpha=0.8, label="decoded")
        a.set_ylabel(f"{name} (m)")
        if row == 1:
            a.set_xlabel("time (s)")
        else:
            a.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)
