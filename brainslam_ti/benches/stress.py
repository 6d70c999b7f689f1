"""Loop-closure stress bench: run the SLAM back end over a grid of perturbed decode streams.

A grid is a baseline and a list of sweeps (TOML, see DEFAULT_GRID). The baseline stream is the oracle's clean
stream with the baseline's error model applied (`noise`, the syntax of `brainslam-ti map --oracle-noise`;
default the oracle's, cnn-like), or a given decode stream as it is. Each sweep is the full product of the axes
it lists: the Perturbation fields among them form a second error model applied on top of the baseline stream
(an axis it does not list adds nothing), the SLAM axes replace the baseline's. Every cell runs `repeats`
times with different noise seeds (the same seeds in every cell). Rows go to results.csv as soon as each run
finishes, so an interrupted bench resumes where it stopped. Runs execute on a `scheduler` (a local process pool
or Dask); `stress_search` finds break points by bisection instead of the full product.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
import tomllib
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Iterator

import numpy as np
from tqdm import tqdm

from ..decoders.decodes import Decodes
from ..evaluation.config import EvalConfig
from ..evaluation.scoring import flat_columns, flat_row, score_run
from ..recording.maze import Maze
from ..decoders.oracle import OracleConfig
from ..decoders.perturb import FIELDS, Perturbation, format_noise, noise_field, parse_noise, perturb
from ..runtime.scheduler import open_scheduler

#: SLAM axes of a grid (besides every Perturbation field): relax (bool), loop_closure (bool),
#: match_distance_m (m), grid (pose cells per x/y axis).
SLAM_AXES = ("relax", "loop_closure", "match_distance_m", "grid")
PERTURBATION_AXES = FIELDS
#: Metric columns of results.csv (cm unless stated): the SLAM run's online and final trajectories, its map, and
#: every baseline of the same perturbed stream, as `evaluation.scoring.flat_row` names them.
METRIC_COLUMNS = tuple(flat_columns())

DEFAULT_GRID = """
# brainslam-ti stress grid. Units: metres, seconds, m/s; angles in degrees only in keys named *_deg.
# Sweep axes are Perturbation fields (brainslam_ti/decoders/perturb.py), applied on top of the baseline stream,
# or SLAM axes (relax, loop_closure, match_distance_m, grid), which replace the baseline's.
repeats = 3

[baseline]
noise = "cnn-like"    # error model of an oracle stream: MODEL[:KEY=VALUE,...] as in map --oracle-noise
relax = true
loop_closure = true
match_distance_m = 0.058
grid = 21

[[sweep]]             # a heat map: extra white position noise x outliers
name = "noise_x_outliers"
pos_noise_m = [0.0, 0.05, 0.10, 0.20]
outlier_frac = [0.0, 0.05, 0.10, 0.20]

[[sweep]]
name = "bias"
bias_m = [0.02, 0.05, 0.10]
relax = [true, false]

[[sweep]]
name = "aliasing"
alias_radius_m = [0.10, 0.20, 0.30]
relax = [true, false]

[[sweep]]
name = "speed_gain"
speed_gain = [-0.2, -0.1, 0.1, 0.2]
relax = [true, false]

[[sweep]]
name = "speed_noise"
speed_noise_mps = [0.05, 0.10]
relax = [true, false]

[[sweep]]
name = "direction_noise"
direction_noise_deg = [0.0, 20.0, 30.0]
relax = [true, false]

[[sweep]]
name = "dropped_windows"
drop_frac = [0.1, 0.3, 0.5]
relax = [true, false]

[[sweep]]
name = "match_distance"
match_distance_m = [0.02, 0.04, 0.10, 0.15]
relax = [true, false]

[[sweep]]
name = "loop_closure"
loop_closure = [true, false]
relax = [true, false]

[[sweep]]
name = "grid"
grid = [11, 31]
relax = [true, false]
"""


@dataclass(frozen=True)
class Cell:
    """One configuration: sweep name, the baseline stream's error model `noise`, and the cell's axes (`params`:
    Perturbation fields applied on top of that stream, and every SLAM axis)."""

    sweep: str
    params: dict
    noise: Perturbation = Perturbation()

    @property
    def key(self) -> str:
        return json.dumps({"sweep": self.sweep, "noise": asdict(self.noise), **self.params}, sort_keys=True)

    @property
    def on_top(self) -> Perturbation:
        """The cell's own perturbation, applied on top of the baseline stream."""
        return Perturbation(**{k: v for k, v in self.params.items() if k in PERTURBATION_AXES})


