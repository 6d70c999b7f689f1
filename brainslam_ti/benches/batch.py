"""`brainslam-ti batch`: `map` over many sessions on one scheduler; one summary table and figure across them.

Each session maps into OUT/<session file stem>/ exactly as `brainslam-ti map` does (`pipelines.map.run_map`, which
moves its files in only when the run succeeds). A session whose folder holds metrics.json is done, so a rerun
maps only the rest. summary.csv has one row per session and SLAM mode with `evaluation.scoring.flat_row`'s columns (cm
unless stated); errors.png shows each trajectory's world-frame MAE across sessions.
"""

from __future__ import annotations

import csv
import json
import logging
from pathlib import Path

from tqdm import tqdm

from ..runtime.atomic import atomic_path
from ..evaluation.scoring import flat_columns, flat_row
from ..pipelines.map import MapConfig, run_map
from ..recording.maze import Maze
from ..runtime.scheduler import open_scheduler

#: summary.csv columns before `evaluation.scoring.flat_columns()`.
ID_COLUMNS = ("session", "mode", "decoder", "steps", "duration_s")


class BatchError(ValueError):
    """Sessions that could not be mapped (each named with its error); the others are in summary.csv."""


def session_folders(sessions: list[Path], out_dir: Path) -> dict[Path, Path]:
    """session -> its output folder OUT/<stem>; missing files and two sessions with one stem refused."""
    missing = [str(s) for s in sessions if not Path(s).is_file()]
    if missing:
        raise FileNotFoundError(f"session file(s) not found: {', '.join(missing)}")
    folders: dict[Path, Path] = {}
    for s in map(Path, sessions):
        folder = out_dir / s.stem
        clash = next((o for o, f in folders.items() if f == folder), None)
        if clash is not None:
            raise ValueError(f"{clash} and {s} would both map into {folder}: rename one")
        folders[s] = folder
    return folders


def _map_one(session: Path, folder: Path, cfg: MapConfig, maze: Maze | None) -> tuple[Path, str | None]:
    """Map one session; (session, None) or (session, the error's message)."""
    try:
        run_map(session, folder, cfg, progress=False, maze=maze)
    except Exception as exc:  # one session's bad data must not stop the others
        return session, f"{type(exc).__name__}: {exc}"
    return session, None


def summary_rows(folders: dict[Path, Path]) -> list[dict]:
    """summary.csv rows of the sessions mapped so far: one per session and mode."""
    rows = []
    for session, folder in folders.items():
        path = folder / "metrics.json"
        if not path.exists():
            continue
        metrics = json.loads(path.read_text())
        ids = {"session": session.stem, "decoder": metrics["source"]["decoder"], "steps": metrics["steps"],
               "duration_s": metrics["duration_s"]}
        for mode, scores in metrics["modes"].items():
            row = flat_row(scores, metrics.get("baselines")) if "final" in scores else {"runtime_s": scores.get("runtime_s")}
            rows.append({**ids, "mode": mode, **row})
    return rows


def write_summary(rows: list[dict], out_dir: Path) -> None:
    """summary.csv and errors.png (final-map and online MAE per mode across sessions, beside the RTS smoother)."""
    with atomic_path(out_dir / "summary.csv") as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[*ID_COLUMNS, *flat_columns()], extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    scored = [r for r in rows if r.get("final_world_mae_cm") is not None]
    if not scored:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = list(dict.fromkeys(r["mode"] for r in scored))
    series = {f"{m} final": [r["final_world_mae_cm"] for r in scored if r["mode"] == m] for m in modes}
    series.update({f"{m} online": [r["online_world_mae_cm"] for r in scored if r["mode"] == m] for m in modes})
    first = [r for r in scored if r["mode"] == modes[0]]
    for name in ("rts_smoother", "kalman_filter", "decoded"):
        series[name.replace("_", " ")] = [r.get(f"{name}_world_mae_cm") for r in first]
    series = {k: [v for v in vals if v is not None] for k, vals in series.items()}
    fig, ax = plt.subplots(figsize=(max(6, 0.7 * len(series)), 4))
    ax.boxplot(list(series.values()), showfliers=False)
    for i, vals in enumerate(series.values(), start=1):
        ax.plot([i] * len(vals), vals, "o", ms=3, color="k", alpha=0.6)
    ax.set_xticks(range(1, len(series) + 1), list(series), rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("MAE, world frame (cm)")
    ax.set_title(f"{len(first)} sessions")
    fig.tight_layout()
    with atomic_path(out_dir / "errors.png", suffix=".png") as tmp:
        fig.savefig(tmp, dpi=80)
    plt.close(fig)


def run_batch(sessions: list[str | Path], out_dir: str | Path, cfg: MapConfig = MapConfig(), scheduler: str = "processes",
              jobs: int | None = None, progress: bool = True, maze: Maze | None = None) -> list[dict]:
    """Map every session not mapped yet on `scheduler` ('processes', 'dask' or a Dask address; `jobs` workers), then
    write summary.csv and errors.png over all mapped ones; returns the summary rows. maze: one skeleton for every
    session (else each session's own). Raises BatchError naming the sessions that failed (after the summary)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out {out_dir} is a file, not a folder")
    folders = session_folders([Path(s) for s in sessions], out_dir)
    todo = [(s, f, cfg, maze) for s, f in folders.items() if not (f / "metrics.json").exists()]
    out_dir.mkdir(parents=True, exist_ok=True)
    failed = []
    if todo:
        with open_scheduler(scheduler, jobs) as sched, \
                tqdm(total=len(folders), initial=len(folders) - len(todo), desc="batch", unit="session", disable=not progress) as bar:
            for session, error in sched.map(_map_one, todo):
                if error is not None:
                    failed.append(f"{session}: {error}")
                    logging.getLogger(__name__).warning("%s failed: %s", session, error)
                bar.update()
    rows = summary_rows(folders)
    write_summary(rows, out_dir)
    if failed:
        raise BatchError(f"{len(failed)} of {len(folders)} sessions failed (the rest are in {out_dir / 'summary.csv'}): "
                         + "; ".join(failed))
    return rows
