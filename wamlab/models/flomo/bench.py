"""``wamlab bench flomo``: latency of one FLOMO planning cycle (App. A.3) for the cpu preset.

A planning cycle = encode the current head image with the frozen reconstruction encoder
(the Wan VAE's stand-in), embed the instruction, then ``N = 10`` joint denoising steps of
the scene-flow (and video) latents and the 16-action chunk through the trunk (shift 5).
The paper reports ~0.9 s per cycle for its 5B trunk on one B200. Also reported: the
trainable parameters and a training step at batch 32 on precomputed latents.
"""

from __future__ import annotations

from typing import Any

import torch

from wamlab import keys
from wamlab.bench import suite, timeit
from wamlab.encoders.reconstruction import PRESETS, ConvAutoencoder
from wamlab.models.flomo.config import (
    FUTURE_FLOW_LATENT,
    FUTURE_VIDEO_LATENT,
    FlomoConfig,
    obs_latent_key,
)
from wamlab.models.flomo.model import FlomoPolicy


@suite("flomo")
def bench_flomo(quick: bool) -> dict[str, Any]:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    reps = 3 if quick else 10
    out: dict[str, Any] = {"device": "cpu", "threads": 1}
    for variant in ("flomo", "flomo_video"):
        cfg = FlomoConfig.from_preset("cpu", variant=variant, device="cpu")
        policy = FlomoPolicy(cfg).eval()
        try:
            policy.encoder()
            encoder = "frozen reconstruction (cpu)"
        except FileNotFoundError:  # not trained on this machine: a random one of the same shape
            policy.set_encoder(ConvAutoencoder(PRESETS["cpu"]).eval())
            encoder = "untrained stand-in (cpu shape)"
        obs = {keys.image_key("head"): torch.rand(1, 1, 3, 64, 64), keys.TASK: ["Put the apple in the bowl."]}
        t = timeit(lambda p=policy, o=obs: p.predict_action_chunk(o), repeats=reps)
        out[f"{variant}_plan_cycle_ms"] = 1e3 * t["mean_s"]
        out[f"{variant}_plan_cycle_min_ms"] = 1e3 * t["min_s"]
        out[f"{variant}_params"] = policy.num_parameters()
        out[f"{variant}_tokens"] = sum(n for _, n in policy.net.layout())
        b, f = 32, len(cfg.flow_frames)
        lat = (cfg.latent_channels, cfg.latent_size, cfg.latent_size)
        batch = {obs_latent_key("head"): torch.randn(b, *lat), FUTURE_FLOW_LATENT: torch.randn(b, f, *lat),
                 FUTURE_VIDEO_LATENT: torch.randn(b, f, *lat), keys.ACTION: torch.randn(b, 16, cfg.action_dim),
                 keys.TASK: ["Put the apple in the bowl."] * b}
        policy.train()
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)

        def step(policy=policy, batch=batch, opt=opt) -> None:
            loss, _ = policy(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        out[f"{variant}_train_step_b32_ms"] = 1e3 * timeit(step, repeats=reps, warmup=1)["mean_s"]
    out["encoder"] = encoder
    out["num_inference_steps"] = 10
    out["paper_plan_cycle_s_b200_5B"] = 0.9
    return out