class GridError(ValueError):
    """A grid that cannot be run: not TOML, an unknown axis, a value of the wrong type or out of range."""


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_value(where: str, axis: str, v) -> None:
    """Refuse a grid value of the wrong type (naming where it is) before anything runs."""
    if axis in ("relax", "loop_closure"):
        if not isinstance(v, bool):
            raise GridError(f"{where}: {axis} takes true or false, got {v!r}")
    elif axis == "grid":
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 3):
            raise GridError(f"{where}: grid takes a whole number of pose cells >= 3, got {v!r}")
    elif not _is_number(v):
        raise GridError(f"{where}: {axis} takes a finite number, got {v!r}")
    elif axis == "match_distance_m" and v <= 0:
        raise GridError(f"{where}: match_distance_m must be > 0, got {v!r}")


def _normalise(params: dict, where: str) -> dict:
    """Perturbation axes as fields in SI units (`perturb.noise_field`: *_deg keys become *_rad), SLAM axes as
    they are; unknown axes and values of the wrong type rejected."""
    out = {}
    for k, v in params.items():
        if k in SLAM_AXES:
            for x in v if isinstance(v, list) else [v]:
                _check_value(where, k, x)
            out[k] = v
            continue
        try:
            field, _ = noise_field(k, 0.0)
        except ValueError:
            raise GridError(f"{where}: unknown grid axis '{k}' (known: {', '.join(PERTURBATION_AXES + SLAM_AXES)}, "
                            "or a *_rad axis as *_deg)") from None
        for x in v if isinstance(v, list) else [v]:
            _check_value(where, k, x)
        out[field] = [noise_field(k, float(x))[1] for x in v] if isinstance(v, list) else noise_field(k, float(v))[1]
    return out


@dataclass(frozen=True)
class Grid:
    """A parsed grid: the baseline's SLAM axes and error model, repeats, and each sweep's axes (name -> values,
    Perturbation axes in SI units)."""

    baseline: dict
    noise: Perturbation
    repeats: int
    sweeps: tuple[tuple[str, dict], ...]

    def baseline_cells(self) -> list[Cell]:
        """The baseline with and without relaxation, so each series is judged against its own."""
        return [Cell("baseline", self.baseline, self.noise),
                Cell("baseline", {**self.baseline, "relax": not self.baseline.get("relax", True)}, self.noise)]

    def cells(self) -> list[Cell]:
        """The baseline cells, then every sweep's full product (each distinct cell once)."""
        cells = self.baseline_cells()
        seen = {c.key for c in cells}
        for name, axes in self.sweeps:
            names = list(axes)
            for combo in np.ndindex(*[len(axes[n]) for n in names]) if names else [()]:
                cell = Cell(name, {**self.baseline, **{n: axes[n][j] for n, j in zip(names, combo)}}, self.noise)
                if cell.key not in seen:
                    seen.add(cell.key)
                    cells.append(cell)
        return cells


