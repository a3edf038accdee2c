"""Closed-loop evaluation: rollouts of a policy in :class:`~wamlab.sim.env.WamEnv`.

``evaluate(policy, task, episodes=N)`` runs ``N`` episodes of ``task`` and reports SR, TP
and the per-subtask success table (:mod:`wamlab.metrics`), steps per episode, the
**inference latency** of ``policy.select_action`` per control step, min / avg / max in ms
over every call of every episode (MIMO Table III; with an action queue most calls only pop
a queued action, the calls that predict a chunk are the max), and the policy's trainable
**parameter count**.

Its parts: the metrics and records (:mod:`wamlab.metrics`), the processor from observation
to batch (:class:`wamlab.processor.ObservationAdapter`), the actors
(:mod:`wamlab.actors`) and the episode loop (:func:`wamlab.sim.rollout.rollout`); this
module holds checkpoint loading for evaluation, the live-view hooks, the process pool and
``wamlab eval``.

Episodes and seeds
------------------
Episode ``i`` builds a fresh env (as ``wamlab collect`` builds a fresh ``World`` per
attempt), resets it with ``seed + i`` and seeds Python's, NumPy's and torch's global
RNGs with ``wamlab.rng.mix_seed(seed, i)`` (for policies that sample, e.g. flow
noise). Nothing carries over between episodes, so each episode's result depends only on
``(policy, task, settings, seed + i)``, not on ``workers`` or on which process ran it.
:func:`eval_cli` (``wamlab eval``) starts at ``wamlab.seeds.HELD_OUT_SEED`` unless told
otherwise: seeds that ``wamlab collect`` does not record by default. With ``workers > 1`` episodes run in ``spawn`` processes (one torch thread each); the
policy travels as its checkpoint path, or as ``(name, config, state_dict)`` for a policy
object, and the normalizer as its ``state_dict()``. Latency is measured in whichever
process ran the episode (the only field that differs between runs).

An episode ends at success (``terminated``), at the step limit (``max_steps``, default
the task's), at a divergence of the simulation (``error``), at a non-finite action
(``error``), or, for the scripted expert, ``SETTLE_STEPS`` steps after its plan finished
(as in ``wamlab.data.collect.expert_rollout``).

Inputs the policy sees
----------------------
The batch is built exactly as :class:`wamlab.data.windows.WindowDataset` +
:func:`wamlab.data.windows.collate` build a training batch from a dataset that ``wamlab
collect`` recorded (:mod:`wamlab.processor`). The env is built with the policy's cameras
at ``image_size`` (default 64, ``wamlab collect``'s default: a checkpoint does not record
the image size of its data) and the action mode its ``action_dim`` implies (16:
``"joint"``, 17: ``"ee"``).

The scripted expert
-------------------
``policy="expert"`` evaluates the task's scripted expert (``wamlab.sim.experts``, with
privileged state) through the same loop, env and metrics: the reference row of the
table. It runs as the env's autopilot, so its action is applied exactly as ``wamlab
collect`` applies it (unclipped float64; clipping to the float32 action bounds moves
targets that sit on a joint limit by ~1e-8, and that alone changes the outcome of some
episodes: the simulation is chaotic), and its SR equals the success rate of the data
collection for the same seeds. The time of ``Expert.act`` (``act_human`` for the human
embodiment, where only the expert can be evaluated) is its latency.

Live views (``workers = 1`` only)
---------------------------------
``live="meshcat"`` mirrors every episode's world into meshcat (a server on 127.0.0.1,
or the visualizer passed as ``vis``) and streams the poses after each control step, with
markers on the current subtask's targets (``wamlab.sim.view``). ``live="rerun"`` starts a
Rerun web viewer on 127.0.0.1 (``wamlab.viz.rerun_log.serve_viewer``) and logs each
episode (camera images, motion, actions, subtask changes) under ``episode_XXX/`` when it
ends; ``rerun_save="file.rrd"`` writes the same recording to a file (with or without a
live view).
"""

from __future__ import annotations

