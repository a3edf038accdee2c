"""One benchmark cell = (policy, task): its demonstrations, its cached training through
``wamlab train``, its held-out evaluation seeds and its cached closed-loop evaluation."""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from wamlab.cache import cached, cached_dataset, cached_json, manifest, policy_module
from wamlab.checkpoint import CHECKPOINTS, best_checkpoint
from wamlab.data.collect import CollectConfig, read_collection
from wamlab.data.reader import WamDataset
from wamlab.errors import ConfigError
from wamlab.evaluate import EvalResult, evaluate, wilson_interval
from wamlab.io import load_json
from wamlab.selection import Score, checkpoint_candidates, checkpoint_step, choose
from wamlab.sim.tasks import get_task
from wamlab.sim.world import World
from wamlab.studies.benchmark.config import KIND_EVAL, KIND_RUN, KIND_SEEDS, BenchmarkConfig
from wamlab.train import SUMMARY
from wamlab.train_entry import train_cli


def dataset_config(task: str, cfg: BenchmarkConfig, *, tracks: bool = False):
    """The :class:`~wamlab.data.collect.CollectConfig` of ``task``'s demonstrations (``tracks``:
    the same episodes with point tracks; rendering never changes the physics)."""
    return CollectConfig(task=task, episodes=cfg.n_demos, seed=0, only_success=True, image_size=cfg.image_size,
                         tracks=bool(tracks))


def dataset(task: str, cfg: BenchmarkConfig, *, tracks: bool = False, workers: int = 1,
            progress: bool = False) -> Path:
    """The (cached) demonstrations of ``task`` (see :func:`dataset_config`)."""
    return cached_dataset(dataset_config(task, cfg, tracks=tracks), workers=workers, progress=progress)


def expert_mean_length(data: str | os.PathLike) -> float:
    """Mean episode length (control steps) of the demonstrations in ``data``."""
    lengths = WamDataset(data).episode_lengths
    if len(lengths) == 0:
        raise ConfigError(f"{data}: the dataset has no episodes")
    return float(sum(int(x) for x in lengths) / len(lengths))


def rollout_cap(mean_length: float, factor: float = 1.5, cap_max: int | None = None) -> int:
    """``ceil(factor * mean_length)``, at most ``cap_max``."""
    if not (mean_length > 0 and factor > 0):
        raise ConfigError(f"rollout_cap: mean_length and factor must be positive, got {mean_length}, {factor}")
    cap = math.ceil(factor * mean_length)
    return cap if cap_max is None else min(cap, int(cap_max))


def _demo_seeds(data: str | os.PathLike) -> tuple[int, list[int]]:
    """``(episodes, seeds)`` of the collection of ``data``: how many episodes it recorded and
    every seed it used (its episodes' and its skipped attempts')."""
    col = read_collection(data)
    episodes = col.get("episodes", [])
    seeds = [int(e["seed"]) for e in episodes]
    seeds += [int(a["seed"]) for a in col.get("skipped_attempts", []) if "seed" in a]
    return len(episodes), seeds


def _cell_code(policy: str) -> tuple[str, ...]:
    """Cache roots of a cell's training and evaluation: this module (it defines the builds)
    and the module of ``policy``, which they reach by name through the policy registry."""
    return (__name__, policy_module(policy))



def trained_policy(policy: str, data: str | os.PathLike, *, steps: int, preset: str = "cpu",
                   overrides: Sequence[str] = (), seed: int = 0, progress: bool = False) -> Path:
    """The run folder of ``wamlab train POLICY --data DATA --preset PRESET --steps STEPS --set
    OVERRIDES... --set train.seed=SEED``, trained once and cached (a killed run resumes).

    The key is exactly these arguments (the dataset by its cache path) plus the source of
    the training code and of the model's package: a study that needs the same policy,
    data and budget gets the same folder. The manifest's ``result`` holds the
    ``TrainResult`` fields :func:`training_info` reads.
    """
    config = {"policy": policy, "preset": preset, "data": os.fspath(data), "steps": int(steps),
              "overrides": [str(x) for x in overrides], "seed": int(seed)}

    def build(work: Path) -> dict[str, Any]:
        items = [*config["overrides"], f"train.seed={int(seed)}", f"train.progress={'true' if progress else 'false'}"]
        res = train_cli(policy, data, preset=preset, steps=int(steps), out_dir=work, overrides=items)
        return res.record()

    return cached(f"{KIND_RUN}/{policy}", config, build, code=_cell_code(policy))


