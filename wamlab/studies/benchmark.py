"""The competence benchmark: every policy on one task ladder, closed loop, one budget.

``wamlab bench policies`` and ``notebooks/08_policy_benchmark.ipynb`` run it; the studies
reuse its trained policies through the cache (:func:`trained_policy` is the one key).

The ladder
----------
* segments (single subtasks of ``MovePickMovePlace``, recorded from the state where the
  scripted expert leaves the parent task): ``Move``, ``Pick``, ``Place``;
* one subtask: ``PushToMark``, ``CloseCabinet``; two: ``PutInBowl``, ``MovePick``;
* three or more: ``PickMovePlace``, and the paper studies' own tasks (RISE's
  ``MovePickMovePlace``, MIMO's ``BoxStowing``).

Every policy gets the **short rungs** (:data:`SHORT_TASKS`). The ``top_k`` policies by mean
short-rung success (ties: mean task progress, then the order of ``policies``) get the
**long rungs** (:data:`LONG_TASKS`), and each paper model also gets its own study's tasks
(:data:`OWN_TASKS`), whatever its rank.

One cell = (policy, task)
-------------------------
1. **Demonstrations**: ``n_demos`` successful scripted-expert episodes
   (``CollectConfig(task, n_demos, seed=0, only_success=True)`` through
   :func:`wamlab.cache.cached_dataset`; attempt seeds from 0 up), collected once per task
   and shared by every policy; the policies of ``tracks_policies`` (FLOMO, which learns
   scene flow) train on the same episodes collected with point tracks.
2. **Training**: the path of ``wamlab train NAME --data DIR`` --
   :func:`wamlab.train.train_cli` with the policy's ``preset``, at most ``steps`` optimizer
   steps, the overrides ``train_overrides`` + ``policy_overrides[NAME]`` +
   ``train.seed=<seed>``, into a cached run folder (:func:`trained_policy`;
   ``wamlab.cache.cached`` keyed by the policy, preset, dataset, step cap, overrides and the
   source of the training code and of the model's package, so a killed training resumes
   from its last checkpoint). ``train_cli`` holds out part of the demonstrations and stops
   on a held-out plateau where its training config asks for it; the cell records the
   stop step, the best step, the stop reason, whether it converged (False: it hit the
   cap while still improving) and the learning curve, read from the ``TrainResult`` and
   the run's ``training_summary.json`` (None where training does not report them).
3. **Closed loop**: :func:`wamlab.evaluate.evaluate` on the run folder (its best
   checkpoint when it kept one, else its last) for ``n_trials`` episodes on held-out
   seeds from ``eval_seed`` up (checked to be disjoint from every demonstration seed;
   for a segment task, seeds whose start state the expert cannot reach are skipped, the
   same for every policy: :func:`eval_seeds`), each capped at ``ceil(rollout_factor *
   the demonstrations' mean episode length)`` control steps (:func:`rollout_cap`). The
   evaluation is cached too (``wamlab.cache.cached_json``), per run folder and settings.
4. **The row**: successes ``k`` of ``n`` trials, the success rate with its Wilson 95 %
   interval (:func:`wamlab.evaluate.wilson_interval`), task progress, per-subtask
   success, the training fields above, training and evaluation wall time, demos, the
   expert's mean length and the rollout cap.

Cells run in ``workers`` spawn processes with one torch thread each (two independent
1-thread trainings are ~1.7x faster than one 2-thread training on a 2-core machine); the
datasets are collected first, in this process, with ``workers`` collection processes. A
cell that raises is recorded with its error (and retried by the next run: nothing of it
is cached) so one broken policy does not stop the ladder; :func:`claims` reports it.

Verdicts
--------
:func:`claims` turns the targets (:data:`TARGETS`) into computed verdicts. A rate is
compared with a threshold through its interval: ``agrees`` when the whole interval is at
or above it, ``disagrees`` when the whole interval is below it, ``within noise`` when it
straddles it (:func:`threshold_verdict`).

Budget of :meth:`BenchmarkConfig.full`
--------------------------------------
Costs measured on the shared 2-core machine, in CPU seconds of one process with one torch
thread (= wall seconds on an idle machine; two such processes together run about twice as
fast as one):

* **training**: ACT about 7 steps/s at batch 32 through ``train_cli``; relative to ACT, under
  the same load: BC 1.7x, BeT 1.3x, MIMO 0.9x, LaST and flow DiT 0.8x, RISE 0.7x, Diffusion
  and FLOMO 0.6x, Being 0.4x (the paper models' prepare steps first train and cache their
  frozen encoders, once). The mean over the ten is about 0.2 s per step, so a cell at the
  400-step cap with a held-out evaluation every 50 steps is about 90 s (setup included); a
  plateau stop ends it earlier;
* **rollouts**: about 24 ms per control step (ACT on PushToMark: half physics and rendering)
  plus 0.3-0.6 s to build each episode's env; a short-rung cell (30 trials, caps of 97-131
  steps, successes ending earlier) is about 75 s;
* **collection**: about 46 ms per recorded frame, a fifth more for the ``only_success``
  probes, 1.7x with point tracks (FLOMO's copies of its tasks); a ``Place`` start state costs
  about 2.5 s of scripted fast-forward.

The short stage is then about 40 x 165 s of cells (about 60 min on two processes) plus about
18 min of collection (the four tasks and FLOMO's track copies): about 80 min. The long stage
(the top 3 on six long rungs, plus the paper models' own tasks not among them: about 20-24
cells) is dominated by rollouts that run to their cap -- ``BoxStowing`` is 30 x 632 steps,
about 8 min per cell -- and by its datasets (about 45k frames): about 75 min more. A full cold
run is therefore about 2.5 h on this machine, twice the 75-minute target; training is about a
third of it, so a smaller step cap buys little: fewer long rungs or a smaller ``top_k`` do.
The run's own wall time and cache use are in :attr:`BenchmarkResults.wall_s` / ``cache``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from wamlab.bench import suite
from wamlab.cache import DATA_CODE, EVAL_CODE, POLICY_CODE
from wamlab.errors import ConfigError
from wamlab.evaluate import wilson_interval
from wamlab.studies import findings
from wamlab.studies.findings import AGREES, DISAGREES, NOT_COMPARABLE, Claim

__all__ = [
    "BENCH_FILE",
    "LONG_TASKS",
    "OWN_TASKS",
    "PAPER_MODELS",
    "POLICIES",
    "SEGMENTS",
    "SHORT_TASKS",
    "TARGETS",
    "WITHIN_NOISE",
    "FLOW_HEADS",
    "BenchmarkConfig",
    "BenchmarkResults",
    "bench_policies",
    "bench_record",
    "claims",
    "dataset",
    "eval_seeds",
    "expert_mean_length",
    "figures",
    "rank_policies",
    "rollout_cap",
    "run",
    "run_cell",
    "table",
    "threshold_verdict",
    "trained_policy",
    "training_info",
]

POLICIES = ("bc", "act", "diffusion", "flow_dit", "bet", "being", "flomo", "mimo", "last", "rise")
PAPER_MODELS = ("being", "flomo", "mimo", "last", "rise")
#: the policies whose action head is a flow-matching ODE (``wamlab.policy.FLOW_HEAD_REMEDY``)
FLOW_HEADS = ("diffusion", "flow_dit", "being", "flomo", "last", "rise")
SEGMENTS = ("Move", "Pick", "Place")
SHORT_TASKS = ("PushToMark", "CloseCabinet", "PutInBowl", "MovePick")
LONG_TASKS = (*SEGMENTS, "PickMovePlace", "MovePickMovePlace", "BoxStowing")
# each paper model's own study tasks (wamlab.studies: being, flomo_ood, sensitivity, probes, gating)
OWN_TASKS: dict[str, tuple[str, ...]] = {
    "being": ("MovePick", "PickMovePlace"),
    "flomo": ("PutInBowl",),
    "mimo": ("BoxStowing",),
    "last": ("PushToMark",),
    "rise": (*SEGMENTS, "MovePickMovePlace"),
}
TARGETS: dict[str, Any] = {
    "baselines": ("act", "mimo"),  # ... at least `baseline_rate` on each of `baseline_tasks`
    "baseline_tasks": ("PushToMark", "CloseCabinet", "PutInBowl"),
    "baseline_rate": 0.8,
    "paper_rate": 0.6,  # each paper model at least this on at least `paper_rungs` short rungs
    "paper_rungs": 2,
    "long_subtasks": 3,  # the best paper model at least `long_rate` on a rung of >= 3 subtasks
    "long_rate": 0.3,
    "segment_model": "rise",  # RISE at least `segment_rate` on each of its segments
    "segment_rate": 0.6,
    "budget_min": 75.0,  # full mode, cold, standalone
}
"""What the benchmark is expected to reach (the verdicts of :func:`claims`)."""

WITHIN_NOISE = findings.WITHIN_NOISE
"""The verdict of a rate whose interval straddles its threshold (``findings``' "within
noise" verdict; "not comparable" where ``findings`` has none)."""

BENCH_FILE = "policies.json"
KIND_RUN, KIND_EVAL, KIND_SEEDS = "bench/runs", "bench/evals", "bench/eval_seeds"


# ----------------------------------------------------------------------------------
# configuration


def _check_int(name: str, v: Any, minimum: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise ConfigError(f"BenchmarkConfig.{name} must be an int >= {minimum}, got {v!r}")


def _check_tasks(name: str, tasks: Sequence[str]) -> None:
    from wamlab.sim.tasks import get_task

    for t in tasks:
        try:
            get_task(t)
        except ConfigError as exc:
            raise ConfigError(f"BenchmarkConfig.{name}: {exc}") from None


@dataclass(frozen=True)
class BenchmarkConfig:
    """Settings of :func:`run` (validated on construction; errors name the field).

    Attributes:
        policies: policy names (``wamlab.policy``), all of which get ``short_tasks``.
        short_tasks: the rungs every policy gets.
        long_tasks: the rungs the ``top_k`` policies by mean short-rung success get.
        top_k: how many policies get the long rungs (0: none).
        own_tasks: ``{policy: tasks}`` each policy also gets, whatever its rank (the
            paper models' own study tasks); entries for policies not in ``policies`` are
            ignored.
        n_demos: successful expert demonstrations per task (seeds 0 up).
        n_trials: closed-loop trials per cell, on held-out seeds from ``eval_seed`` up.
        steps: the step cap of every training (``train_cli(steps=...)``).
        preset: the policies' config preset.
        train_overrides: ``--set`` items for every training (e.g. ``"eval_every=50"``).
        policy_overrides: ``{policy: --set items}`` added after ``train_overrides``.
        rollout_factor: rollout cap = ``ceil(rollout_factor * expert mean length)``.
        rollout_cap_max: an upper bound on that cap (None: none; for smoke runs only).
        eval_seed: the first evaluation seed.
        seed: the training seed (``train.seed``).
        image_size: rendered image size of the demonstrations and rollouts.
        workers: processes for cells and collection.
        tracks_policies: policies that train on point tracks (FLOMO's scene flow): their
            demonstrations are the same episodes collected with ``tracks=True``.
    """

    policies: tuple[str, ...] = POLICIES
    short_tasks: tuple[str, ...] = SHORT_TASKS
    long_tasks: tuple[str, ...] = LONG_TASKS
    top_k: int = 3
    own_tasks: Mapping[str, tuple[str, ...]] = field(default_factory=lambda: dict(OWN_TASKS))
    n_demos: int = 50
    n_trials: int = 30
    steps: int = 400
    preset: str = "cpu"
    train_overrides: tuple[str, ...] = ()
    policy_overrides: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    rollout_factor: float = 1.5
    rollout_cap_max: int | None = None
    eval_seed: int = 100_000
    seed: int = 0
    image_size: int = 64
    workers: int = 2
    tracks_policies: tuple[str, ...] = ("flomo",)

    def __post_init__(self) -> None:
        def tup(v: Any, name: str) -> tuple[str, ...]:
            if isinstance(v, str) or not isinstance(v, Iterable):
                raise ConfigError(f"BenchmarkConfig.{name} must be a sequence of strings, got {v!r}")
            out = tuple(v)
            if not all(isinstance(x, str) and x for x in out):
                raise ConfigError(f"BenchmarkConfig.{name} must hold non-empty strings, got {v!r}")
            return out

        def mapping(v: Any, name: str) -> dict[str, tuple[str, ...]]:
            if not isinstance(v, Mapping):
                raise ConfigError(f"BenchmarkConfig.{name} must be a mapping policy -> list of strings, got {v!r}")
            return {str(k): tup(v[k], f"{name}[{k!r}]") for k in sorted(v)}

        for name in ("policies", "short_tasks", "long_tasks", "train_overrides", "tracks_policies"):
            object.__setattr__(self, name, tup(getattr(self, name), name))
        for name in ("own_tasks", "policy_overrides"):
            object.__setattr__(self, name, mapping(getattr(self, name), name))
        if not self.policies:
            raise ConfigError("BenchmarkConfig.policies is empty")
        if not self.short_tasks:
            raise ConfigError("BenchmarkConfig.short_tasks is empty")
        for name in ("policies", "short_tasks", "long_tasks"):
            seq = getattr(self, name)
            if len(set(seq)) != len(seq):
                raise ConfigError(f"BenchmarkConfig.{name} has duplicates: {list(seq)}")
        _check_tasks("short_tasks", self.short_tasks)
        _check_tasks("long_tasks", self.long_tasks)
        for p, ts in self.own_tasks.items():
            _check_tasks(f"own_tasks[{p!r}]", ts)
        for p in self.policy_overrides:
            if p not in self.policies:
                raise ConfigError(f"BenchmarkConfig.policy_overrides: {p!r} is not one of the policies "
                                  f"{list(self.policies)}")
        for item in (*self.train_overrides, *(x for v in self.policy_overrides.values() for x in v)):
            if "=" not in item:
                raise ConfigError(f"BenchmarkConfig: an override must be key=value, got {item!r}")
        _check_int("top_k", self.top_k, 0)
        _check_int("n_demos", self.n_demos, 2)
        _check_int("n_trials", self.n_trials, 1)
        _check_int("steps", self.steps, 1)
        _check_int("eval_seed", self.eval_seed, 0)
        _check_int("seed", self.seed, 0)
        _check_int("image_size", self.image_size, 8)
        _check_int("workers", self.workers, 1)
        if self.rollout_cap_max is not None:
            _check_int("rollout_cap_max", self.rollout_cap_max, 1)
        rf = self.rollout_factor
        if isinstance(rf, bool) or not isinstance(rf, int | float) or not math.isfinite(rf) or rf <= 0:
            raise ConfigError(f"BenchmarkConfig.rollout_factor must be a positive number, got {rf!r}")
        if not isinstance(self.preset, str) or not self.preset:
            raise ConfigError(f"BenchmarkConfig.preset must be a preset name, got {self.preset!r}")

    @classmethod
    def full(cls) -> BenchmarkConfig:
        """The benchmark as specified: ten policies, the whole ladder, 50 demos, 30 trials per
        cell, a 2000-step training cap with a held-out evaluation every 100 steps and a
        plateau after 5 evaluations without improvement. The flow heads (:data:`FLOW_HEADS`)
        train at ``lr=3e-4``: at the default 1e-4 the flow DiT's held-out loss is still
        falling at 3000 steps (``scripts/state_remedy_ablation.py``); the regression and CVAE
        heads keep the default. See the module docstring for the cost."""
        return cls(steps=2000, train_overrides=("eval_every=100", "patience=5"),
                   policy_overrides={p: ("lr=3e-4",) for p in FLOW_HEADS})

    def restricted(self, tasks: Sequence[str], policies: Sequence[str] | None = None) -> BenchmarkConfig:
        """This config on the short rungs ``tasks`` only (and only ``policies``, when given),
        with no long stage and no own tasks: a part of the ladder, for a run that cannot
        afford all of it. Its cells are the same cells (same cache keys) as the full run's."""
        pols = self.policies if policies is None else tuple(policies)
        return dataclasses.replace(self, short_tasks=tuple(tasks), long_tasks=(), top_k=0, own_tasks={},
                                   policies=pols,
                                   policy_overrides={p: v for p, v in self.policy_overrides.items() if p in pols})

    @classmethod
    def quick(cls) -> BenchmarkConfig:
        """A smoke run at a tiny budget (CI): two policies on one task, 3 demos, 10 training
        steps, 3 trials, rollouts capped at 40 steps, no long stage."""
        return cls(policies=("act", "bc"), short_tasks=("PushToMark",), long_tasks=(), top_k=0, own_tasks={},
                   n_demos=3, n_trials=3, steps=10, rollout_cap_max=40)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> BenchmarkConfig:
        return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d})

    def overrides_for(self, policy: str) -> tuple[str, ...]:
        """The ``--set`` items of ``policy``'s trainings (``train_overrides`` then its own)."""
        return (*self.train_overrides, *self.policy_overrides.get(policy, ()))

    def long_cells(self, promoted: Sequence[str]) -> list[tuple[str, str]]:
        """The (policy, task) cells of the long stage for the ``promoted`` policies: their
        long rungs, then every policy's own tasks not already run, in ladder order."""
        short = {(p, t) for p in self.policies for t in self.short_tasks}
        out: list[tuple[str, str]] = []
        order = {t: i for i, t in enumerate((*self.short_tasks, *self.long_tasks))}
        for p in self.policies:
            tasks = list(self.long_tasks) if p in promoted else []
            tasks += [t for t in self.own_tasks.get(p, ()) if t not in tasks]
            for t in sorted(tasks, key=lambda t: order.get(t, len(order))):
                if (p, t) not in short and (p, t) not in out:
                    out.append((p, t))
        return out


