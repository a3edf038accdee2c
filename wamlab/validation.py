"""Held-out evaluation of a training run: the held-out batches and their loss, and the
early-stopping state (best evaluation, evaluations since the last improvement, the curve)."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import torch

from wamlab.distributed import to_device
from wamlab.errors import ConfigError
from wamlab.policy import Policy
from wamlab.rng import fixed_rng, mix_seed

if TYPE_CHECKING:
    from collections.abc import Mapping

    from wamlab.optim import EMA

__all__ = ["HeldOut", "Plateau", "VAL_SEED_TAG", "check_val_batch"]

VAL_SEED_TAG = 0x7A11DA7E  # mixed with config.seed: the RNG seed of every held-out evaluation


@dataclasses.dataclass
class Plateau:
    """Early-stopping state: the best evaluation (lowest held-out loss), the loss of the
    last improving evaluation (``ref_val``), evaluations since then, and the curve."""

    best_val: float | None = None
    best_step: int | None = None
    ref_val: float | None = None
    since: int = 0
    curve: list[dict[str, Any]] = dataclasses.field(default_factory=list)

    def update(self, step: int, val: float, train_loss: float | None, min_delta: float) -> bool:
        """Record an evaluation; True when it is a new best (lowest loss so far)."""
        self.curve.append({"step": step, "train_loss": train_loss, "val_loss": val})
        if self.ref_val is None or val < self.ref_val - min_delta * abs(self.ref_val):
            self.ref_val, self.since = val, 0
        else:
            self.since += 1
        if self.best_val is None or val < self.best_val:
            self.best_val, self.best_step = val, step
            return True
        return False

    def exhausted(self, patience: int | None) -> bool:
        return patience is not None and bool(self.curve) and self.since >= patience

    def state_dict(self) -> dict[str, Any]:
        return {"best_val": self.best_val, "best_step": self.best_step, "ref_val": self.ref_val,
                "since": self.since, "curve": [dict(e) for e in self.curve]}

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> Plateau:
        return cls(best_val=state["best_val"], best_step=state["best_step"], ref_val=state["ref_val"],
                   since=int(state["since"]), curve=[dict(e) for e in state["curve"]])


class HeldOut:
    """The held-out set of a run: the first ``max_batches`` batches of ``batch_size``
    samples of ``dataset`` in index order (the last may be smaller), collated and
    normalised once (with a fixed RNG, in case the dataset or normaliser draws random
    numbers) and kept in CPU memory."""

    def __init__(self, dataset: Any, batch_size: int, max_batches: int, collate_fn: Any, norm_fn: Any,
                 seed: int, device: torch.device) -> None:
        try:
            n = len(dataset)
        except TypeError:
            raise ConfigError(f"val_dataset must be a map-style dataset with a length, got "
                              f"{type(dataset).__name__}") from None
        if n < 1:
            raise ConfigError("val_dataset is empty: hold out at least one sample, or set eval_every=0")
        self.dataset, self.collate_fn, self.norm_fn = dataset, collate_fn, norm_fn
        self.seed, self.device = seed, device
        stop = min(n, batch_size * max_batches)
        self.index = [list(range(i, min(i + batch_size, stop))) for i in range(0, stop, batch_size)]
        self._batches: list[tuple[Any, int]] | None = None

    def batches(self, policy: Policy) -> list[tuple[Any, int]]:
        if self._batches is None:
            out = []
            with fixed_rng(mix_seed(self.seed, VAL_SEED_TAG, 1), self.device):
                for idx in self.index:
                    batch = self.collate_fn([self.dataset[i] for i in idx])
                    if not out:
                        check_val_batch(policy, batch)
                    out.append((self.norm_fn(batch) if self.norm_fn is not None else batch, len(idx)))
            self._batches = out
        return self._batches

    def loss(self, policy: Policy, ema: EMA | None, use_amp: bool, amp_dtype: torch.dtype) -> float:
        """Sample-weighted mean of ``policy.forward(batch)[0]`` over the held-out batches:
        eval mode, no gradients, EMA weights if ``ema``, every RNG seeded alike at every
        call; the policy's weights, mode and the caller's RNG states are restored."""
        batches = self.batches(policy)
        device = self.device
        saved = None
        if ema is not None:
            saved = {k: v.detach().clone() for k, v in policy.state_dict().items()}
            ema.copy_to(policy)
        was_training = policy.training
        policy.eval()
        total, count = 0.0, 0
        try:
            with fixed_rng(mix_seed(self.seed, VAL_SEED_TAG), device), torch.no_grad():
                for batch, size in batches:
                    with torch.autocast(device_type=device.type, dtype=amp_dtype, enabled=use_amp):
                        loss, _ = policy(to_device(batch, device))
                    total += float(loss) * size
                    count += size
        finally:
            if saved is not None:
                policy.load_state_dict(saved)
            policy.train(was_training)
        return total / count


def check_val_batch(policy: Policy, batch: Any) -> None:
    try:
        policy.check_batch(batch, training=True)
    except (KeyError, ValueError, TypeError) as exc:
        msg = exc.args[0] if len(exc.args) == 1 and isinstance(exc.args[0], str) else str(exc)
        try:
            err = type(exc)(f"val_dataset: {msg}")
        except Exception:  # an exception type that takes other arguments
            raise exc from None
        raise err from None