import atexit
import dataclasses
import hashlib
import logging
import multiprocessing as mp
import os
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from wamlab.actors import EXPERT, ExpertActor, PolicyActor
from wamlab.bounds import check_device, cpu_cores, path_errors
from wamlab.checkpoint import best_checkpoint, latest_checkpoint, load_policy
from wamlab.errors import CheckpointError, CheckpointNotFoundError, ConfigError
from wamlab.io import load_json
from wamlab.lock import OutputLock
from wamlab.metrics import (
    EpisodeRecord,
    EvalResult,
    format_table,
    subtask_success,
    task_progress,
    wilson_interval,
    within_noise,
)
from wamlab.policy import Policy, make_policy, policy_class, policy_names, resolve_device
from wamlab.processor import IDENTITY, ObservationAdapter, as_normalizer
from wamlab.rng import mix_seed, seed_all
from wamlab.seeds import COLLECT_SEED, HELD_OUT_SEED, seed_range
from wamlab.sim.env import WamEnv
from wamlab.sim.rollout import SETTLE_STEPS, RolloutHooks, rollout
from wamlab.sim.tasks import get_task
from wamlab.sim.world import CONTROL_DT, RANDOMIZATION_AXES

__all__ = [
    "EXPERT",
    "IDENTITY",
    "SETTLE_STEPS",
    "EpisodeRecord",
    "EvalResult",
    "ObservationAdapter",
    "evaluate",
    "eval_cli",
    "format_table",
    "load_for_eval",
    "subtask_success",
    "task_progress",
    "wilson_interval",
    "within_noise",
]

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------
# loading


def _checkpoint_dir(path: str | os.PathLike) -> Path:
    """``path`` if it is a checkpoint folder; for a run folder its best checkpoint
    (lowest held-out loss, :func:`wamlab.checkpoint.best_checkpoint`) when it has one, else
    its newest step checkpoint."""
    path = Path(path)
    if not path.exists():
        raise CheckpointNotFoundError(f"checkpoint not found: {path}")
    if (path / "model.safetensors").is_file():
        return path
    latest = best_checkpoint(path) or latest_checkpoint(path)
    if latest is None:
        raise CheckpointNotFoundError(f"no wamlab checkpoint in {path} (expected model.safetensors there or "
                                f"checkpoints/step_*/ below it)")
    return latest


def load_for_eval(path: str | os.PathLike, *, device: str | torch.device | None = None, use_ema: bool = True,
                  config_overrides: Mapping[str, Any] | None = None, normalizer: Any = None,
                  ) -> tuple[Any, Any, Path]:
    """``(policy, normalizer, checkpoint dir)`` from a train output folder or checkpoint dir.

    The policy comes from :func:`wamlab.checkpoint.load_policy` (eval mode, EMA weights when
    saved); ``device`` None is CUDA when available. ``normalizer`` None takes the
    checkpoint's stats and raises ValueError naming the checkpoint when it has none (pass
    ``"identity"`` for a policy trained without normalization, or a Normalizer / state
    dict to override). A checkpoint of a policy that is not registered raises ValueError
    naming the checkpoint and the policy.
    """
    ckpt = _checkpoint_dir(path)
    try:
        config = load_json(ckpt / "config.json")
    except CheckpointNotFoundError:
        raise CheckpointNotFoundError(f"checkpoint {ckpt} has no config.json") from None
    rec = config.get("policy") if isinstance(config, Mapping) else None
    if not isinstance(rec, Mapping) or "name" not in rec:
        raise CheckpointError(f"checkpoint {ckpt}: config.json has no 'policy' record (not written by wamlab.train)")
    name = rec["name"]
    try:
        policy_class(name)
    except ValueError:
        raise CheckpointError(f"checkpoint {ckpt} was written by policy {name!r}, which is not a known policy "
                         f"(known: {', '.join(policy_names()) or 'none'})") from None
    if normalizer is None:
        extra_path = ckpt / "extra.json"
        extra = load_json(extra_path) if extra_path.is_file() else {}
        state = extra.get("normalization") if isinstance(extra, Mapping) else None
        if state is None:
            raise CheckpointError(
                f"checkpoint {ckpt} has no normalization stats ({extra_path.name} 'normalization' is "
                f"{'missing' if not isinstance(extra, Mapping) or 'normalization' not in extra else 'null'}): "
                f"the policy's inputs and actions cannot be mapped to and from its training scale; pass "
                f"normalizer='identity' (wamlab eval --no-normalization) if it was trained on raw values")
        try:
            normalizer = as_normalizer(state)
        except ValueError as exc:
            raise CheckpointError(f"checkpoint {ckpt}: {exc}") from None
    else:
        normalizer = as_normalizer(normalizer)
    dev = resolve_device("auto" if device is None else device)
    policy, _ = load_policy(ckpt, use_ema=use_ema, device=dev, config_overrides=config_overrides)
    return policy, normalizer, ckpt


