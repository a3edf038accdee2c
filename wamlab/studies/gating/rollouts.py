"""The gating study's long-horizon rollouts: cached per (method, task, seed, checkpoint, cap),
run in the study's process pool, on held-out evaluation seeds (checked against the
collection's), to caps measured from the expert's demonstrations, and the one rollout kept
with its frames (Fig. 7)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wamlab.cache import cached, cached_json, policy_module
from wamlab.checkpoint import CHECKPOINTS
from wamlab.data.collect import read_collection
from wamlab.data.normalize import Normalizer
from wamlab.errors import ConfigError
from wamlab.models.rise.transitions import RolloutTrace, rerun_episode, run_subtask_sequence
from wamlab.parallel import run_jobs
from wamlab.selection import checkpoint_step
from wamlab.sim.tasks import get_task
from wamlab.sim.world import CONTROL_DT
from wamlab.studies.gating.config import GatingConfig
from wamlab.studies.gating.paper import HORIZONS, LONG_TASK, METHODS, SLUGS
from wamlab.studies.gating.training import (
    assert_segmented,
    build_frozen_encoder,
    dataset,
    kept_checkpoints,
    policy_config,
    tested_checkpoint,
    train_identity,
    train_method,
)
from wamlab.train import load_policy

_LOADED: dict[tuple[str, str], Any] = {}


def load_run(run: str, checkpoint: str):
    """``(policy, Normalizer)`` of checkpoint folder ``checkpoint`` (``step_*`` / ``best_*``) of run
    folder ``run`` (the last one kept in memory)."""
    key = (run, checkpoint)
    if key not in _LOADED:
        policy, norm = load_policy(Path(run) / CHECKPOINTS / checkpoint, use_ema=False, device="cpu")
        policy.eval()
        _LOADED.clear()
        _LOADED[key] = (policy, Normalizer.from_state_dict(norm))
    return _LOADED[key]


# ----------------------------------------------------------------------------------
# seeds and caps


def task_segments(task: str) -> tuple[int, ...]:
    """The segments (subtask indices of ``MovePickMovePlace``, the segmented data's task) that
    ``task``'s subtasks are: its kinds as a contiguous run of the long task's kinds
    (``MovePick``: walk, pick; ``PickMovePlace``: pick, carry, place)."""
    kinds = [s.kind for s in get_task(task).subtasks]
    long_kinds = [s.kind for s in get_task(LONG_TASK).subtasks]
    offsets = [i for i in range(len(long_kinds) - len(kinds) + 1) if long_kinds[i:i + len(kinds)] == kinds]
    if len(offsets) != 1:
        raise ValueError(f"{task}: its subtasks {kinds} are not one run of {LONG_TASK}'s {long_kinds}")
    return tuple(range(offsets[0], offsets[0] + len(kinds)))


def expert_mean_lengths(mean_length: Mapping[Any, float]) -> dict[str, float]:
    """The expert's mean episode length (control steps) of each task of Table I: the sum of
    the mean lengths of its segments' demonstrations (``mean_length``: ``{subtask: mean
    frames}``, :func:`~wamlab.studies.gating.training.assert_segmented`); the expert runs
    each subtask from the state it reaches at the end of the previous one, as in the
    segmented collection."""
    by = {int(k): float(v) for k, v in mean_length.items()}
    out = {}
    for task in HORIZONS.values():
        missing = [k for k in task_segments(task) if k not in by]
        if missing:
            raise ValueError(f"{task}: no demonstrations of segments {missing} to measure the expert's length on")
        out[task] = sum(by[k] for k in task_segments(task))
    return out


def rollout_caps(cfg: GatingConfig, root: str | os.PathLike | None = None) -> dict[str, int]:
    """The rollout cap of each task of Table I: ``ceil(cfg.rollout_factor x`` the expert's
    mean episode length measured on the demonstrations of ``root`` (default: the study's
    dataset)``)``, at most ``cfg.rollout_cap_max``; with ``rollout_factor`` None the fixed
    caps of ``cfg.max_steps``."""
    if cfg.rollout_factor is None:
        return {task: cfg.steps_for(task) for task in HORIZONS.values()}
    lengths = expert_mean_lengths(assert_segmented(root if root is not None else dataset(cfg))["mean_length"])
    caps = {task: math.ceil(cfg.rollout_factor * n) for task, n in lengths.items()}
    return caps if cfg.rollout_cap_max is None else {t: min(c, cfg.rollout_cap_max) for t, c in caps.items()}


def eval_seeds(cfg: GatingConfig, n: int | None = None) -> list[int]:
    """The first ``n`` (default ``cfg.trials``) evaluation seeds, from ``cfg.eval_seed`` up."""
    return [cfg.eval_seed + i for i in range(cfg.trials if n is None else int(n))]


def demonstration_seeds(root: str | os.PathLike) -> list[int]:
    """Every seed the collection of ``root`` used: its episodes' and its skipped attempts'."""
    col = read_collection(root)
    seeds = [int(e["seed"]) for e in col.get("episodes", [])]
    return seeds + [int(a["seed"]) for a in col.get("skipped_attempts", []) if "seed" in a]


def check_eval_seeds(cfg: GatingConfig, root: str | os.PathLike) -> None:
    """Raise ConfigError unless every evaluation seed (Table I's and Fig. 5's) lies outside
    the seeds the collection of ``root`` used."""
    demo = demonstration_seeds(root)
    clash = sorted(set(eval_seeds(cfg, cfg.eval_trials)) & set(demo))
    if clash:
        raise ConfigError(f"GatingConfig.eval_seed: evaluation seeds {clash[:5]} are demonstration seeds "
                          f"(the collection used seeds {min(demo)}..{max(demo)})")


# ----------------------------------------------------------------------------------
# rollouts


def rollout(cfg: GatingConfig, method: str, task: str, seed: int, checkpoint: str | None = None,
            run: str | os.PathLike | None = None, max_steps: int | None = None) -> dict[str, Any]:
    """One long-horizon rollout of ``method`` from checkpoint folder ``checkpoint`` (default:
    the tested one, :func:`~wamlab.studies.gating.training.tested_checkpoint`) for at most
    ``max_steps`` control steps (default: :func:`rollout_caps`), cached."""
    _, transitions = METHODS[method]
    path = str(run) if run is not None else str(train_method(cfg, method))
    checkpoint = tested_checkpoint(path) if checkpoint is None else str(checkpoint)
    cap = rollout_caps(cfg)[task] if max_steps is None else int(max_steps)
    step = checkpoint_step(checkpoint)
    # keyed by the run's artifact key too: retrained weights (new code) give new rollouts
    ident = {"train": train_identity(cfg, method), "checkpoint": Path(path).name, "weights": checkpoint,
             "step": step, "task": task, "seed": int(seed), "transitions": transitions, "max_steps": cap}

    def compute() -> dict[str, Any]:
        torch.set_num_threads(1)
        build_frozen_encoder(policy_config(cfg, method))
        policy, norm = load_run(path, checkpoint)
        trace = run_subtask_sequence(policy, task, seed=int(seed), transitions=transitions, normalizer=norm,
                                     max_steps=cap)
        fed = {trace.instructions[i] for i in trace.instruction_index}
        if trace.long_instruction in fed:
            raise AssertionError(f"{task}: the long-horizon instruction reached the policy")
        return {"method": method, "step": step, "checkpoint": checkpoint, "max_steps": cap, **trace.to_dict()}

    return cached_json(f"studies/gating/rollout/{SLUGS[method]}", ident, compute,
                       code=[__name__, policy_module("rise")])


#: a rollout job: (method, task, seed, checkpoint folder, step cap)
Job = tuple[str, str, int, str, int]


def _rollout_job(cfg: GatingConfig, method: str, task: str, seed: int, checkpoint: str, cap: int,
                 run: str) -> dict[str, Any]:
    return rollout(cfg, method, task, seed, checkpoint, run, cap)


def run_rollouts(cfg: GatingConfig, jobs: Sequence[Job], runs: Mapping[str, Path]) -> list[dict[str, Any]]:
    """``jobs`` of (method, task, seed, checkpoint, cap) -> rollout dicts in job order."""
    return run_jobs([(_rollout_job, (cfg, m, t, s, c, cap, str(runs[m]))) for m, t, s, c, cap in jobs],
                    workers=cfg.workers)


def table_jobs(cfg: GatingConfig, runs: Mapping[str, Path], caps: Mapping[str, int]) -> list[Job]:
    """Table I: every method on every horizon, ``cfg.trials`` seeds, from its tested checkpoint."""
    tested = {m: tested_checkpoint(runs[m]) for m in METHODS}
    return [(m, t, s, tested[m], int(caps[t])) for m in METHODS for t in HORIZONS.values() for s in eval_seeds(cfg)]


def curve_jobs(cfg: GatingConfig, runs: Mapping[str, Path], caps: Mapping[str, int]) -> list[Job]:
    """Fig. 5: GR00T and RISE on ``cfg.curve_task`` from each of their kept step checkpoints,
    ``cfg.fig5_trials`` seeds each."""
    task = cfg.curve_task
    return [(m, task, s, c, int(caps[task])) for m in ("GR00T", "RISE") for c in kept_checkpoints(runs[m])
            for s in eval_seeds(cfg, cfg.fig5_trials)]


def gate_trace(cfg: GatingConfig, run: str | os.PathLike, method: str = "RISE", task: str = LONG_TASK,
               seed: int | None = None, rrd: str | os.PathLike | None = None,
               max_steps: int | None = None) -> dict[str, Any]:
    """One rollout from the tested checkpoint kept with every head-camera frame (Fig. 7),
    cached as an artifact (``trace.json`` + ``frames.npz``); with ``rrd`` also written as a
    Rerun recording with the gate as a time series. ``max_steps``: default :func:`rollout_caps`."""
    seed = cfg.eval_seed if seed is None else int(seed)
    _, transitions = METHODS[method]
    checkpoint = tested_checkpoint(run)
    cap = rollout_caps(cfg)[task] if max_steps is None else int(max_steps)
    ident = {"train": train_identity(cfg, method), "checkpoint": Path(run).name, "weights": checkpoint,
             "task": task, "seed": seed, "transitions": transitions, "max_steps": cap}

    def build(work: Path) -> None:
        torch.set_num_threads(1)
        build_frozen_encoder(policy_config(cfg, method))
        policy, norm = load_run(str(run), checkpoint)
        tr = run_subtask_sequence(policy, task, seed=seed, transitions=transitions, normalizer=norm,
                                  max_steps=cap, keep_frames=True, frame_stride=1)
        (work / "trace.json").write_text(json.dumps({"method": method, "checkpoint": checkpoint, **tr.to_dict()}))
        np.savez_compressed(work / "frames.npz", frames=np.stack(tr.frames))

    path = cached(f"studies/gating/trace/{SLUGS[method]}", ident, build,
                  code=[__name__, policy_module("rise")])
    trace = json.loads((path / "trace.json").read_text())
    frames = np.load(path / "frames.npz")["frames"]
    if rrd is not None:
        # lazy: display code (rerun-sdk), only with rrd=
        from wamlab.viz.rerun_log import log_episode, open_recording

        fields = {f.name for f in dataclasses.fields(RolloutTrace)}
        tr = RolloutTrace(**{k: v for k, v in trace.items() if k in fields})
        tr.frames = list(frames)
        rec = open_recording("wamlab-rise-gating", save=rrd)
        log_episode(rec, rerun_episode(tr), fps=1.0 / CONTROL_DT, prefix=f"{SLUGS[method]}_{task}")
        rec.flush()
    trace["frames"] = frames
    return trace
