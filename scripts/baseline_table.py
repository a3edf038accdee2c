"""Baseline SR/TP table on one task (issue #5): collect, train each baseline, evaluate.

    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python scripts/baseline_table.py \
        --task PushToMark --episodes 50 --steps 2000 --eval-episodes 20 \
        --policies bc,act,diffusion,flow_dit,bet --out figures/baselines --workers 1

Steps (every one is cached under ``--runs`` and reused / resumed on a rerun):

1. ``wamlab collect``: ``--episodes`` scripted-expert episodes of ``--task`` with seeds
   ``0 .. episodes-1`` into ``<runs>/<task>-e<episodes>/data`` (resumable).
2. ``wamlab train <policy> --preset cpu`` for ``--steps`` optimizer steps into
   ``<runs>/<task>-e<episodes>/<policy>-s<steps>`` (``train()`` resumes from there);
   the wall time of every call is summed in ``train_wall.json``.
3. Closed-loop evaluation of the final checkpoint for ``--eval-episodes`` episodes with
   seeds ``eval_seed ..`` (default 100000, disjoint from the training seeds), plus the
   scripted expert on the same seeds; each result is cached as ``eval-*.json``.
4. ``<out>/<task>.json`` / ``.csv`` / ``.md``: SR, TP, per-subtask success, latency,
   parameters, training steps and wall time for every row.

Several processes may run disjoint ``--policies`` at once (each writes only its own run
folders; the table lists every policy of ``--policies`` that has a cached result, so a
final call with all of them assembles the table without recomputing anything).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import csv  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

POLICIES = ("bc", "act", "diffusion", "flow_dit", "bet")
EVAL_SEED = 100_000


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _read_json(path: Path) -> Any | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    tmp.replace(path)


def collect_data(task: str, episodes: int, root: Path, workers: int) -> dict[str, Any]:
    from wamlab.data.collect import CollectConfig, collect

    t0 = time.perf_counter()
    res = collect(CollectConfig(task=task, episodes=episodes, seed=0), root, workers=workers, progress=False)
    info = {"path": os.fspath(root), "episodes": res.episodes, "frames": res.frames, "successes": res.successes,
            "seeds": [0, episodes - 1], "wall_s_this_call": time.perf_counter() - t0, "reused": res.skipped}
    log(f"data {root}: {res.episodes} episodes, {res.frames} frames, {res.successes} expert successes"
        + (" (reused)" if res.skipped else f" ({info['wall_s_this_call']:.0f} s)"))
    return info


def train_policy(name: str, data: Path, run: Path, steps: int, overrides: list[str]) -> dict[str, Any]:
    from wamlab.cli import train_cli
    from wamlab.train import latest_checkpoint

    wall_file = run / "train_wall.json"
    wall = _read_json(wall_file) or {"calls": []}
    ckpt = latest_checkpoint(run) if run.exists() else None
    done = ckpt is not None and ckpt.name == f"step_{steps:08d}"
    if not done:
        t0 = time.perf_counter()
        res = train_cli(name, data, preset="cpu", steps=steps, out_dir=run,
                        overrides=["progress=false", "device=cpu", *overrides])
        wall["calls"].append({"start_step": res.start_step, "step": res.step, "wall_s": time.perf_counter() - t0,
                              "samples_per_s": res.samples_per_s, "metrics": res.metrics})
        wall["final_metrics"] = res.metrics
        _write_json(wall_file, wall)
        ckpt = latest_checkpoint(run)
    step = int(ckpt.name.split("_")[-1]) if ckpt is not None else 0
    total = sum(c["wall_s"] for c in wall["calls"])
    log(f"{name}: trained {step} steps, {total:.0f} s in all, final metrics {wall.get('final_metrics')}")
    return {"train_steps": step, "train_wall_s": total, "train_calls": wall["calls"],
            "final_metrics": wall.get("final_metrics"), "checkpoint": os.fspath(ckpt) if ckpt else None}


def eval_policy(policy: str, task: str, cache: Path, episodes: int, seed: int, workers: int):
    from wamlab.evaluate import EvalResult, evaluate

    if cache.exists():
        return EvalResult.load(cache)
    res = evaluate(policy, task, episodes=episodes, seed=seed, workers=workers, device="cpu", progress=False)
    res.save(cache)
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="PushToMark")
    p.add_argument("--episodes", type=int, default=50, help="demonstration episodes (seeds 0..N-1)")
    p.add_argument("--steps", type=int, default=2000, help="optimizer steps per policy")
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    p.add_argument("--policies", default=",".join(POLICIES))
    p.add_argument("--out", default="figures/baselines")
    p.add_argument("--runs", default="runs/baselines")
    p.add_argument("--workers", type=int, default=1, help="collection / evaluation processes")
    p.add_argument("--set", dest="overrides", action="append", default=None,
                   help="train/policy override key=value for every policy (default: lr=3e-4 warmup_steps=100)")
    p.add_argument("--no-expert", action="store_true", help="skip the scripted-expert row")
    p.add_argument("--table-only", action="store_true", help="only assemble the table from cached results")
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    policies = [s.strip() for s in args.policies.split(",") if s.strip()]
    if args.eval_seed < args.episodes:
        p.error(f"--eval-seed {args.eval_seed} overlaps the training seeds 0..{args.episodes - 1}")
    overrides = args.overrides if args.overrides is not None else ["lr=3e-4", "warmup_steps=100"]
    base = Path(args.runs) / f"{args.task}-e{args.episodes}"
    data = base / "data"
    tag = f"eval-seed{args.eval_seed}-n{args.eval_episodes}.json"
    t_all = time.perf_counter()

    data_info = None if args.table_only else collect_data(args.task, args.episodes, data, args.workers)

    rows: list[tuple[Any, dict[str, Any]]] = []
    failures: dict[str, str] = {}
    if not args.no_expert:
        cache = base / "expert" / tag
        if cache.exists() or not args.table_only:
            res = eval_policy("expert", args.task, cache, args.eval_episodes, args.eval_seed, args.workers)
            rows.append((res, {"train_steps": None, "train_wall_s": None}))
            log(res.summary())
    for name in policies:
        run = base / f"{name}-s{args.steps}"
        cache = run / tag
        try:
            if args.table_only:
                if not cache.exists():
                    continue
                extra = {"train_steps": args.steps,
                         "train_wall_s": sum(c["wall_s"] for c in (_read_json(run / "train_wall.json")
                                                                   or {"calls": []})["calls"])}
            else:
                extra = train_policy(name, data, run, args.steps, overrides)
            t0 = time.perf_counter()
            res = eval_policy(os.fspath(run), args.task, cache, args.eval_episodes, args.eval_seed, args.workers)
            res.policy = name
            extra["eval_wall_s"] = res.wall_s
            log(res.summary() + f"\n  (eval call {time.perf_counter() - t0:.0f} s)")
            rows.append((res, extra))
        except Exception as exc:  # report and go on with the next policy
            failures[name] = "".join(traceback.format_exception(exc))
            log(f"{name} FAILED:\n{failures[name]}")

    if not rows:
        log("no results to tabulate")
        return 1
    write_table(args, rows, failures, data_info, overrides, time.perf_counter() - t_all)
    return 0 if not failures else 2


def write_table(args, rows, failures, data_info, overrides, wall_s) -> None:
    from wamlab.evaluate import format_table

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table_rows = []
    for res, extra in rows:
        row = res.to_rows()[0]
        row["train_steps"] = extra.get("train_steps")
        tw = extra.get("train_wall_s")
        row["train_wall_min"] = None if tw is None else round(tw / 60.0, 2)
        table_rows.append(row)
    # format_table's columns plus training steps / wall time: build it from the rows
    md = format_table([r for r, _ in rows])
    lines = md.split("\n")
    lines[0] += " train_steps | train_wall_min |"
    lines[1] += "---|---|"
    for i, row in enumerate(table_rows):
        steps = "-" if row["train_steps"] is None else str(row["train_steps"])
        tw = "-" if row["train_wall_min"] is None else f"{row['train_wall_min']:.1f}"
        lines[2 + i] += f" {steps} | {tw} |"
    head = (f"# Baselines on {args.task}\n\n"
            f"{args.episodes} expert demos (seeds 0..{args.episodes - 1}), cpu presets, {args.steps} steps each "
            f"(overrides {' '.join(overrides)}); closed-loop eval on {args.eval_episodes} episodes, "
            f"seeds {args.eval_seed}..{args.eval_seed + args.eval_episodes - 1}. Latency in ms per "
            f"select_action call.\n\n")
    md_text = head + "\n".join(lines) + "\n"
    if failures:
        md_text += "\nFailed:\n\n" + "\n".join(f"* {k}: `{v.strip().splitlines()[-1]}`" for k, v in failures.items()) + "\n"
    (out / f"{args.task}.md").write_text(md_text)
    cols: list[str] = []
    for r in table_rows:
        cols += [c for c in r if c not in cols]
    with open(out / f"{args.task}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in table_rows:
            w.writerow({c: r.get(c) for c in cols})
    payload = {
        "task": args.task, "episodes": args.episodes, "steps": args.steps, "eval_episodes": args.eval_episodes,
        "eval_seeds": [args.eval_seed, args.eval_seed + args.eval_episodes - 1],
        "train_seeds": [0, args.episodes - 1], "overrides": overrides, "data": data_info,
        "command": " ".join(sys.argv), "python": platform.python_version(), "wall_s_this_call": wall_s,
        "rows": [{**row, **{k: v for k, v in extra.items() if k not in row},
                  "metrics": res.to_dict()["metrics"], "policy_config": res.policy_config,
                  "errors": [e.error for e in res.episodes if e.error]}
                 for (res, extra), row in zip(rows, table_rows)],
        "failures": failures,
    }
    _write_json(out / f"{args.task}.json", payload)
    log(f"wrote {out / args.task}.json/.csv/.md\n{md_text}")


if __name__ == "__main__":
    sys.exit(main())
