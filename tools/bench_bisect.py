"""Break points of the default stress grid: the full grid against `stress --search bisect` (with confident and with
exact verdicts), and the runs each used.

The stream: the generator's behaviour model (`bench_scheduler.clean_stream`, no LFP) every 0.125 s for --minutes,
under the default grid (cnn-like baseline) with --repeats seeds (default: the grid's 3). Runs the full grid, then
the bisection, and prints per search line (sweep, axis, relax setting, side of the baseline) the grid's break
point (the listed value nearest the baseline that breaks, the other axes of the sweep at the baseline) beside the
bisection's, whether they agree within one grid step (the same listed value or the next one out), and the runs
of each.

    python tools/bench_bisect.py [--minutes 2] [--repeats 3] [--jobs N] [--out DIR]
"""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))


def grid_break(entries, line, found):
    """The full grid's break point along a bisection line: the first of its values (nearest the baseline first)
    whose grid cell, the sweep's other axes at the baseline, breaks; None: it holds over the line."""
    from brainslam_ti.benches.stress_report import base_for, breaks
    from brainslam_ti.benches.stress_search import _reference

    for v in line.values:
        for e in entries:
            p = e["params"]
            if e["sweep"] != line.sweep or p.get(line.axis) != v:
                continue
            if all(p.get(k, _reference(k, line.fixed)) == _reference(k, line.fixed) for k in {*p, *line.fixed} - {line.axis}):
                if breaks(e, base_for(e, found)):
                    return v
                break
    return None


def main(argv=None) -> int:
    from bench_scheduler import clean_stream

    from brainslam_ti.benches.stress import DEFAULT_GRID, parse_grid, read_grid, run_stress
    from brainslam_ti.benches.stress_report import aggregate, baselines
    from brainslam_ti.benches.stress_search import run_search, search_lines

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=2.0, help="stream length (min; 480 steps per minute)")
    ap.add_argument("--repeats", type=int, default=None, help="seeds per cell and most per probe (default: the grid's 3)")
    ap.add_argument("--jobs", type=int, default=None, help="worker processes (default: the usable CPUs)")
    ap.add_argument("--out", type=Path, default=None, help="keep the runs here (DIR/grid, DIR/bisect; a rerun resumes; "
                    "default: a temporary folder)")
    args = ap.parse_args(argv)
    if not args.minutes > 0 or (args.repeats is not None and args.repeats < 1) or (args.jobs is not None and args.jobs < 1):
        ap.error(f"--minutes must be > 0, --repeats and --jobs >= 1; got {args.minutes}, {args.repeats}, {args.jobs}")
    decodes, maze = clean_stream(args.minutes)
    print(f"bench_bisect: {len(decodes)} steps, default grid, {args.repeats or read_grid(DEFAULT_GRID).repeats} repeats, load average {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = args.out or tmp
        start = time.perf_counter()
        rows = run_stress(decodes, maze, f"{tmp}/grid", repeats=args.repeats, jobs=args.jobs, progress=False)
        grid_s = time.perf_counter() - start
        searches = {}
        for mode in ("confident", "exact"):
            start = time.perf_counter()
            found = run_search(decodes, maze, f"{tmp}/bisect_{mode}", repeats=args.repeats, jobs=args.jobs, progress=False,
                               verdicts=mode)
            searches[mode] = found, time.perf_counter() - start
    entries = aggregate(rows, parse_grid(DEFAULT_GRID)[0])
    bases = baselines(entries)
    lines = search_lines(read_grid(DEFAULT_GRID))
    for mode, (found, bisect_s) in searches.items():
        print(f"\n{mode} verdicts")
        compare(found, lines, entries, bases, len(rows), grid_s, bisect_s)
    return 0


def compare(found, lines, entries, bases, grid_runs, grid_s, bisect_s) -> None:
    """Print each search line's grid and bisection break points and the runs used."""
    from brainslam_ti.benches.stress_report import format_value

    agree = total = 0
    for a in found["axes"]:
        show = lambda v: "holds" if v is None else format_value(a["axis"], v)  # noqa: E731
        for done in a["lines"]:
            (line,) = [ln for ln in lines if (ln.sweep, ln.axis, ln.fixed.get("relax"), list(ln.values))
                       == (a["sweep"], a["axis"], a["relax"], done["values"])]
            g, b = grid_break(entries, line, bases), done["break"]
            ok = g == b or (g is not None and b is not None and abs(line.values.index(b) - line.values.index(g)) <= 1)
            agree += ok
            total += 1
            print(f"  {a['sweep']:>16} {a['axis']:>20} relax={a['relax']!s:>5} to {show(line.values[-1]):>7}: grid "
                  f"{show(g):>7}  bisect {show(b):>7}  {'same within one step' if ok else 'DIFFERENT'}  "
                  f"(probes: {', '.join(f'{show(v)} in {n}' for v, _, n in done['probes'])})")
    print(f"{agree} of {total} search lines agree; runs: grid {grid_runs} in {grid_s:.0f} s, bisection {found['runs']} in "
          f"{bisect_s:.0f} s ({found['runs'] / grid_runs:.0%} of the grid's)")


if __name__ == "__main__":
    raise SystemExit(main())