# ----------------------------------------------------------------------------------
# data, training and evaluation of one cell


def dataset_config(task: str, cfg: BenchmarkConfig, *, tracks: bool = False):
    """The :class:`~wamlab.data.collect.CollectConfig` of ``task``'s demonstrations (``tracks``:
    the same episodes with point tracks; rendering never changes the physics)."""
    from wamlab.data.collect import CollectConfig

    return CollectConfig(task=task, episodes=cfg.n_demos, seed=0, only_success=True, image_size=cfg.image_size,
                         tracks=bool(tracks))


def dataset(task: str, cfg: BenchmarkConfig, *, tracks: bool = False, workers: int = 1,
            progress: bool = False) -> Path:
    """The (cached) demonstrations of ``task`` (see :func:`dataset_config`)."""
    from wamlab.cache import cached_dataset

    return cached_dataset(dataset_config(task, cfg, tracks=tracks), workers=workers, progress=progress)


def expert_mean_length(data: str | os.PathLike) -> float:
    """Mean episode length (control steps) of the demonstrations in ``data``."""
    from wamlab.data.reader import WamDataset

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
    from wamlab.data.collect import read_collection

    col = read_collection(data)
    episodes = col.get("episodes", [])
    seeds = [int(e["seed"]) for e in episodes]
    seeds += [int(a["seed"]) for a in col.get("skipped_attempts", []) if "seed" in a]
    return len(episodes), seeds