# ----------------------------------------------------------------------------------
# live views


class _LiveHooks:
    """meshcat streaming and/or Rerun logging of the rollouts (main process only).

    Rerun gets what a recorded episode holds (``wamlab.viz.rerun_log.RolloutStreams``): the
    3D scene (body transforms and shapes, camera frusta), the camera images, named action,
    state and motion series, subtask events and a blueprint, under ``episode_<i>/``.

    Live viewers never stop the rollouts: a viewer that cannot be started, dies or stops
    answering gives one ``ViewerWarning`` and is dropped (meshcat through
    ``GuardedVisualizer``, Rerun through ``GuardedRecording``; any other exception of a live
    hook is caught the same way). The ``rerun_save`` file has a recording of its own whose
    errors do propagate: it is the user's output.
    """

    def __init__(self, live: str | None, rerun_save: str | os.PathLike | None, vis: Any,
                 say: Callable[[str], None], fps: float) -> None:
        self.live, self.say, self.fps = live, say, fps
        self.vis = vis
        self.view = self.markers = None
        self.rec = None  # the .rrd file (errors propagate)
        self.live_rec = None  # the live Rerun viewer (guarded)
        self.viewer = None
        self.streams = None  # wamlab.viz.rerun_log.RolloutStreams of the episode being rolled out
        if rerun_save is not None or live == "rerun":
            # lazy: display code (rerun-sdk), only for a recording or a live view
            from wamlab.viz.rerun_log import open_recording

            if rerun_save is not None:
                self.rec = open_recording("wamlab-eval", save=rerun_save)
            if live == "rerun":
                self._live(self._start_rerun)

    def _live(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run a live-view step; on failure warn once and drop the live view."""
        if self.live is None:
            return None
        try:
            return fn(*args)
        except Exception as exc:  # noqa: BLE001 - a viewer fault must not stop the rollouts
            # lazy: display code, only when a live view failed
            from wamlab.viz.rerun_log import ViewerWarning

            warnings.warn(f"live view {self.live!r} failed ({type(exc).__name__}: {exc}); "
                          "the evaluation continues without it", ViewerWarning, stacklevel=2)
            self.live = None
            self.view = self.markers = None
            self.live_rec = None
            return None

    def _start_rerun(self) -> None:
        # lazy: display code (rerun-sdk), only for a live view
        from wamlab.viz.rerun_log import open_recording, serve_viewer, stop_viewer

        self.viewer, connect, web = serve_viewer()
        atexit.register(stop_viewer, self.viewer)  # it outlives evaluate(), not the process
        self.say(f"rerun: {web}")
        self.live_rec = open_recording("wamlab-eval", connect=connect, guard=True)
        self.live_rec.flush_timeout_s = 5.0  # per episode: a local viewer takes well under 1 s

    def _reset_meshcat(self, env) -> None:
        # lazy: display code (meshcat), only for a live view
        from wamlab.sim.view import _Markers, subtask_targets
        from wamlab.viz.meshcat_view import MeshcatView

        first = self.view is None
        self.view = MeshcatView(env.world.model, self.vis)
        self.vis = self.view.vis
        if first and hasattr(self.vis, "url"):
            self.say(f"meshcat: {self.view.url()}")
        self.markers = _Markers(self.view)
        self._targets = subtask_targets
        self._step_meshcat(env)

    def _step_meshcat(self, env) -> None:
        if self.view is not None and self.view.alive:
            self.view.update(env.world.data)
            self.markers.update(self._targets(env.world))

    def reset(self, index: int, env) -> None:
        if self.live == "meshcat":
            self._live(self._reset_meshcat, env)
        if self.rec is not None or self.live_rec is not None:
            # lazy: display code (rerun-sdk), only when recording
            from wamlab.viz.rerun_log import RolloutStreams

            self.streams = RolloutStreams(env)  # the 3D scene, cameras, state, motion, actions

    def frame(self, env, obs) -> None:
        if self.streams is not None:
            self.streams.frame(env, obs)

    def step(self, env, action=None) -> None:
        if self.streams is not None and action is not None:
            self.streams.action(action)
        if self.view is not None:
            self._live(self._step_meshcat, env)

    def end(self, index: int, env, rec: EpisodeRecord) -> None:
        streams, self.streams = self.streams, None
        if streams is None or not streams.frames:
            return
        prefix = f"episode_{index:03d}"
        if self.rec is not None:
            streams.log(self.rec, fps=self.fps, prefix=prefix)
        if self.live_rec is not None:
            self._live(lambda: streams.log(self.live_rec, fps=self.fps, prefix=prefix))
            self._live(self.live_rec.flush)  # a dead viewer shows here (guarded: warns once)

    def close(self) -> None:
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()  # the .rrd file is complete (with its footer) once evaluate returns
            self.rec = None
        if self.live_rec is not None:
            self._live(self.live_rec.flush)


# ----------------------------------------------------------------------------------
# one episode


@dataclasses.dataclass(frozen=True)
class _RunConfig:
    task: str
    embodiment: str
    randomize: tuple[str, ...]
    max_steps: int | None
    image_size: int
    seed: int


def _make_env(actor, rc: _RunConfig):
    kw = actor.env_kwargs()
    return WamEnv(rc.task, embodiment=rc.embodiment, action_mode=kw["action_mode"], randomize=rc.randomize,
                  cameras=kw["cameras"], image_size=rc.image_size, depth=kw["depth"], max_steps=rc.max_steps,
                  autopilot=actor.autopilot)


class _EpisodeMetrics(RolloutHooks):
    """The latency of the actor's calls and the BLAKE2b digest of the executed actions
    (what the autopilot reports it applied, else the actor's action; float64 bytes)."""

    def __init__(self, actor) -> None:
        self.actor = actor
        self.latency: list[float] = []
        self.digest = hashlib.blake2b(digest_size=16)

    def before_act(self, env, obs, info) -> None:
        self.actor.last_ms = None  # set by the policy's act, or by the expert inside env.step

    def on_step(self, env, obs, info, action) -> None:
        if self.actor.last_ms is not None:
            self.latency.append(self.actor.last_ms)
        applied = info.get("action", action)
        if applied is not None:
            self.digest.update(np.asarray(applied, np.float64).tobytes())


class _LiveEpisode(RolloutHooks):
    """Episode ``index`` of the live views (:class:`_LiveHooks`)."""

    def __init__(self, live: _LiveHooks, index: int) -> None:
        self.live, self.index = live, index

    def on_reset(self, env, obs, info) -> None:
        self.live.reset(self.index, env)

    def before_step(self, env, obs, action) -> None:
        self.live.frame(env, obs)

    def on_step(self, env, obs, info, action) -> None:
        self.live.step(env, info.get("action", action))


def _run_episode(actor, rc: _RunConfig, index: int, hooks: _LiveHooks | None = None) -> EpisodeRecord:
    t_start = time.perf_counter()
    seed = rc.seed + index
    seed_all(mix_seed(rc.seed, index))  # policies may draw from the global RNGs
    env = _make_env(actor, rc)
    try:
        obs, info = env.reset(seed=seed)
        actor.reset(env, obs, info)
        metrics = _EpisodeMetrics(actor)
        episode_hooks = [metrics] if hooks is None else [metrics, _LiveEpisode(hooks, index)]
        res = rollout(env, actor, episode_hooks, obs=obs, info=info, settle_steps=SETTLE_STEPS, check_finite=True)
        world = env.world
        done = [bool(x) for x in world.subtasks_done()]
        lat = metrics.latency
        rec = EpisodeRecord(
            index=int(index), seed=int(seed), success=bool(world.success()) and res.error is None,
            progress=task_progress(done), steps=res.steps, subtasks_done=done,
            subtask_done_steps=[None if s is None else int(s) for s in world.subtask_done_steps()],
            error=res.error, instruction=str(world.instruction), action_digest=metrics.digest.hexdigest(),
            params={k: (v if isinstance(v, str | int | float | bool) or v is None else str(v))
                    for k, v in world.params.items()},
            latency_calls=len(lat), latency_sum_ms=float(sum(lat)),
            latency_min_ms=min(lat) if lat else None, latency_max_ms=max(lat) if lat else None,
        )
        if hooks is not None:
            hooks.end(index, env, rec)
    finally:
        env.close()
    rec.wall_s = time.perf_counter() - t_start
    return rec


# ----------------------------------------------------------------------------------
# workers


_WORKER: dict[str, Any] = {}


def _actor_from_spec(spec: Mapping[str, Any]):
    if spec["kind"] == EXPERT:
        return ExpertActor(spec["embodiment"] == "human")
    if spec["kind"] == "checkpoint":
        policy, _, _ = load_for_eval(spec["path"], device=spec["device"], use_ema=spec["use_ema"],
                                     config_overrides=spec["config_overrides"], normalizer="identity")
    else:
        policy = make_policy(spec["name"], spec["config"])
        policy.load_state_dict(spec["state_dict"])
        policy.eval()
    return PolicyActor(policy, spec["normalizer"], spec["embodiment"])


def _worker_init(spec: Mapping[str, Any]) -> None:
    torch.set_num_threads(1)
    _WORKER["spec"] = spec
    _WORKER["actor"] = None


def _worker_episode(rc: _RunConfig, index: int) -> EpisodeRecord:
    if _WORKER.get("actor") is None:
        _WORKER["actor"] = _actor_from_spec(_WORKER["spec"])
    return _run_episode(_WORKER["actor"], rc, index)


# ----------------------------------------------------------------------------------
# evaluate


def _task_axes(task: str, randomize: Sequence[str] | str | None) -> tuple[str, ...]:
    try:
        spec = get_task(task)  # ValueError listing the known tasks
    except (ValueError, TypeError) as exc:
        raise ConfigError(str(exc)) from None
    if randomize is None:
        return tuple(spec.randomize)
    axes = (randomize,) if isinstance(randomize, str) else tuple(randomize)
    bad = [a for a in axes if a not in RANDOMIZATION_AXES]
    if bad:
        raise ConfigError(f"randomize: unknown axes {bad}; known: {list(RANDOMIZATION_AXES)}")
    return axes


def evaluate(
    policy: Any,
    task: str,
    *,
    episodes: int,
    seed: int = 0,
    normalizer: Any = None,
    workers: int = 1,
    embodiment: str = "robot",
    randomize: Sequence[str] | str | None = None,
    max_steps: int | None = None,
    live: str | None = None,
    rerun_save: str | os.PathLike | None = None,
    progress: bool = True,
    image_size: int = 64,
    device: str | torch.device | None = None,
    use_ema: bool = True,
    config_overrides: Mapping[str, Any] | None = None,
    vis: Any = None,
    log_fn: Callable[[str], None] = print,
) -> EvalResult:
    """Closed-loop rollouts of ``policy`` on ``task`` (see the module docstring).

    Args:
        policy: a :class:`wamlab.policy.Policy`, a train output folder / checkpoint dir,
            or ``"expert"`` (the task's scripted expert, the reference row).
        task: task name (``wamlab.sim.tasks.task_names()``).
        episodes: number of rollouts; episode ``i`` uses seed ``seed + i``.
        normalizer: None (a checkpoint's own stats; for a policy object: no
            normalization), ``"identity"``, a ``Normalizer`` or its ``state_dict()``.
        workers: processes (results do not depend on it).
        embodiment: ``"robot"``, or ``"human"`` (expert only).
        randomize: randomization axes (None: the task's own, as ``wamlab collect``).
        max_steps: step limit per episode (None: the task's).
        live: ``"meshcat"``, ``"rerun"`` or None (needs ``workers == 1``).
        rerun_save: also write the rollouts to this ``.rrd`` file (``workers == 1``).
        progress: tqdm progress bar.
        image_size: rendered image size (the data's; ``wamlab collect`` default 64).
        device: for a checkpoint path (None: CUDA when available).
        use_ema, config_overrides: for a checkpoint path (``wamlab.checkpoint.load_policy``),
            e.g. ``{"n_action_steps": 1, "temporal_ensemble_m": 0.01}``.
        vis: a meshcat(-like) visualizer for ``live="meshcat"`` (default: start one).
        log_fn: where URLs of live views are printed.
    """
    t0 = time.perf_counter()
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"episodes must be an int >= 1, got {episodes!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers must be an int >= 1, got {workers!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed must be a non-negative int, got {seed!r}")
    if live not in (None, "meshcat", "rerun"):
        raise ConfigError(f"live must be 'meshcat', 'rerun' or None, got {live!r}")
    if (live is not None or rerun_save is not None) and workers != 1:
        raise ConfigError("live views and rerun_save run in this process: use workers=1")
    if embodiment not in ("robot", "human"):
        raise ConfigError(f"embodiment must be 'robot' or 'human', got {embodiment!r}")
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1):
        raise ConfigError(f"max_steps must be a positive int or None, got {max_steps!r}")
    axes = _task_axes(task, randomize)
    if device is not None and not isinstance(device, torch.device):
        check_device(device, "device")

    checkpoint = None
    restore_training = None
    if isinstance(policy, str) and policy == EXPERT:
        actor = ExpertActor(embodiment == "human")
        spec: dict[str, Any] = {"kind": EXPERT, "embodiment": embodiment}
        policy_config = None
    else:
        if embodiment == "human":
            raise ConfigError("the human embodiment has no robot actions: only policy='expert' can be evaluated on it")
        if isinstance(policy, str | os.PathLike):
            pol, norm, ckpt = load_for_eval(policy, device=device, use_ema=use_ema,
                                            config_overrides=config_overrides, normalizer=normalizer)
            checkpoint = os.fspath(ckpt)
            spec = {"kind": "checkpoint", "path": checkpoint, "device": device, "use_ema": use_ema,
                    "config_overrides": dict(config_overrides or {}),
                    "normalizer": norm.state_dict() if norm is not None else None}
        elif isinstance(policy, Policy):
            pol, norm = policy, as_normalizer(normalizer)
            restore_training = pol.training
            pol.eval()
            spec = {"kind": "module", "name": pol.name, "config": pol.config.to_dict(),
                    "state_dict": {k: v.detach().cpu() for k, v in pol.state_dict().items()},
                    "normalizer": norm.state_dict() if norm is not None else None}
        else:
            raise TypeError(f"policy must be a Policy, a checkpoint path or 'expert', got {type(policy).__name__}")
        spec["embodiment"] = embodiment
        actor = PolicyActor(pol, norm, embodiment)
        policy_config = pol.config.to_dict()

    rc = _RunConfig(task=task, embodiment=embodiment, randomize=axes, max_steps=max_steps,
                    image_size=int(image_size), seed=int(seed))
    tspec = get_task(task)
    subs = tspec.subtasks
    bar = tqdm(total=episodes, desc=f"eval {actor.name} {task}", unit="ep", disable=not progress,
               dynamic_ncols=True)
    records: list[EpisodeRecord] = []

    def done(rec: EpisodeRecord) -> None:
        records.append(rec)
        bar.update(1)
        bar.set_postfix(SR=f"{sum(r.success for r in records) / len(records):.2f}")

    hooks = None
    try:
        if workers == 1:
            if live is not None or rerun_save is not None:
                hooks = _LiveHooks(live, rerun_save, vis, log_fn, fps=1.0 / CONTROL_DT)
            for i in range(episodes):
                done(_run_episode(actor, rc, i, hooks))
        else:
            with ProcessPoolExecutor(min(workers, episodes), mp_context=mp.get_context("spawn"),
                                     initializer=_worker_init, initargs=(spec,)) as pool:
                futures = [pool.submit(_worker_episode, rc, i) for i in range(episodes)]
                try:
                    for fut in as_completed(futures):
                        done(fut.result())
                except BaseException:
                    for fut in futures:
                        fut.cancel()
                    raise
    finally:
        bar.close()
        if hooks is not None:
            hooks.close()
        if restore_training:
            policy.train()
    records.sort(key=lambda r: r.index)
    return EvalResult(
        policy=actor.name, task=task, episodes=records, subtask_kinds=[s.kind for s in subs],
        subtask_names=[s.instruction for s in subs], seed=int(seed), embodiment=embodiment,
        randomize=list(axes), max_steps=max_steps, image_size=int(image_size),
        action_mode=actor.env_kwargs()["action_mode"], workers=workers, num_parameters=actor.num_parameters,
        checkpoint=checkpoint, policy_config=policy_config, wall_s=time.perf_counter() - t0,
    )


