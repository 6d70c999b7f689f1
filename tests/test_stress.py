"""Stress bench: grid parsing, a 2 x 2 grid end to end, resume after an interruption."""

import csv
import math

import numpy as np
import pytest

from brainslam_ti.decoders.oracle import OracleConfig, oracle_decodes, oracle_stream
from brainslam_ti.decoders.perturb import CNN_LIKE, Perturbation, parse_noise
from brainslam_ti.benches.stress import DEFAULT_GRID, METRIC_COLUMNS, parse_grid, run_stress
from lap_session import lap_session

GRID = """
repeats = 1
[baseline]
noise = "pos=0.03"
relax = true
[[sweep]]
name = "two_by_two"
outlier_frac = [0.0, 0.2]
relax = [true, false]
"""


def test_parse_grid_products_and_units():
    cells, repeats = parse_grid(GRID)
    assert repeats == 1
    assert [c.sweep for c in cells] == ["baseline"] * 2 + ["two_by_two"] * 4
    assert [c.params["relax"] for c in cells[:2]] == [True, False]  # a baseline for each relaxation setting
    assert {(c.params["outlier_frac"], c.params["relax"]) for c in cells[2:]} == {(0.0, True), (0.0, False), (0.2, True), (0.2, False)}
    # every cell starts from the baseline's error model; a sweep's perturbation axes go on top of it
    assert all(c.noise == Perturbation(pos_noise_m=0.03) for c in cells)
    assert cells[0].on_top == Perturbation() and cells[-1].on_top == Perturbation(outlier_frac=0.2)
    cells, _ = parse_grid('[[sweep]]\ndirection_noise_deg = [90.0]\nturn_dir = [30.0]\n')
    assert cells[2].params["direction_noise_rad"] == pytest.approx(np.pi / 2)
    assert cells[2].params["turn_noise_rad"] == pytest.approx(np.pi / 6)  # the noise syntax's keys work too
    assert cells[0].noise == CNN_LIKE  # no baseline noise: the oracle's default
    with pytest.raises(ValueError, match="unknown grid axis 'colour'"):
        parse_grid("[[sweep]]\ncolour = [1]\n")
    with pytest.raises(ValueError, match="outlier_frac must be < 1"):
        parse_grid("[[sweep]]\noutlier_frac = [0.5, 1.0]\n")
    with pytest.raises(ValueError, match="put pos_noise_m into its noise string"):
        parse_grid("[baseline]\npos_noise_m = 0.03\n[[sweep]]\ngrid = [11]\n")
    # a stream with decoder noise is its own baseline: the caller passes no error model
    cells, _ = parse_grid(GRID, noise=Perturbation())
    assert cells[0].noise == Perturbation() and cells[-1].on_top == Perturbation(outlier_frac=0.2)


def test_default_grid_baseline_is_the_oracle_default():
    cells, repeats = parse_grid(DEFAULT_GRID)
    assert repeats == 3 and cells[0].noise == OracleConfig().noise == CNN_LIKE == parse_noise("cnn-like")
    assert len({c.key for c in cells}) == len(cells)
    # --oracle-noise replaces the grid's model in every cell
    white = parse_noise("white")
    assert all(c.noise == white for c in parse_grid(DEFAULT_GRID, noise=white)[0])
    by_sweep = {c.sweep: c for c in cells}
    assert by_sweep["direction_noise"].on_top.direction_noise_rad in (0.0, math.radians(20), math.radians(30))