def _model_package(policy: str) -> str:
    """The package that holds ``policy``'s model (``wamlab.models.<family>``)."""
    from wamlab.policy import policy_class

    mod = policy_class(policy).__module__
    parts = mod.split(".")
    return ".".join(parts[:3]) if parts[:2] == ["wamlab", "models"] and len(parts) >= 3 else mod


def _train_code(policy: str) -> tuple[str, ...]:
    return (*POLICY_CODE, _model_package(policy))


_RESULT_FIELDS = ("step", "start_step", "max_steps", "stop_reason", "converged", "best_step", "best_val_loss",
                  "wall_s", "loop_s", "val_s", "samples_per_s", "curve")


def _plain(v: Any) -> Any:
    """``v`` as JSON-ready data (paths as strings, tuples as lists, numpy scalars as numbers)."""
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, Path):
        return str(v)
    if hasattr(v, "item") and callable(v.item):
        return v.item()
    return v


def trained_policy(policy: str, data: str | os.PathLike, *, steps: int, preset: str = "cpu",
                   overrides: Sequence[str] = (), seed: int = 0, progress: bool = False) -> Path:
    """The run folder of ``wamlab train POLICY --data DATA --preset PRESET --steps STEPS --set
    OVERRIDES... --set train.seed=SEED``, trained once and cached (a killed run resumes).

    The key is exactly these arguments (the dataset by its cache path) plus the source of
    the training code and of the model's package: a study that needs the same policy,
    data and budget gets the same folder. The manifest's ``result`` holds the
    ``TrainResult`` fields :func:`training_info` reads.
    """
    from wamlab.cache import cached

    config = {"policy": policy, "preset": preset, "data": os.fspath(data), "steps": int(steps),
              "overrides": [str(x) for x in overrides], "seed": int(seed)}

    def build(work: Path) -> dict[str, Any]:
        from wamlab.train import train_cli

        items = [*config["overrides"], f"train.seed={int(seed)}", f"train.progress={'true' if progress else 'false'}"]
        res = train_cli(policy, data, preset=preset, steps=int(steps), out_dir=work, overrides=items)
        out = {k: _plain(getattr(res, k)) for k in _RESULT_FIELDS if hasattr(res, k)}
        out["metrics"] = _plain(getattr(res, "metrics", {}) or {})
        return out

    return cached(f"{KIND_RUN}/{policy}", config, build, code=_train_code(policy))


