"""What a trained policy reads, normalised, along its own rollouts (or the expert's).

    python scripts/input_excursions.py RUN --task PushToMark --seeds 100000 100001 100002 \
        --max-steps 194 --hold-constant both --out figures/bench/ablations/X.json

Per seed and per rule for constant features (``--hold-constant``: the normalizer's rule as
saved, ``true``, ``false`` or ``both``), :func:`wamlab.diagnose.input_excursions`: success,
steps, the peak ``|value|`` of every normalised input with its dimension and step, and the
first step beyond ``--threshold``. ``--rows`` also keeps every step's row. The JSON is
written atomically.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from wamlab.diagnose import input_excursions
from wamlab.io import save_json


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="a train output folder or checkpoint dir")
    ap.add_argument("--task", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", required=True)
    ap.add_argument("--max-steps", type=int, required=True)
    ap.add_argument("--autopilot", action="store_true", help="the expert drives; the policy only reads")
    ap.add_argument("--hold-constant", choices=("saved", "true", "false", "both"), default="saved")
    ap.add_argument("--threshold", type=float, default=3.0)
    ap.add_argument("--rows", action="store_true", help="keep every step's row")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    rules = {"saved": [None], "true": [True], "false": [False], "both": [False, True]}[args.hold_constant]
    episodes = []
    for hold in rules:
        for seed in args.seeds:
            ex = input_excursions(args.run, args.task, seed, max_steps=args.max_steps, autopilot=args.autopilot,
                                  hold_constant=hold, threshold=args.threshold)
            if not args.rows:
                ex.pop("rows")
            episodes.append(ex)
            peaks = ", ".join(f"{k} {v['max_abs']:.3g} (dim {v['dim']}, step {v['step']})" for k, v in ex["peak"].items())
            print(f"hold_constant={ex['hold_constant']} seed {seed}: success {ex['success']} in {ex['steps']} steps; "
                  f"peak {peaks}; first above {args.threshold:g}: {ex['first_above']}")
    save_json(args.out, {"run": str(args.run), "task": args.task, "max_steps": args.max_steps,
                         "autopilot": args.autopilot, "threshold": args.threshold, "episodes": episodes})
    return 0


if __name__ == "__main__":
    sys.exit(main())
