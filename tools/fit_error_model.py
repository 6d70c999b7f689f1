"""Fit the cnn-like decode error model to a CNN's decodes of a session, and check how well it reproduces them.

    .venv/bin/python tools/fit_error_model.py SESSION --decodes decodes.csv [--json fit.json]
    .venv/bin/python tools/fit_error_model.py SESSION --model model.pt        (decodes the test segment first)

decodes.csv is what `brainslam-ti map` or `brainslam-ti decode` writes: t, x, y, speed, direction and the ref_*
columns. The fit (`brainslam_ti.decoders.error_fit.fit_cnn_like`) measures the errors against the reference
(`error_statistics`: position error s.d., autocorrelation time, bias-map variance, tail fraction and stretch
length, speed gain, speed error s.d. and time, direction error s.d. near turns and away from them, direction
error time), then simulates the model on the same reference stream and corrects each parameter until the
simulated statistics land on the measured ones. It prints the fitted parameters, the measured vs simulated
table (a simulated statistic within 20 % of the measured one passes; the speed gain is compared as 1 + gain),
the same table for the current defaults (`perturb.CNN_LIKE`), and the fit as a --oracle-noise string.

Fit only on tuning sessions (generator seed < 100): seeds >= 1000 are held out for reporting, and the tool
refuses any generated session of seed >= 100. The defaults in perturb.CNN_LIKE came from (a realistic
session; perturb.CNN_LIKE_STATIONARY from the same commands on the generator before its realism effects):

    .venv/bin/python -m synth.generate --out seed1.h5 --seed 1
    .venv/bin/brainslam-ti train seed1.h5 --out seed1.pt --epochs 32 --quiet
    .venv/bin/python tools/fit_error_model.py seed1.h5 --model seed1.pt
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

from brainslam_ti.runtime.atomic import atomic_path  # noqa: E402
from brainslam_ti.decoders.decodes import Decodes  # noqa: E402
from brainslam_ti.decoders.error_fit import (  # noqa: E402
    STATISTICS, FitConfig, fit_cnn_like, reference_stream, simulated_statistics,
)
from brainslam_ti.decoders.perturb import CNN_LIKE, FIELDS, NOISE_KEYS, format_noise  # noqa: E402
from brainslam_ti.recording.session import Session  # noqa: E402

#: A simulated statistic within this fraction of the measured one matches.
TOLERANCE = 0.2


def report_value(name: str, value: float) -> float:
    """A statistic or parameter in report units: cm, cm^2, cm/s, degrees, % (gains and fractions), s, 1/s."""
    if name.endswith("_m2"):
        return 1e4 * value
    if name.endswith("_mps") or name.endswith("_m"):
        return 100 * value
    if name.endswith("_rad"):
        return math.degrees(value)
    if name.endswith("_frac") or name == "speed_gain":
        return 100 * value
    return value


def miss(name: str, measured: float, simulated: float) -> float:
    """Relative miss of a simulated statistic (the gain as 1 + gain, a variance as its square root)."""
    if name == "speed_gain":
        measured, simulated = 1 + measured, 1 + simulated
    if name.endswith("_m2"):
        measured, simulated = math.sqrt(max(measured, 0.0)), math.sqrt(max(simulated, 0.0))
    return abs(simulated - measured) / abs(measured) if measured else (0.0 if simulated == 0 else math.inf)


def table(measured: dict, simulated: dict, title: str, spread: dict | None = None) -> tuple[str, bool]:
    """A markdown table of measured vs simulated statistics (with the s.d. of one simulated stream, if given)
    and whether every one is within TOLERANCE."""
    sd_head = " | s.d. of one simulated stream" if spread else ""
    lines = [f"| statistic | CNN (measured) | {title} (mean over seeds){sd_head} | miss |",
             "|---|---|---|---|" + ("---|" if spread else "")]
    ok = True
    for name, label in STATISTICS.items():
        m = miss(name, measured[name], simulated[name])
        ok &= m <= TOLERANCE
        sd = f" | {report_value(name, spread[name]):.2g}" if spread else ""
        lines.append(f"| {label} | {report_value(name, measured[name]):.3g} | {report_value(name, simulated[name]):.3g}{sd} | "
                     f"{100 * m:.0f} %{'' if m <= TOLERANCE else ' (> 20 %)'} |")
    return "\n".join(lines), ok


def parameters(fit, default) -> str:
    """The fitted and default parameters as a markdown table, in the spec keys' units."""
    key_of = {field: key for key, (field, _) in NOISE_KEYS.items()}
    lines = ["| parameter | key | fitted | default |", "|---|---|---|---|"]
    for field in FIELDS:
        f, d = getattr(fit, field), getattr(default, field)
        if f or d:
            factor = NOISE_KEYS[key_of[field]][1]
            lines.append(f"| {field} | {key_of[field]} | {f / factor:.4g} | {d / factor:.4g} |")
    return "\n".join(lines)