def training_info(run_dir: str | os.PathLike) -> dict[str, Any]:
    """What a cached run reports about its training: the ``TrainResult`` fields stored in
    its manifest, updated with the run's ``training_summary.json`` when it has one. Keys
    that training does not report are absent."""
    from wamlab.cache import manifest
    from wamlab.io import load_json
    from wamlab.train import SUMMARY

    info = dict(manifest(run_dir).get("result") or {})
    path = Path(run_dir) / SUMMARY
    if path.is_file():
        summary = load_json(path)
        if isinstance(summary, Mapping):  # the run's own record wins ("stop_step" is TrainResult.step)
            info.update({("step" if k == "stop_step" else k): v for k, v in summary.items()})
    return info


def _reachable(task: str, seed: int, image_size: int) -> bool:
    """Whether the expert reaches the start state of segment task ``task`` at ``seed``."""
    from wamlab.data.collect import CollectConfig
    from wamlab.sim.world import World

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
    from wamlab.sim.tasks import get_task

    spec = get_task(task)
    if spec.segment_of is None or not spec.segment:  # nothing to fast-forward through
        return list(range(int(start), int(start) + int(n)))
    tries = int(max_tries) if max_tries is not None else 4 * int(n)

    def scan() -> list[int]:
        return _first_usable(lambda s: _reachable(task, s, image_size), n, start, tries,
                             f"segment task {task!r} (start state reachable)")

    from wamlab.cache import cached_json

    key = {"task": task, "n": int(n), "start": int(start), "image_size": int(image_size), "max_tries": tries}
    return [int(s) for s in cached_json(KIND_SEEDS, key, scan, code=DATA_CODE)]


def _seed_blocks(seeds: Sequence[int]) -> list[tuple[int, int]]:
    """``[(first seed, count), ...]`` of the runs of consecutive seeds in ``seeds``."""
    blocks: list[list[int]] = []
    for s in seeds:
        if blocks and s == blocks[-1][0] + blocks[-1][1]:
            blocks[-1][1] += 1
        else:
            blocks.append([int(s), 1])
    return [(a, b) for a, b in blocks]


