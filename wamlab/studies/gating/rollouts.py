"""The gating study's long-horizon rollouts: cached per (method, task, seed, checkpoint),
run in the study's process pool, and the one rollout kept with its frames (Fig. 7)."""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wamlab.cache import cached, cached_json, policy_module
from wamlab.data.normalize import Normalizer
from wamlab.models.rise.transitions import RolloutTrace, rerun_episode, run_subtask_sequence
from wamlab.sim.world import CONTROL_DT
from wamlab.studies.gating.config import GatingConfig
from wamlab.studies.gating.paper import HORIZONS, LONG_TASK, METHODS, SLUGS
from wamlab.studies.gating.pool import process_pool
from wamlab.studies.gating.training import (
    build_frozen_encoder,
    policy_config,
    train_identity,
    train_method,
)
from wamlab.train import load_policy

_LOADED: dict[tuple[str, int], Any] = {}


def load_run(run: str, step: int):
    """``(policy, Normalizer)`` of checkpoint ``step`` of run folder ``run`` (the last one kept in memory)."""
    key = (run, step)
    if key not in _LOADED:
        policy, norm = load_policy(Path(run) / "checkpoints" / f"step_{step:08d}", use_ema=False, device="cpu")
        policy.eval()
        _LOADED.clear()
        _LOADED[key] = (policy, Normalizer.from_state_dict(norm))
    return _LOADED[key]


def rollout(cfg: GatingConfig, method: str, task: str, seed: int, step: int | None = None,
            run: str | os.PathLike | None = None) -> dict[str, Any]:
    """One long-horizon rollout of ``method`` at checkpoint ``step`` (default: the last), cached."""
    step = cfg.train_steps if step is None else int(step)
    _, transitions = METHODS[method]
    path = str(run) if run is not None else str(train_method(cfg, method))
    # keyed by the checkpoint's artifact key too: retrained weights (new code) give new rollouts
    ident = {"train": train_identity(cfg, method), "checkpoint": Path(path).name, "step": step, "task": task,
             "seed": int(seed), "transitions": transitions, "max_steps": cfg.steps_for(task)}

    def compute() -> dict[str, Any]:
        torch.set_num_threads(1)
        build_frozen_encoder(policy_config(cfg, method))
        policy, norm = load_run(path, step)
        trace = run_subtask_sequence(policy, task, seed=int(seed), transitions=transitions, normalizer=norm,
                                     max_steps=cfg.steps_for(task))
        fed = {trace.instructions[i] for i in trace.instruction_index}
        if trace.long_instruction in fed:
            raise AssertionError(f"{task}: the long-horizon instruction reached the policy")
        return {"method": method, "step": step, **trace.to_dict()}

    return cached_json(f"studies/gating/rollout/{SLUGS[method]}", ident, compute,
                       code=[__name__, policy_module("rise")])


def _rollout_job(cfg: GatingConfig, method: str, task: str, seed: int, step: int, run: str) -> dict[str, Any]:
    return rollout(cfg, method, task, seed, step, run)


def run_rollouts(cfg: GatingConfig, jobs: Sequence[tuple[str, str, int, int]], runs: Mapping[str, Path]
                 ) -> list[dict[str, Any]]:
    """``jobs`` of (method, task, seed, step) -> rollout dicts in job order."""
    if cfg.workers <= 1:
        return [rollout(cfg, m, t, s, st, runs[m]) for m, t, s, st in jobs]
    with process_pool(cfg.workers) as pool:
        futures = [pool.submit(_rollout_job, cfg, m, t, s, st, str(runs[m])) for m, t, s, st in jobs]
        return [f.result() for f in futures]


def eval_seeds(cfg: GatingConfig) -> list[int]:
    return [cfg.eval_seed + i for i in range(cfg.trials)]


def table_jobs(cfg: GatingConfig) -> list[tuple[str, str, int, int]]:
    return [(m, t, s, cfg.train_steps) for m in METHODS for t in HORIZONS.values() for s in eval_seeds(cfg)]


def curve_jobs(cfg: GatingConfig) -> list[tuple[str, str, int, int]]:
    return [(m, cfg.curve_task, s, st) for m in ("GR00T", "RISE") for st in cfg.checkpoint_steps()
            for s in eval_seeds(cfg)]


def gate_trace(cfg: GatingConfig, run: str | os.PathLike, method: str = "RISE", task: str = LONG_TASK,
               seed: int | None = None, rrd: str | os.PathLike | None = None) -> dict[str, Any]:
    """One rollout kept with every head-camera frame (Fig. 7), cached as an artifact
    (``trace.json`` + ``frames.npz``); with ``rrd`` also written as a Rerun recording with the
    gate as a time series."""
    seed = cfg.eval_seed if seed is None else int(seed)
    _, transitions = METHODS[method]
    ident = {"train": train_identity(cfg, method), "checkpoint": Path(run).name, "task": task, "seed": seed,
             "transitions": transitions, "max_steps": cfg.steps_for(task)}

    def build(work: Path) -> None:
        torch.set_num_threads(1)
        build_frozen_encoder(policy_config(cfg, method))
        policy, norm = load_run(str(run), cfg.train_steps)
        tr = run_subtask_sequence(policy, task, seed=seed, transitions=transitions, normalizer=norm,
                                  max_steps=cfg.steps_for(task), keep_frames=True, frame_stride=1)
        (work / "trace.json").write_text(json.dumps({"method": method, **tr.to_dict()}))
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