def read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_two_by_two_grid_runs_and_resumes(tmp_path):
    session = lap_session(minutes=1.0)
    decodes = oracle_decodes(session, 0.064)
    out = tmp_path / "stress"
    rows = run_stress(decodes, session.maze, out, GRID, jobs=2, progress=False)
    assert len(rows) == 6
    first = read(out / "results.csv")
    assert len(first) == 6
    by = {(r["outlier_frac"], r["relax"]): {k: v for k, v in r.items()} for r in first if r["sweep"] == "two_by_two"}
    f = lambda cell, column: float(by[cell][column])  # noqa: E731
    # the perturbation reached the stream: 20 % outliers make the raw decodes much worse
    assert f(("0.2", "True"), "decoded_world_mae_cm") > 2 * f(("0.0", "True"), "decoded_world_mae_cm")
    # and the SLAM ran on it: on the clean stream the relaxed map is good, loop closures are correct events,
    # and every baseline of the same stream is in the row
    # the baseline stream is the one `map --decoder oracle` makes with that model and seed 1000 (repeat 0)
    same = oracle_stream(session, OracleConfig(noise=Perturbation(pos_noise_m=0.03), step_s=0.064, seed=1000))
    decoded_mae = 100 * np.hypot(same.x - same.ref_x, same.y - same.ref_y).mean()
    assert f(("0.0", "True"), "decoded_world_mae_cm") == pytest.approx(decoded_mae, rel=1e-4)
    assert all(r["noise"] == "none:pos=0.03" for r in first)
    clean = by[("0.0", "True")]
    assert f(("0.0", "True"), "final_world_mae_cm") < 5.0 and f(("0.0", "True"), "erroneous_links") == 0
    assert f(("0.0", "True"), "closure_events") > 0 and f(("0.0", "True"), "precision") > 0.9
    assert f(("0.0", "True"), "rts_smoother_world_mae_cm") < f(("0.2", "True"), "rts_smoother_world_mae_cm")
    assert set(METRIC_COLUMNS) <= set(clean)
    # the relaxation setting reached the SLAM: without it the map is the online pose, with it it moves
    assert f(("0.0", "False"), "final_world_mae_cm") == pytest.approx(f(("0.0", "False"), "online_world_mae_cm"))
    assert f(("0.2", "True"), "final_world_mae_cm") != pytest.approx(f(("0.2", "True"), "online_world_mae_cm"))
    summary = (out / "summary.md").read_text()
    assert "RTS smoother" in summary and "world frame" in summary
    assert (out / "summary.md").exists() and any(p.name.startswith("curve_") for p in out.iterdir())

    # interrupt: keep the header and two rows, plus a torn half line
    lines = (out / "results.csv").read_text().splitlines(keepends=True)
    (out / "results.csv").write_text("".join(lines[:3]) + lines[3][:20])
    rows = run_stress(decodes, session.maze, out, GRID, jobs=2, progress=False)
    second = read(out / "results.csv")
    assert len(second) == 6 and len({(r["key"], r["repeat"]) for r in second}) == 6
    assert second[:2] == first[:2]  # finished cells were kept, not redone (runtimes identical)


def test_slam_axes_change_only_what_they_name():
    from dataclasses import replace

    from brainslam_ti.slam.config import PRESETS, RatSLAMConfig
    from brainslam_ti.benches.stress import slam_config

    default = RatSLAMConfig()
    assert slam_config({}) == default
    assert slam_config({"relax": False}) == replace(default, relax_loops=0, final_relax_loops=0)
    assert slam_config({"loop_closure": False}) == PRESETS["no_loop_closure"] == replace(default, loop_closure=False)
    assert slam_config({"grid": 31, "match_distance_m": 0.1}) == replace(default, nx=31, ny=31, match_distance_m=0.1)


