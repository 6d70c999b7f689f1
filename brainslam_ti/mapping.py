"""`brainslam-ti map`: session -> decodes -> RatSLAM (every mode) -> metrics, maps and report in one folder.

Nothing is half-written in the output folder: every file is produced in a staging folder beside it and moved in
only when the whole run has succeeded.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .decodes import Decodes
from .evaluate import EvalConfig, align, slam_metrics
from .maze import Maze
from .oracle import OracleConfig, oracle_decodes
from .render import render_map, render_report
from .session import Session
from .slam.config import RatSLAMConfig
from .slam.ratslam import RatSLAM, SlamResult

#: The SLAM modes every run reports side by side: name -> config.
MODES = {
    "improved": RatSLAMConfig(),
    "paper": RatSLAMConfig.paper(),
    "no_loop_closure": RatSLAMConfig.no_loop_closure(),
}


@dataclass(frozen=True)
class MapConfig:
    """decoder: 'cnn' or 'oracle'; segment: 'test' (last 1 - train_fraction) or 'all' (None: 'test' for the CNN,
    'all' for the oracle); mode: the SLAM mode drawn in map.png ('improved' or 'paper'); preset: CNN preset;
    model: a trained model to use instead of training one; slam: overrides for every mode's RatSLAMConfig."""

    decoder: str = "cnn"
    oracle: OracleConfig = OracleConfig()
    segment: str | None = None
    mode: str = "improved"
    preset: str = "cpu"
    epochs: int | None = None
    train_minutes: float | None = None
    model: Path | None = None
    train_fraction: float = 0.8
    slam: dict = field(default_factory=dict)
    evaluation: EvalConfig = EvalConfig()

    def __post_init__(self) -> None:
        if self.decoder not in ("cnn", "oracle"):
            raise ValueError(f"decoder must be 'cnn' or 'oracle', got {self.decoder!r}")
        if self.segment not in (None, "test", "all"):
            raise ValueError(f"segment must be 'test' or 'all', got {self.segment!r}")
        if self.mode not in ("improved", "paper"):
            raise ValueError(f"mode must be 'improved' or 'paper', got {self.mode!r}")

    @property
    def resolved_segment(self) -> str:
        return self.segment or ("all" if self.decoder == "oracle" else "test")


def get_decodes(session_path: Path, session: Session, cfg: MapConfig, out_dir: Path, stage: Path, progress: bool) -> tuple[Decodes, dict]:
    """The decode stream for SLAM and a JSON-able description of where it came from.

    The CNN path trains into out_dir/model.pt (resumed / reused on later runs) unless cfg.model is given, and
    writes decodes.csv, the decoder table and its plots into `stage`.
    """
    if cfg.decoder == "oracle":
        start = cfg.train_fraction * session.duration_s if cfg.resolved_segment == "test" else 0.0
        decodes = oracle_decodes(session, cfg.oracle, start_s=start)
        decodes.to_csv(stage / "decodes.csv")
        return decodes, {"decoder": "oracle", **asdict(cfg.oracle)}
    from .decoder.infer import run_decode
    from .decoder.train import train_decoder

    model = cfg.model
    if model is None:
        model = out_dir / "model.pt"
        train_decoder(session, model, preset=cfg.preset, epochs=cfg.epochs, minutes=cfg.train_minutes, progress=progress)
    table = run_decode(session, model, stage / "decodes.csv", segment=cfg.resolved_segment,
                       table_path=stage / "decoder_table.json", progress=progress)
    return Decodes.from_csv(stage / "decodes.csv"), {"decoder": "cnn", "model": str(model), "preset": cfg.preset, "table": table}


def _trajectory_rows(result: SlamResult, decodes: Decodes, aligned: np.ndarray | None) -> np.ndarray:
    cols = [np.arange(len(result.t)), result.t, result.map_xy[:, 0], result.map_xy[:, 1], result.map_theta]
    nan = np.full(len(result.t), np.nan)
    cols += [aligned[:, 0], aligned[:, 1]] if aligned is not None else [nan, nan]
    cols += [decodes.ref_x, decodes.ref_y] if decodes.has_reference else [nan, nan]
    return np.column_stack(cols)