# ----------------------------------------------------------------------------------
# command line (``wamlab eval``)


def eval_cli(ckpt: str, task: str, *, episodes: int, workers: int = 1, seed: int = HELD_OUT_SEED,
             live: str | None = None,
             out: str | os.PathLike | None = None, embodiment: str = "robot", randomize: str | None = None,
             max_steps: int | None = None, image_size: int | None = None, rerun_save: str | None = None,
             device: str | None = None, progress: bool = True, normalizer: Any = None) -> EvalResult:
    """What ``wamlab eval CKPT --task T --episodes N`` does: evaluate, print, save JSON.

    ``device`` is checked first (:func:`wamlab.bounds.check_device`); ``workers`` is capped
    at the CPU cores (with a note); ``image_size`` None takes the size of the checkpoint's
    training images (recorded by ``wamlab train``; 64 for the expert and older checkpoints),
    and another size is refused. ``seed`` defaults to the held-out seeds
    (``wamlab.seeds.HELD_OUT_SEED``); the seeds used are printed before the rollouts start.
    The ``out`` file is locked for the run
    (:class:`wamlab.lock.OutputLock`): a second eval writing it at the same time is refused.
    """
    check_device(device)
    if isinstance(workers, int) and not isinstance(workers, bool) and workers > cpu_cores():
        print(f"wamlab eval: --workers {workers} lowered to {cpu_cores()} (the CPU cores)", file=sys.stderr)
        workers = cpu_cores()
    if ckpt != EXPERT:
        image_size = _checked_image_size(ckpt, image_size)
    image_size = 64 if image_size is None else image_size
    if out is None:
        return _eval_cli(ckpt, task, episodes, workers, seed, live, None, embodiment, randomize, max_steps,
                         image_size, rerun_save, device, progress, normalizer)
    with path_errors("--out"), OutputLock(out, what="wamlab eval", is_file=True):
        return _eval_cli(ckpt, task, episodes, workers, seed, live, out, embodiment, randomize, max_steps,
                         image_size, rerun_save, device, progress, normalizer)