def _evaluate_run(run_dir: Path, task: str, seeds: Sequence[int], max_steps: int, image_size: int,
                  policy: str) -> dict[str, Any]:
    """The cached closed-loop evaluation of a run folder on ``seeds`` (``EvalResult.to_dict``)."""
    from wamlab.cache import cached_json

    key = {"run": os.fspath(run_dir), "task": task, "seeds": [int(s) for s in seeds], "max_steps": int(max_steps),
           "image_size": int(image_size), "device": "cpu"}

    def compute() -> dict[str, Any]:
        from wamlab.evaluate import evaluate

        parts = [evaluate(os.fspath(run_dir), task, episodes=count, seed=first, max_steps=int(max_steps),
                          image_size=int(image_size), workers=1, progress=False, device="cpu")
                 for first, count in _seed_blocks(seeds)]
        episodes = []
        for part in parts:
            for e in part.episodes:
                episodes.append(dataclasses.replace(e, index=len(episodes)))
        merged = dataclasses.replace(parts[0], episodes=episodes, seed=int(seeds[0]),
                                     wall_s=sum(p.wall_s for p in parts))
        return merged.to_dict()

    return cached_json(KIND_EVAL, key, compute, code=(*EVAL_CODE, _model_package(policy)))


def run_cell(cfg: BenchmarkConfig, policy: str, task: str, *, stage: str = "short") -> dict[str, Any]:
    """The row of cell (``policy``, ``task``): demonstrations, training and evaluation, each
    cached (see the module docstring)."""
    from wamlab.evaluate import EvalResult
    from wamlab.sim.tasks import get_task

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
    ev = EvalResult.from_dict(_evaluate_run(run_dir, task, seeds, cap, cfg.image_size, policy))
    k = sum(bool(e.success) for e in ev.episodes)
    lo, hi = wilson_interval(k, ev.n)
    ckpt = Path(ev.checkpoint).name if ev.checkpoint else None
    return {
        "policy": policy, "task": task, "stage": stage, "status": "ok", "error": None,
        "subtasks": len(get_task(task).subtasks), "subtask_kinds": list(ev.subtask_kinds),
        "k": k, "n": ev.n, "success_rate": k / ev.n, "ci_lo": lo, "ci_hi": hi,
        "task_progress": ev.task_progress, "subtask_success": list(ev.subtask_success),
        "mean_steps": ev.mean_steps, "episode_errors": sum(1 for e in ev.episodes if e.error),
        "demos": demos, "expert_mean_length": mean_len, "rollout_cap": cap,
        "eval_seed_first": int(seeds[0]), "eval_seed_last": int(seeds[-1]),
        "step_cap": info.get("max_steps", cfg.steps), "stop_step": info.get("step"),
        "best_step": info.get("best_step"), "stop_reason": info.get("stop_reason"),
        "converged": info.get("converged"), "checkpoint": ckpt,
        "train_wall_s": info.get("wall_s"), "eval_wall_s": ev.wall_s,
        "num_parameters": ev.num_parameters, "curve": info.get("curve"),
    }


def _error_row(policy: str, task: str, stage: str, exc: BaseException) -> dict[str, Any]:
    from wamlab.sim.tasks import get_task

    return {"policy": policy, "task": task, "stage": stage, "status": "error",
            "error": f"{type(exc).__name__}: {exc}".splitlines()[0][:300],
            "subtasks": len(get_task(task).subtasks), "k": None, "n": 0, "success_rate": None, "ci_lo": None,
            "ci_hi": None}


# ----------------------------------------------------------------------------------
# results


@dataclass
class BenchmarkResults:
    """What :func:`run` returns: one row per cell (:func:`run_cell`; failed cells have
    ``status == "error"``), the short-rung ranking and the promoted policies, and the run's
    wall time and cache use."""

    config: dict[str, Any]
    rows: list[dict[str, Any]]
    ranking: list[dict[str, Any]] = field(default_factory=list)
    promoted: list[str] = field(default_factory=list)
    wall_s: float | None = None
    cache: dict[str, Any] = field(default_factory=dict)

    @property
    def cfg(self) -> BenchmarkConfig:
        return BenchmarkConfig.from_dict(self.config)

    @property
    def policies(self) -> list[str]:
        return list(dict.fromkeys(r["policy"] for r in self.rows))

    @property
    def tasks(self) -> list[str]:
        """Tasks in ladder order (the short rungs, then the long ones, then any other)."""
        seen = list(dict.fromkeys(r["task"] for r in self.rows))
        ladder = [*self.config.get("short_tasks", ()), *self.config.get("long_tasks", ())]
        return [t for t in ladder if t in seen] + [t for t in seen if t not in ladder]

    def cell(self, policy: str, task: str) -> dict[str, Any] | None:
        for r in self.rows:
            if r["policy"] == policy and r["task"] == task:
                return r
        return None

    @property
    def errors(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r.get("status") != "ok"]

    def to_dict(self) -> dict[str, Any]:
        return _plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> BenchmarkResults:
        return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d})


def rank_policies(rows: Sequence[Mapping[str, Any]], policies: Sequence[str], tasks: Sequence[str]
                  ) -> list[dict[str, Any]]:
    """Policies by mean success over ``tasks`` (a failed or missing cell counts as 0), best
    first; ties by mean task progress, then by their order in ``policies``."""
    out = []
    for i, p in enumerate(policies):
        cells = [r for r in rows if r["policy"] == p and r["task"] in tasks]
        sr = [float(r["success_rate"]) if r.get("status") == "ok" else 0.0 for r in cells]
        tp = [float(r["task_progress"]) if r.get("status") == "ok" else 0.0 for r in cells]
        n = max(len(tasks), 1)
        out.append({"policy": p, "mean_success": sum(sr) / n, "mean_progress": sum(tp) / n, "order": i})
    out.sort(key=lambda r: (-r["mean_success"], -r["mean_progress"], r["order"]))
    for r in out:
        del r["order"]
    return out


def _cache_counts() -> tuple[int, int]:
    from wamlab.cache import STATS

    return len(STATS.hits), len(STATS.misses)


# ----------------------------------------------------------------------------------
# running


