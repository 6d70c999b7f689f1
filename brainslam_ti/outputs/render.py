"""Pictures of a SLAM run: the experience map rasterised with OpenCV, and a matplotlib report figure."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..runtime.atomic import atomic_path
from ..recording.maze import Maze

# BGR colours
_SKELETON = (200, 200, 200)
_PATH = (230, 160, 60)
_LINK = (40, 40, 40)
_NODE = (30, 30, 200)
_TEXT = (0, 0, 0)
#: The best baseline's path (map.png draws it beside the SLAM's where it scores better).
BASELINE_COLOUR = (40, 170, 40)
#: Height (px) of one legend row, and the length (px) of its colour swatch.
_LEGEND_ROW_PX, _SWATCH_PX = 22, 30


@dataclass(frozen=True)
class RenderConfig:
    """px_per_m: raster resolution (pixels per metre); margin_m: blank border (m); node_radius_px, line widths;
    y_down: draw +y down the picture, for positions in camera axes (a session's `y_down` attribute; default +y up)."""

    px_per_m: float = 400.0
    margin_m: float = 0.15
    node_radius_px: int = 3
    link_px: int = 1
    path_px: int = 1
    skeleton_px: int = 14
    y_down: bool = False


def _write_png(path: Path, image: np.ndarray) -> None:
    """Encode first, then write atomically (never a half PNG)."""
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode {path}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())