def training_info(run_dir: str | os.PathLike) -> dict[str, Any]:
    """What a cached run reports about its training: the ``TrainResult`` fields stored in
    its manifest, updated with the run's ``training_summary.json`` when it has one. Keys
    that training does not report are absent."""
    info = dict(manifest(run_dir).get("result") or {})
    path = Path(run_dir) / SUMMARY
    if path.is_file():
        summary = load_json(path)
        if isinstance(summary, Mapping):  # the run's own record wins ("stop_step" is TrainResult.step)
            info.update({("step" if k == "stop_step" else k): v for k, v in summary.items()})
    return info


def _reachable(task: str, seed: int, image_size: int) -> bool:
    """Whether the expert reaches the start state of segment task ``task`` at ``seed``."""
    cfg = CollectConfig(task=task, episodes=1, seed=int(seed), image_size=image_size)
    world = World(cfg.world_config(render=False))
    try:
        world.reset(int(seed))
    except RuntimeError:  # World._fast_forward: the expert failed an earlier subtask
        return False
    finally:
        world.close()
    return True


def _first_usable(usable: Callable[[int], bool], n: int, start: int, tries: int, what: str) -> list[int]:
    """The first ``n`` seeds ``s`` of ``start .. start + tries - 1`` with ``usable(s)``."""
    out: list[int] = []
    for s in range(int(start), int(start) + int(tries)):
        if usable(s):
            out.append(s)
            if len(out) == n:
                return out
    raise ConfigError(f"eval_seeds: only {len(out)} of seeds {start}..{start + tries - 1} of {what} are usable; "
                      f"{n} are needed")


def eval_seeds(task: str, n: int, start: int, *, image_size: int = 64, max_tries: int | None = None) -> list[int]:
    """The ``n`` held-out seeds of ``task``: ``start, start + 1, ...``; for a segment task that
    starts after the parent's first subtask, the first ``n`` from ``start`` whose start state
    the scripted expert reaches (cached per task, so every policy is rolled out from the same
    starts; at most ``max_tries``, default ``4 n``, seeds are tried)."""
    spec = get_task(task)
    if spec.segment_of is None or not spec.segment:  # nothing to fast-forward through
        return list(range(int(start), int(start) + int(n)))
    tries = int(max_tries) if max_tries is not None else 4 * int(n)

    def scan() -> list[int]:
        return _first_usable(lambda s: _reachable(task, s, image_size), n, start, tries,
                             f"segment task {task!r} (start state reachable)")

    key = {"task": task, "n": int(n), "start": int(start), "image_size": int(image_size), "max_tries": tries}
    return [int(s) for s in cached_json(KIND_SEEDS, key, scan, code=[__name__])]


def _seed_blocks(seeds: Sequence[int]) -> list[tuple[int, int]]:
    """``[(first seed, count), ...]`` of the runs of consecutive seeds in ``seeds``."""
    blocks: list[list[int]] = []
    for s in seeds:
        if blocks and s == blocks[-1][0] + blocks[-1][1]:
            blocks[-1][1] += 1
        else:
            blocks.append([int(s), 1])
    return [(a, b) for a, b in blocks]


