"""The benchmark's ladder, targets and settings (:class:`BenchmarkConfig`, validated on
construction)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from wamlab.errors import ConfigError
from wamlab.seeds import HELD_OUT_SEED, VALIDATION_SEED
from wamlab.sim.tasks import get_task

POLICIES = ("bc", "act", "diffusion", "flow_dit", "bet", "being", "flomo", "mimo", "last", "rise")
PAPER_MODELS = ("being", "flomo", "mimo", "last", "rise")
#: the policies whose action head is a flow-matching ODE (``wamlab.policy.FLOW_HEAD_REMEDY``)
FLOW_HEADS = ("diffusion", "flow_dit", "being", "flomo", "last", "rise")
#: the policies whose instruction input is off in their cpu preset (ACT and MIMO: off in
#: their papers too, a labelled deviation in their configs); the full benchmark turns it on,
#: because PutInBowl, MovePick and PickMovePlace name their target object only in the
#: instruction (:data:`INSTRUCTION_OVERRIDE`). Diffusion and BeT have no instruction input.
INSTRUCTION_ON_REQUEST = ("bc", "act", "flow_dit", "mimo")
INSTRUCTION_OVERRIDE = "text_encoder=minilm"
#: the policies whose state hides the base velocity in the full benchmark
#: (``PolicyConfig.hidden_state``). The base velocity is the integrated locomotion command,
#: so a policy that sees it can keep walking by copying it: ACT on CloseCabinet walked
#: 150-220 cm past the cabinet in every failed trial where the expert walks 16-25 cm
#: (``figures/bench/ablations/traces_act_CloseCabinet_*.json``), and its closed-loop
#: success fell with training; hidden, its validation success stays at 7-9/10 from step
#: 1500 on and its test success is 20/30 against 19/30 (choice) and 12/30 (best loss)
#: (``parts/CloseCabinet_act.json``). ACT's own state is joint
#: positions. MIMO, measured the same way, does not gain (4/30 hidden against 5/30,
#: ``ablations/mimo_CloseCabinet_hidden_base_velocity.json``) and keeps its base token
#: ``X_b`` whole; the other policies are not measured and keep their state whole.
BASE_VELOCITY_HIDDEN = ("act",)
HIDDEN_STATE_OVERRIDE = "hidden_state=base_lin_vel,base_ang_vel"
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

ROLLOUT_FACTOR = 3.0
"""Rollout cap of a cell as a multiple of the expert's mean episode length. The learned
policies finish a task well after the expert does (notebook 08's time-to-success figure
draws each cell's successes against the cap), and the field's suites leave room for that: robomimic's default rollout horizon is 400 steps, while
its proficient-human Lift and Can demonstrations average 48 and 116 steps (9,666 and 23,207
frames over 200 episodes each). 1.5x, the least the benchmark allows, is reported beside it
(``report_factors``) from the same rollouts."""

BENCH_FILE = "policies.json"
KIND_RUN, KIND_EVAL, KIND_SEEDS = "bench/runs", "bench/evals", "bench/eval_seeds"


# ----------------------------------------------------------------------------------
# configuration


def _check_int(name: str, v: Any, minimum: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise ConfigError(f"BenchmarkConfig.{name} must be an int >= {minimum}, got {v!r}")


def _check_tasks(name: str, tasks: Sequence[str]) -> None:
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
        rollout_factor: rollout cap = ``ceil(rollout_factor * expert mean length)``: the
            limit every trial runs to and the one the headline rate and the verdicts use.
        report_factors: shorter caps (factors of the expert mean length, below
            ``rollout_factor``) whose rates are reported too, read off the same rollouts
            (:meth:`wamlab.metrics.EvalResult.within`: a shorter limit only cuts an episode
            short).
        rollout_cap_max: an upper bound on the caps (None: none; for smoke runs only).
        eval_seed: the first evaluation seed.
        seed: the training seed (``train.seed``).
        image_size: rendered image size of the demonstrations and rollouts.
        workers: processes for cells and collection.
        tracks_policies: policies that train on point tracks (FLOMO's scene flow): their
            demonstrations are the same episodes collected with ``tracks=True``.
        select_trials: validation rollouts per kept checkpoint that choose the checkpoint
            the test trials roll out (:mod:`wamlab.selection`); 0: no choice, the run's
            best-loss checkpoint is tested.
        select_every: steps between the checkpoints a training keeps for the choice
            (``save_every``, all kept), with ``select_trials``.
        select_seed: the first validation seed (apart from the demonstration and test
            seeds: checked per cell).
        eval_overrides: ``{policy: {config field: value}}`` changed in the trained policy's
            config for every closed-loop rollout of its cells (validation and test), never
            in training: how its chunks are executed (``n_action_steps``,
            ``temporal_ensemble_m``). Part of the evaluations' cache keys and of the rows.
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
    rollout_factor: float = ROLLOUT_FACTOR
    report_factors: tuple[float, ...] = (1.5,)
    rollout_cap_max: int | None = None
    eval_seed: int = HELD_OUT_SEED
    seed: int = 0
    image_size: int = 64
    workers: int = 2
    tracks_policies: tuple[str, ...] = ("flomo",)
    select_trials: int = 0
    select_every: int = 500
    select_seed: int = VALIDATION_SEED
    eval_overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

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

        factors = self.report_factors
        if isinstance(factors, str) or not isinstance(factors, Iterable):
            raise ConfigError(f"BenchmarkConfig.report_factors must be a sequence of numbers, got {factors!r}")
        object.__setattr__(self, "report_factors", tuple(factors))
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
        if not isinstance(self.eval_overrides, Mapping):
            raise ConfigError(f"BenchmarkConfig.eval_overrides must be a mapping policy -> {{field: value}}, got "
                              f"{self.eval_overrides!r}")
        evals: dict[str, dict[str, Any]] = {}
        for p in sorted(self.eval_overrides):
            fields = self.eval_overrides[p]
            if p not in self.policies:
                raise ConfigError(f"BenchmarkConfig.eval_overrides: {p!r} is not one of the policies "
                                  f"{list(self.policies)}")
            if not isinstance(fields, Mapping) or not all(isinstance(k, str) and k for k in fields):
                raise ConfigError(f"BenchmarkConfig.eval_overrides[{p!r}] must map config field names to values, "
                                  f"got {fields!r}")
            bad = {k: v for k, v in fields.items() if not (v is None or isinstance(v, bool | int | float | str))}
            if bad:
                raise ConfigError(f"BenchmarkConfig.eval_overrides[{p!r}]: values must be numbers, strings, "
                                  f"booleans or None, got {bad!r}")
            evals[str(p)] = dict(sorted(fields.items()))
        object.__setattr__(self, "eval_overrides", evals)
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
        _check_int("select_trials", self.select_trials, 0)
        _check_int("select_every", self.select_every, 1)
        _check_int("select_seed", self.select_seed, 0)
        if self.rollout_cap_max is not None:
            _check_int("rollout_cap_max", self.rollout_cap_max, 1)
        rf = self.rollout_factor
        if isinstance(rf, bool) or not isinstance(rf, int | float) or not math.isfinite(rf) or rf <= 0:
            raise ConfigError(f"BenchmarkConfig.rollout_factor must be a positive number, got {rf!r}")
        for f in self.report_factors:
            if isinstance(f, bool) or not isinstance(f, int | float) or not math.isfinite(f) or not 0 < f < rf:
                raise ConfigError(f"BenchmarkConfig.report_factors must hold numbers in (0, rollout_factor={rf}), "
                                  f"got {f!r}")
        if len(set(self.report_factors)) != len(self.report_factors):
            raise ConfigError(f"BenchmarkConfig.report_factors has duplicates: {list(self.report_factors)}")
        if not isinstance(self.preset, str) or not self.preset:
            raise ConfigError(f"BenchmarkConfig.preset must be a preset name, got {self.preset!r}")

    @classmethod
    def full(cls) -> BenchmarkConfig:
        """The benchmark as specified: ten policies, the whole ladder, 50 demos, 30 trials per
        cell, a 4000-step training cap with a held-out evaluation every 100 steps and a
        plateau after 5 evaluations without improvement, and the tested checkpoint chosen
        from one every 500 steps by 10 validation rollouts each (:mod:`wamlab.selection`:
        the best-loss checkpoint is not the one that acts best, and a longer cap is safe
        only when the choice does not follow the loss). The flow heads (:data:`FLOW_HEADS`)
        train at ``lr=3e-4``: at the default 1e-4 the flow DiT's held-out loss is still
        falling at 3000 steps (``scripts/state_remedy_ablation.py``); the regression and CVAE
        heads keep the default. The policies of :data:`INSTRUCTION_ON_REQUEST` read the
        instruction (MiniLM), as the paper models do; those of :data:`BASE_VELOCITY_HIDDEN` do
        not see the base velocity. See the module docstring for the cost."""
        overrides: dict[str, tuple[str, ...]] = {p: ("lr=3e-4",) for p in FLOW_HEADS}
        for p in INSTRUCTION_ON_REQUEST:
            overrides[p] = (*overrides.get(p, ()), INSTRUCTION_OVERRIDE)
        for p in BASE_VELOCITY_HIDDEN:
            overrides[p] = (*overrides.get(p, ()), HIDDEN_STATE_OVERRIDE)
        return cls(steps=4000, train_overrides=("eval_every=100", "patience=5"), policy_overrides=overrides,
                   select_trials=10, select_every=500)

    def restricted(self, tasks: Sequence[str], policies: Sequence[str] | None = None) -> BenchmarkConfig:
        """This config on the short rungs ``tasks`` only (and only ``policies``, when given),
        with no long stage and no own tasks: a part of the ladder, for a run that cannot
        afford all of it. Its cells are the same cells (same cache keys) as the full run's."""
        pols = self.policies if policies is None else tuple(policies)
        return dataclasses.replace(self, short_tasks=tuple(tasks), long_tasks=(), top_k=0, own_tasks={},
                                   policies=pols,
                                   policy_overrides={p: v for p, v in self.policy_overrides.items() if p in pols},
                                   eval_overrides={p: v for p, v in self.eval_overrides.items() if p in pols})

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
        """The config of :meth:`to_dict` (a saved record). A record without ``report_factors``
        predates them: it reported its one cap only."""
        fields = {f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d}
        fields.setdefault("report_factors", ())
        return cls(**fields)

    def overrides_for(self, policy: str) -> tuple[str, ...]:
        """The ``--set`` items of ``policy``'s trainings: ``train_overrides``, then its own,
        then, with ``select_trials``, a checkpoint every ``select_every`` steps, all kept."""
        keep = (f"save_every={self.select_every}", "keep_checkpoints=0") if self.select_trials else ()
        return (*self.train_overrides, *self.policy_overrides.get(policy, ()), *keep)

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