def _write_csv(path: Path, header: str, rows: np.ndarray) -> None:
    np.savetxt(path, rows, delimiter=",", header=header, comments="", fmt="%.6f")


def experience_map_json(result: SlamResult) -> dict:
    r = result
    return {
        "units": {"x": "m", "y": "m", "theta": "rad", "distance": "m", "heading": "rad", "facing": "rad", "t": "s",
                  "count": "measurements averaged into the link"},
        "frame": "map frame as SLAM built it, no alignment: it starts at the first decoded position and heading "
                 "(with position priors it is held to the decoded positions' world frame)",
        "nodes": [
            {"id": i, "x": float(r.exp_x[i]), "y": float(r.exp_y[i]), "theta": float(r.exp_theta[i]),
             "view_cell": int(r.exp_view_cell[i]), "step": int(r.exp_step[i]), "t": float(r.t[r.exp_step[i]])}
            for i in range(len(r.exp_x))
        ],
        "links": [
            {"source": int(r.link_source[k]), "target": int(r.link_target[k]), "distance": float(r.link_distance[k]),
             "heading": float(r.link_heading[k]), "facing": float(r.link_facing[k]), "t": float(r.link_time[k]),
             "count": int(r.link_count[k])}
            for k in range(len(r.link_source))
        ],
    }


def evaluate_run(result: SlamResult, decodes: Decodes, maze: Maze | None, cfg: EvalConfig) -> dict:
    """Metrics of one SLAM run against the decodes' reference."""
    ref = np.c_[decodes.ref_x, decodes.ref_y]
    out = slam_metrics(
        t=result.t, map_xy=result.map_xy, ref_xy=ref, decoded_xy=np.c_[decodes.x, decodes.y],
        node_xy=result.node_xy, node_step=result.exp_step, link_src=result.link_source, link_dst=result.link_target,
        matched_step=result.loop_closure_step, maze=maze, cfg=cfg,
    )
    out["runtime_s"] = result.timings["total_s"]
    out["reseeds"] = result.n_reseeds
    return out


