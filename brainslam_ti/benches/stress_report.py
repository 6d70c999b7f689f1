"""Tables, plots and break points of a stress-bench run (reads results.csv rows)."""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from ..runtime.atomic import atomic_path
from ..decoders.perturb import format_noise

#: A cell "breaks" against the baseline with the same relaxation setting (every rule is relative, so a noisy
#: baseline stream does not make every cell break) when its mean final-map MAE exceeds max(BREAK_MAE_FACTOR x
#: baseline, baseline + BREAK_MAE_CM), or it makes on average more than BREAK_LINKS_FACTOR x the baseline's
#: erroneous links plus BREAK_LINKS, or its loop-closure precision falls more than BREAK_PRECISION_DROP below
#: the baseline's.
BREAK_MAE_FACTOR = 2.0
BREAK_MAE_CM = 10.0
BREAK_LINKS_FACTOR = 1.5
BREAK_LINKS = 1.0
BREAK_PRECISION_DROP = 0.1
#: The range of one run's value of each metric a break rule reads (MAE and link counts are non-negative,
#: precision is a fraction): what lets a search stop repeating a probe once no further run can change its verdict.
BREAK_METRIC_RANGE = {"final_world_mae_cm": (0.0, math.inf), "erroneous_links": (0.0, math.inf), "precision": (0.0, 1.0)}

#: Columns of results.csv (see `evaluation.scoring.flat_row`) aggregated per cell. MAE is the final map's, in the world frame.
_METRICS = ("final_world_mae_cm", "final_rigid_mae_cm", "final_scale_factor", "precision", "recall", "recall_at_full_precision",
            "erroneous_links", "runtime_s", "decoded_world_mae_cm", "rts_smoother_world_mae_cm", "kalman_filter_world_mae_cm")


def as_number(v) -> float:
    if isinstance(v, str):
        if v in ("True", "False"):
            return float(v == "True")
        try:
            return float(v)
        except ValueError:
            return math.nan
    return float(v)


def mean_over_repeats(vals) -> float:
    """The mean of a metric over a cell's repeats, ignoring missing (NaN) runs; NaN when none is finite."""
    vals = np.asarray(vals, dtype=float)
    return float(np.nanmean(vals)) if np.isfinite(vals).any() else math.nan


def aggregate(rows: list[dict], cells: list) -> list[dict]:
    """One entry per cell present in rows: params, n repeats, mean and s.d. of each metric."""
    by_key = defaultdict(list)
    for r in rows:
        by_key[r["key"]].append(r)
    out = []
    for cell in cells:
        runs = by_key.get(cell.key)
        if not runs:
            continue
        entry = {"sweep": cell.sweep, "params": cell.params, "n": len(runs)}
        for m in _METRICS:
            vals = np.array([as_number(r[m]) for r in runs])
            entry[m] = mean_over_repeats(vals)
            entry[m + "_sd"] = float(np.nanstd(vals)) if np.isfinite(vals).sum() > 1 else 0.0
        out.append(entry)
    return out


def _varying(entries: list[dict]) -> list[str]:
    keys = entries[0]["params"].keys()
    return [k for k in keys if len({repr(e["params"][k]) for e in entries}) > 1]


def axis_label(axis: str) -> str:
    """Axis name as reported (cm, degrees)."""
    return {"pos_noise_m": "position noise", "outlier_frac": "outliers", "bias_m": "slow bias",
            "alias_radius_m": "aliasing radius", "speed_gain": "speed gain", "speed_noise_mps": "speed noise",
            "direction_noise_rad": "direction noise", "drop_frac": "dropped windows",
            "match_distance_m": "match distance", "grid": "pose grid"}.get(axis, axis)


def format_value(axis: str, v) -> str:
    """A value in report units: cm for metres, degrees for radians, % for fractions."""
    if isinstance(v, bool) or isinstance(v, str) and v in ("True", "False"):
        return "on" if v in (True, "True") else "off"
    x = as_number(v)
    if axis.endswith("_rad"):
        return f"{np.degrees(x):.0f} deg"
    if axis.endswith("_mps"):
        return f"{100 * x:g} cm/s"
    if axis.endswith("_m"):
        return f"{100 * x:g} cm"
    if axis.endswith("_frac") or axis == "speed_gain":
        return f"{100 * x:+g} %" if axis == "speed_gain" else f"{100 * x:g} %"
    return f"{x:g}"


def _show(params: dict) -> str:
    return ", ".join(f"{axis_label(k)} {format_value(k, v)}" for k, v in params.items())