def describe_seeds(seed: int, episodes: int) -> str:
    """Which seeds an evaluation from ``seed`` uses, and whether ``wamlab collect`` records them
    by default (from ``wamlab.seeds.COLLECT_SEED``)."""
    counted = isinstance(episodes, int) and episodes > 0
    used = f"seeds {seed_range(seed, episodes)}" if counted else f"seeds from {seed}"
    if isinstance(seed, int) and seed >= HELD_OUT_SEED:
        return f"{used} (held out: `wamlab collect` records from seed {COLLECT_SEED} by default)"
    return (f"{used} (--seed {seed}: these may be seeds `wamlab collect` recorded for training; "
            f"the held-out seeds start at {HELD_OUT_SEED})")


def _checked_image_size(ckpt: str | os.PathLike, image_size: int | None) -> int | None:
    """The image size to render for ``ckpt``: its training images' (``extra.json`` "data"
    "image_hw", written by ``wamlab train``) when ``image_size`` is None; a ConfigError when
    ``image_size`` differs from it. Unknown (older checkpoints): ``image_size`` as given."""
    try:
        extra = load_json(_checkpoint_dir(ckpt) / "extra.json")
    except CheckpointError:
        return image_size
    data = extra.get("data") if isinstance(extra, Mapping) else None
    hw = data.get("image_hw") if isinstance(data, Mapping) else None
    if not isinstance(hw, Mapping) or not hw:
        return image_size
    sizes = {(int(v[0]), int(v[1])) for v in hw.values() if isinstance(v, list | tuple) and len(v) == 2}
    if len(sizes) != 1:
        return image_size
    h, w = sizes.pop()
    if h != w:  # not square: rendering cannot match it anyway
        return image_size
    if image_size is None:
        return h
    if int(image_size) != h:
        raise ConfigError(f"--image-size {image_size}: {ckpt} was trained on {h}x{w} images "
                          f"({data.get('root', 'its dataset')}); evaluate with --image-size {h}")
    return int(image_size)


def _eval_cli(ckpt, task, episodes, workers, seed, live, out, embodiment, randomize, max_steps, image_size,
              rerun_save, device, progress, normalizer) -> EvalResult:
    axes = None
    if randomize is not None:
        axes = () if randomize.strip().lower() in ("", "none") else tuple(
            a.strip() for a in randomize.split(",") if a.strip())
    policy = EXPERT if ckpt == EXPERT else ckpt
    print(f"wamlab eval: {describe_seeds(seed, episodes)}", flush=True)
    res = evaluate(policy, task, episodes=episodes, seed=seed, workers=workers, embodiment=embodiment,
                   randomize=axes, max_steps=max_steps, live=live, rerun_save=rerun_save, progress=progress,
                   image_size=image_size, device=device, normalizer=normalizer)
    print(res.summary())
    print(format_table(res))
    if out is not None:
        path = res.save(out)
        print(f"wamlab eval: results -> {path}")
    return res