def _cell_job(cfg: BenchmarkConfig, policy: str, task: str, stage: str
              ) -> tuple[dict[str, Any], list[str], list[str], float]:
    """One cell; returns its row and the cache events it caused."""
    from wamlab.cache import STATS

    h0, m0, b0 = len(STATS.hits), len(STATS.misses), STATS.build_s
    try:
        row = run_cell(cfg, policy, task, stage=stage)
    except Exception as exc:  # noqa: BLE001 - recorded in the row and reported by claims()
        row = _error_row(policy, task, stage, exc)
    return row, STATS.hits[h0:], STATS.misses[m0:], STATS.build_s - b0


def _seeds_job(task: str, n: int, start: int, image_size: int) -> tuple[list[int], list[str], list[str], float]:
    from wamlab.cache import STATS

    h0, m0, b0 = len(STATS.hits), len(STATS.misses), STATS.build_s
    seeds = eval_seeds(task, n, start, image_size=image_size)
    return seeds, STATS.hits[h0:], STATS.misses[m0:], STATS.build_s - b0


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)


def _pool_map(jobs: Sequence[tuple[Callable[..., Any], tuple]], workers: int,
              done: Callable[[int, Any], None]) -> None:
    """Run ``fn(*args)`` for each job in ``workers`` spawn processes of one torch thread each
    (1: here, with this process's threads), calling
    ``done(i, result)`` as each finishes; worker cache events are added to this process's."""
    from wamlab.cache import STATS

    def merge(i: int, out: Any, here: bool) -> None:
        value, hits, misses, build_s = out
        if not here:
            STATS.hits.extend(hits)
            STATS.misses.extend(misses)
            STATS.build_s += build_s
        done(i, value)

    if workers <= 1 or len(jobs) <= 1:
        for i, (fn, args) in enumerate(jobs):
            merge(i, fn(*args), True)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=mp.get_context("spawn"),
                             initializer=_worker_init) as pool:
        futures = {pool.submit(fn, *args): i for i, (fn, args) in enumerate(jobs)}
        try:
            for fut in as_completed(futures):
                merge(futures[fut], fut.result(), False)
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _run_stage(cfg: BenchmarkConfig, cells: Sequence[tuple[str, str]], stage: str, progress: bool
               ) -> list[dict[str, Any]]:
    """Rows of ``cells`` (in order): datasets and segment seeds first, then the cells, the
    longest rollouts first so that the two processes finish together."""
    from tqdm.auto import tqdm

    from wamlab.sim.tasks import get_task

    if not cells:
        return []
    tasks = list(dict.fromkeys(t for _, t in cells))
    needed = list(dict.fromkeys((t, p in cfg.tracks_policies) for p, t in cells))
    cost: dict[str, float] = {}  # the expert's mean length: the cell's rollout cost
    for t, tracks in needed:  # collected here, with cfg.workers collection processes
        data = dataset(t, cfg, tracks=tracks, workers=cfg.workers, progress=progress)
        cost.setdefault(t, expert_mean_length(data))
    segs = [t for t in tasks if get_task(t).segment_of is not None and get_task(t).segment]
    _pool_map([(_seeds_job, (t, cfg.n_trials, cfg.eval_seed, cfg.image_size)) for t in segs], cfg.workers,
              lambda i, v: None)
    order = sorted(range(len(cells)), key=lambda i: -cost[cells[i][1]])
    rows: list[dict[str, Any] | None] = [None] * len(cells)
    bar = tqdm(total=len(cells), desc=f"benchmark ({stage} rungs)", unit="cell", disable=not progress,
               dynamic_ncols=True)

    def done(j: int, row: dict[str, Any]) -> None:
        rows[order[j]] = row
        bar.update(1)
        if row["status"] == "ok":
            bar.set_postfix_str(f"{row['policy']}/{row['task']}: {row['k']}/{row['n']}")
        else:
            tqdm.write(f"benchmark: {row['policy']} on {row['task']} failed: {row['error']}")

    try:
        _pool_map([(_cell_job, (cfg, *cells[i], stage)) for i in order], cfg.workers, done)
    finally:
        bar.close()
    return rows  # type: ignore[return-value]


def run(cfg: BenchmarkConfig, progress: bool = True) -> BenchmarkResults:
    """Run the benchmark (see the module docstring); every part is cached, so a second run
    reads the results back and an interrupted one resumes."""
    if not isinstance(cfg, BenchmarkConfig):
        raise TypeError(f"run: cfg must be a BenchmarkConfig, got {type(cfg).__name__}")
    from wamlab.policy import policy_class

    for p in cfg.policies:
        policy_class(p)  # ConfigError naming the unknown policy
    t0 = time.perf_counter()
    h0, m0 = _cache_counts()
    short = [(p, t) for t in cfg.short_tasks for p in cfg.policies]
    rows = _run_stage(cfg, short, "short", progress)
    ranking = rank_policies(rows, cfg.policies, cfg.short_tasks)
    promoted = [r["policy"] for r in ranking[:cfg.top_k]]
    rows += _run_stage(cfg, cfg.long_cells(promoted), "long", progress)
    h1, m1 = _cache_counts()
    return BenchmarkResults(config=cfg.to_dict(), rows=rows, ranking=ranking, promoted=promoted,
                            wall_s=time.perf_counter() - t0, cache={"hits": h1 - h0, "built": m1 - m0})


# ----------------------------------------------------------------------------------
# verdicts


def threshold_verdict(interval: Sequence[float], threshold: float) -> str:
    """``agrees`` if the interval ``(lo, hi)`` lies at or above ``threshold``, ``disagrees`` if
    it lies below, else :data:`WITHIN_NOISE`."""
    lo, hi = float(interval[0]), float(interval[1])
    if lo >= threshold:
        return AGREES
    if hi < threshold:
        return DISAGREES
    return WITHIN_NOISE


def _rate_text(row: Mapping[str, Any] | None) -> str:
    if row is None:
        return "not run"
    if row.get("status") != "ok":
        return "failed"
    return f"{row['success_rate']:.2f} ({row['k']}/{row['n']}, [{row['ci_lo']:.2f}, {row['ci_hi']:.2f}])"


