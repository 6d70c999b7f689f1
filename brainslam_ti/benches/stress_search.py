"""Break points by bisection: per axis, the mildest perturbation at which the map breaks, without the full product.

Each sweep axis of a grid becomes search lines: for each value of the sweep's `relax` series (when it lists
relax beside other axes) and each side of the baseline's value that the axis's values reach, the line holds that
side's listed values from the nearest to the farthest, every other axis at the baseline. The baseline's value
holds by definition. A line bisects its listed values, the range open beyond the farthest (as if one more value
there broke): it probes the middle of the values between the farthest known to hold and the mildest known to
break (at first: the middle of the line, rounded outwards, so a line of one or two values probes its farthest)
until at most one listed value lies between them, or the farthest value holds; it reports the mildest break: the
full grid's break point is that value or the listed value just before it (within one grid step). Axes are
listed to span mild to severe, so most break inside their range, where starting in the middle settles a line of
three values in one probe. Probes are the grid's own configurations with its seeds, so
they repeat its runs. A probe runs its repeats one at a time and stops as soon as no remaining repeat can change
its verdict (`verdict`): `stress_report.breaks` on the means over all repeats against the baseline of the same
relaxation setting, exactly as in the full grid. All lines advance together, one run per open probe per round,
so the rounds run in parallel on the scheduler and a resumed search replays the same runs from results.csv.
Assumes a break is monotone along a line (it bisects the first change from holding to breaking) and that each
run's break metrics lie in `stress_report.BREAK_METRIC_RANGE` (MAE and link counts >= 0, precision <= 1).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..runtime.atomic import atomic_path
from ..decoders.decodes import Decodes
from ..recording.maze import Maze
from ..decoders.perturb import Perturbation
from ..slam.config import RatSLAMConfig
from .stress import DEFAULT_GRID, Cell, Grid, check_repeats, read_grid, read_results, stress_session
from .stress_report import (BREAK_METRIC_RANGE, aggregate, as_number, axis_label, base_for, baselines, break_limits, breaks,
                            format_value, mean_over_repeats)


def _reference(axis: str, baseline: dict):
    """The baseline's value of an axis: its SLAM setting, or the unperturbed Perturbation field."""
    if axis in baseline:
        return baseline[axis]
    if axis in ("relax", "loop_closure"):
        return True
    if axis == "grid":
        return RatSLAMConfig().nx
    if axis == "match_distance_m":
        return RatSLAMConfig().match_distance_m
    return getattr(Perturbation(), axis)