def breaks(entry: dict, base: dict) -> list[str]:
    """Reasons a cell counts as broken against the baseline entry (empty list: it holds)."""
    why = []
    limits = break_limits(base)
    if entry["final_world_mae_cm"] > limits["final_world_mae_cm"][1]:
        why.append(f"MAE {entry['final_world_mae_cm']:.0f} cm")
    if entry["erroneous_links"] > limits["erroneous_links"][1]:
        why.append(f"{entry['erroneous_links']:.1f} erroneous links")
    if entry["precision"] < limits["precision"][1]:
        why.append(f"closure precision {entry['precision']:.2f}")
    return why


def break_limits(base: dict) -> dict[str, tuple[str, float]]:
    """The break rules against a baseline entry: metric -> ('>' or '<', limit); a cell breaks when the mean over
    its repeats of any of these metrics passes its limit."""
    mae = base["final_world_mae_cm"]
    return {"final_world_mae_cm": (">", max(BREAK_MAE_FACTOR * mae, mae + BREAK_MAE_CM)),
            "erroneous_links": (">", BREAK_LINKS_FACTOR * base["erroneous_links"] + BREAK_LINKS),
            "precision": ("<", base["precision"] - BREAK_PRECISION_DROP)}


def baselines(entries: list[dict]) -> list[dict]:
    """The baseline entries (the best cell when the rows hold none), the first one the grid's own."""
    return [e for e in entries if e["sweep"] == "baseline"] or [min(entries, key=lambda e: e["final_world_mae_cm"])]


def base_for(entry: dict, found: list[dict]) -> dict:
    """The baseline entry with the same relaxation setting as entry (else the first)."""
    relax = entry["params"].get("relax", True)
    return next((b for b in found if b["params"].get("relax", True) == relax), found[0])


def _summary_head(cells: list, found: list[dict]) -> list[str]:
    """The summary's opening lines: the baseline stream and its scores, and the break rule."""
    lines = ["# Stress bench summary", "", f"Baseline stream: {format_noise(cells[0].noise, 3)} error model; every "
             "sweep perturbs it further.", ""]
    for b in found:
        lines.append(f"Baseline ({_show(b['params'])}): final map MAE {b['final_world_mae_cm']:.1f} cm (world frame), "
                     f"{b['erroneous_links']:.1f} erroneous links, closure precision {b['precision']:.3f}, recall at 100 % "
                     f"precision {b['recall_at_full_precision']:.3f}; the same stream's RTS smoother "
                     f"{b['rts_smoother_world_mae_cm']:.1f} cm, Kalman filter {b['kalman_filter_world_mae_cm']:.1f} cm, "
                     f"decoded positions {b['decoded_world_mae_cm']:.1f} cm.")
    lines += ["",
             f"A configuration breaks when its mean MAE exceeds max({BREAK_MAE_FACTOR:g} x baseline, baseline + "
             f"{BREAK_MAE_CM:g} cm), it makes on average more than {BREAK_LINKS_FACTOR:g} x the baseline's erroneous links "
             f"(joining places > 20 cm apart in truth) plus {BREAK_LINKS:g}, or its loop-closure precision falls more than "
             f"{BREAK_PRECISION_DROP:g} below the baseline's. Each series "
             "is judged against the baseline with the same relaxation setting; means over repeats; the break point "
             "is the value nearest the baseline at which the map breaks.", ""]
    return lines


def _curve(plt, name: str, group: list[dict], axis: str, found: list[dict], out_dir: Path) -> list[str]:
    """curve_<name>.png of a 1-D sweep along `axis` (a series per relaxation setting) and its summary lines."""
    base = found[0]
    lines = []
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for relax in sorted({e["params"].get("relax") for e in group}, reverse=True):
        sub = sorted((e for e in group if e["params"].get("relax") == relax), key=lambda e: as_number(e["params"][axis]))
        x = [as_number(e["params"][axis]) for e in sub]
        label = "relaxation" if relax in (True, "True", None) else "no relaxation"
        ax[0].errorbar(x, [e["final_world_mae_cm"] for e in sub], yerr=[e["final_world_mae_cm_sd"] for e in sub], marker="o", capsize=3, label=label)
        if relax in (True, "True", None):
            ax[0].plot(x, [e["rts_smoother_world_mae_cm"] for e in sub], ls=":", marker="x", color="0.3",
                       label="RTS smoother of the same stream")
        ax[1].plot(x, [e["precision"] for e in sub], marker="o", label=f"precision ({label})")
        ax[1].plot(x, [e["recall"] for e in sub], marker="s", ls="--", label=f"recall ({label})")
        values = ", ".join(f"{format_value(axis, e['params'][axis])}: {e['final_world_mae_cm']:.1f}" for e in sub)
        if isinstance(sub[0]["params"][axis], bool):
            lines.append(f"- **{axis_label(axis)}** ({label}): MAE (cm) {values}.")
            continue
        ref = as_number(base["params"].get(axis, 0.0))
        nearest_first = sorted(sub, key=lambda e: abs(as_number(e["params"][axis]) - ref))
        first = next((e for e in nearest_first if breaks(e, base_for(e, found))), None)
        if first:
            lines.append(f"- **{axis_label(axis)}** ({label}): MAE (cm) {values}; breaks at "
                         f"{format_value(axis, first['params'][axis])} ({'; '.join(breaks(first, base_for(first, found)))}).")
        else:
            lines.append(f"- **{axis_label(axis)}** ({label}): MAE (cm) {values}; holds over the whole range.")
    ax[0].axhline(base["final_world_mae_cm"], color="0.5", ls=":", label="baseline")
    ax[0].set_xlabel(axis)
    ax[0].set_ylabel("final map MAE, world frame (cm)")
    ax[0].legend(fontsize=8)
    ax[1].set_xlabel(axis)
    ax[1].set_ylim(-0.05, 1.05)
    ax[1].set_ylabel("loop closure")
    ax[1].legend(fontsize=7)
    fig.suptitle(name)
    fig.tight_layout()
    fig.savefig(out_dir / f"curve_{name}.png", dpi=80)
    plt.close(fig)
    return lines


