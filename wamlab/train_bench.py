"""``wamlab bench train``: overhead of :func:`wamlab.train.train` and policy inference latency.

Both loops train the same BC "cpu" policy on the same synthetic in-memory dataset
(64 px head camera, 16-step chunks), with the same DataLoader batch size, in the same
process, alternating so that machine load affects both alike:

* **bare**: ``DataLoader(shuffle=True)`` + AdamW + ``zero_grad / forward / backward /
  step``, nothing else;
* **train()**: the full loop (schedule, gradient clipping, metric windows, progress bar,
  ``metrics.csv`` / ``metrics.jsonl`` in a temp folder; no periodic checkpoints).

``overhead_x`` = bare samples/s / train() samples/s over the step loop (target <= 1.15),
best of the repeats for each; ``train_call_overhead_x`` uses the whole ``train()``
call (set-up and the final checkpoint included). Inference: ``predict_action_chunk``
latency at batch 1 (min / mean / max) and ``select_action`` per call with the action
queue.
"""

from __future__ import annotations

import tempfile
import time
from typing import Any

import torch

from wamlab import keys
from wamlab.bench import suite, timeit

__all__ = ["SyntheticDataset", "bench_train"]

# bench sizes (a test shrinks them); QUICK overrides for --quick
SIZES = {"steps": 60, "repeats": 3, "batch": 32, "image": 64, "samples": 512, "latency_repeats": 100}
QUICK = {"steps": 20, "repeats": 2, "latency_repeats": 20}


class SyntheticDataset(torch.utils.data.Dataset):
    """Random samples in the training-batch format (LeRobot keys), held in memory."""

    def __init__(self, n: int, chunk: int, action_dim: int, state_dim: int, image: int,
                 cameras: tuple[str, ...] = ("head",), seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        self.state = torch.randn(n, state_dim, generator=g)
        self.action = torch.randn(n, chunk, action_dim, generator=g)
        self.images = {c: torch.rand(n, 3, image, image, generator=g) for c in cameras}
        self.pad = torch.zeros(chunk, dtype=torch.bool)

    def __len__(self) -> int:
        return len(self.state)

    def __getitem__(self, i: int) -> dict[str, Any]:
        out = {keys.OBS_STATE: self.state[i], keys.ACTION: self.action[i],
               keys.pad_key(keys.ACTION): self.pad, keys.TASK: "pick the apple"}
        for c, im in self.images.items():
            out[keys.image_key(c)] = im[i]
        return out


def _bare_loop(policy, dataset, steps: int, batch_size: int, lr: float, device) -> float:
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=True, drop_last=True)
    opt = torch.optim.AdamW(policy.parameters(), lr=lr)
    policy.train()
    done = 0
    t0 = time.perf_counter()
    while done < steps:
        for batch in loader:
            batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
            loss, _ = policy(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            done += 1
            if done == steps:
                break
    return time.perf_counter() - t0


@suite("train")
def bench_train(quick: bool) -> dict[str, Any]:
    """train() vs a bare PyTorch loop (samples/s, overhead ratio) and inference latency."""
    from wamlab.policy import make_policy, resolve_device
    from wamlab.train import TrainConfig, train

    device = resolve_device("auto")
    sz = {**SIZES, **(QUICK if quick else {})}
    steps, repeats, batch = sz["steps"], sz["repeats"], sz["batch"]
    torch.manual_seed(0)
    cfg = dict(chunk_size=16, n_action_steps=8, action_dim=14, state_dim=20, image_size=sz["image"],
               device=str(device))
    dataset = SyntheticDataset(sz["samples"], 16, 14, 20, sz["image"])
    policy = make_policy("bc", **cfg)

    bare_s, loop_s, call_s = [], [], []
    _bare_loop(policy, dataset, 5, batch, 1e-4, device)  # warm-up (allocator, kernels)
    for r in range(repeats):
        bare_s.append(_bare_loop(policy, dataset, steps, batch, 1e-4, device))
        with tempfile.TemporaryDirectory() as tmp:
            tc = TrainConfig(steps=steps, batch_size=batch, lr=1e-4, warmup_steps=5, log_every=10,
                             out_dir=tmp, progress=False, seed=r, device=str(device))
            res = train(policy, dataset, tc, resume=False)
        loop_s.append(res.loop_s)
        call_s.append(res.wall_s)
    samples = steps * batch
    out: dict[str, Any] = {
        "device": str(device),
        "policy": f"bc (cpu preset, {sz['image']} px head camera)",
        "params": policy.num_parameters(),
        "batch_size": batch,
        "steps_per_repeat": steps,
        "bare_samples_per_s": samples / min(bare_s),
        "train_samples_per_s": samples / min(loop_s),
        "overhead_x": min(loop_s) / min(bare_s),
        "train_call_overhead_x": min(call_s) / min(bare_s),
        "overhead_target_x": 1.15,
    }

    policy.eval()
    obs = {k: (v.unsqueeze(0).to(device) if isinstance(v, torch.Tensor) else v)
           for k, v in dataset[0].items() if k != keys.ACTION}
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    def chunk() -> None:
        policy.predict_action_chunk(obs)
        sync()

    t = timeit(chunk, repeats=sz["latency_repeats"], warmup=3)
    out["predict_chunk_ms_min"] = 1e3 * t["min_s"]
    out["predict_chunk_ms_mean"] = 1e3 * t["mean_s"]
    out["predict_chunk_ms_max"] = 1e3 * t["max_s"]
    policy.reset()

    def act() -> None:
        policy.select_action(obs)
        sync()

    t = timeit(act, repeats=2 * sz["latency_repeats"], warmup=0)
    out["select_action_ms_min"] = 1e3 * t["min_s"]
    out["select_action_ms_mean"] = 1e3 * t["mean_s"]
    out["select_action_ms_max"] = 1e3 * t["max_s"]
    return out