@dataclass
class Line:
    """One search line: `axis` of `sweep` from `ref` (holds) through `values` (the listed values on one side, nearest
    first), with `fixed` the other axes' values (the baseline's and the series value)."""

    sweep: str
    axis: str
    fixed: dict
    ref: float | bool
    values: tuple
    held: int = field(default=0, init=False)
    broken: int | None = field(default=None, init=False)
    probes: list = field(default_factory=list, init=False)

    def point(self, i: int):
        """The i-th point of the line: 0 the baseline's value, then `values`."""
        return self.ref if i == 0 else self.values[i - 1]

    @property
    def broke(self):
        """The mildest value known to break, or None."""
        return None if self.broken is None else self.point(self.broken)

    def next_probe(self):
        """The value to probe next, or None when the line is settled."""
        upper = len(self.values) + 1 if self.broken is None else self.broken  # open beyond the farthest value
        if self.held == len(self.values) or (self.broken is not None and self.broken - self.held <= 2):
            return None
        return self.point((self.held + upper + 1) // 2)  # the outer middle: a break can stop early

    def record(self, value, broken: bool, runs: int) -> None:
        """A probe's verdict, found after `runs` repeats."""
        self.probes.append((value, broken, runs))
        i = self.values.index(value) + 1
        if broken:
            self.broken = i
        else:
            self.held = i

    def cell(self, value, noise: Perturbation) -> Cell:
        return Cell(f"{self.sweep}.{self.axis}", {**self.fixed, self.axis: value}, noise)


def search_lines(grid: Grid) -> list[Line]:
    """The search lines of every sweep of a grid (see the module docstring)."""
    lines = []
    for name, axes in grid.sweeps:
        series = axes["relax"] if "relax" in axes and len(axes) > 1 else [None]
        main = [a for a in axes if not (a == "relax" and series != [None])]
        for relax in series:
            fixed = dict(grid.baseline) if relax is None else {**grid.baseline, "relax": relax}
            for axis in main:
                ref = _reference(axis, fixed)
                values = axes[axis]
                if isinstance(ref, bool):
                    lines += [Line(name, axis, fixed, ref, (v,)) for v in dict.fromkeys(values) if v != ref]
                    continue
                for side in ([v for v in values if v < ref], [v for v in values if v > ref]):
                    if side:
                        side = sorted(set(side), key=lambda v: abs(v - ref))
                        lines.append(Line(name, axis, fixed, ref, tuple(int(v) if axis == "grid" else float(v) for v in side)))
    return lines


#: How probes stop early (module docstring).
VERDICTS = ("confident", "exact")
#: One-sided z of a confident verdict (99 %).
CONFIDENT_Z = 2.326
#: Floors of the pooled spread: coefficient of variation for MAE and links, s.d. for precision.
SPREAD_FLOOR = {"final_world_mae_cm": 0.1, "erroneous_links": 0.1, "precision": 0.03}


@dataclass(frozen=True)
class Spread:
    """Run-to-run spread of the break metrics among repeats of one configuration, pooled over the configurations
    with two or more finite runs so far: `relative` per metric, the coefficient of variation (MAE and link counts,
    whose spread grows with their size) or the s.d. (precision); each at least its SPREAD_FLOOR."""

    values: dict

    @classmethod
    def pooled(cls, runs_by_cell: list[dict[str, list[float]]]) -> "Spread":
        out = {}
        for metric, floor in SPREAD_FLOOR.items():
            num = dof = 0.0
            for runs in runs_by_cell:
                v = np.asarray(runs[metric], dtype=float)
                v = v[np.isfinite(v)]
                if v.size < 2:
                    continue
                scale = 1.0 if metric == "precision" else max(abs(float(v.mean())), 1e-9)
                num += float(np.sum((v / scale - v.mean() / scale) ** 2))
                dof += v.size - 1
            out[metric] = max(float(np.sqrt(num / dof)) if dof else 0.0, floor)
        return cls(out)

    def sd(self, metric: str, mean: float) -> float:
        """The s.d. of one run of `metric` around a configuration mean of `mean`."""
        return self.values[metric] * (1.0 if metric == "precision" else abs(mean))


def verdict(runs: dict[str, list[float]], base: dict, repeats: int, spread: Spread | None = None) -> bool | None:
    """Whether a probe breaks once all `repeats` of its runs are in, judged from the runs so far (`runs`: metric ->
    one value per run, NaN for a missing one): the `breaks` verdict on the means over repeats when all are in; True
    earlier when a rule passes its limit whatever values (in `BREAK_METRIC_RANGE`, or NaN) the remaining runs give;
    with a `spread`, also True when a rule's final mean is predicted past its limit, or False when every rule's is
    predicted within its limit, at CONFIDENT_Z (`_confident`); else None."""
    done = len(runs["final_world_mae_cm"])
    left = repeats - done
    if left <= 0:
        return bool(breaks({m: mean_over_repeats(v) for m, v in runs.items()}, base))
    exact = _certain_break(runs, base, left)
    if exact or spread is None:
        return exact
    return _confident(runs, base, left, spread)


def _confident(runs: dict[str, list[float]], base: dict, left: int, spread: Spread) -> bool | None:
    """The verdict predicted with CONFIDENT_Z: after n finite runs of mean m, the final mean over n + left runs has
    s.d. s * sqrt(left^2 / n + left) / (n + left) (the unknown true mean and the remaining runs' own spread, s =
    `spread.sd`); True if a rule is past its limit by z s.d., False if every rule is within it by z s.d."""
    holds = True
    for metric, (op, limit) in break_limits(base).items():
        v = np.asarray(runs[metric], dtype=float)
        v = v[np.isfinite(v)]
        if not v.size:
            return None
        n, m = v.size, float(v.mean())
        margin = CONFIDENT_Z * spread.sd(metric, m) * np.sqrt(left ** 2 / n + left) / (n + left)
        past = m - margin > limit if op == ">" else m + margin < limit
        within = m + margin < limit if op == ">" else m - margin > limit
        if past:
            return True
        holds &= bool(within)
    return False if holds else None


def _certain_break(runs: dict[str, list[float]], base: dict, left: int) -> bool | None:
    """True when a rule passes its limit whatever values (in `BREAK_METRIC_RANGE`, or NaN) the `left` remaining
    runs give; else None (a rule cannot be cleared early, as MAE and link counts have no upper bound)."""
    for metric, (op, limit) in break_limits(base).items():
        vals = np.asarray(runs[metric], dtype=float)
        vals = vals[np.isfinite(vals)]
        if not vals.size:
            continue  # every remaining run may be missing too, leaving no mean
        low, high = BREAK_METRIC_RANGE[metric]
        total, n = vals.sum(), vals.size
        # the mean over all runs lies between the mean so far (the rest missing) and the mean with every remaining
        # run at the end of the range that works against the rule
        if op == ">" and min(total / n, (total + left * low) / (n + left)) > limit:
            return True
        if op == "<" and max(total / n, (total + left * high) / (n + left)) < limit:
            return True
    return None


def break_point(line_group: list[Line]):
    """The mildest break of an axis over its lines on both sides (nearest the baseline), or None if it holds."""
    broke = [ln for ln in line_group if ln.broke is not None]
    return min(broke, key=lambda ln: abs(ln.broke - ln.ref)).broke if broke else None


def run_search(decodes: Decodes, maze: Maze, out_dir: str | Path, grid_text: str = DEFAULT_GRID, jobs: int | None = None,
               repeats: int | None = None, noise: Perturbation | None = None, progress: bool = True,
               scheduler: str = "processes", verdicts: str = "confident") -> dict:
    """Bisect every axis of the grid (runs cached in out_dir/results.csv like `run_stress`), write summary.md (the
    probes' curves and break points, then the search's table) and search.json; returns search.json's content:
    'axes' (sweep, axis, relax, break point or None, and per line its values, break point and probes: value,
    breaks, runs), 'runs' used and 'grid_runs' of the full grid. verdicts: 'confident' or 'exact' (module
    docstring)."""
    if verdicts not in VERDICTS:
        raise ValueError(f"verdicts must be one of {VERDICTS}, got {verdicts!r}")
    grid = read_grid(grid_text, noise)
    repeats = check_repeats(repeats, grid.repeats)
    lines = search_lines(grid)
    bases = grid.baseline_cells()
    asked = {c.key: repeats for c in bases}  # cell key -> the runs asked of it (repeats 0 .. n-1)
    cells = list(bases)
    with stress_session(decodes, maze, out_dir, scheduler, jobs) as (results, sched), \
            tqdm(desc="bisect", unit="run", disable=not progress) as bar:
        while True:
            probes = [(ln, v, ln.cell(v, grid.noise)) for ln in lines for v in [ln.next_probe()] if v is not None]
            if not probes:
                break
            for _, _, c in probes:
                if c.key not in asked:
                    cells.append(c)
                asked[c.key] = asked.get(c.key, 0) + 1
            results.run(sched, [(c, k) for c in cells for k in range(asked[c.key])], bar)
            rows = _asked_rows(results.path, asked)
            found = baselines(_entries(rows, bases))
            by_cell = _runs_by_cell(rows)
            spread = Spread.pooled(list(by_cell.values())) if verdicts == "confident" else None
            for ln, v, c in probes:
                said = verdict(by_cell[c.key], base_for({"params": c.params}, found), repeats, spread)
                if said is not None:
                    ln.record(v, said, asked[c.key])
    out = {"axes": [], "runs": sum(asked.values()), "grid_runs": len(grid.cells()) * repeats, "repeats": repeats,
           "verdicts": verdicts}
    groups: dict = {}
    for ln in lines:
        groups.setdefault((ln.sweep, ln.axis, ln.fixed.get("relax")), []).append(ln)
    for (sweep, axis, relax), group in groups.items():
        out["axes"].append({"sweep": sweep, "axis": axis, "relax": relax, "break": break_point(group),
                            "lines": [{"values": list(ln.values), "break": ln.broke, "probes": ln.probes} for ln in group]})
    out_dir = Path(out_dir)
    with atomic_path(out_dir / "search.json") as tmp:
        tmp.write_text(json.dumps(out, indent=1))
    from .stress_report import write_report

    write_report(_asked_rows(results.path, asked), cells, out_dir, extra=_summary(out))
    return out


def _asked_rows(path: Path, asked: dict) -> list[dict]:
    """The rows of results.csv that the search asked for (a cell's first `asked[key]` repeats)."""
    return [r for r in read_results(path) if int(r["repeat"]) < asked.get(r["key"], 0)]


def _runs_by_cell(rows: list[dict]) -> dict[str, dict[str, list[float]]]:
    """cell key -> break metric -> its runs' values (NaN for a missing one), in repeat order."""
    out: dict = {}
    for r in sorted(rows, key=lambda r: int(r["repeat"])):
        cell = out.setdefault(r["key"], {m: [] for m in BREAK_METRIC_RANGE})
        for m in BREAK_METRIC_RANGE:
            cell[m].append(as_number(r[m]))
    return out


def _entries(rows: list[dict], cells: list[Cell]) -> list[dict]:
    """aggregate's entries with each cell's key."""
    by_key = {c.key: c for c in cells}
    return [{**e, "key": c.key} for c in by_key.values() for e in aggregate(rows, [c])]


def _summary(out: dict) -> list[str]:
    lines = ["", "## Break points by bisection", "",
             "Per axis, the mildest listed value at which the map breaks (same rules), found by bisection over the listed "
             "values with the other axes at the baseline: the full grid's break point is this value or the listed value "
             "just before it. Probes in the order run.", ""]
    for a in out["axes"]:
        series = "" if a["relax"] is None else f" ({'relaxation' if a['relax'] else 'no relaxation'})"
        probes = ", ".join(f"{format_value(a['axis'], v)} {'breaks' if b else 'holds'} ({n} run{'s' if n > 1 else ''})"
                           for line in a["lines"] for v, b, n in line["probes"])
        said = f"breaks at {format_value(a['axis'], a['break'])}" if a["break"] is not None else "holds over the whole range"
        lines.append(f"- **{axis_label(a['axis'])}** [{a['sweep']}]{series}: {said} (probes: {probes}).")
    stop = ("once no further repeat could change its verdict" if out["verdicts"] == "exact" else
            "once its verdict was certain or predicted with 99 % confidence from the pooled run-to-run spread")
    lines += ["", f"{out['runs']} runs (baselines included; each probe up to {out['repeats']} repeat"
              f"{'s' if out['repeats'] > 1 else ''}, stopped {stop}) where the "
              f"full grid takes {out['grid_runs']} ({out['runs'] / out['grid_runs']:.0%})."]
    return lines
