"""Why do trained policies fail closed loop? Replay error, closed-loop success and a trace.

For each ``NAME=RUN_DIR`` given, on one task:

* the open-loop error along the expert's trajectories (``wamlab.diagnose.expert_replay_error``)
  on ``--replay-seeds`` held-out seeds: per action part (upper body, hands, locomotion),
  the policy's normalised L1 beside the "predict the expert's mean" baseline;
* closed-loop success on ``--trials`` held-out seeds (``wamlab.evaluate.evaluate``);
* a closed-loop trace of the first seed (``wamlab.diagnose.rollout_trace``), summarised:
  the lowest palm height, the base's forward travel and its lateral drift, beside the
  expert's on that seed.

Writes JSON (``--out``)::

    .venv/bin/python scripts/failure_diagnosis.py --task PushToMark --out figures/bench/failure_diagnosis.json \\
        being=RUN_A flow_dit=RUN_B
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def _summary(trace: dict) -> dict:
    rows = trace["rows"]
    low = min(min(r["ee_pos"][0][2], r["ee_pos"][1][2]) for r in rows)
    x = [r["base_pose"][0] for r in rows]
    y = [r["base_pose"][1] for r in rows]
    return {"success": trace["success"], "steps": trace["steps"], "lowest_palm_z": round(float(low), 3),
            "base_forward_m": round(float(x[-1] - x[0]), 3), "base_lateral_drift_m": round(float(max(y) - min(y)), 3)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="NAME=RUN_DIR")
    ap.add_argument("--task", default="PushToMark")
    ap.add_argument("--replay-seeds", type=int, default=5)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--max-steps", type=int, default=97, help="closed-loop cap (1.5 x the expert's mean)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from wamlab.diagnose import expert_replay_error, rollout_trace
    from wamlab.evaluate import evaluate, wilson_interval
    from wamlab.seeds import HELD_OUT_SEED
    from wamlab.sim.robot import G1Robot

    parts = G1Robot.action_layout("joint")
    runs = [item.split("=", 1) for item in args.runs]
    out = {"task": args.task, "replay_seeds": args.replay_seeds, "trials": args.trials,
           "max_steps": args.max_steps, "first_seed": HELD_OUT_SEED, "runs": {}}
    seeds = range(HELD_OUT_SEED, HELD_OUT_SEED + args.replay_seeds)
    out["expert_trace"] = _summary(rollout_trace(runs[0][1], args.task, HELD_OUT_SEED, max_steps=args.max_steps,
                                                 autopilot=True))
    for name, run in runs:
        rep = expert_replay_error(run, args.task, seeds)
        by_part = {}
        for part, sl in parts.items():
            dims = [d for d in range(*sl.indices(len(rep.policy_l1))) if d not in rep.constant_dims]
            if dims:
                pol, base = rep.mean(dims)
                by_part[part] = {"policy": round(pol, 3), "baseline": round(base, 3)}
        ev = evaluate(run, args.task, episodes=args.trials, seed=HELD_OUT_SEED, max_steps=args.max_steps,
                      progress=False, device="cpu", log_fn=lambda s: None)
        k = sum(bool(e.success) for e in ev.episodes)
        lo, hi = wilson_interval(k, ev.n)
        trace = _summary(rollout_trace(run, args.task, HELD_OUT_SEED, max_steps=args.max_steps))
        out["runs"][name] = {"run": os.fspath(run), "policy": rep.policy, "replay_l1": by_part,
                             "replay_l1_per_dim": rep.to_dict()["policy_l1"], "success": k, "n": ev.n,
                             "ci": [round(lo, 3), round(hi, 3)], "task_progress": ev.task_progress, "trace": trace}
        print(name, by_part, f"{k}/{ev.n}", trace, flush=True)
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(out, indent=1))
    os.replace(tmp, path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
