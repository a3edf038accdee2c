"""Settings of the RISE gating study (:class:`GatingConfig`, validated on construction)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from wamlab.data.collect import CollectConfig
from wamlab.errors import ConfigError
from wamlab.seeds import HELD_OUT_SEED
from wamlab.studies.gating.paper import HORIZONS, LONG_TASK

#: the least rollout cap, as a multiple of the expert's mean episode length, that a study may
#: set (the benchmark's least, ``wamlab.studies.benchmark.config.ROLLOUT_FACTOR``'s report cap)
MIN_ROLLOUT_FACTOR = 1.5
#: a collection of N episodes probes at most this many attempts per episode (+ 10), from
#: ``data_seed`` up (``wamlab.data.collect``, ``wamlab.seeds``)
ATTEMPTS_PER_EPISODE = 10


@dataclasses.dataclass(frozen=True)
class GatingConfig:
    """Settings of the study (``quick()``: the CI-sized version that runs every code path;
    ``full()``: the scale at which the study's question can be answered).

    Attributes:
        episodes_per_subtask: segmented demonstrations per subtask (x4 subtasks).
        data_seed: first collection seed; ``eval_seed``: first evaluation seed (the
            evaluation seeds must lie outside the collection's attempts: checked here on
            the attempts a collection may probe, and in :func:`~wamlab.studies.gating.run_study`
            on the seeds it did use).
        preset: RISEConfig preset; ``policy_overrides``: extra (field, value) pairs.
        train_steps: the training's step cap (it stops earlier on a held-out plateau when
            ``val_fraction > 0``); ``batch_size``, ``lr``, ``lr_warmup``: the optimizer;
            ``warmup_steps``: RISE's energy-guided warm-up (Eq. 21) in optimizer steps.
        val_fraction: share of each subtask's demonstrations held out for the held-out loss
            (0: no held-out split, no plateau stop; the run goes to ``train_steps``).
        eval_every, patience, val_batches: the held-out evaluation of :func:`wamlab.train.train`
            (every ``eval_every`` steps on at most ``val_batches`` batches; a stop after
            ``patience`` evaluations without a 1 % improvement).
        save_every: steps between kept checkpoints (all kept; 0: ``train_steps // curve_points``).
            The kept step checkpoints are the points of Fig. 5.
        curve_points: with ``save_every`` 0, the evenly spaced checkpoints of Fig. 5 (the last
            = ``train_steps``).
        curve_task: the horizon Fig. 5 is measured on; ``curve_trials``: rollouts per
            (method, checkpoint) there (0: ``trials``).
        trials: rollouts per (method, horizon) cell of Table I, on the tested checkpoint (the
            best held-out-loss checkpoint; the last one without a held-out split).
        rollout_factor: rollout cap of each task = ``ceil(rollout_factor x the expert's mean
            episode length)``, measured on the collected data (the sum of the mean segment
            lengths of the task's subtasks); None: the fixed caps of ``max_steps``.
        rollout_cap_max: an upper bound on the measured caps (None: none; smoke runs only).
        max_steps: per-task step limits of the rollouts when ``rollout_factor`` is None.
        tolerance: steps within which a detection matches a true boundary.
        workers: processes for training (one method each) and rollouts.
        seed: training seed (it also draws the held-out episodes).
    """

    episodes_per_subtask: int = 10
    data_seed: int = 0
    preset: str = "cpu"
    policy_overrides: tuple[tuple[str, Any], ...] = ()
    train_steps: int = 900
    batch_size: int = 32
    lr: float = 3e-4
    lr_warmup: int = 50
    warmup_steps: int = 300
    val_fraction: float = 0.0
    eval_every: int = 100
    patience: int = 10
    val_batches: int = 8
    save_every: int = 0
    curve_points: int = 3
    curve_task: str = "MovePick"
    curve_trials: int = 0
    trials: int = 4
    eval_seed: int = 10_000
    rollout_factor: float | None = None
    rollout_cap_max: int | None = None
    max_steps: tuple[tuple[str, int], ...] = (("MovePick", 110), ("PickMovePlace", 200), (LONG_TASK, 270))
    tolerance: int = 20
    workers: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ConfigError:
            return ConfigError(f"GatingConfig.{name} {why}, got {getattr(self, name)!r}")

        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        def is_num(v: Any) -> bool:
            return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)

        for name, least in (("episodes_per_subtask", 1), ("data_seed", 0), ("train_steps", 1), ("batch_size", 1),
                            ("lr_warmup", 0), ("warmup_steps", 0), ("eval_every", 1), ("patience", 1),
                            ("val_batches", 1), ("save_every", 0), ("curve_points", 1), ("curve_trials", 0),
                            ("trials", 1), ("eval_seed", 0), ("tolerance", 0), ("workers", 1), ("seed", 0)):
            if not is_int(getattr(self, name)) or getattr(self, name) < least:
                raise bad(name, f"must be an int >= {least}")
        if not isinstance(self.preset, str) or not self.preset:
            raise bad("preset", "must be a RISEConfig preset name")
        if not is_num(self.lr) or self.lr <= 0:
            raise bad("lr", "must be a positive number")
        if not is_num(self.val_fraction) or not 0 <= self.val_fraction < 1:
            raise bad("val_fraction", "must be a number in [0, 1)")
        if self.val_fraction > 0 and self.episodes_per_subtask < 2:
            raise bad("val_fraction", f"needs episodes_per_subtask >= 2 to hold one out per subtask "
                                      f"(episodes_per_subtask={self.episodes_per_subtask})")
        if self.warmup_steps >= self.train_steps:
            raise bad("warmup_steps", f"must end before the step cap train_steps={self.train_steps}")
        earliest_stop = self.eval_every * (self.patience + 1)
        if self.val_fraction > 0 and self.warmup_steps >= earliest_stop:
            # the first evaluation always improves; `patience` more without improvement stop the run
            raise bad("warmup_steps", f"must end before the earliest plateau stop, eval_every * (patience + 1) = "
                                      f"{earliest_stop} steps, so that RISE always reaches its main objective (Eq. 22)")
        if self.curve_task not in HORIZONS.values():
            raise bad("curve_task", f"must be one of {list(HORIZONS.values())}")
        if self.rollout_factor is not None and (not is_num(self.rollout_factor)
                                                or self.rollout_factor < MIN_ROLLOUT_FACTOR):
            raise bad("rollout_factor", f"must be None or a number >= {MIN_ROLLOUT_FACTOR} (x the expert's mean "
                                        "episode length)")
        if self.rollout_cap_max is not None and (not is_int(self.rollout_cap_max) or self.rollout_cap_max < 1):
            raise bad("rollout_cap_max", "must be None or an int >= 1")
        caps = dict(self.max_steps) if isinstance(self.max_steps, tuple) else {}
        if (not isinstance(self.max_steps, tuple) or set(caps) != set(HORIZONS.values())
                or not all(is_int(v) and v >= 1 for v in caps.values())):
            raise bad("max_steps", f"must be ((task, steps >= 1), ...) for the tasks {list(HORIZONS.values())}")
        if not isinstance(self.policy_overrides, tuple) or not all(
                isinstance(p, tuple) and len(p) == 2 and isinstance(p[0], str) for p in self.policy_overrides):
            raise bad("policy_overrides", "must be ((RISEConfig field, value), ...)")
        demo_last = self.data_seed + ATTEMPTS_PER_EPISODE * 4 * self.episodes_per_subtask + 10 - 1
        eval_last = self.eval_seed + self.eval_trials - 1
        if self.eval_seed <= demo_last and self.data_seed <= eval_last:
            raise ConfigError(f"GatingConfig.eval_seed={self.eval_seed}: evaluation seeds {self.eval_seed}..{eval_last} "
                              f"overlap the seeds the collection may use, {self.data_seed}..{demo_last}")

    @classmethod
    def quick(cls, seed: int = 0) -> GatingConfig:
        """Tiny: two demonstrations per subtask (one held out), a few steps with a held-out
        evaluation every 2 steps and a plateau after one without improvement, one short
        rollout per cell (caps measured on the data, bounded at 12 steps)."""
        return cls(episodes_per_subtask=2, train_steps=6, batch_size=4, lr_warmup=0, warmup_steps=3,
                   val_fraction=0.5, eval_every=2, patience=1, val_batches=2, save_every=3, trials=1,
                   rollout_factor=3.0, rollout_cap_max=12, workers=1, seed=seed)

    @classmethod
    def full(cls, seed: int = 0) -> GatingConfig:
        """The study at a scale where its question can be answered.

        * **Data**: 50 segmented demonstrations per subtask, 200 in all (the segmented
          collection records subtask ``i mod 4`` for episode ``i``, so 4 x 50 episodes give
          exactly 50 per subtask). RISE records 200 per subtask and object (§V-C); 50 per
          subtask is the benchmark's ``n_demos``.
        * **Training**: a 4000-step cap (the benchmark's) with the training loop's held-out
          plateau stop: 10 % of each subtask's episodes held out (5 of 50), the held-out loss
          every 100 steps on up to 40 batches (1280 windows: the whole held-out set of 20
          episodes while the segments average under 64 frames), a stop
          after 5 evaluations without a 1 % improvement; a checkpoint every 500 steps, all
          kept. lr 3e-4 (what the benchmark's flow heads train at) with a cosine decay over
          the cap.
        * **Warm-up** (Eq. 21): 500 steps. The paper gives no length; it warm-starts the
          responsibilities only "early in training", while "both experts are inaccurate"
          (§IV-B), and hands off "before the error-derived responsibilities become reliable"
          (§V-E): an early phase set by how far the experts have learnt, not by the cap. At
          lr 3e-4 and batch 32 the flow loss of this model falls steeply over its first
          300 steps and slowly after (the default config's 900-step runs), so 500 steps cover
          that phase, and they end before the earliest possible plateau
          stop (step 600: the first evaluation, then 5 without improvement), so every RISE
          run is trained on Eq. 22 after its warm-up. The first kept checkpoint (step 500)
          is the end of the warm-up.
        * **Rollouts**: Table I: 30 trials per (method, horizon) on the best held-out-loss
          checkpoint; Fig. 5: 10 trials per (method, kept checkpoint) on ``MovePick`` (at 30
          trials the 8 or so kept checkpoints per method would cost as much as the table
          again; 10 trials separate only large differences). Evaluation seeds from
          :data:`wamlab.seeds.HELD_OUT_SEED`, disjoint from the collection's seeds. Rollout
          caps 3x the expert's mean episode length of each task, measured on the data (the
          benchmark's ``ROLLOUT_FACTOR``).

        Cost on the shared 2-core machine, two processes (timed at batch 32 on the quick
        data, under load): a training step about 0.12-0.15 s and a held-out evaluation about
        1.5 s, so about 10 min per method at the cap, 20 min for the four; a rollout about
        15 ms per control step plus 0.5 s to build the world, so at most about 17 min for
        Table I (360 rollouts to caps of about 180 / 360 / 460 steps) and 5 min for Fig. 5;
        the collection about 6 min: under an hour cold, less when trainings stop on a plateau
        and rollouts succeed before their caps.
        """
        return cls(episodes_per_subtask=50, train_steps=4000, batch_size=32, lr=3e-4, lr_warmup=50,
                   warmup_steps=500, val_fraction=0.1, eval_every=100, patience=5, val_batches=40,
                   save_every=500, curve_trials=10, trials=30, eval_seed=HELD_OUT_SEED, rollout_factor=3.0,
                   workers=2, seed=seed)

    @property
    def eval_trials(self) -> int:
        """Evaluation seeds used: those of Table I and those of Fig. 5, from ``eval_seed`` up."""
        return max(self.trials, self.fig5_trials)

    @property
    def fig5_trials(self) -> int:
        """Rollouts per (method, checkpoint) of Fig. 5."""
        return self.curve_trials or self.trials

    @property
    def checkpoint_every(self) -> int:
        """Steps between the kept checkpoints."""
        return self.save_every or max(1, self.train_steps // self.curve_points)

    @property
    def held_out(self) -> bool:
        """Whether training holds out demonstrations (and stops on a held-out plateau)."""
        return self.val_fraction > 0

    def steps_for(self, task: str) -> int:
        """The fixed rollout cap of ``task`` (``max_steps``; with ``rollout_factor`` the caps
        are measured: :func:`wamlab.studies.gating.rollouts.rollout_caps`)."""
        return dict(self.max_steps)[task]

    def checkpoint_steps(self) -> list[int]:
        """The steps of the checkpoints a run that reaches ``train_steps`` keeps: every
        ``checkpoint_every`` steps and the last."""
        every = self.checkpoint_every
        steps = list(range(every, self.train_steps + 1, every)) + [self.train_steps]
        return sorted(set(steps))

    def collect_config(self):
        return CollectConfig(task=LONG_TASK, episodes=4 * self.episodes_per_subtask, segmented=True,
                             only_success=True, seed=self.data_seed)
