"""``wamlab bench rise``: inference latency per action chunk for M experts vs one.

RISE replaces GR00T's single DiT with M experts and a meta-controller (Sec. IV-A); every
Euler step evaluates all M experts (Eq. 11), so the chunk's cost grows with M while the
backbone is shared. Measured on the ``cpu`` preset (frozen semantic image tokens, MiniLM
instruction, K = 4 Euler steps, batch 1, one torch thread), random weights:

* ``chunk_ms_M{m}``: ``predict_action_chunk`` (backbone + meta-controller + K steps of M
  experts) for M = 1, 2 (and 4 unless ``quick``);
* ``gate_ms``: ``gate`` alone (backbone + meta-controller), what the transition detector
  evaluates every control step;
* ``chunk_ratio_M2_vs_M1``: the cost of the second expert;
* ``train_step_ms_M{m}``: one forward + backward at batch 32 (chunk 16).

A missing frozen encoder is trained (and cached) before the first policy is built.
"""

from __future__ import annotations

from typing import Any

import torch

from wamlab import keys
from wamlab.bench import suite, timeit
from wamlab.encoders.registry import build_encoder
from wamlab.policy import make_config, make_policy


def _obs(config, batch: int):
    g = torch.Generator().manual_seed(0)
    obs = {keys.OBS_STATE: torch.randn(batch, 1, config.state_dim, generator=g),
           keys.TASK: ["pick up the apple"] * batch}
    for cam in config.cameras:
        obs[keys.image_key(cam)] = torch.rand(batch, 1, 3, 64, 64, generator=g)
    return obs


@suite("rise")
def bench_rise(quick: bool) -> dict[str, Any]:
    torch.set_num_threads(1)
    build_encoder("semantic", make_config("rise").encoder_preset)  # the constructor only loads it
    torch.manual_seed(0)
    reps = 5 if quick else 20
    out: dict[str, Any] = {"preset": "cpu", "K": None, "device": "cpu"}
    for m in (1, 2) if quick else (1, 2, 4):
        pol = make_policy("rise", None, n_experts=m, training_mode="rise" if m == 2 else "no_warmup",
                          device="cpu")
        pol.eval()
        out["K"] = pol.config.num_inference_steps
        obs = _obs(pol.config, 1)
        with torch.inference_mode():
            out[f"chunk_ms_M{m}"] = 1e3 * timeit(lambda pol=pol, obs=obs: pol.predict_action_chunk(obs), repeats=reps)["mean_s"]
            if m == 2:
                out["gate_ms"] = 1e3 * timeit(lambda pol=pol, obs=obs: pol.gate(obs), repeats=reps)["mean_s"]
        out[f"params_M{m}"] = pol.num_parameters()
        pol.train()
        pol.fit_energy_stats(torch.randn(64, pol.config.action_dim))
        batch = _obs(pol.config, 32)
        batch[keys.ACTION] = torch.randn(32, pol.config.chunk_size, pol.config.action_dim)

        def step(pol=pol, batch=batch):
            loss, _ = pol(batch)
            loss.backward()

        out[f"train_step_ms_M{m}"] = 1e3 * timeit(step, repeats=max(2, reps // 2), warmup=1)["mean_s"]
    out["chunk_ratio_M2_vs_M1"] = out["chunk_ms_M2"] / out["chunk_ms_M1"]
    return out
