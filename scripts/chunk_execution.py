"""Closed-loop success of one trained policy under other ways of executing its chunks.

Temporal ensembling with the preset's ``m`` and a larger one, re-planning every step
without ensembling, and an action queue of 8; the same held-out seeds (100000+) and cap::

    MUJOCO_GL=egl .venv/bin/python scripts/chunk_execution.py RUN_DIR PutInBowl --cap 208 \\
        --out figures/bench/ablations/chunk_execution_act_PutInBowl.json
"""

from __future__ import annotations

import argparse

import torch

from wamlab.evaluate import evaluate
from wamlab.io import save_json
from wamlab.metrics import wilson_interval

VARIANTS = {
    "ensemble m=0.01 (preset)": {},
    "ensemble m=0.1": {"temporal_ensemble_m": 0.1},
    "no ensembling, re-plan every step": {"temporal_ensemble_m": None, "n_action_steps": 1},
    "action queue of 8": {"temporal_ensemble_m": None, "n_action_steps": 8},
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a train output folder")
    ap.add_argument("task")
    ap.add_argument("--cap", type=int, required=True, help="rollout step limit")
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--out", required=True, help="the record to write (JSON)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    for name, changes in VARIANTS.items():
        ev = evaluate(args.run, args.task, episodes=args.trials, seed=100000, max_steps=args.cap, progress=False,
                      config_overrides=changes, image_size=64, log_fn=lambda s: None)
        k = sum(e.success for e in ev.episodes)
        rows.append({"variant": name, "overrides": changes, "k": k, "n": ev.n, "ci": list(wilson_interval(k, ev.n)),
                     "subtask_success": list(ev.subtask_success), "task_progress": ev.task_progress})
        print(rows[-1], flush=True)
    save_json(args.out, {"task": args.task, "max_steps": args.cap, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
