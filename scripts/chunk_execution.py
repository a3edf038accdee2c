"""Closed-loop success of one trained policy under other ways of executing its chunks.

Two families, on the same held-out seeds (100000+) and cap: ``ensemble`` (a policy that
re-plans every step with temporal ensembling, ACT / MIMO): the preset's ``m`` and a larger
one, re-planning every step without ensembling, and an action queue of 8; ``queue`` (a
policy that executes a queue of actions, the flow heads): its preset's queue, shorter
queues, re-planning every step, and temporal ensembling::

    MUJOCO_GL=egl .venv/bin/python scripts/chunk_execution.py RUN_DIR PutInBowl --cap 208 \\
        --out figures/bench/ablations/chunk_execution_act_PutInBowl.json
    MUJOCO_GL=egl .venv/bin/python scripts/chunk_execution.py CHECKPOINT_DIR CloseCabinet --cap 259 \\
        --family queue --out figures/bench/ablations/chunk_execution_rise_CloseCabinet.json
"""

from __future__ import annotations

import argparse

import torch

from wamlab.evaluate import evaluate
from wamlab.io import save_json
from wamlab.metrics import wilson_interval

FAMILIES = {
    "ensemble": {
        "ensemble m=0.01 (preset)": {},
        "ensemble m=0.1": {"temporal_ensemble_m": 0.1},
        "no ensembling, re-plan every step": {"temporal_ensemble_m": None, "n_action_steps": 1},
        "action queue of 8": {"temporal_ensemble_m": None, "n_action_steps": 8},
    },
    "queue": {
        "action queue (preset)": {},
        "action queue of 4": {"n_action_steps": 4},
        "action queue of 2": {"n_action_steps": 2},
        "re-plan every step": {"n_action_steps": 1},
        "ensemble m=0.01, re-plan every step": {"n_action_steps": 1, "temporal_ensemble_m": 0.01},
    },
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a train output folder")
    ap.add_argument("task")
    ap.add_argument("--cap", type=int, required=True, help="rollout step limit")
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--family", choices=sorted(FAMILIES), default="ensemble", help="which variants (docstring)")
    ap.add_argument("--about", default="", help="what the record is (policy, cell, when)")
    ap.add_argument("--out", required=True, help="the record to write (JSON)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    for name, changes in FAMILIES[args.family].items():
        ev = evaluate(args.run, args.task, episodes=args.trials, seed=100000, max_steps=args.cap, progress=False,
                      config_overrides=changes, image_size=64, log_fn=lambda s: None)
        k = sum(e.success for e in ev.episodes)
        rows.append({"variant": name, "overrides": changes, "k": k, "n": ev.n, "ci": list(wilson_interval(k, ev.n)),
                     "subtask_success": list(ev.subtask_success), "task_progress": ev.task_progress})
        print(rows[-1], flush=True)
    save_json(args.out, {"run": args.run, "task": args.task, "max_steps": args.cap, "family": args.family,
                         "rows": rows, **({"about": args.about} if args.about else {})})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