def _count_verdict(agree: int, possible: int, needed: int) -> str:
    """Verdict of "at least ``needed`` cells reach a threshold": ``agree`` cells do for sure
    (whole interval above), ``possible`` might (interval reaches it)."""
    if agree >= needed:
        return AGREES
    if possible < needed:
        return DISAGREES
    return WITHIN_NOISE


def claims(results: BenchmarkResults, include_timing: bool = True) -> list[Claim]:
    """The targets (:data:`TARGETS`) as computed verdicts on ``results`` (one Claim each):

    * each baseline of ``TARGETS["baselines"]`` on each of ``baseline_tasks`` at least
      ``baseline_rate``;
    * each paper model at least ``paper_rate`` on at least ``paper_rungs`` short rungs;
    * the best paper model at least ``long_rate`` on a rung of ``long_subtasks`` or more;
    * RISE at least ``segment_rate`` on each segment;
    * cells whose training hit its cap while still improving, and cells that failed;
    * with ``include_timing``, the run's wall time against ``budget_min`` (a timing claim:
      meaningful for a cold full run only).

    A cell that was not run, or failed, makes its claim "not comparable".
    """
    T = TARGETS
    cfg = results.config
    short = list(cfg.get("short_tasks", SHORT_TASKS))
    out: list[Claim] = []
    src = "benchmark target"

    for p in T["baselines"]:
        for t in T["baseline_tasks"]:
            row = results.cell(p, t)
            ok = row is not None and row.get("status") == "ok"
            verdict = threshold_verdict((row["ci_lo"], row["ci_hi"]), T["baseline_rate"]) if ok else NOT_COMPARABLE
            out.append(Claim(f"{p} success on {t}", _rate_text(row), f">= {T['baseline_rate']:.2f}", verdict, src))

    for p in PAPER_MODELS:
        cells = [(t, results.cell(p, t)) for t in short]
        run_ = [(t, r) for t, r in cells if r is not None and r.get("status") == "ok"]
        if not run_:
            out.append(Claim(f"{p}: short rungs at >= {T['paper_rate']:.2f}", "not run" if all(
                r is None for _, r in cells) else "failed", f">= {T['paper_rungs']} rungs", NOT_COMPARABLE, src))
            continue
        agree = sum(r["ci_lo"] >= T["paper_rate"] for _, r in run_)
        possible = sum(r["ci_hi"] >= T["paper_rate"] for _, r in run_)
        text = f"{agree} sure, {possible} possible of {len(run_)}: " + "; ".join(
            f"{t} {_rate_text(r)}" for t, r in run_)
        verdict = _count_verdict(agree, possible, T["paper_rungs"])
        if len(run_) < len(short) and verdict == DISAGREES and possible + len(short) - len(run_) >= T["paper_rungs"]:
            verdict = NOT_COMPARABLE  # the missing rungs could still make it
        out.append(Claim(f"{p}: short rungs at >= {T['paper_rate']:.2f}", text, f">= {T['paper_rungs']} rungs",
                         verdict, src))

    from wamlab.sim.tasks import get_task

    long_rows = [r for r in results.rows if r["policy"] in PAPER_MODELS and r.get("status") == "ok"
                 and len(get_task(r["task"]).subtasks) >= T["long_subtasks"]]
    what = f"best paper model on a rung of >= {T['long_subtasks']} subtasks"
    if long_rows:
        best = max(long_rows, key=lambda r: (r["success_rate"], r["ci_lo"]))
        verdict = _count_verdict(sum(r["ci_lo"] >= T["long_rate"] for r in long_rows),
                                 sum(r["ci_hi"] >= T["long_rate"] for r in long_rows), 1)
        out.append(Claim(what, f"{best['policy']} on {best['task']}: {_rate_text(best)}",
                         f">= {T['long_rate']:.2f}", verdict, src))
    else:
        out.append(Claim(what, "not run", f">= {T['long_rate']:.2f}", NOT_COMPARABLE, src))

    seg_model = T["segment_model"]
    for t in SEGMENTS:
        row = results.cell(seg_model, t)
        ok = row is not None and row.get("status") == "ok"
        verdict = threshold_verdict((row["ci_lo"], row["ci_hi"]), T["segment_rate"]) if ok else NOT_COMPARABLE
        out.append(Claim(f"{seg_model} success on segment {t}", _rate_text(row), f">= {T['segment_rate']:.2f}",
                         verdict, src))

    known = [r for r in results.rows if r.get("status") == "ok" and r.get("converged") is not None]
    not_conv = [f"{r['policy']}/{r['task']}" for r in known if r["converged"] is False]
    if known:
        text = f"{len(not_conv)} of {len(known)}" + (f": {', '.join(not_conv)}" if not_conv else "")
        out.append(Claim("cells whose training hit its step cap while still improving (not converged)", text, "0",
                         AGREES if not not_conv else DISAGREES, src))
    else:
        out.append(Claim("cells whose training hit its step cap while still improving (not converged)",
                         "training reports no convergence", "0", NOT_COMPARABLE, src))
    failed = results.errors
    out.append(Claim("cells that failed to run", f"{len(failed)} of {len(results.rows)}" + (
        ": " + "; ".join(f"{r['policy']}/{r['task']}: {r['error']}" for r in failed) if failed else ""), "0",
        AGREES if not failed else DISAGREES, src))
    if include_timing and results.wall_s is not None:
        minutes = results.wall_s / 60.0
        built = int(results.cache.get("built") or 0)
        full = dataclasses.replace(results.cfg, seed=0) == BenchmarkConfig.full()
        cold = built >= 2 * len(results.rows)  # at least every cell's training and evaluation built now
        verdict = (AGREES if minutes <= T["budget_min"] else DISAGREES) if full and cold else NOT_COMPARABLE
        out.append(Claim(f"wall time of this run ({'full' if full else 'not the full'} config, {built} cached "
                         f"artifacts built, {results.cache.get('hits')} reused; the target is for a cold full run)",
                         round(minutes, 1), f"<= {T['budget_min']:.0f}", verdict, src, unit="min", fmt=".1f",
                         timing=True))
    return out