def render_map(
    path: str | Path,
    node_xy: np.ndarray,
    link_src: np.ndarray,
    link_dst: np.ndarray,
    path_xy: np.ndarray | None = None,
    maze: Maze | None = None,
    title: str = "",
    cfg: RenderConfig = RenderConfig(),
    legend: str = "",
    baseline: tuple[np.ndarray, str] | None = None,
) -> np.ndarray:
    """Rasterise an experience map (node_xy (K, 2) m, links as index arrays (L,)) to a PNG and return the image.

    path_xy (N, 2) m: the estimated path drawn under the map; maze: the true skeleton drawn beneath (pass
    coordinates already in the map's frame, i.e. after alignment). +y points up in the picture. legend: a legend
    row for the path (its colour and this text); baseline: ((N, 2) m, text), another trajectory drawn under the
    path in BASELINE_COLOUR with its own legend row. The legend rows sit under the title, above the map.
    """
    node_xy = np.asarray(node_xy, dtype=np.float64).reshape(-1, 2)
    pts = [node_xy]
    if path_xy is not None:
        pts.append(np.asarray(path_xy, dtype=np.float64))
    if baseline is not None:
        pts.append(np.asarray(baseline[0], dtype=np.float64))
    if maze is not None:
        pts.append(maze.nodes)
    allpts = np.concatenate(pts)
    allpts = allpts[np.all(np.isfinite(allpts), axis=1)]
    if len(allpts) == 0:
        raise ValueError("nothing to draw: no finite node, path or skeleton coordinates")
    lo = allpts.min(axis=0) - cfg.margin_m
    hi = allpts.max(axis=0) + cfg.margin_m
    scale = cfg.px_per_m
    width = int(np.ceil((hi[0] - lo[0]) * scale)) + 1
    rows = [(colour, text) for colour, text in ((_PATH, legend), (BASELINE_COLOUR, baseline[1] if baseline else ""))
            if text]
    top = _LEGEND_ROW_PX * len(rows)  # room for the legend
    height = int(np.ceil((hi[1] - lo[1]) * scale)) + 40 + top  # and for the scale bar
    if width * height > 40_000_000:
        raise ValueError(f"map spans {hi - lo} m: too large to rasterise at {scale} px/m")
    image = np.full((height, width, 3), 255, np.uint8)
    shift = 4  # sub-pixel precision bits for OpenCV drawing

    def to_px(xy: np.ndarray) -> np.ndarray:
        px = np.empty((len(xy), 2))
        px[:, 0] = (xy[:, 0] - lo[0]) * scale
        px[:, 1] = ((xy[:, 1] - lo[1]) if cfg.y_down else (hi[1] - xy[:, 1])) * scale + top
        return np.round(px * (1 << shift)).astype(np.int32)

    if maze is not None:
        a, b = to_px(maze.nodes[maze.edges[:, 0]]), to_px(maze.nodes[maze.edges[:, 1]])
        for p, q in zip(a, b):
            cv2.line(image, tuple(map(int, p)), tuple(map(int, q)), _SKELETON, cfg.skeleton_px, cv2.LINE_AA, shift)
    if baseline is not None and len(baseline[0]) > 1:
        cv2.polylines(image, [to_px(np.asarray(baseline[0]))], False, BASELINE_COLOUR, cfg.path_px + 1, cv2.LINE_AA, shift)
    if path_xy is not None and len(path_xy) > 1:
        cv2.polylines(image, [to_px(np.asarray(path_xy))], False, _PATH, cfg.path_px, cv2.LINE_AA, shift)
    if len(link_src):
        a, b = to_px(node_xy[np.asarray(link_src)]), to_px(node_xy[np.asarray(link_dst)])
        for p, q in zip(a, b):
            cv2.line(image, tuple(map(int, p)), tuple(map(int, q)), _LINK, cfg.link_px, cv2.LINE_AA, shift)
    for p in to_px(node_xy):
        cv2.circle(image, tuple(map(int, p)), cfg.node_radius_px << shift, _NODE, -1, cv2.LINE_AA, shift)

    bar_m = 0.5 if (hi[0] - lo[0]) > 0.8 else 0.1
    x0, y0 = 10, height - 15
    cv2.line(image, (x0, y0), (x0 + int(bar_m * scale), y0), _TEXT, 3, cv2.LINE_AA)
    cv2.putText(image, f"{bar_m * 100:.0f} cm", (x0 + int(bar_m * scale) + 8, y0 + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.5, _TEXT, 1, cv2.LINE_AA)
    if title:
        cv2.putText(image, title, (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, _TEXT, 1, cv2.LINE_AA)
    for k, (colour, text) in enumerate(rows):
        y = 20 + _LEGEND_ROW_PX * (k + 1)
        cv2.rectangle(image, (10, y - 7), (10 + _SWATCH_PX, y - 3), colour, -1)  # no anti-aliasing: the exact colour
        cv2.putText(image, text, (18 + _SWATCH_PX, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, _TEXT, 1, cv2.LINE_AA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_png(path, image)
    return image


#: Running-mean window (s) of the error-over-time panel of `render_report`.
ERROR_SMOOTHING_S = 2.0


def running_mean(values: np.ndarray, width: int) -> np.ndarray:
    """(n,) centred running mean over `width` samples (width <= n), NaNs left out (NaN where a window has none)."""
    ok = np.isfinite(values)
    kernel = np.ones(width)
    total = np.convolve(np.where(ok, values, 0.0), kernel, mode="same")
    count = np.convolve(ok.astype(float), kernel, mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan)


def _map_panel(a, map_xy: np.ndarray, ref_xy: np.ndarray, closure_steps: np.ndarray, maze: Maze | None) -> None:
    """The final map over the truth and the skeleton, closure events marked."""
    if maze is not None:
        for i, j in maze.edges:
            a.plot(*maze.nodes[[i, j]].T, color="0.85", lw=8, solid_capstyle="round", zorder=0)
    a.plot(*ref_xy.T, color="0.4", lw=0.8, label="truth")
    a.plot(*map_xy.T, color="tab:blue", lw=0.8, label="SLAM final map")
    steps = np.asarray(closure_steps, dtype=np.int64)
    if len(steps):
        a.scatter(*map_xy[steps].T, s=6, color="tab:red", zorder=3, label="closure events")
    a.set_aspect("equal")
    a.set_xlabel("x (m)")
    a.set_ylabel("y (m)")
    a.legend(loc="upper right", fontsize=8)
    a.set_title("map vs truth (world frame)")


def _error_panel(a, t: np.ndarray, errors: dict[str, np.ndarray]) -> None:
    """Each trajectory's position error over time (running mean)."""
    step = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    width = min(max(int(round(ERROR_SMOOTHING_S / step)), 1), max(len(t), 1))
    for name, err in errors.items():
        a.plot(t, 100 * running_mean(err, width), lw=0.8, alpha=0.85, label=name)
    a.set_xlabel("time (s)")
    a.set_ylabel(f"position error (cm, {ERROR_SMOOTHING_S:g} s running mean)")
    a.legend(fontsize=7)
    a.set_title("position error over time")


def _recognition_panel(a, place_recognition: dict[str, dict]) -> None:
    """Each mode's place-recognition curve."""
    for k, (name, pr) in enumerate(place_recognition.items()):
        a.plot(pr["recall"], pr["precision"], marker=".", ms=3, lw=1.2, ls=("-", "--", ":", "-.")[k % 4],
               label=f"{name} (R@100%P {pr['recall_at_full_precision']:.2f})")
    a.set_xlim(-0.02, 1.02)
    a.set_ylim(-0.02, 1.02)
    a.set_xlabel("recall (revisit events)")
    a.set_ylabel("precision")
    a.legend(fontsize=7)
    a.set_title("place recognition over the match threshold")


def _decode_panels(ax, t: np.ndarray, errors: dict[str, np.ndarray], speed: tuple, direction: tuple) -> None:
    """The bottom row of ax (2, 3): decoded against true speed and direction over time, and the error
    distributions."""
    a = ax[1, 0]
    a.plot(t, 100 * speed[1], color="0.3", lw=0.8, label="true")
    a.plot(t, 100 * speed[0], color="tab:green", lw=0.6, alpha=0.8, label="decoded")
    a.set_xlabel("time (s)")
    a.set_ylabel("speed (cm/s)")
    a.legend(fontsize=8)
    a.set_title("speed")

    a = ax[1, 1]
    a.plot(t, np.degrees(direction[1]), ".", color="0.3", ms=1.5, label="true")
    a.plot(t, np.degrees(direction[0]), ".", color="tab:purple", ms=1, alpha=0.6, label="decoded")
    a.set_yticks([0, 90, 180, 270, 360])
    a.set_xlabel("time (s)")
    a.set_ylabel("travel direction (deg)")
    a.legend(fontsize=8, markerscale=6)
    a.set_title("direction")

    a = ax[1, 2]
    for name, err in errors.items():
        e = np.sort(100 * err[np.isfinite(err)])
        a.plot(e, np.arange(1, len(e) + 1) / max(len(e), 1), lw=0.9, label=name)
    a.set_xscale("log")
    a.set_xlabel("position error (cm, world frame)")
    a.set_ylabel("fraction of steps")
    a.legend(fontsize=7)
    a.set_title("error distribution")


def render_report(
    path: str | Path,
    t: np.ndarray,
    map_xy: np.ndarray,
    ref_xy: np.ndarray,
    errors: dict[str, np.ndarray],
    speed: tuple[np.ndarray, np.ndarray],
    direction: tuple[np.ndarray, np.ndarray],
    closure_steps: np.ndarray,
    place_recognition: dict[str, dict],
    maze: Maze | None = None,
    title: str = "",
    y_down: bool = False,
) -> None:
    """A 2 x 3 matplotlib summary of one run, written atomically as PNG.

    t (N,) s; map_xy, ref_xy (N, 2) m in the world frame (no alignment); errors: name -> (N,) position error
    (m) of each trajectory (the SLAM and its baselines), drawn over time and as distributions; speed and
    direction: (decoded, true) pairs of (N,) arrays in m/s and rad; closure_steps: indices of loop-closure
    events, marked on the path; place_recognition: mode -> `evaluation.closures.place_recognition` dict (PR curves).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 3, figsize=(17, 9))
    _map_panel(ax[0, 0], map_xy, ref_xy, closure_steps, maze)
    if y_down:  # camera axes: +y down, as the recording's own pictures
        ax[0, 0].invert_yaxis()
    _error_panel(ax[0, 1], t, errors)
    _recognition_panel(ax[0, 2], place_recognition)
    _decode_panels(ax, t, errors, speed, direction)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=90, format="png")
    finally:
        plt.close(fig)