def load_decodes(args: argparse.Namespace) -> Decodes:
    if args.decodes is not None:
        return Decodes.from_csv(args.decodes)
    from brainslam_ti.pipelines.decode import decode_and_score

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "decodes.csv"
        decode_and_score(args.session, args.model, out, segment="test", plots=False, progress=False)
        return Decodes.from_csv(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("session", type=Path, help="the session the decodes are of (its maze; a tuning seed)")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--decodes", type=Path, help="decodes.csv with ref_* columns (from brainslam-ti map / decode)")
    source.add_argument("--model", type=Path, help="a trained model: decode the session's test segment with it")
    p.add_argument("--iterations", type=int, default=FitConfig.iterations, help="simulate-and-correct rounds (default %(default)s)")
    p.add_argument("--check-seeds", type=int, default=200,
                   help="simulated streams (seeds 0..N-1) the fit and the defaults are checked on (default %(default)s)")
    p.add_argument("--json", type=Path, default=None, help="write the fit, both statistics and the tables here")
    args = p.parse_args(argv)
    if args.iterations < 0 or args.check_seeds < 1:
        p.error(f"--iterations must be >= 0 and --check-seeds >= 1, got {args.iterations} and {args.check_seeds}")
    missing = [str(f) for f in (args.session, args.decodes, args.model) if f is not None and not f.is_file()]
    if missing:
        p.error(f"no such file: {', '.join(missing)}")
    try:
        with Session.load(args.session) as session:
            seed = session.summary().get("seed")
            maze = session.maze
    except ValueError as exc:  # every data error of the package is one (SessionError, MazeError, ...)
        print(f"{p.prog}: bad data: {exc}", file=sys.stderr)
        return 3
    if seed is not None and int(seed) >= 100:
        p.error(f"{args.session} is a generated session of seed {seed}: fit only on tuning seeds (< 100); "
                "seeds >= 1000 are held out for reporting")
    if maze is None:
        p.error(f"{args.session} has no maze skeleton")
    try:
        decodes = load_decodes(args)
    except ValueError as exc:
        print(f"{p.prog}: bad data: {exc}", file=sys.stderr)
        return 3
    cfg = FitConfig(iterations=args.iterations)
    fit, measured, _ = fit_cnn_like(decodes, maze, cfg)
    check = range(args.check_seeds)
    simulated, spread = simulated_statistics(reference_stream(decodes), fit, maze, check)
    defaults, _ = simulated_statistics(reference_stream(decodes), CNN_LIKE, maze, check)
    fit_table, fit_ok = table(measured, simulated, "simulated from the fit", spread)
    default_table, default_ok = table(measured, defaults, "simulated from perturb.CNN_LIKE")
    text = "\n\n".join([
        f"Error model fit: {args.session} (seed {seed}), {len(decodes)} decodes "
        f"{decodes.t[0]:.1f}-{decodes.t[-1]:.1f} s; fitted in {args.iterations} rounds of {len(cfg.seeds)} simulated "
        f"streams each; checked on {args.check_seeds} streams simulated on the decodes' own reference (seeds "
        f"0-{args.check_seeds - 1}); {int(measured['tail_stretches'])} tail stretch(es) measured, "
        f"{int(simulated['tail_stretches'])} simulated.",
        parameters(fit, CNN_LIKE),
        fit_table + f"\n\nEvery statistic of the fit within {100 * TOLERANCE:g} %: {'yes' if fit_ok else 'no'}.",
        default_table + f"\n\nEvery statistic of the defaults within {100 * TOLERANCE:g} %: {'yes' if default_ok else 'no'}.",
        f"As --oracle-noise (3 digits): {format_noise(fit, digits=3)}",
    ])
    print(text)
    if args.json is not None:
        with atomic_path(args.json) as tmp:
            tmp.write_text(json.dumps({"session": str(args.session), "seed": seed, "fit": asdict(fit),
                                            "measured": measured, "simulated": simulated, "defaults": defaults,
                                            "fit_within_tolerance": bool(fit_ok), "report": text}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