def evaluate_run(run_dir: Path, task: str, seeds: Sequence[int], max_steps: int, image_size: int,
                  policy: str, workers: int = 1, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The cached closed-loop evaluation of a run folder (or one of its checkpoints) on
    ``seeds`` (``EvalResult.to_dict``), the trained config changed by ``overrides`` for the
    rollouts (``BenchmarkConfig.eval_overrides``); ``workers`` processes: the episodes do
    not depend on it, so it is not part of the key."""
    key = {"run": os.fspath(run_dir), "task": task, "seeds": [int(s) for s in seeds], "max_steps": int(max_steps),
           "image_size": int(image_size), "device": "cpu"}
    if overrides:  # keyed only when set: the evaluations of the preset's execution keep their key
        key["config_overrides"] = dict(sorted(overrides.items()))

    def compute() -> dict[str, Any]:
        parts = [evaluate(os.fspath(run_dir), task, episodes=count, seed=first, max_steps=int(max_steps),
                          image_size=int(image_size), workers=int(workers), progress=False, device="cpu",
                          config_overrides=dict(overrides) if overrides else None)
                 for first, count in _seed_blocks(seeds)]
        episodes = []
        for part in parts:
            for e in part.episodes:
                episodes.append(dataclasses.replace(e, index=len(episodes)))
        merged = dataclasses.replace(parts[0], episodes=episodes, seed=int(seeds[0]),
                                     wall_s=sum(p.wall_s for p in parts))
        return merged.to_dict()

    return cached_json(KIND_EVAL, key, compute, code=_cell_code(policy))


def select_checkpoint(run_dir: Path, task: str, seeds: Sequence[int], max_steps: int, image_size: int,
                      policy: str, overrides: Mapping[str, Any] | None = None) -> tuple[Path, list[dict[str, Any]]]:
    """The checkpoint of ``run_dir`` that :func:`wamlab.selection.choose` prefers after a
    cached rollout of every candidate (:func:`wamlab.selection.checkpoint_candidates`) on
    the validation ``seeds`` (under ``overrides``, as :func:`evaluate_run`), and every
    candidate's score (``Score.to_dict``, by step)."""
    scores = []
    for cand in checkpoint_candidates(run_dir):
        ev = EvalResult.from_dict(evaluate_run(run_dir / CHECKPOINTS / cand.name, task, seeds, max_steps,
                                               image_size, policy, overrides=overrides))
        k = sum(bool(e.success) for e in ev.episodes)
        scores.append(Score(cand, k, ev.n, float(ev.task_progress)))
    chosen = choose(scores)
    return run_dir / CHECKPOINTS / chosen.candidate.name, [s.to_dict() for s in scores]


def _selection_fields(cfg: BenchmarkConfig, task: str, run_dir: Path, test_seeds: Sequence[int],
                      demo_seeds: Sequence[int], cap: int, expert_mean: float,
                      policy: str) -> tuple[Path, dict[str, Any]]:
    """With ``cfg.select_trials``: the checkpoint chosen on validation seeds, and the row's
    selection fields (the validation scores, the chosen step, and the test rate of the
    best-loss checkpoint for comparison); without: the run folder itself and no fields."""
    if not cfg.select_trials:
        return run_dir, {}
    val_seeds = eval_seeds(task, cfg.select_trials, cfg.select_seed, image_size=cfg.image_size)
    clash = sorted(set(val_seeds) & (set(test_seeds) | set(demo_seeds)))
    if clash:
        raise ConfigError(f"BenchmarkConfig.select_seed: validation seeds {clash[:5]} of {task} are test or "
                          f"demonstration seeds")
    overrides = cfg.eval_overrides.get(policy)
    chosen, scores = select_checkpoint(run_dir, task, val_seeds, cap, cfg.image_size, policy, overrides)
    step = next(s["step"] for s in scores if s["checkpoint"] == chosen.name)
    fields: dict[str, Any] = {"selection": scores, "selected_step": step,
                              "select_seed_first": int(val_seeds[0]), "select_trials": len(val_seeds)}
    by_loss = best_checkpoint(run_dir)
    if by_loss is not None:
        # the best-loss checkpoint of the chosen step holds the chosen weights: reuse its (cached) test rollouts
        same = checkpoint_step(by_loss.name) == step
        ev = EvalResult.from_dict(evaluate_run(chosen if same else by_loss, task, test_seeds, cap, cfg.image_size,
                                               policy, overrides=overrides))
        fields["by_loss"] = {"checkpoint": by_loss.name, **_rate_fields(ev),
                             "by_cap": _by_cap(ev, expert_mean, cfg)}
    return chosen, fields


def run_cell(cfg: BenchmarkConfig, policy: str, task: str, *, stage: str = "short") -> dict[str, Any]:
    """The row of cell (``policy``, ``task``): demonstrations, training, the choice of a
    checkpoint (with ``cfg.select_trials``) and the test evaluation, each cached (see the
    module docstring)."""
    data = dataset(task, cfg, tracks=policy in cfg.tracks_policies)
    demos, demo_seeds = _demo_seeds(data)
    mean_len = expert_mean_length(data)
    cap = rollout_cap(mean_len, cfg.rollout_factor, cfg.rollout_cap_max)
    seeds = eval_seeds(task, cfg.n_trials, cfg.eval_seed, image_size=cfg.image_size)
    overlap = sorted(set(seeds) & set(demo_seeds))
    if overlap:
        raise ConfigError(f"BenchmarkConfig.eval_seed: evaluation seeds {overlap[:5]} of {task} are demonstration "
                          f"seeds (demonstrations used seeds up to {max(demo_seeds)})")
    run_dir = trained_policy(policy, data, steps=cfg.steps, preset=cfg.preset, overrides=cfg.overrides_for(policy),
                             seed=cfg.seed)
    info = training_info(run_dir)
    tested, selection = _selection_fields(cfg, task, run_dir, seeds, demo_seeds, cap, mean_len, policy)
    ev = EvalResult.from_dict(evaluate_run(tested, task, seeds, cap, cfg.image_size, policy,
                                           overrides=cfg.eval_overrides.get(policy)))
    return {
        "policy": policy, "task": task, "stage": stage, "status": "ok", "error": None,
        "subtasks": len(get_task(task).subtasks), **eval_fields(ev, mean_len, cfg),
        "demos": demos, "eval_seed_first": int(seeds[0]), "eval_seed_last": int(seeds[-1]),
        "step_cap": info.get("max_steps", cfg.steps), "stop_step": info.get("step"),
        "best_step": info.get("best_step"), "stop_reason": info.get("stop_reason"),
        "converged": info.get("converged"), "run": f"{KIND_RUN}/{policy}/{run_dir.name}",
        "train_wall_s": info.get("wall_s"), "num_parameters": ev.num_parameters, "curve": info.get("curve"),
        "eval_overrides": dict(cfg.eval_overrides.get(policy) or {}), **selection,
    }


def _rate_fields(ev: EvalResult) -> dict[str, Any]:
    k = sum(bool(e.success) for e in ev.episodes)
    lo, hi = wilson_interval(k, ev.n)
    return {"k": k, "n": ev.n, "success_rate": k / ev.n, "ci_lo": lo, "ci_hi": hi,
            "task_progress": ev.task_progress, "subtask_success": list(ev.subtask_success),
            "mean_steps": ev.mean_steps}


def _by_cap(ev: EvalResult, expert_mean: float, cfg: BenchmarkConfig) -> list[dict[str, Any]]:
    """The rate fields of ``ev`` within each cap of ``cfg.report_factors`` and the full cap
    (``{"factor", "cap", ...}``, shortest first; :meth:`EvalResult.within`)."""
    if ev.max_steps is None:
        raise ConfigError(f"eval_fields: the evaluation of {ev.policy} on {ev.task} has no step limit")
    out = []
    for factor in (*sorted(cfg.report_factors), cfg.rollout_factor):
        short = rollout_cap(expert_mean, factor, cfg.rollout_cap_max)
        out.append({"factor": float(factor), "cap": short, **_rate_fields(ev.within(min(short, ev.max_steps)))})
    return out


def eval_fields(ev: EvalResult, expert_mean: float, cfg: BenchmarkConfig) -> dict[str, Any]:
    """The closed-loop fields of a cell's row from its evaluation ``ev`` (run to the cap of
    ``cfg.rollout_factor``): successes ``k`` of ``n`` with the Wilson interval, task progress
    and per-subtask success at that cap; ``by_cap``, the same at each cap of
    ``cfg.report_factors`` and at the full cap (``{"factor", "cap", ...}``, shortest first,
    read off the same rollouts: :meth:`EvalResult.within`); ``success_steps``, the step at
    which each successful trial ended; the step counts, errors, checkpoint and wall time."""
    cap = ev.max_steps
    return {
        **_rate_fields(ev), "by_cap": _by_cap(ev, expert_mean, cfg), "subtask_kinds": list(ev.subtask_kinds),
        "success_steps": sorted(int(e.steps) for e in ev.episodes if e.success),
        "episode_errors": sum(1 for e in ev.episodes if e.error),
        "expert_mean_length": expert_mean, "rollout_cap": cap,
        "checkpoint": Path(ev.checkpoint).name if ev.checkpoint else None, "eval_wall_s": ev.wall_s,
    }


def _error_row(policy: str, task: str, stage: str, exc: BaseException) -> dict[str, Any]:
    return {"policy": policy, "task": task, "stage": stage, "status": "error",
            "error": f"{type(exc).__name__}: {exc}".splitlines()[0][:300],
            "subtasks": len(get_task(task).subtasks), "k": None, "n": 0, "success_rate": None, "ci_lo": None,
            "ci_hi": None}
