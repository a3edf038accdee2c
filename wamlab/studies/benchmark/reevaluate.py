"""A saved benchmark record's trained policies evaluated again under new closed-loop settings.

Training is the cost of a cell; evaluation is minutes. When only how cells are rolled out
changes -- the rollout cap (``rollout_factor``), the shorter caps reported beside it
(``report_factors``), how a policy executes its chunks (``eval_overrides``), or the
evaluation code itself (a fix of how observations and actions are mapped) --
:func:`reevaluate` rolls each recorded cell's tested checkpoint out again through the
benchmark's own cached evaluation (:func:`~wamlab.studies.benchmark.cells.eval_fields` of
the same seeds), and its best-loss checkpoint where the row compares one (``by_loss``), and
keeps everything its training measured. A row's choice of checkpoint (``selection``) is
kept as recorded: it was made on validation rollouts under the record's settings. The record's
other settings cannot change this way (:data:`EVAL_SETTINGS`), and a run folder must be the
training the row recorded: same policy and task, and its stored training result (wall
time, best checkpoint) equal to the row's, or the cell is refused.

Rows name their run folder (``"run"``, relative to the cache's artifact folder); for a
record from before they did, pass ``runs={"policy/task": folder}``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from wamlab.cache import cache_root
from wamlab.checkpoint import CHECKPOINTS
from wamlab.errors import ConfigError
from wamlab.evaluate import EvalResult
from wamlab.selection import checkpoint_step
from wamlab.studies.benchmark.cells import (
    _by_cap,
    _rate_fields,
    eval_fields,
    eval_seeds,
    evaluate_run,
    rollout_cap,
    training_info,
)
from wamlab.studies.benchmark.config import BenchmarkConfig
from wamlab.studies.benchmark.ladder import BenchmarkResults

__all__ = ["EVAL_SETTINGS", "reevaluate", "run_folder"]

EVAL_SETTINGS = ("rollout_factor", "report_factors", "rollout_cap_max", "workers", "eval_overrides")
"""The config fields :func:`reevaluate` may change: how cells are rolled out, not what was
trained nor on which seeds."""


def run_folder(row: Mapping[str, Any], runs: Mapping[str, str | os.PathLike] | None = None) -> Path:
    """The run folder of a record's row: ``runs["policy/task"]`` when given, else the row's
    ``"run"`` under the cache's artifact folder."""
    cell = f"{row['policy']}/{row['task']}"
    if runs and cell in runs:
        return Path(runs[cell])
    if not row.get("run"):
        raise ConfigError(f"reevaluate: cell {cell} names no run folder (a record from before rows did): "
                          f"pass runs={{{cell!r}: <run folder>}}")
    return cache_root() / "artifacts" / str(row["run"])


def _check_same_training(row: Mapping[str, Any], run_dir: Path) -> None:
    cell = f"{row['policy']}/{row['task']}"
    if not run_dir.is_dir():
        raise ConfigError(f"reevaluate: cell {cell}: run folder {run_dir} does not exist")
    info = training_info(run_dir)
    recorded, stored = row.get("train_wall_s"), info.get("wall_s")
    if recorded is None or stored is None or abs(float(recorded) - float(stored)) > 1e-6:
        raise ConfigError(f"reevaluate: cell {cell}: {run_dir} is not the recorded training "
                          f"(training wall time {stored} s, the row's {recorded} s)")


def reevaluate(results: BenchmarkResults, *, runs: Mapping[str, str | os.PathLike] | None = None,
               progress: bool = True, **changes: Any) -> BenchmarkResults:
    """``results`` with every ``ok`` cell evaluated again under the config changed by
    ``changes`` (only :data:`EVAL_SETTINGS`), on the same held-out seeds; training fields,
    learning curves and ``part`` labels are kept, failed cells are kept as they are.
    Evaluations are cached like the benchmark's own (a killed re-evaluation resumes)."""
    bad = sorted(set(changes) - set(EVAL_SETTINGS))
    if bad:
        raise ConfigError(f"reevaluate: {bad} are not evaluation settings; only {list(EVAL_SETTINGS)} may change")
    cfg: BenchmarkConfig = dataclasses.replace(results.cfg, **changes)
    rows = []
    for row in tqdm(results.rows, desc="re-evaluate", unit="cell", disable=not progress):
        if row.get("status") != "ok":
            rows.append(dict(row))
            continue
        run_dir = run_folder(row, runs)
        _check_same_training(row, run_dir)
        task, policy = row["task"], row["policy"]
        seeds = eval_seeds(task, cfg.n_trials, cfg.eval_seed, image_size=cfg.image_size)
        recorded = (row["eval_seed_first"], row.get("eval_seed_last", seeds[-1]), row["n"])
        if (seeds[0], seeds[-1], len(seeds)) != recorded:  # records before eval_seed_last: first seed and count
            raise ConfigError(f"reevaluate: cell {policy}/{task}: {len(seeds)} seeds {seeds[0]}..{seeds[-1]} are "
                              f"not the recorded {recorded[2]} seeds {recorded[0]}..{recorded[1]}")
        mean = float(row["expert_mean_length"])
        cap = rollout_cap(mean, cfg.rollout_factor, cfg.rollout_cap_max)
        chosen = row.get("selected_step") is not None and row.get("checkpoint")
        tested = run_dir / CHECKPOINTS / row["checkpoint"] if chosen else run_dir
        tested_result = _rollouts(cfg, tested, policy, task, seeds, cap)
        fields = eval_fields(tested_result, mean, cfg)
        if row.get("checkpoint") and fields["checkpoint"] != row["checkpoint"]:
            raise ConfigError(f"reevaluate: cell {policy}/{task}: evaluated {fields['checkpoint']}, the row "
                              f"recorded {row['checkpoint']}")
        fields["eval_overrides"] = dict(cfg.eval_overrides.get(policy) or {})
        if row.get("by_loss"):
            # the best-loss checkpoint of the tested step holds the tested weights: its rollouts are those
            same = chosen and checkpoint_step(row["by_loss"]["checkpoint"]) == checkpoint_step(row["checkpoint"])
            by_loss = tested_result if same else _rollouts(
                cfg, run_dir / CHECKPOINTS / row["by_loss"]["checkpoint"], policy, task, seeds, cap)
            fields["by_loss"] = {"checkpoint": row["by_loss"]["checkpoint"], **_rate_fields(by_loss),
                                 "by_cap": _by_cap(by_loss, mean, cfg)}
        rows.append({**row, **fields, "run": row.get("run") or _relative_run(run_dir)})
    return dataclasses.replace(results, config=cfg.to_dict(), rows=rows)


def _rollouts(cfg: BenchmarkConfig, target: Path, policy: str, task: str, seeds, cap: int) -> EvalResult:
    """The cached evaluation of ``target`` (a run folder or one of its checkpoints) under ``cfg``."""
    return EvalResult.from_dict(evaluate_run(target, task, seeds, cap, cfg.image_size, policy, workers=cfg.workers,
                                             overrides=cfg.eval_overrides.get(policy)))


def _relative_run(run_dir: Path) -> str:
    root = cache_root() / "artifacts"
    try:
        return run_dir.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return str(run_dir)