def test_bisection_finds_the_grid_break_with_a_third_of_the_runs(tmp_path):
    from brainslam_ti.benches.stress_report import aggregate, breaks
    from brainslam_ti.benches.stress_search import run_search

    gains = [round(0.02 * i, 2) for i in range(24)]  # one grid step: 2 % speed gain
    grid = f'repeats = 2\n[baseline]\nnoise = "pos=0.03"\n[[sweep]]\nname = "gain"\nspeed_gain = {gains}\nrelax = [false]\n'
    session = lap_session(minutes=1.0)
    decodes = oracle_decodes(session, 0.128)
    run_stress(decodes, session.maze, tmp_path / "grid", grid, jobs=2, progress=False)
    rows = read(tmp_path / "grid" / "results.csv")
    # the grid's break point: the smallest gain whose map breaks against the baseline without relaxation
    entries = aggregate(rows, parse_grid(grid)[0])
    base = next(e for e in entries if e["sweep"] == "baseline" and e["params"].get("relax", True) is False)
    grid_breaks = {e["params"]["speed_gain"]: bool(breaks(e, base)) for e in entries if e["sweep"] == "gain"}
    broken = sorted(v for v, b in grid_breaks.items() if b)
    assert broken and 0.02 < broken[0] < 0.45  # it breaks inside the range
    found = run_search(decodes, session.maze, tmp_path / "bisect", grid, jobs=2, progress=False, verdicts="exact")
    (axis,) = found["axes"]
    (line,) = axis["lines"]
    assert axis["axis"] == "speed_gain" and axis["relax"] is False
    assert axis["break"] in (broken[0], round(broken[0] + 0.02, 2))  # the grid's break or the next value out
    # probes are grid cells (same seeds): each early-stopped verdict is the grid's verdict over both repeats
    assert [(v, b) for v, b, _ in line["probes"]] == [(v, grid_breaks[v]) for v, _, _ in line["probes"]]
    assert all(n == 2 for v, b, n in line["probes"] if not b)  # a hold needs every repeat
    assert found["runs"] == 2 * 2 + sum(n for _, _, n in line["probes"])  # two baselines, both repeats
    assert found["grid_runs"] == len(rows) == 52
    assert found["runs"] <= found["grid_runs"] / 3
    assert len(read(tmp_path / "bisect" / "results.csv")) == found["runs"]
    assert "Break points by bisection" in (tmp_path / "bisect" / "summary.md").read_text()
    # resumed, the search replays its probes from results.csv and runs nothing new
    again = run_search(decodes, session.maze, tmp_path / "bisect", grid, jobs=2, progress=False, verdicts="exact")
    assert again == found and len(read(tmp_path / "bisect" / "results.csv")) == found["runs"]
    # confident verdicts: the same break point within one grid step, with no more runs than the exact ones
    sure = run_search(decodes, session.maze, tmp_path / "confident", grid, jobs=2, progress=False)
    assert sure["verdicts"] == "confident" and sure["runs"] <= found["runs"]
    assert sure["axes"][0]["break"] in (broken[0], round(broken[0] + 0.02, 2))


def test_early_stopped_verdict_equals_the_full_repeats_verdict():
    from brainslam_ti.benches.stress_report import breaks
    from brainslam_ti.benches.stress_search import verdict

    nan = math.nan
    base = {"final_world_mae_cm": 10.0, "erroneous_links": 2.0, "precision": 0.9}  # limits: 20 cm, 4 links, 0.8

    def runs(mae, links, precision):
        return {"final_world_mae_cm": list(mae), "erroneous_links": list(links), "precision": list(precision)}

    assert verdict(runs([61], [0], [1]), base, 3) is True  # 61 / 3 > 20 cm whatever the next two give
    assert verdict(runs([59], [0], [1]), base, 3) is None  # 59, 0, 0 would hold:
    assert verdict(runs([59, 0, 0], [0] * 3, [1] * 3), base, 3) is False
    assert verdict(runs([1], [13], [1]), base, 3) is True and verdict(runs([1], [12], [1]), base, 3) is None
    assert verdict(runs([1, 1], [0, 0], [0.3, 0.4]), base, 3) is True  # (0.3 + 0.4 + 1) / 3 < 0.8
    assert verdict(runs([1, 1], [0, 0], [0.8, 0.7]), base, 3) is None  # (0.8 + 0.7 + 1) / 3 > 0.8
    assert verdict(runs([nan], [nan], [nan]), base, 3) is None
    assert verdict(runs([0, 0], [0, 0], [1, 1]), base, 3) is None  # a hold is never certain before the last run
    # random run results, missing (NaN) runs included: an early verdict is the full verdict for every way the
    # remaining runs can turn out (the random one and the least breaking one), and None means the least breaking
    # completion holds (the search stops as early as the rules allow)
    rng = np.random.default_rng(0)
    early = 0
    for _ in range(3000):
        b = {"final_world_mae_cm": rng.uniform(5, 20), "erroneous_links": rng.uniform(0, 3), "precision": rng.uniform(0.5, 1)}
        full = runs(rng.exponential(15, 3), rng.poisson(3, 3).astype(float), rng.uniform(0.3, 1, 3))
        for m in full:
            full[m] = [nan if rng.random() < 0.15 else v for v in full[m]]

        def judged(r):  # the rules on the means over repeats, computed here with NumPy
            with np.errstate(all="ignore"):
                means = {m: float(np.nanmean(v)) if np.isfinite(v).any() else nan for m, v in r.items()}
            return bool(breaks(means, b))

        assert verdict(full, b, 3) is judged(full)
        for k in (1, 2):
            seen = {m: v[:k] for m, v in full.items()}
            mild = {m: v + [(1.0 if m == "precision" else 0.0) if np.isfinite(v).any() else nan] * (3 - k) for m, v in seen.items()}
            said = verdict(seen, b, 3)
            if said is None:
                assert judged(mild) is False
            else:
                early += 1
                assert said is True and judged(full) and judged(mild)
    assert early > 300