def run_map(session_path: str | Path, out_dir: str | Path, cfg: MapConfig = MapConfig(), fs: float | None = None,
            metres_per_unit: float = 1.0, progress: bool = True) -> dict:
    """Run the whole stack; returns the metrics dict also written to out_dir/metrics.json."""
    session_path = Path(session_path)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".staging-", dir=out_dir))
    try:
        with Session.load(session_path, fs=fs, metres_per_unit=metres_per_unit) as session:
            t0 = time.perf_counter()
            decodes, source = get_decodes(session_path, session, cfg, out_dir, stage, progress)
            maze = session.maze
        decode_s = time.perf_counter() - t0
        results = {}
        for name, base in MODES.items():
            slam_cfg = replace(base, **cfg.slam)
            results[name] = RatSLAM(slam_cfg).run(decodes, progress=progress)
        metrics: dict = {"session": str(session_path), "source": source, "segment": cfg.resolved_segment,
                         "steps": len(decodes), "duration_s": float(decodes.t[-1] - decodes.t[0]),
                         "decode_s": decode_s, "drawn_mode": cfg.mode, "modes": {}}
        if decodes.has_reference:
            for name, result in results.items():
                metrics["modes"][name] = evaluate_run(result, decodes, maze, cfg.evaluation)
        else:
            metrics["modes"] = {name: {"runtime_s": r.timings["total_s"]} for name, r in results.items()}

        result = results[cfg.mode]
        node_xy = result.node_xy
        links = (result.link_source, result.link_target)
        aligned = None
        if decodes.has_reference:
            ref = np.c_[decodes.ref_x, decodes.ref_y]
            valid = np.all(np.isfinite(ref), axis=1)
            rigid = align(result.map_xy[valid], ref[valid])
            aligned = rigid.apply(result.map_xy)
            inverse_maze = None
            if maze is not None:
                # draw the skeleton in the map frame: invert the map -> truth alignment
                back = (maze.nodes - rigid.translation) @ rigid.rotation
                inverse_maze = Maze(maze.name, back, maze.edges)
            render_map(stage / "map.png", rigid.apply(node_xy), *links, path_xy=aligned, maze=maze,
                       title=f"{cfg.mode} map, aligned to truth")
            render_map(stage / "map_raw.png", node_xy, *links, path_xy=result.map_xy,
                       maze=inverse_maze, title=f"{cfg.mode} map as built (skeleton drawn in the map frame)")
            closures = np.flatnonzero(result.revisit)
            render_report(stage / "report.png", result.t, aligned, np.c_[decodes.ref_x, decodes.ref_y],
                          np.c_[decodes.x, decodes.y], (decodes.speed, decodes.ref_speed),
                          (decodes.direction, decodes.ref_direction), closures, maze=maze,
                          title=f"{session_path.name}: {source['decoder']} decodes, {cfg.mode} SLAM")
        else:
            render_map(stage / "map.png", node_xy, *links, path_xy=result.map_xy, title=f"{cfg.mode} map")
            render_map(stage / "map_raw.png", node_xy, *links, path_xy=result.map_xy, title=f"{cfg.mode} map")
        (stage / "experience_map.json").write_text(json.dumps(experience_map_json(result), indent=1))
        _write_csv(stage / "trajectory.csv", "step,t,x,y,theta,aligned_x,aligned_y,ref_x,ref_y",
                   _trajectory_rows(result, decodes, aligned))
        (stage / "metrics.json").write_text(json.dumps(metrics, indent=2, default=float))
        for item in stage.iterdir():
            os.replace(item, out_dir / item.name)
        return metrics
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def format_metrics(metrics: dict) -> str:
    """The terminal table: one column per SLAM mode, in cm unless stated."""
    modes = metrics["modes"]
    names = list(modes)
    rows = [("SLAM MAE (cm)", ("trajectory", "mae_cm"), "{:.1f}"), ("SLAM RMSE / ATE (cm)", ("trajectory", "rmse_cm"), "{:.1f}"),
            ("scale factor", ("trajectory", "scale_factor"), "{:.3f}"), ("node MAE (cm)", ("nodes", "mae_cm"), "{:.1f}"),
            ("experiences", ("nodes", "count"), "{:d}"), ("links", ("links", "count"), "{:d}"),
            ("erroneous links", ("links", "erroneous"), "{:d}"), ("loop closures", ("loop_closure", "closures"), "{:d}"),
            ("closure precision", ("loop_closure", "precision"), "{:.3f}"), ("closure recall", ("loop_closure", "recall"), "{:.3f}"),
            ("link-to-skeleton (cm)", ("shape", "link_to_skeleton_cm"), "{:.1f}"), ("skeleton covered", ("shape", "skeleton_coverage"), "{:.2f}"),
            ("decoded-position MAE (cm)", ("decoded_positions", "mae_cm"), "{:.1f}"), ("runtime (s)", ("runtime_s",), "{:.1f}")]
    lines = [f"{metrics['source']['decoder']} decodes, {metrics['steps']} steps over {metrics['duration_s']:.0f} s ({metrics['segment']} segment)",
             f"{'':<27}" + "".join(f"{n:>16}" for n in names)]
    for label, path, fmt in rows:
        cells = []
        for n in names:
            v = modes[n]
            for key in path:
                v = v.get(key) if isinstance(v, dict) else None
            cells.append(fmt.format(v) if v is not None else "-")
        if any(c != "-" for c in cells):
            lines.append(f"{label:<27}" + "".join(f"{c:>16}" for c in cells))
    return "\n".join(lines)
