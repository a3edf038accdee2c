"""Ablation of the proprioception remedy for flow heads (``wamlab.policy.FLOW_HEAD_REMEDY``).

Trains the flow DiT on one task through ``wamlab train`` (the same path as every policy)
under each training variant, evaluates each run closed loop on held-out seeds with the
prior's noise at scale 1 and 0, and writes the table (successes, trials, Wilson 95 %
interval, stop step, converged) as JSON::

    .venv/bin/python scripts/state_remedy_ablation.py --data runs/push50 --runs runs/remedy \\
        --out figures/bench/state_remedy.json

The dataset is a ``wamlab collect PushToMark --episodes 50`` folder. A variant whose run
folder already holds a finished training, or whose evaluation JSON exists, is reused, so a
killed ablation resumes. Trainings and evaluations run as separate 1-thread processes, two
at a time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

# (name, max steps, --set overrides); the remedy's two parts are state_dropout at training
# time and noise_scale at inference (an evaluation setting, so every run is scored at both)
VARIANTS = [
    ("state", 1000, ["lr=1e-4", "state_dropout=0", "noise_scale=1"]),
    ("no_state", 1000, ["lr=1e-4", "state_dim=0", "noise_scale=1"]),
    ("state_dropout_0.5", 1000, ["lr=1e-4", "state_dropout=0.5", "noise_scale=1"]),
    ("state_noise_0.2", 1000, ["lr=1e-4", "state_dropout=0", "state_noise=0.2", "noise_scale=1"]),
    ("state_lr3e-4", 3000, ["lr=3e-4", "state_dropout=0", "noise_scale=1"]),
    ("no_state_lr3e-4", 3000, ["lr=3e-4", "state_dim=0", "noise_scale=1"]),
    ("state_dropout_0.5_lr3e-4", 3000, ["lr=3e-4", "state_dropout=0.5", "noise_scale=1"]),
]
NOISE_SCALES = (1.0, 0.0)


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def _train(wamlab: str, data: Path, run: Path, steps: int, sets: list[str]) -> None:
    if (run / "training_summary.json").exists():
        return
    cmd = [wamlab, "train", "flow_dit", "--data", str(data), "--steps", str(steps), "--out", str(run),
           "--set", "progress=false", *sets]
    subprocess.run(cmd, check=True, env=_env(), stdout=subprocess.DEVNULL)


def _evaluate(run: Path, task: str, episodes: int, seed: int, noise_scale: float) -> dict:
    out = run / f"eval_noise{noise_scale:g}.json"
    if not out.exists():
        code = ("import sys, torch; torch.set_num_threads(1); from wamlab.evaluate import evaluate; "
                "r = evaluate(sys.argv[1], sys.argv[2], episodes=int(sys.argv[3]), seed=int(sys.argv[4]), "
                "progress=False, device='cpu', config_overrides={'noise_scale': float(sys.argv[5])}, "
                "log_fn=lambda s: None); r.save(sys.argv[6])")
        subprocess.run([sys.executable, "-c", code, str(run), task, str(episodes), str(seed),
                        str(noise_scale), str(out)], check=True, env=_env())
    return json.loads(out.read_text())


def main() -> int:
    from wamlab.evaluate import wilson_interval
    from wamlab.io import save_json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, type=Path, help="collected dataset folder")
    ap.add_argument("--task", default="PushToMark")
    ap.add_argument("--runs", required=True, type=Path, help="folder for the variants' run folders")
    ap.add_argument("--episodes", type=int, default=20, help="held-out rollouts per evaluation")
    ap.add_argument("--seed", type=int, default=100000, help="first held-out seed")
    ap.add_argument("--out", type=Path, default=Path("figures/bench/state_remedy.json"))
    args = ap.parse_args()
    wamlab = str(Path(sys.executable).with_name("wamlab"))
    with ThreadPoolExecutor(2) as pool:
        list(pool.map(lambda v: _train(wamlab, args.data, args.runs / v[0], v[1], v[2]), VARIANTS))
        jobs = [(v, s) for v in VARIANTS for s in NOISE_SCALES]
        evals = list(pool.map(lambda j: _evaluate(args.runs / j[0][0], args.task, args.episodes,
                                                  args.seed, j[1]), jobs))
    rows = []
    for ((name, steps, sets), scale), ev in zip(jobs, evals):
        summary = json.loads((args.runs / name / "training_summary.json").read_text())
        k = sum(bool(e["success"]) for e in ev["episodes"])
        n = len(ev["episodes"])
        lo, hi = wilson_interval(k, n)
        rows.append({"variant": name, "overrides": sets, "max_steps": steps, "noise_scale": scale,
                     "successes": k, "trials": n, "success_rate": k / n, "wilson95": [lo, hi],
                     "stop_step": summary.get("stop_step"), "best_step": summary.get("best_step"),
                     "converged": summary.get("converged"), "best_val_loss": summary.get("best_val_loss")})
    save_json(args.out, {"policy": "flow_dit", "preset": "cpu", "task": args.task,
                         "dataset": os.fspath(args.data.name), "eval_seed": args.seed, "rows": rows})
    for r in rows:
        print(f"{r['variant']:>28} noise {r['noise_scale']:g}: {r['successes']:>2}/{r['trials']} "
              f"[{r['wilson95'][0]:.2f}, {r['wilson95'][1]:.2f}]  stop {r['stop_step']} conv {r['converged']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