def test_pooled_spread_and_its_floors():
    from brainslam_ti.benches.stress_search import SPREAD_FLOOR, Spread

    cells = [{"final_world_mae_cm": [10.0, 14.0], "erroneous_links": [0.0, 0.0], "precision": [0.5, 0.9]},
             {"final_world_mae_cm": [20.0, 20.0, math.nan], "erroneous_links": [2.0], "precision": [0.7, 0.7, 0.7]}]
    spread = Spread.pooled(cells)
    # MAE: CV pooled over 1 + 1 degrees of freedom: ((10/12 - 1)^2 + (14/12 - 1)^2 + 0) / 2
    assert spread.values["final_world_mae_cm"] == pytest.approx(math.sqrt((2 * (2 / 12) ** 2) / 2))
    assert spread.values["erroneous_links"] == SPREAD_FLOOR["erroneous_links"]  # no spread seen: the floor
    assert spread.values["precision"] == pytest.approx(math.sqrt((0.2 ** 2 * 2) / 3))
    assert spread.sd("final_world_mae_cm", 30.0) == pytest.approx(30.0 * spread.values["final_world_mae_cm"])
    assert spread.sd("precision", 0.2) == spread.values["precision"]


def test_confident_verdicts_stop_early_and_agree_with_the_full_repeats():
    from brainslam_ti.benches.stress_report import breaks
    from brainslam_ti.benches.stress_search import Spread, verdict

    base = {"final_world_mae_cm": 10.0, "erroneous_links": 2.0, "precision": 0.9}  # limits: 20 cm, 4 links, 0.8
    spread = Spread({"final_world_mae_cm": 0.1, "erroneous_links": 0.1, "precision": 0.03})

    def runs(mae, links, precision):
        return {"final_world_mae_cm": list(mae), "erroneous_links": list(links), "precision": list(precision)}

    # one run far inside every limit holds; one near a limit waits; one far past it breaks (exact would wait)
    assert verdict(runs([8], [1], [0.95]), base, 3, spread) is False
    assert verdict(runs([8], [1], [0.95]), base, 3) is None
    assert verdict(runs([18], [1], [0.95]), base, 3, spread) is None
    assert verdict(runs([40], [1], [0.95]), base, 3, spread) is True and verdict(runs([40], [1], [0.95]), base, 3) is None
    # runs drawn with the assumed spread: the early verdict is the verdict over all repeats nearly always
    rng = np.random.default_rng(0)
    agree = early = total = 0
    for _ in range(4000):
        mean = {"final_world_mae_cm": rng.uniform(5, 40), "erroneous_links": rng.uniform(0.5, 8), "precision": rng.uniform(0.6, 1)}
        full = {m: list(mu + spread.sd(m, mu) * rng.normal(size=3)) for m, mu in mean.items()}
        truth = bool(breaks({m: float(np.mean(v)) for m, v in full.items()}, base))
        said = verdict({m: v[:1] for m, v in full.items()}, base, 3, spread)
        if said is not None:
            early += 1
            agree += said is truth
        total += 1
    assert early > 0.5 * total and agree >= 0.98 * early