# ----------------------------------------------------------------------------------
# tables and figures

_TABLE_COLUMNS = ("policy", "task", "stage", "status", "subtasks", "k", "n", "success_rate", "ci_lo", "ci_hi",
                  "task_progress", "mean_steps", "episode_errors", "demos", "expert_mean_length", "rollout_cap",
                  "eval_seed_first", "step_cap", "stop_step", "best_step", "stop_reason", "converged",
                  "checkpoint", "train_wall_s", "eval_wall_s", "num_parameters", "error")


def table(results: BenchmarkResults) -> list[dict[str, Any]]:
    """One flat row per cell (the CSV's columns; no learning curve), policies x ladder order."""
    order = {t: i for i, t in enumerate(results.tasks)}
    pol = {p: i for i, p in enumerate(results.config.get("policies", results.policies))}
    rows = sorted(results.rows, key=lambda r: (pol.get(r["policy"], len(pol)), order.get(r["task"], len(order))))
    return [{c: r.get(c) for c in _TABLE_COLUMNS} for r in rows]


def _heatmap(results: BenchmarkResults):
    import matplotlib.pyplot as plt
    import numpy as np

    pols = [p for p in results.config.get("policies", results.policies) if p in results.policies]
    tasks = results.tasks
    vals = np.full((len(pols), len(tasks)), np.nan)
    for i, p in enumerate(pols):
        for j, t in enumerate(tasks):
            r = results.cell(p, t)
            if r is not None and r.get("status") == "ok":
                vals[i, j] = r["success_rate"]
    fig, ax = plt.subplots(figsize=(1.25 * len(tasks) + 2.2, 0.62 * len(pols) + 1.8))
    cmap = plt.get_cmap("viridis").with_extremes(bad="#dddddd")
    im = ax.imshow(np.ma.masked_invalid(vals), cmap=cmap, vmin=0, vmax=1, aspect="auto")
    for i, p in enumerate(pols):
        for j, t in enumerate(tasks):
            r = results.cell(p, t)
            if r is None:
                txt, dark = "", False
            elif r.get("status") != "ok":
                txt, dark = "failed", False
            else:
                mark = " †" if r.get("converged") is False else ""
                txt = f"{r['k']}/{r['n']}{mark}\n[{r['ci_lo']:.2f}, {r['ci_hi']:.2f}]"
                dark = r["success_rate"] < 0.55
            ax.text(j, i, txt, ha="center", va="center", fontsize=6.5, color="white" if dark else "black")
    ax.set_xticks(range(len(tasks)), [f"{t}\n({len(_subtasks(t))})" for t in tasks], fontsize=7, rotation=30,
                  ha="right")
    ax.set_yticks(range(len(pols)), pols, fontsize=8)
    ax.set_xlabel("task (subtasks)")
    cfg = results.config
    ax.set_title(f"closed-loop success: successes/trials, Wilson 95 % interval; {cfg.get('n_demos')} demos, "
                 f"training cap {cfg.get('steps')} steps\n(grey: not run; † training hit its cap while still "
                 f"improving)", fontsize=8)
    fig.colorbar(im, ax=ax, shrink=0.8, label="success rate")
    fig.tight_layout()
    return fig


def _subtasks(task: str) -> list:
    from wamlab.sim.tasks import get_task

    return get_task(task).subtasks


def _curves(results: BenchmarkResults):
    """Held-out loss relative to its first evaluation against step, per cell, one panel per
    task (None if no cell has a curve): the policies' losses have different scales."""
    import matplotlib.pyplot as plt

    tasks = [t for t in results.tasks if any(r.get("curve") for r in results.rows if r["task"] == t)]
    if not tasks:
        return None
    ncol = min(4, len(tasks))
    nrow = math.ceil(len(tasks) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.4 * ncol, 2.6 * nrow), squeeze=False)
    for ax, t in zip(axes.flat, tasks):
        for r in results.rows:
            pts = [c for c in (r.get("curve") or []) if c.get("val_loss") is not None] if r["task"] == t else []
            if pts and float(pts[0]["val_loss"]) > 0:
                ax.plot([c["step"] for c in pts], [float(c["val_loss"]) / float(pts[0]["val_loss"]) for c in pts],
                        marker=".", ms=3, lw=1,
                        label=r["policy"] + (" (not converged)" if r.get("converged") is False else ""))
        ax.set_title(t, fontsize=8)
        ax.set_xlabel("step", fontsize=7)
        ax.set_ylabel("held-out loss / first", fontsize=7)
        ax.set_yscale("log")
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=5)
    for ax in list(axes.flat)[len(tasks):]:
        ax.set_visible(False)
    fig.suptitle("held-out learning curves, each relative to its first evaluation (dagger in the heatmap: not "
                 "converged)", fontsize=9)
    fig.tight_layout()
    return fig


def bench_record(results: BenchmarkResults) -> dict[str, Any]:
    """The record ``wamlab bench policies`` saves as ``figures/bench/policies.json``."""
    from wamlab.info import environment_report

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
    import matplotlib.pyplot as plt

    from wamlab.io import save_json
    from wamlab.viz.save import save_figure, save_numbers

    out: dict[str, Path] = {}
    fig = _heatmap(results)
    out["heatmap"] = save_figure(fig, "policy_task_success", figure_dir, caption=(
        "closed-loop success rate per policy and task: successes/trials and the Wilson 95 % interval per cell"))[0]
    curves = _curves(results)
    if curves is not None:
        out["curves"] = save_figure(curves, "learning_curves", figure_dir,
                                    caption="held-out learning curve of every trained cell")[0]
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
def bench_policies(quick: bool) -> dict[str, Any]:
    """``wamlab bench policies [--quick]``: :func:`run` of the full (or quick) config; prints
    the table and returns :func:`summary` (the runner saves it under ``figures/bench``)."""
    cfg = BenchmarkConfig.quick() if quick else BenchmarkConfig.full()
    results = run(cfg, progress=True)
    print(_markdown(table(results)))
    return summary(results)