def read_grid(text: str, noise: Perturbation | None = None) -> Grid:
    """A TOML grid, checked. noise: the baseline stream's error model; None takes the grid's [baseline] noise
    (default the oracle's, cnn-like). A stream that already carries decoder errors takes noise=Perturbation(),
    so its baseline is the stream as it is. Raises GridError for a grid that cannot be run."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise GridError(f"the grid is not valid TOML: {exc}") from None
    repeats = doc.get("repeats", 3)
    if not (isinstance(repeats, int) and not isinstance(repeats, bool) and repeats >= 1):
        raise GridError(f"repeats must be a whole number >= 1, got {repeats!r}")
    baseline = dict(doc.get("baseline", {}))
    spec = baseline.pop("noise", None)
    stray = [k for k in baseline if k not in SLAM_AXES]
    if stray:
        raise GridError(f"[baseline] takes noise = \"MODEL[:KEY=VALUE,...]\" and SLAM axes; put {', '.join(stray)} "
                        "into its noise string (e.g. noise = \"cnn-like:pos=0.05\")")
    for k, v in baseline.items():
        _check_value("[baseline]", k, v)
    if noise is None:
        try:
            noise = parse_noise(spec) if spec is not None else OracleConfig().noise
        except ValueError as exc:
            raise GridError(f"[baseline] noise: {exc}") from None
    sweeps = doc.get("sweep", [])
    if not isinstance(sweeps, list):
        raise GridError("sweeps are [[sweep]] tables (an array of tables), got a single [sweep] table")
    if not sweeps:
        raise GridError("the grid has no [[sweep]] tables")
    parsed = []
    for i, sweep in enumerate(sweeps):
        sweep = dict(sweep)
        name = str(sweep.pop("name", f"sweep{i}"))
        where = f"sweep '{name}'"
        lists = {k: v if isinstance(v, list) else [v] for k, v in sweep.items()}
        empty = [k for k, v in lists.items() if not v]
        if empty or not lists:
            raise GridError(f"{where}: {'axis ' + ', '.join(empty) + ' lists' if empty else 'it names'} no values")
        axes = _normalise(lists, where)
        for n in axes:  # a bad value fails here, not in a worker
            if n in PERTURBATION_AXES:
                for v in axes[n]:
                    try:
                        Perturbation(**{n: v})
                    except ValueError as exc:
                        raise GridError(f"{where}: {exc}") from None
        parsed.append((name, axes))
    return Grid(baseline, noise, repeats, tuple(parsed))


def parse_grid(text: str, noise: Perturbation | None = None) -> tuple[list[Cell], int]:
    """Cells (the baseline with and without relaxation first) and repeats of a TOML grid (`read_grid`)."""
    grid = read_grid(text, noise)
    return grid.cells(), grid.repeats


def slam_config(params: dict):
    """RatSLAMConfig of a cell: the full system with `relax` false switching off relaxation only (and with it
    the position priors, which act through it), `loop_closure` false giving the no-loop-closure ablation."""
    from ..slam.config import PRESETS

    base = PRESETS["full"] if params.get("loop_closure", True) else PRESETS["no_loop_closure"]
    changes = {}
    if not params.get("relax", True):
        changes["relax_loops"] = changes["final_relax_loops"] = 0
    if "match_distance_m" in params:
        changes["match_distance_m"] = float(params["match_distance_m"])
    if "grid" in params:
        changes["nx"] = changes["ny"] = int(params["grid"])
    return replace(base, **changes)


def run_cell(cell: Cell, repeat: int, decodes: Decodes, maze: Maze) -> dict:
    """Apply the cell's baseline noise (seed 1000 + repeat), then its own perturbation on top (seed (1000 +
    repeat, 1)), run SLAM, score it and the baselines of the same stream: one results.csv row (dict)."""
    from ..slam.ratslam import RatSLAM

    stream = perturb(perturb(decodes, cell.noise, maze, seed=1000 + repeat), cell.on_top, maze, seed=(1000 + repeat, 1))
    t0 = time.perf_counter()
    result = RatSLAM(slam_config(cell.params)).run(stream, progress=False)
    scores, _ = score_run({"run": result}, stream, maze, EvalConfig(), main="run")
    row = {"key": cell.key, "sweep": cell.sweep, "repeat": repeat, "noise": format_noise(cell.noise), **cell.params,
           **flat_row(scores["modes"]["run"], scores["baselines"])}
    row["runtime_s"] = time.perf_counter() - t0
    return row


def _columns() -> list[str]:
    return ["key", "sweep", "repeat", "noise", *PERTURBATION_AXES, *SLAM_AXES, *METRIC_COLUMNS]


def read_results(path: Path) -> list[dict]:
    """Rows of an existing results.csv (a torn last line from an interrupt is ignored)."""
    if not path.exists():
        return []
    rows = []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            if row.get("runtime_s") not in (None, ""):
                rows.append(row)
    return rows


class Results:
    """out_dir/results.csv: the runs already finished, and the single writer that appends each new row as it
    arrives (a run that comes back twice, e.g. rerun after its worker died, is written once)."""

    def __init__(self, out_dir: Path):
        self.path = Path(out_dir) / "results.csv"
        if self.path.exists() and self.path.stat().st_size > 0:
            with open(self.path, newline="") as f:
                if next(csv.reader(f), []) != _columns():
                    raise ValueError(f"{self.path} has other columns than this version writes; use a new output folder")
        _repair_tail(self.path)
        self.done = {(r["key"], int(r["repeat"])) for r in read_results(self.path)}

    def missing(self, runs: list[tuple[Cell, int]]) -> list[tuple[Cell, int]]:
        """The (cell, repeat) pairs of runs not finished yet, each once."""
        seen, out = set(self.done), []
        for cell, k in runs:
            if (cell.key, k) not in seen:
                seen.add((cell.key, k))
                out.append((cell, k))
        return out

    def run(self, scheduler, runs: list[tuple[Cell, int]], bar: tqdm) -> int:
        """Run the missing pairs of runs on the scheduler, appending rows as they finish; the number run."""
        todo = self.missing(runs)
        if not todo:
            return 0
        with open(self.path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=_columns(), extrasaction="ignore")
            if f.tell() == 0:
                writer.writeheader()
            for row in scheduler.map(run_cell, todo):
                if (row["key"], row["repeat"]) in self.done:
                    continue
                writer.writerow(row)
                f.flush()
                self.done.add((row["key"], row["repeat"]))
                bar.set_postfix(last=f"{row['runtime_s']:.1f}s")
                bar.update()
        return len(todo)


@contextmanager
def stress_session(decodes: Decodes, maze: Maze, out_dir: str | Path, scheduler: str = "processes",
                   jobs: int | None = None) -> Iterator[tuple[Results, object]]:
    """The results file of out_dir and a scheduler whose workers hold the decode stream and the maze."""
    if not decodes.has_reference:
        raise ValueError("the stress bench needs decodes with a reference (ref_x, ref_y) to score against")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out {out_dir} is a file, not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    results = Results(out_dir)
    with open_scheduler(scheduler, jobs, shared={"decodes": decodes, "maze": maze}) as sched:
        yield results, sched


def check_repeats(repeats: int | None, grid_repeats: int) -> int:
    """The repeats to run: the caller's (>= 1) or the grid's."""
    if repeats is None:
        return grid_repeats
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats must be a whole number >= 1, got {repeats!r}")
    return repeats


def run_stress(decodes: Decodes, maze: Maze, out_dir: str | Path, grid_text: str = DEFAULT_GRID, jobs: int | None = None,
               repeats: int | None = None, noise: Perturbation | None = None, progress: bool = True,
               scheduler: str = "processes") -> list[dict]:
    """Run every (cell, repeat) not already in out_dir/results.csv on `scheduler` ('processes', 'dask' or a Dask
    address; `jobs` workers), then write the plots and summary.md. noise: the baseline error model
    (`parse_grid`)."""
    cells, grid_repeats = parse_grid(grid_text, noise)
    repeats = check_repeats(repeats, grid_repeats)
    runs = [(c, k) for c in cells for k in range(repeats)]
    t0 = time.perf_counter()
    with stress_session(decodes, maze, out_dir, scheduler, jobs) as (results, sched):
        todo = len(results.missing(runs))
        with tqdm(total=len(runs), initial=len(runs) - todo, desc="stress", unit="run", disable=not progress) as bar:
            results.run(sched, runs, bar)
        workers = sched.workers
    wall = time.perf_counter() - t0
    if todo:
        logging.getLogger(__name__).info("%d runs in %.0f s wall on %d workers: %.1f s per run, %.1f s per configuration "
                                         "(%d repeats)", todo, wall, workers, wall / todo * workers,
                                         wall / max(todo // repeats, 1), repeats)
    from .stress_report import write_report

    rows = read_results(results.path)
    write_report(rows, cells, Path(out_dir))
    return rows


def _repair_tail(path: Path) -> None:
    """Drop a torn (newline-less) last line left by an interrupted write."""
    if not path.exists() or path.stat().st_size == 0:
        return
    data = path.read_bytes()
    if not data.endswith(b"\n"):
        path.write_bytes(data[: data.rfind(b"\n") + 1])
