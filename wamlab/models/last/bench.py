"""``wamlab bench last``: LaST 1.0 inference latency with the latent branch dropped vs kept.

§III-D.3 / Table V: the branch-decoupled mask lets inference skip the latent tokens. One
``predict_action_chunk`` call (K = 4 Euler steps, batch 1, the cpu preset at wamlab's
G1 sizes: 16-d actions, 35-d state, three 64 px views) is timed with the latent branch
dropped and kept, in the same process, interleaved, on an untrained model (latency does not
depend on the weights). Also reported: token counts and one training step.
"""

from __future__ import annotations

from typing import Any

import torch

from wamlab import keys
from wamlab.bench import suite, timeit
from wamlab.models.last.model import FUTURE_LATENT
from wamlab.policy import make_policy


def _obs(config, b: int):
    g = torch.Generator().manual_seed(0)
    obs = {keys.OBS_STATE: torch.randn(b, 1, config.state_dim, generator=g),
           keys.TASK: ["push the wooden block forward onto the red mark"] * b}
    for cam in config.cameras:
        obs[keys.image_key(cam)] = torch.rand(b, 1, 3, config.image_size, config.image_size, generator=g)
    return obs


@suite("last")
def bench_last(quick: bool) -> dict[str, Any]:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    policy = make_policy("last", preset="cpu", action_dim=16, state_dim=35, device="cpu").eval()
    c = policy.config
    obs = _obs(c, 1)
    reps = 5 if quick else 30
    out: dict[str, Any] = {"preset": "cpu", "params": policy.num_parameters(),
                           "tokens_kept": int(policy.layout_full.groups.numel()),
                           "tokens_dropped": int(policy.layout_drop.groups.numel()),
                           "euler_steps": c.num_inference_steps}
    with torch.no_grad():
        drop, keep = [], []
        for _ in range(2):  # interleave so that machine load hits both alike
            drop.append(timeit(lambda: policy.predict_action_chunk(obs, keep_latent=False), repeats=reps))
            keep.append(timeit(lambda: policy.predict_action_chunk(obs, keep_latent=True), repeats=reps))
    out["chunk_ms_latent_dropped"] = 1e3 * min(d["mean_s"] for d in drop)
    out["chunk_ms_latent_kept"] = 1e3 * min(k["mean_s"] for k in keep)
    out["chunk_ms_latent_dropped_min"] = 1e3 * min(d["min_s"] for d in drop)
    out["chunk_ms_latent_kept_min"] = 1e3 * min(k["min_s"] for k in keep)
    out["speedup_dropped_vs_kept"] = out["chunk_ms_latent_kept"] / out["chunk_ms_latent_dropped"]

    b = 32
    batch = _obs(c, b)
    batch[keys.ACTION] = torch.randn(b, c.chunk_size, c.action_dim)
    batch[FUTURE_LATENT] = torch.randn(b, len(c.latent_arms) * c.num_future_frames * c.latent_tokens,
                                       c.latent_token_dim)
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)

    def step() -> None:
        loss, _ = policy(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    out["train_step_ms_batch32"] = 1e3 * timeit(step, repeats=2 if quick else 5, warmup=1)["mean_s"]
    return out
