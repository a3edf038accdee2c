"""Closed-loop success of one training's checkpoints against its step, beside the held-out loss.

Trains like a benchmark cell (the full benchmark's ``--set`` items for the policy and
``train.seed=0``) with a checkpoint every ``--every`` steps, all kept, then rolls every
checkpoint out on 30 held-out seeds from 100000 (the benchmark's). Resumable: a finished
training is not redone and checkpoints already evaluated are kept from ``out``::

    MUJOCO_GL=egl .venv/bin/python scripts/success_vs_step.py act CloseCabinet DATA_DIR RUN_DIR \\
        --steps 6000 --cap 259 --out figures/bench/ablations/success_vs_step_act_CloseCabinet.json
"""

from __future__ import annotations

import argparse
import csv
import json
import os
from pathlib import Path

import torch

from wamlab.evaluate import evaluate
from wamlab.io import save_json
from wamlab.metrics import wilson_interval
from wamlab.studies.benchmark import BenchmarkConfig
from wamlab.train_entry import train_cli


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy")
    ap.add_argument("task")
    ap.add_argument("data", help="the collected dataset the cell trains on")
    ap.add_argument("run", help="the training's output folder")
    ap.add_argument("--steps", type=int, default=6000, help="training step cap")
    ap.add_argument("--every", type=int, default=500, help="steps between kept checkpoints")
    ap.add_argument("--cap", type=int, required=True, help="rollout step limit")
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--out", required=True, help="the record to write (JSON)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    run = Path(args.run)
    if not (run / "training_summary.json").exists():
        items = [*BenchmarkConfig.full().overrides_for(args.policy), f"save_every={args.every}",
                 "keep_checkpoints=0", "train.seed=0", "train.progress=false"]
        train_cli(args.policy, args.data, preset="cpu", steps=args.steps, out_dir=run, overrides=items)
    val: dict[int, float] = {}
    with open(run / "metrics.csv") as f:
        for row in csv.DictReader(f):
            if row.get("val_loss"):
                val[int(row["step"])] = float(row["val_loss"])
    rows = json.load(open(args.out))["rows"] if os.path.exists(args.out) else []
    seen = {r["checkpoint"] for r in rows}
    for ckpt in sorted((run / "checkpoints").iterdir()):
        if ckpt.name in seen:
            continue
        step = int(ckpt.name.rsplit("_", 1)[1])
        ev = evaluate(ckpt, args.task, episodes=args.trials, seed=100000, max_steps=args.cap, progress=False,
                      image_size=64, log_fn=lambda s: None)
        k = sum(e.success for e in ev.episodes)
        rows.append({"checkpoint": ckpt.name, "step": step, "val_loss": val.get(step), "k": k, "n": ev.n,
                     "ci": list(wilson_interval(k, ev.n)), "subtask_success": list(ev.subtask_success)})
        print(rows[-1], flush=True)
        summary = {k: v for k, v in json.load(open(run / "training_summary.json")).items()
                   if k in ("stop_step", "best_step", "best_val_loss", "max_steps", "stop_reason", "converged")}
        save_json(args.out, {"policy": args.policy, "task": args.task, "max_steps": args.cap, "steps": args.steps,
                             "training": summary, "rows": sorted(rows, key=lambda r: (r["step"], r["checkpoint"]))})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
