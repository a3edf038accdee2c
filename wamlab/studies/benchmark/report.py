"""The benchmark's outputs: the flat table, the saved figures and numbers, the record of
``wamlab bench policies`` and that command itself."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from wamlab.bench import suite
from wamlab.info import environment_report
from wamlab.io import save_json
from wamlab.studies.benchmark.cells import _plain
from wamlab.studies.benchmark.config import BENCH_FILE, BenchmarkConfig
from wamlab.studies.benchmark.ladder import BenchmarkResults, run
from wamlab.studies.plots.benchmark import learning_curves, success_heatmap
from wamlab.viz.save import save_figure, save_numbers

_TABLE_COLUMNS = ("policy", "task", "stage", "status", "subtasks", "k", "n", "success_rate", "ci_lo", "ci_hi",
                  "task_progress", "mean_steps", "episode_errors", "demos", "expert_mean_length", "rollout_cap",
                  "eval_seed_first", "step_cap", "stop_step", "best_step", "stop_reason", "converged",
                  "checkpoint", "train_wall_s", "eval_wall_s", "num_parameters", "error", "part")


def table(results: BenchmarkResults) -> list[dict[str, Any]]:
    """One flat row per cell (the CSV's columns; no learning curve), policies x ladder order."""
    order = {t: i for i, t in enumerate(results.tasks)}
    pol = {p: i for i, p in enumerate(results.config.get("policies", results.policies))}
    rows = sorted(results.rows, key=lambda r: (pol.get(r["policy"], len(pol)), order.get(r["task"], len(order))))
    return [{c: r.get(c) for c in _TABLE_COLUMNS} for r in rows]


def bench_record(results: BenchmarkResults) -> dict[str, Any]:
    """The record ``wamlab bench policies`` saves as ``figures/bench/policies.json``."""
    return {"suite": "policies", "quick": results.cfg == BenchmarkConfig.quick(),
            "wall_s": results.wall_s, "environment": environment_report(), "results": summary(results)}


def summary(results: BenchmarkResults) -> dict[str, Any]:
    """The benchmark's numbers as one JSON-ready mapping: config, ranking, promoted
    policies, the table rows, the learning curves, wall time and cache use."""
    return _plain({"config": results.config, "ranking": results.ranking, "promoted": results.promoted,
                   "cells": table(results),
                   "curves": {f"{r['policy']}/{r['task']}": r.get("curve") for r in results.rows if r.get("curve")},
                   "wall_s": results.wall_s, "cache": results.cache})


def figures(results: BenchmarkResults, figure_dir: str | os.PathLike, *, bench_dir: str | os.PathLike | None = None,
            show: bool = False) -> dict[str, Path]:
    """Save the heatmap (PNG), the learning curves (PNG, when training reports them) and the
    numbers (``policies.csv`` / ``policies.json``: :func:`table`; ``ranking.json``;
    ``learning_curves.json``) under ``figure_dir``, and, with ``bench_dir``, the record of
    :func:`bench_record` as ``<bench_dir>/policies.json``. Returns the paths by name."""
    # lazy: matplotlib only when a figure is drawn (not for `wamlab bench policies`)
    import matplotlib.pyplot as plt

    out: dict[str, Path] = {}
    fig = success_heatmap(results)
    cfg = results.config
    budget = (f"{cfg.get('n_demos')} scripted demos per task, training cap {cfg.get('steps')} steps, "
              f"{cfg.get('n_trials')} held-out trials per cell, {cfg.get('preset')} presets")
    out["heatmap"] = save_figure(fig, "policy_task_success", figure_dir, caption=(
        f"Closed-loop success of every policy (rows) on every task run (columns), Unitree G1 robot in MuJoCo: "
        f"successes/trials and the Wilson 95 % interval per cell; {budget}; grey: not run"))[0]
    curves = learning_curves(results)
    if curves is not None:
        out["curves"] = save_figure(curves, "learning_curves", figure_dir, caption=(
            f"Held-out loss of every benchmark training (Unitree G1 robot), relative to its first evaluation, "
            f"one panel per task and one colour per policy; dashed: hit the step cap while still improving; "
            f"{budget}"))[0]
    if show:
        plt.show()
    plt.close(fig)
    if curves is not None:
        plt.close(curves)
    out["table"] = save_numbers(table(results), "policies", figure_dir)
    out["ranking"] = save_numbers({"ranking": results.ranking, "promoted": results.promoted,
                                   "config": results.config}, "ranking", figure_dir)
    out["curves_json"] = save_numbers({f"{r['policy']}/{r['task']}": r.get("curve") for r in results.rows},
                                      "learning_curves", figure_dir)
    if bench_dir is not None:
        path = Path(bench_dir) / BENCH_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        save_json(path, bench_record(results))
        out["bench"] = path
    return out



# ----------------------------------------------------------------------------------
# ``wamlab bench policies``


def _markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    lines = ["| policy | task | k/n | rate | 95 % interval | stop step | converged | train s |", "|" + "---|" * 8]
    for r in rows:
        if r.get("status") != "ok":
            lines.append(f"| {r['policy']} | {r['task']} | failed: {r.get('error')} | | | | | |")
            continue
        tw = r.get("train_wall_s")
        lines.append(f"| {r['policy']} | {r['task']} | {r['k']}/{r['n']} | {r['success_rate']:.2f} | "
                     f"[{r['ci_lo']:.2f}, {r['ci_hi']:.2f}] | {r.get('stop_step')} | {r.get('converged')} | "
                     f"{'-' if tw is None else f'{tw:.0f}'} |")
    return "\n".join(lines)


@suite("policies")
def bench_policies(quick: bool, progress: bool = True) -> dict[str, Any]:
    """``wamlab bench policies [--quick]``: :func:`run` of the full (or quick) config; prints
    the table and returns :func:`summary` (the runner saves it under ``figures/bench``)."""
    cfg = BenchmarkConfig.quick() if quick else BenchmarkConfig.full()
    results = run(cfg, progress=progress)
    print(_markdown(table(results)))
    return summary(results)
