"""Settings of the RISE gating study (:class:`GatingConfig`)."""

from __future__ import annotations

import dataclasses
from typing import Any

from wamlab.data.collect import CollectConfig
from wamlab.studies.gating.paper import LONG_TASK


@dataclasses.dataclass(frozen=True)
class GatingConfig:
    """Settings of the study (``quick()``: the CI-sized version that runs every code path).

    Attributes:
        episodes_per_subtask: segmented demonstrations per subtask (x4 subtasks).
        data_seed: first collection seed; ``eval_seed``: first evaluation seed.
        preset: RISEConfig preset; ``policy_overrides``: extra (field, value) pairs.
        train_steps, batch_size, lr, lr_warmup: training; ``warmup_steps``: RISE's
            energy-guided warm-up (Eq. 21) in optimizer steps.
        curve_points: checkpoints for Fig. 5 (evenly spaced, the last = ``train_steps``).
        curve_task: the horizon Fig. 5 is measured on.
        trials: rollouts per (method, horizon) cell.
        max_steps: per-task step limits of the rollouts.
        tolerance: steps within which a detection matches a true boundary.
        workers: processes for training (one method each) and rollouts.
        seed: training seed.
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
    curve_points: int = 3
    curve_task: str = "MovePick"
    trials: int = 4
    eval_seed: int = 10_000
    max_steps: tuple[tuple[str, int], ...] = (("MovePick", 110), ("PickMovePlace", 200), (LONG_TASK, 270))
    tolerance: int = 20
    workers: int = 2
    seed: int = 0

    @classmethod
    def quick(cls, seed: int = 0) -> GatingConfig:
        """Tiny: one demonstration per subtask, a few steps, one short rollout per cell."""
        return cls(episodes_per_subtask=1, train_steps=6, batch_size=4, lr_warmup=0, warmup_steps=3,
                   curve_points=2, trials=1, max_steps=(("MovePick", 10), ("PickMovePlace", 10), (LONG_TASK, 12)),
                   workers=1, seed=seed)

    def steps_for(self, task: str) -> int:
        return dict(self.max_steps)[task]

    def checkpoint_steps(self) -> list[int]:
        every = max(1, self.train_steps // self.curve_points)
        steps = [every * i for i in range(1, self.curve_points)] + [self.train_steps]
        return sorted(set(s for s in steps if 0 < s <= self.train_steps))

    def collect_config(self):
        return CollectConfig(task=LONG_TASK, episodes=4 * self.episodes_per_subtask, segmented=True,
                             only_success=True, seed=self.data_seed)
