"""Where do a policy's hands and the task's objects go? Closed-loop traces beside the expert's.

For each held-out seed, one episode driven by the policy of RUN and one by the task's
scripted expert (``wamlab.diagnose.rollout_trace``), summarised per object: the closest
either palm came to it (cm, and the step), how far it moved (cm), its final position
relative to the bowl when the scene has one (cm, x/y), and its final height; plus the step
at which the first subtask ended, the base's forward and lateral travel, the lowest either
palm went, and, in a scene with the cabinet, the door's angle at the start, its smallest and
final angle and the first step it moved by a degree; and how much the commanded action changes
from one control step to the next (the mean and the 95th percentile of ``|a_t - a_(t-1)|``
over the action's dimensions, in the env's action units): a policy that dithers between
chunks shows it there. Per window of ``--window`` steps, the mean commanded base velocity
(``locomotion``: forward, lateral, turn) and hand closure (``hands``): where the expert stands
still to grasp, a policy that keeps creeping shows it there. ``--set KEY=VALUE`` changes the policy's config for the rollouts (how its
chunks are executed, e.g. ``--set n_action_steps=1``); RUN may be a train output folder (its
best checkpoint) or one checkpoint folder::

    MUJOCO_GL=egl .venv/bin/python scripts/object_traces.py RUN_DIR PutInBowl --cap 208 \\
        --out figures/bench/ablations/traces_act_PutInBowl.json
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from wamlab.diagnose import rollout_trace
from wamlab.io import save_json
from wamlab.sim.robot import G1Robot


def summarise(trace: dict, window: int = 20) -> dict:
    rows = trace["rows"]
    start, end = rows[0]["objects"], rows[-1]["objects"]
    objects = {}
    for name in start:
        gaps = [min(np.linalg.norm(np.subtract(r["ee_pos"][hand], r["objects"][name])) for hand in (0, 1))
                for r in rows]
        info = {"closest_palm_cm": round(100 * float(min(gaps)), 1), "closest_at_step": int(np.argmin(gaps)),
                "moved_cm": round(100 * float(np.linalg.norm(np.subtract(end[name], start[name]))), 1),
                "final_z": round(float(end[name][2]), 3)}
        if "bowl" in end and name != "bowl":
            info["minus_bowl_xy_cm"] = [round(100 * float(d), 1) for d in np.subtract(end[name], end["bowl"])[:2]]
        objects[name] = info
    lateral = [r["base_pose"][1] for r in rows]
    forward = [r["base_pose"][0] for r in rows]
    out = {"success": trace["success"], "steps": trace["steps"],
           "first_subtask_done_at": next((r["step"] for r in rows if r["subtask_index"] >= 1), None),
           "base_lateral_travel_cm": round(100 * float(max(lateral) - min(lateral)), 1),
           "base_forward_travel_cm": round(100 * float(max(forward) - min(forward)), 1),
           "lowest_palm_z": round(float(min(min(r["ee_pos"][0][2], r["ee_pos"][1][2]) for r in rows)), 3),
           "objects": objects}
    actions = np.asarray([r["action"] for r in rows if r.get("action") is not None], float)
    if len(actions) > 1:
        change = np.abs(np.diff(actions, axis=0)).mean(axis=1)
        out["action_change"] = {"mean": round(float(change.mean()), 4),
                                "p95": round(float(np.percentile(change, 95)), 4)}
        layout = G1Robot.action_layout("joint" if actions.shape[1] == 16 else "ee")
        out["by_window"] = [{"steps": [start, min(start + window, len(actions))],
                             **{part: np.round(actions[start:start + window, layout[part]].mean(axis=0), 3).tolist()
                                for part in ("locomotion", "hands")}}
                            for start in range(0, len(actions), window)]
    door = [r.get("door_deg") for r in rows]
    if door and door[0] is not None:
        out["door_deg"] = {"start": round(door[0], 1), "min": round(min(door), 1), "end": round(door[-1], 1),
                           "first_moved_at": next((i for i, d in enumerate(door) if abs(d - door[0]) > 1.0), None)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a train output folder")
    ap.add_argument("task")
    ap.add_argument("--cap", type=int, required=True, help="rollout step limit")
    ap.add_argument("--seeds", type=int, default=8, help="held-out seeds from 100000")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a policy config field changed for the rollouts (repeatable; the value is read as JSON)")
    ap.add_argument("--no-expert", action="store_true", help="trace the policy only")
    ap.add_argument("--window", type=int, default=20, help="steps per window of the action summary")
    ap.add_argument("--out", required=True, help="the record to write (JSON)")
    args = ap.parse_args()
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            ap.error(f"--set {item!r}: expected KEY=VALUE")
        overrides[key] = json.loads(value)
    torch.set_num_threads(1)
    who_runs = (("policy", False),) if args.no_expert else (("policy", False), ("expert", True))
    episodes = []
    for seed in range(100000, 100000 + args.seeds):
        row = {"seed": seed}
        for who, autopilot in who_runs:
            row[who] = summarise(rollout_trace(args.run, args.task, seed, max_steps=args.cap, autopilot=autopilot,
                                               config_overrides=overrides or None), args.window)
        episodes.append(row)
        print(json.dumps(row), flush=True)
    save_json(args.out, {"task": args.task, "run": args.run, "max_steps": args.cap, "config_overrides": overrides,
                         "episodes": episodes})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