def _heatmap(plt, name: str, group: list[dict], a: str, b: str, found: list[dict], out_dir: Path) -> list[str]:
    """heatmap_<name>.png of a 2-D sweep over axes a and b (MAE and precision) and its summary line."""
    lines = []
    va = sorted({as_number(e["params"][a]) for e in group})
    vb = sorted({as_number(e["params"][b]) for e in group})
    grid = np.full((len(va), len(vb)), np.nan)
    prec = np.full_like(grid, np.nan)
    for e in group:
        i, j = va.index(as_number(e["params"][a])), vb.index(as_number(e["params"][b]))
        grid[i, j], prec[i, j] = e["final_world_mae_cm"], e["precision"]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for k, (data, title) in enumerate(((grid, "SLAM MAE (cm)"), (prec, "closure precision"))):
        im = ax[k].imshow(data, origin="lower", cmap="viridis" if k else "magma_r", aspect="auto")
        ax[k].set_xticks(range(len(vb)), [f"{v:g}" for v in vb])
        ax[k].set_yticks(range(len(va)), [f"{v:g}" for v in va])
        ax[k].set_xlabel(b)
        ax[k].set_ylabel(a)
        ax[k].set_title(title)
        for i in range(len(va)):
            for j in range(len(vb)):
                ax[k].text(j, i, f"{data[i, j]:.1f}" if k == 0 else f"{data[i, j]:.2f}", ha="center", va="center", color="w", fontsize=8)
        fig.colorbar(im, ax=ax[k])
    fig.tight_layout()
    fig.savefig(out_dir / f"heatmap_{name}.png", dpi=80)
    plt.close(fig)
    bad = [e for e in group if breaks(e, base_for(e, found))]
    if bad:
        edge = min(bad, key=lambda e: (as_number(e["params"][a]) / max(va) + as_number(e["params"][b]) / max(vb)))
        lines.append(f"- **{axis_label(a)} x {axis_label(b)}**: {len(bad)} of {len(group)} cells break; the mildest "
                     f"broken cell is {axis_label(a)} {format_value(a, edge['params'][a])}, {axis_label(b)} "
                     f"{format_value(b, edge['params'][b])} ({'; '.join(breaks(edge, base_for(edge, found)))}).")
    else:
        lines.append(f"- **{axis_label(a)} x {axis_label(b)}**: every cell holds (max MAE {np.nanmax(grid):.1f} cm).")
    return lines

def write_report(rows: list[dict], cells: list, out_dir: Path, extra: list[str] = ()) -> None:
    """Curves per 1-D sweep, heat maps per 2-D sweep, and summary.md with the break points (then the lines of
    `extra`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entries = aggregate(rows, cells)
    if not entries:
        return
    found = baselines(entries)
    lines = _summary_head(cells, found)
    sweeps = defaultdict(list)
    for e in entries:
        sweeps[e["sweep"]].append(e)
    for name, group in sweeps.items():
        if name == "baseline":
            continue
        axes = _varying(group)
        series_axis = "relax" if "relax" in axes and len(axes) > 1 else None
        main = [a for a in axes if a != series_axis]
        if len(main) == 1:
            lines += _curve(plt, name, group, main[0], found, out_dir)
        elif len(main) == 2:
            lines += _heatmap(plt, name, group, *main, found, out_dir)
        else:
            for e in group:
                lines.append(f"- {name} {e['params']}: MAE {e['final_world_mae_cm']:.1f} cm, precision {e['precision']:.2f}")
    runtime = np.mean([e["runtime_s"] for e in entries])
    lines += ["", f"{len(entries)} configurations, mean SLAM runtime {runtime:.1f} s per run."]
    lines += list(extra)
    with atomic_path(out_dir / "summary.md") as tmp:
        tmp.write_text("\n".join(lines) + "\n")
