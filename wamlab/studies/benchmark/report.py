"""The benchmark's outputs: the flat table, the saved figures and numbers, the record of
``wamlab bench policies`` and that command itself."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from wamlab.bench import suite
from wamlab.info import environment_report
from wamlab.io import plain, save_json
from wamlab.studies.benchmark.config import BENCH_FILE, BenchmarkConfig
from wamlab.studies.benchmark.ladder import BenchmarkResults, run
from wamlab.studies.plots.benchmark import (
    checkpoint_choice,
    learning_curves,
    success_heatmap,
    success_within_cap,
)
from wamlab.viz.save import save_figure, save_numbers

_TABLE_COLUMNS = ("policy", "task", "stage", "status", "subtasks", "k", "n", "success_rate", "ci_lo", "ci_hi",
                  "task_progress", "mean_steps", "episode_errors", "demos", "expert_mean_length", "rollout_cap",
                  "measured_cap", "measured_k",
                  "eval_seed_first", "step_cap", "stop_step", "best_step", "stop_reason", "converged",
                  "checkpoint", "selected_step", "select_trials", "run", "train_wall_s", "eval_wall_s",
                  "num_parameters", "error", "part")


DETAILS = ("curve", "by_cap", "success_steps", "subtask_kinds", "subtask_success", "selection", "by_loss")
"""Per-cell lists the record keeps beside the flat table (``"details"``; the learning curves
also as ``"curves"``)."""


def _short_caps(row: Mapping[str, Any]) -> dict[str, Any]:
    """Flat columns of a row's shorter caps: ``cap_1.5x``, ``k_1.5x``, ``rate_1.5x``,
    ``ci_lo_1.5x``, ``ci_hi_1.5x`` per reported factor (the full cap is the row's own); with
    a chosen checkpoint, the best-loss checkpoint's ``k_by_loss``, ``ci_lo_by_loss``,
    ``ci_hi_by_loss`` and ``checkpoint_by_loss``."""
    out: dict[str, Any] = {}
    for b in (row.get("by_cap") or [])[:-1]:
        tag = f"{float(b['factor']):g}x"
        out.update({f"cap_{tag}": b["cap"], f"k_{tag}": b["k"], f"rate_{tag}": b["success_rate"],
                    f"ci_lo_{tag}": b["ci_lo"], f"ci_hi_{tag}": b["ci_hi"]})
    loss = row.get("by_loss")
    if loss:  # the best-loss checkpoint's test rate, beside the chosen one's
        out.update({"k_by_loss": loss["k"], "ci_lo_by_loss": loss["ci_lo"], "ci_hi_by_loss": loss["ci_hi"],
                    "checkpoint_by_loss": loss["checkpoint"]})
    return out


def _ordered_rows(results: BenchmarkResults) -> list[dict[str, Any]]:
    order = {t: i for i, t in enumerate(results.tasks)}
    pol = {p: i for i, p in enumerate(results.config.get("policies", results.policies))}
    return sorted(results.rows, key=lambda r: (pol.get(r["policy"], len(pol)), order.get(r["task"], len(order))))


def table(results: BenchmarkResults) -> list[dict[str, Any]]:
    """One flat row per cell (the CSV's columns: :data:`_TABLE_COLUMNS`, then the shorter
    caps' columns; no per-cell lists, :data:`DETAILS`), policies x ladder order."""
    return [{**{c: r.get(c) for c in _TABLE_COLUMNS}, **_short_caps(r)} for r in _ordered_rows(results)]


def bench_record(results: BenchmarkResults) -> dict[str, Any]:
    """The record ``wamlab bench policies`` saves as ``figures/bench/policies.json``."""
    return {"suite": "policies", "quick": results.cfg == BenchmarkConfig.quick(),
            "wall_s": results.wall_s, "environment": environment_report(), "results": summary(results)}


def summary(results: BenchmarkResults) -> dict[str, Any]:
    """The benchmark's numbers as one JSON-ready mapping: config, ranking, promoted
    policies, the table rows, the learning curves and the other per-cell lists
    (:data:`DETAILS`), wall time and cache use."""
    details = {f"{r['policy']}/{r['task']}": {k: r[k] for k in DETAILS if r.get(k) is not None}
               for r in _ordered_rows(results)}
    return plain({"config": results.config, "ranking": results.ranking, "promoted": results.promoted,
                   "cells": table(results),
                   "curves": {f"{r['policy']}/{r['task']}": r.get("curve") for r in results.rows if r.get("curve")},
                   "details": {cell: d for cell, d in details.items() if d},
                   "wall_s": results.wall_s, "cache": results.cache})


def summary_markdown(results: BenchmarkResults) -> str:
    """The notebook's closing summary, rendered from ``results``: per task the best cell
    (highest rate, then the higher interval bound) with its interval, cap and its rate within
    each shorter reported cap; then the promoted policies, failed and not converged cells."""
    ok = [r for r in results.rows if r.get("status") == "ok"]
    lines = []
    for t in results.tasks:
        cells = [r for r in ok if r["task"] == t]
        if not cells:
            continue
        r = max(cells, key=lambda r: (r["success_rate"], r["ci_lo"]))
        shorter = "".join(f"; {b['k']}/{b['n']} within {b['cap']} steps ({float(b['factor']):g}x)"
                          for b in (r.get("by_cap") or [])[:-1])
        if r.get("measured_cap"):  # a row cut to the merged table's cap
            shorter += f"; {r['measured_k']}/{r['n']} within {r['measured_cap']} steps, as far as its trials ran"
        lines.append(f"* **{t}**: best {r['policy']} with {r['k']}/{r['n']} ({r['success_rate']:.2f}, interval "
                     f"[{r['ci_lo']:.2f}, {r['ci_hi']:.2f}]) within the rollout cap of {r['rollout_cap']} steps"
                     f"{shorter}, {r['demos']} demos")
    for t in results.tasks:  # merged parts collected their demonstrations apart
        lengths: dict[float, list[str]] = {}
        for r in ok:
            if r["task"] == t and r.get("expert_mean_length") is not None:
                lengths.setdefault(round(float(r["expert_mean_length"]), 2), []).append(r["policy"])
        if len(lengths) > 1:
            lines.append(f"* **{t}**: the cells did not all train on the same demonstrations (expert mean length "
                         + "; ".join(f"{m:g} for {', '.join(p)}" for m, p in sorted(lengths.items())) + ")")
    chose = [r for r in ok if r.get("selection") and r.get("by_loss")]
    if chose:
        better = sum(r["k"] > r["by_loss"]["k"] for r in chose)
        worse = sum(r["k"] < r["by_loss"]["k"] for r in chose)
        cells = "; ".join(f"{r['policy']}/{r['task']} {r['k']}/{r['n']} at step {r['selected_step']} against "
                          f"{r['by_loss']['k']}/{r['by_loss']['n']}" for r in chose)
        lines.append(f"* **Checkpoint choice**: in {better} of {len(chose)} cells the checkpoint chosen by validation "
                     f"rollouts did better on the test seeds than the best-loss checkpoint, in {worse} worse "
                     f"({cells})")
    promoted = ", ".join(results.promoted) or "none"
    failed = ", ".join(f"{r['policy']}/{r['task']}" for r in results.errors) or "none"
    not_conv = ", ".join(f"{r['policy']}/{r['task']}" for r in ok if r.get("converged") is False) or "none"
    return ("\n".join(lines) + f"\n\nPromoted to the long rungs: {promoted}. Failed cells: {failed}. "
            f"Not converged: {not_conv}.")


def _config_budget(cfg: Mapping[str, Any]) -> str:
    choice = (f", checkpoint chosen by {cfg['select_trials']} validation rollouts" if cfg.get("select_trials")
              else ", best-loss checkpoint")
    return f"{cfg.get('steps')}-step cap{choice}"


def _at_factor(row: Mapping[str, Any], factor: float) -> Mapping[str, Any] | None:
    """``row``'s rate fields within ``factor`` x the expert's mean length: its ``by_cap``
    entry of that factor (every cap a row reports, its headline one included), or None."""
    return next((b for b in row.get("by_cap") or [] if float(b["factor"]) == float(factor)), None)


def compare_budgets(results: BenchmarkResults, earlier: BenchmarkResults) -> list[dict[str, Any]]:
    """The cells run under both ``results``' budget and an ``earlier`` one, side by side, at
    the shorter of the two runs' headline caps (``factor`` x the expert's mean length; both
    rows report it in ``by_cap``): the earlier successes, this run's tested checkpoint's and,
    where this run chose one, the best-loss checkpoint's, each with its Wilson interval and
    cap; the chosen step; and this run's successes at its own headline cap. Ladder order."""
    factor = min(float(results.config.get("rollout_factor")), float(earlier.config.get("rollout_factor")))
    out = []
    for r in _ordered_rows(results):
        before = earlier.cell(r["policy"], r["task"])
        if r.get("status") != "ok" or before is None or before.get("status") != "ok":
            continue
        then, now = _at_factor(before, factor), _at_factor(r, factor)
        if then is None or now is None:
            continue
        loss = _at_factor(r["by_loss"], factor) if r.get("by_loss") else None
        out.append({"policy": r["policy"], "task": r["task"], "factor": factor,
                    "earlier_budget": _config_budget(earlier.config), "earlier_k": then["k"], "earlier_n": then["n"],
                    "earlier_ci_lo": then["ci_lo"], "earlier_ci_hi": then["ci_hi"], "earlier_cap": then["cap"],
                    "budget": _config_budget(results.config), "k": now["k"], "n": now["n"], "ci_lo": now["ci_lo"],
                    "ci_hi": now["ci_hi"], "cap": now["cap"], "selected_step": r.get("selected_step"),
                    "k_by_loss": None if loss is None else loss["k"],
                    "ci_lo_by_loss": None if loss is None else loss["ci_lo"],
                    "ci_hi_by_loss": None if loss is None else loss["ci_hi"],
                    "k_full_cap": r["k"], "full_cap": r["rollout_cap"]})
    return out


def figures(results: BenchmarkResults, figure_dir: str | os.PathLike, *, bench_dir: str | os.PathLike | None = None,
            show: bool = False) -> dict[str, Path]:
    """Save the heatmap (PNG), the learning curves (PNG, when training reports them), the
    success within each rollout cap (PNG, when cells record their success steps) and the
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
    within = success_within_cap(results)
    if within is not None:
        caps = ", ".join(f"{float(f):g}x" for f in (*cfg.get("report_factors", ()), cfg.get("rollout_factor")))
        out["within_cap"] = save_figure(within, "success_within_cap", figure_dir, caption=(
            f"Fraction of each cell's held-out trials (Unitree G1 robot) that succeeded within a rollout cap, "
            f"against the cap as a multiple of the expert's mean episode length, one panel per task and one colour "
            f"per policy; the trials ran to the largest cap once and are cut at every shorter one (dotted: the "
            f"reported caps, {caps}); {budget}"))[0]
    choice = checkpoint_choice(results)
    if choice is not None:
        out["choice"] = save_figure(choice, "checkpoint_choice", figure_dir, caption=(
            f"Choosing the tested checkpoint of each benchmark training (Unitree G1 robot): closed-loop success "
            f"of every kept checkpoint on {cfg.get('select_trials')} validation seeds (blue, Wilson 95 % band; "
            f"dotted: the chosen step), the held-out loss (grey, right axis), and the test success on "
            f"{cfg.get('n_trials')} other seeds of the chosen checkpoint (red star) and of the best-loss one "
            f"(black square); {budget}"))[0]
    if show:
        plt.show()
    for f in (fig, curves, within, choice):
        if f is not None:
            plt.close(f)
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
