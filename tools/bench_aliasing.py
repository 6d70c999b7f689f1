"""Template-aliasing stress axis of the novel-maze path: how alike may two places' LFP templates be before the
map breaks?

Session B is decoded once (`novel.novel_inputs`); then for each mix m the view cells see templates in which every
window's unit vector is (1 - m) own + m that of a window at the same fraction of the partner edge, travelling the
same way along it (edges paired 0-1, 2-3, ...; `familiarity.alias_places`, drawn with `--repeats` seeds). m = 0
is the unperturbed baseline; at m = 0.5 a place and its partner look as alike as two visits of one place. Per mix: the measured cosine of paired places (unit vectors and the matched
sequence templates, beside those of true revisits of a place, which correct closures see, and the match
threshold), the similarity-aligned ATE of the final map, erroneous links
and closure precision / recall, means over repeats; a mix breaks the map by the stress bench's rules
(`stress_report.breaks`, the map error being the similarity-aligned ATE here) against m = 0.

    python tools/bench_aliasing.py --session B1.h5 --model A1.pt --odometry A1.odometry.npz --out aliasing.json
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from brainslam_ti.runtime.atomic import atomic_path
from brainslam_ti.decoders.familiarity import EMBEDDINGS, FamiliarityConfig
from brainslam_ti.outputs.run_folder import strict_json
from brainslam_ti.pipelines.novel import NovelConfig, map_inputs, novel_inputs
from brainslam_ti.benches.stress_report import breaks

COLUMNS = {"paired_cosine": ("aliasing", "paired_cosine_after"),
           "paired_sequence_cosine": ("aliasing", "paired_sequence_cosine"),
           "revisit_cosine": ("aliasing", "revisit_cosine_after"),
           "revisit_sequence_cosine": ("aliasing", "revisit_sequence_cosine"),
           "final_world_mae_cm": ("modes", "lfp", "final", "similarity_rmse_cm"),
           "erroneous_links": ("modes", "lfp", "links", "erroneous"),
           "precision": ("modes", "lfp", "loop_closure", "precision"),
           "recall": ("modes", "lfp", "loop_closure", "recall")}


def _get(d: dict, path: tuple) -> float:
    for k in path:
        d = d[k]
    return float(d)


def run(session: Path, model: Path, odometry: Path | None, mixes: list[float], repeats: int, cfg: NovelConfig) -> list[dict]:
    """One entry per mix: the means over repeats of COLUMNS (the m = 0 baseline runs once: it changes nothing, and
    its paired cosines are those of distinct places as they are)."""
    inputs = novel_inputs(session, model, cfg, progress=False, odometry_path=odometry)
    entries = []
    for mix in mixes:
        rows = []
        for seed in range(repeats if mix > 0 else 1):
            metrics, _ = map_inputs(inputs, replace(cfg, alias_mix=mix, alias_seed=seed), progress=False)
            rows.append({k: _get(metrics, path) for k, path in COLUMNS.items()})
        entry = {"mix": mix, "runs": len(rows), **{k: float(np.mean([r[k] for r in rows])) for k in COLUMNS}}
        entries.append(entry)
        print(f"mix {mix:.2f}: " + ", ".join(f"{k} {entry[k]:.3f}" for k in COLUMNS), flush=True)
    return entries


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--session", type=Path, required=True, help="session B (synthetic: its truth places the aliases)")
    p.add_argument("--model", type=Path, required=True, help="the CNN trained on session A")
    p.add_argument("--odometry", type=Path, help="the cortical odometry model trained on A (default: the CNN's heads)")
    p.add_argument("--mix", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.3, 0.4, 0.5],
                   help="aliasing mixes, in [0, 0.5] (default %(default)s); 0 is the baseline and is always run")
    p.add_argument("--repeats", type=int, default=3, help="draws per mix > 0 (default %(default)s)")
    p.add_argument("--embedding", default="cnn", choices=EMBEDDINGS, help="familiarity template kind (default %(default)s)")
    p.add_argument("--out", type=Path, help="write the entries and break point as JSON here")
    args = p.parse_args(argv)
    if any(not 0 <= m <= 0.5 for m in args.mix) or args.repeats < 1:
        p.error("every --mix must be in [0, 0.5] and --repeats >= 1")
    missing = [str(f) for f in (args.session, args.model, args.odometry) if f is not None and not f.is_file()]
    if missing:
        p.error(f"no such file: {', '.join(missing)}")
    cfg = NovelConfig(familiarity=FamiliarityConfig(embedding=args.embedding))
    mixes = sorted(set([0.0, *args.mix]))
    entries = run(args.session, args.model, args.odometry, mixes, args.repeats, cfg)
    base = entries[0]
    broken = [(e, breaks(e, base)) for e in entries[1:]]
    first = next(((e, why) for e, why in broken if why), None)
    print(f"\nbaseline (mix 0): similarity ATE {base['final_world_mae_cm']:.1f} cm, {base['erroneous_links']:.0f} erroneous "
          f"links, precision {base['precision']:.2f}, recall {base['recall']:.2f}; match threshold {cfg.match.threshold:g}")
    for e, why in broken:
        print(f"  mix {e['mix']:.2f}: paired places' cosine {e['paired_cosine']:.2f} (sequence {e['paired_sequence_cosine']:.2f}; "
              f"true revisits {e['revisit_cosine']:.2f}, {e['revisit_sequence_cosine']:.2f}), ATE {e['final_world_mae_cm']:.1f} cm, "
              f"{e['erroneous_links']:.0f} erroneous links, precision {e['precision']:.2f} "
              f"-> {'breaks: ' + '; '.join(why) if why else 'holds'}")
    verdict = (f"breaks at mix {first[0]['mix']:.2f}, where paired places' sequence templates have cosine "
               f"{first[0]['paired_sequence_cosine']:.2f}" if first else "holds at every mix")
    print(f"the map {verdict}")
    if args.out:
        with atomic_path(args.out) as tmp:
            tmp.write_text(json.dumps(strict_json({"entries": entries, "break": first[0]["mix"] if first else None,
                                                   "verdict": verdict, "argv": argv or sys.argv[1:]}), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
