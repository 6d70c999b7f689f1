"""Scoring a run: every SLAM mode and every baseline of one decode stream, the SLAM-against-baseline comparison,
and the one table of columns the `map` terminal table and the stress results share."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..decoders.decodes import Decodes
from ..geometry import align
from ..recording.maze import Maze
from .baselines import SKELETON_BASELINES, baseline_trajectories
from .closures import closure_events, place_recognition
from .config import EvalConfig
from .map_graph import erroneous_links, map_shape
from .trajectory import score_trajectories, trajectory_scores, valid_reference


#: The trajectories every run is scored on besides the SLAM's, by causality: the causal ones are compared
#: with the online SLAM pose, the offline ones with the final map (names as `baselines.baseline_trajectories`;
#: the skeleton HMM's only where a maze is given).
CAUSAL_BASELINES = ("decoded", "kalman_filter", "front_end", "grid_hmm_filter", "skeleton_hmm_filter")
OFFLINE_BASELINES = ("rts_smoother", "grid_hmm", "skeleton_hmm")


def evaluate_run(result, decodes: Decodes, maze: Maze | None, cfg: EvalConfig = EvalConfig()) -> dict:
    """Scores of one SLAM run (a `SlamResult`) against the decodes' reference: the online pose and the final
    map (`trajectory_scores`), the map's nodes (world frame and after the final map's rigid fit), links,
    closure events, the place-recognition curve of its view-cell input (when loop closure is on), and the map's
    shape on the skeleton."""
    ref_all = np.c_[decodes.ref_x, decodes.ref_y]
    valid = valid_reference(ref_all)
    renumber = np.full(len(ref_all), -1, dtype=np.int64)
    renumber[valid] = np.arange(valid.sum())
    t, ref = result.t[valid], ref_all[valid]
    out: dict = {"online": trajectory_scores(t, result.map_xy_online[valid], ref, cfg),
                 "final": trajectory_scores(t, result.map_xy[valid], ref, cfg), "scored_steps": int(valid.sum())}
    rigid = align(result.map_xy[valid], ref)
    node_xy = result.node_xy
    node_ref = ref_all[result.exp_step]
    node_ok = np.all(np.isfinite(node_ref), axis=1)
    out["nodes"] = {"count": int(len(node_xy))}
    if node_ok.sum() >= 2:
        world = np.linalg.norm(node_xy[node_ok] - node_ref[node_ok], axis=1)
        fitted = np.linalg.norm(rigid.apply(node_xy[node_ok]) - node_ref[node_ok], axis=1)
        out["nodes"].update({"world_mae_cm": 100 * float(world.mean()), "rigid_mae_cm": 100 * float(fitted.mean()),
                             "scale_factor": align(node_xy[node_ok], node_ref[node_ok], with_scale=True).scale})
    src, dst = np.asarray(result.link_source, dtype=np.int64), np.asarray(result.link_target, dtype=np.int64)
    scored = node_ok[src] & node_ok[dst]
    out["links"] = {"count": int(len(src)), "loop_closing": int(result.n_loop_links),
                    "erroneous": erroneous_links(src[scored], dst[scored], np.nan_to_num(node_ref), result.exp_step, cfg)}
    steps = np.flatnonzero(result.revisit & valid)
    matched = renumber[result.loop_closure_step[steps]]
    ok = matched >= 0
    events_cfg = replace(cfg, match_radius_m=result.config.get("match_distance_m", cfg.match_radius_m))
    out["loop_closure"] = closure_events(t, ref, renumber[steps[ok]], matched[ok], events_cfg)
    if result.config.get("loop_closure", True) and result.config.get("view_templates", "position") == "position":
        out["place_recognition"] = place_recognition(t, ref, result.template_xy[valid], events_cfg)
    if maze is not None:
        out["shape"] = map_shape(rigid.apply(node_xy), src, dst, maze, cfg)
    out["alignment"] = {"rotation": rigid.rotation.tolist(), "translation_m": rigid.translation.tolist()}
    out["runtime_s"] = float(result.timings.get("total_s", float("nan")))
    out["reseeds"] = int(result.n_reseeds)
    return out


def comparison(baselines: dict[str, dict], mode: dict, metric: str = "world_mae_cm", uses_skeleton: bool = False) -> dict:
    """The two questions the bench exists for, on `metric`: does the online SLAM pose beat the best causal
    baseline, and does the final map beat the best offline one (each given exactly the SLAM's decodes, and the
    maze skeleton only when the SLAM used it too: SKELETON_BASELINES count only with uses_skeleton)?"""
    out = {}
    for label, slam_key, names in (("online_vs_causal", "online", CAUSAL_BASELINES), ("final_vs_offline", "final", OFFLINE_BASELINES)):
        present = [n for n in names if n in baselines and (uses_skeleton or n not in SKELETON_BASELINES)]
        if not present:
            continue
        best = min(present, key=lambda n: baselines[n][metric])
        slam = mode[slam_key][metric]
        out[label] = {"metric": metric, "slam": slam, "best_baseline": best, "baseline": baselines[best][metric],
                      "slam_better": bool(slam < baselines[best][metric])}
    return out


def score_run(results: dict, decodes: Decodes, maze: Maze | None, cfg: EvalConfig = EvalConfig(),
              main: str = "full") -> tuple[dict, dict[str, np.ndarray]]:
    """Every mode and every baseline of one decode stream, scored the same ways (see `brainslam_ti.evaluation.trajectory`, `closures`, `map_graph`):
    {'baselines': {name: scores}, 'kalman': its fitted noise, 'modes': {name: scores}, 'comparison': the
    `main` mode against the best causal and offline baselines, the skeleton HMM's among them when the `main`
    run's config says 'skeleton_used'}, and the baseline trajectories. The baselines get exactly the decodes the
    SLAM got; the front-end baseline is the `main` run's own front end."""
    trajectories, tracks = baseline_trajectories(decodes, results[main].front_xy, maze=maze)
    ref = np.c_[decodes.ref_x, decodes.ref_y]
    out = {"baselines": score_trajectories(decodes.t, trajectories, ref, cfg),
           "kalman": {"pos_sd_m": tracks.pos_sd_m, "vel_sd_mps": tracks.vel_sd_mps, "rejected": tracks.rejected},
           "modes": {name: evaluate_run(r, decodes, maze, cfg) for name, r in results.items()}}
    out["comparison"] = comparison(out["baselines"], out["modes"][main], uses_skeleton=bool(results[main].config.get("skeleton_used")))
    return out, trajectories


def running_medians(results: dict, baselines: dict[str, np.ndarray], ref: np.ndarray, running: np.ndarray) -> dict:
    """The median world-frame error (cm) over the (N,) bool `running` steps (see `EvalConfig.running_speed_mps`) of
    every baseline trajectory (N, 2) m and of every run's final map and online pose against ref (N, 2) m:
    {'steps': count, 'baselines': {name: cm}, 'modes': {name: {'final': cm, 'online': cm}}}; None where no step
    runs. The real-data target compares these (a real rat's test segment is mostly rest off the track)."""
    use = np.asarray(running, dtype=bool) & np.all(np.isfinite(ref), axis=1)

    def median(xy: np.ndarray) -> float | None:
        return 100 * float(np.median(np.linalg.norm(np.asarray(xy)[use] - ref[use], axis=1))) if use.any() else None

    return {"steps": int(use.sum()), "baselines": {name: median(xy) for name, xy in baselines.items()},
            "modes": {name: {"final": median(r.map_xy), "online": median(r.map_xy_online)} for name, r in results.items()}}


#: One table of what a run reports, used by the `map` terminal table and the stress results:
#: column name -> (path inside a mode's scores, label, format). Trajectory columns apply to every trajectory.
TRAJECTORY_COLUMNS = {
    "world_mae_cm": ("MAE world", "{:.1f}"), "world_rmse_cm": ("RMSE world", "{:.1f}"),
    "rigid_mae_cm": ("MAE rigid", "{:.1f}"), "rigid_rmse_cm": ("ATE rigid", "{:.1f}"),
    "scale_factor": ("scale", "{:.3f}"), "rpe_m_cm": ("RPE /1 m", "{:.1f}"), "rpe_10s_cm": ("RPE /10 s", "{:.1f}"),
}
MAP_COLUMNS = {
    "experiences": (("nodes", "count"), "experiences", "{:d}"),
    "links": (("links", "count"), "links", "{:d}"),
    "erroneous_links": (("links", "erroneous"), "erroneous links", "{:d}"),
    "closure_events": (("loop_closure", "events"), "closure events", "{:d}"),
    "precision": (("loop_closure", "precision"), "closure precision", "{:.3f}"),
    "recall": (("loop_closure", "recall"), "closure recall", "{:.3f}"),
    "recall_at_full_precision": (("place_recognition", "recall_at_full_precision"), "recall @ 100 % precision", "{:.3f}"),
    "link_to_skeleton_cm": (("shape", "link_to_skeleton_cm"), "link-to-skeleton (cm)", "{:.1f}"),
    "skeleton_coverage": (("shape", "skeleton_coverage"), "skeleton covered", "{:.2f}"),
    "runtime_s": (("runtime_s",), "runtime (s)", "{:.1f}"),
}


def lookup(d: dict, path: tuple):
    """d[path[0]][path[1]]...; None where a key is missing."""
    for key in path:
        d = d.get(key) if isinstance(d, dict) else None
    return d


def flat_row(mode: dict, baselines: dict[str, dict] | None = None) -> dict:
    """One flat row of a mode's scores (`online_*`, `final_*` trajectory columns and MAP_COLUMNS) plus, with
    baselines, `<baseline>_<column>` for each: the stress bench's results.csv row."""
    row = {f"{part}_{c}": mode[part][c] for part in ("online", "final") for c in TRAJECTORY_COLUMNS}
    row.update({name: lookup(mode, path) for name, (path, _, _) in MAP_COLUMNS.items()})
    for name, scores in (baselines or {}).items():
        row.update({f"{name}_{c}": scores[c] for c in TRAJECTORY_COLUMNS})
    return row


def flat_columns(baselines=CAUSAL_BASELINES + OFFLINE_BASELINES) -> list[str]:
    """The keys of `flat_row` with those baselines, in order."""
    return ([f"{part}_{c}" for part in ("online", "final") for c in TRAJECTORY_COLUMNS] + list(MAP_COLUMNS)
            + [f"{name}_{c}" for name in baselines for c in TRAJECTORY_COLUMNS])


def _cell(value, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "-"
    return fmt.format(value)


def format_metrics(metrics: dict) -> str:
    """The terminal tables of a `map` run (cm unless stated): every trajectory with the same columns, causal
    ones beside the online SLAM poses and offline ones beside the final maps; then the maps per mode."""
    modes, base = metrics.get("modes", {}), metrics.get("baselines", {})
    head = f"{'':<28}" + "".join(f"{label:>12}" for label, _ in TRAJECTORY_COLUMNS.values())
    lines = [f"{metrics['source']['decoder']} decodes, {metrics['steps']} steps over {metrics['duration_s']:.0f} s "
             f"({metrics['segment']} segment); world = no alignment, rigid = after a rigid fit"]

    def block(title: str, rows: list[tuple[str, dict]]) -> None:
        lines.extend(["", title, head])
        for name, scores in rows:
            lines.append(f"{name:<28}" + "".join(f"{_cell(scores.get(c), fmt):>12}" for c, (_, fmt) in TRAJECTORY_COLUMNS.items()))

    def label(name: str) -> str:
        return f"{name}*" if name in SKELETON_BASELINES else name

    block("causal (online) estimates", [(label(n), base[n]) for n in CAUSAL_BASELINES if n in base]
          + [(f"{m} (online)", s["online"]) for m, s in modes.items() if "online" in s])
    block("offline estimates", [(label(n), base[n]) for n in OFFLINE_BASELINES if n in base]
          + [(f"{m} (final map)", s["final"]) for m, s in modes.items() if "final" in s])
    if any(n in base for n in SKELETON_BASELINES):
        lines.append("* uses the maze skeleton: compared only with a back end that uses it too")
    names = list(modes)
    lines.extend(["", f"{'maps':<28}" + "".join(f"{n:>16}" for n in names)])
    for path, label, fmt in MAP_COLUMNS.values():
        cells = [_cell(lookup(modes[n], path), fmt) for n in names]
        if any(c != "-" for c in cells):
            lines.append(f"{label:<28}" + "".join(f"{c:>16}" for c in cells))
    running = metrics.get("running")
    if running and running["steps"]:
        cells = [f"{n}{'*' if n in SKELETON_BASELINES else ''} {_cell(v, '{:.1f}')}" for n, v in running["baselines"].items()]
        cells += [f"{m} final {_cell(v['final'], '{:.1f}')} / online {_cell(v['online'], '{:.1f}')}" for m, v in running["modes"].items()]
        lines.extend(["", f"median error while running ({running['steps']} steps, cm, world): " + ", ".join(cells)])
    for label, c in metrics.get("comparison", {}).items():
        verdict = "beats" if c["slam_better"] else "does not beat"
        lines.append(f"{label.replace('_', ' ')}: SLAM {c['slam']:.1f} cm {verdict} {c['best_baseline']} "
                     f"{c['baseline']:.1f} cm ({c['metric']})")
    return "\n".join(lines)