def test_search_lines_cover_both_sides_and_booleans():
    from brainslam_ti.benches.stress import read_grid
    from brainslam_ti.benches.stress_search import search_lines

    grid = read_grid('[baseline]\nmatch_distance_m = 0.06\n[[sweep]]\nname = "g"\nspeed_gain = [-0.2, -0.1, 0.1, 0.3]\n'
                     'relax = [true, false]\n[[sweep]]\nname = "m"\nmatch_distance_m = [0.02, 0.1]\n'
                     '[[sweep]]\nname = "lc"\nloop_closure = [true, false]\n')
    lines = [(ln.sweep, ln.axis, ln.fixed.get("relax"), ln.ref, ln.values) for ln in search_lines(grid)]
    assert lines == [("g", "speed_gain", True, 0.0, (-0.1, -0.2)), ("g", "speed_gain", True, 0.0, (0.1, 0.3)),
                     ("g", "speed_gain", False, 0.0, (-0.1, -0.2)), ("g", "speed_gain", False, 0.0, (0.1, 0.3)),
                     ("m", "match_distance_m", None, 0.06, (0.02,)), ("m", "match_distance_m", None, 0.06, (0.1,)),
                     ("lc", "loop_closure", None, True, (False,))]


@pytest.mark.parametrize("text, message", [
    ('repeats = 0\n[[sweep]]\ngrid = [11]\n', "repeats must be a whole number >= 1, got 0"),
    ('[[sweep]]\nname = "s"\ngrid = ["x"]\n', "sweep 's': grid takes a whole number of pose cells >= 3, got 'x'"),
    ('[[sweep]]\nname = "s"\npos_noise_m = ["a"]\n', "sweep 's': pos_noise_m takes a finite number, got 'a'"),
    ('[[sweep]]\nname = "s"\nrelax = [1]\n', "sweep 's': relax takes true or false, got 1"),
    ('[[sweep]]\nname = "s"\nouter_frac = []\n', "sweep 's': axis outer_frac lists no values"),
    ('[baseline]\nmatch_distance_m = "far"\n[[sweep]]\ngrid = [11]\n', "[baseline]: match_distance_m takes a finite number"),
    ('[[sweep]\n', "the grid is not valid TOML"),
])
def test_bad_grids_are_refused_by_name(text, message):
    from brainslam_ti.benches.stress import GridError

    with pytest.raises(GridError) as exc:
        parse_grid(text)
    assert message in str(exc.value)


def test_non_positive_repeats_run_nothing(tmp_path):
    session = lap_session(minutes=0.5)
    for repeats in (0, -1):
        with pytest.raises(ValueError, match=f"repeats must be a whole number >= 1, got {repeats}"):
            run_stress(oracle_decodes(session, 0.128), session.maze, tmp_path / "out", GRID, repeats=repeats, progress=False)
    assert not (tmp_path / "out").exists()


def test_stress_usage_and_bad_grid_exit_codes(tmp_path, capsys):
    from brainslam_ti.cli import main

    path = tmp_path / "lap.h5"
    lap_session(minutes=0.5).save(path)
    out = tmp_path / "out"
    bad = tmp_path / "bad.toml"
    bad.write_text('[[sweep]]\nname = "s"\ngrid = ["x"]\n')
    cases = [(["--repeats", "-1"], 2, "--repeats: must be at least 1"), (["--repeats", "0"], 2, "must be at least 1"),
             (["--step", "0"], 2, "unrecognized arguments: --step 0"), (["--jobs", "0"], 2, "--jobs: must be at least 1"),
             (["--scheduler", "threads"], 2, "unknown scheduler 'threads'"),
             (["--grid", str(bad)], 3, "grid takes a whole number of pose cells >= 3, got 'x'")]
    for extra, code, message in cases:
        try:
            got = main(["stress", str(path), "--out", str(out), "--quiet", *extra])
        except SystemExit as exc:  # argparse's usage errors
            got = exc.code
        assert got == code, extra
        assert message in capsys.readouterr().err, extra
    assert not out.exists()  # nothing was run or written
