"""``wamlab bench being``: one action-expert query with the cached prior vs recomputing it.

App. A.5: "A single action-expert query requires less than 0.01 seconds" (RTX 4090,
paper size) because the prior's per-step caches are reused between refreshes. Both
paths run here in the same process on the same observation, ``cpu`` preset, batch 1,
one torch thread:

* ``cached_query_ms``: :meth:`BeingRuntime.query` while the cache is fresh: encode the
  current frame, the observation tokens, N = 10 expert Euler steps over the cache;
* ``recompute_query_ms``: the same query with ``use_cache=False``: the prior's N steps
  on the K context frames (encoder included), then the expert;
* ``speedup_x`` = recompute / cached; targets: >= 5x and cached < 10 ms.
"""

from __future__ import annotations

from typing import Any

import torch

from wamlab.bench import suite
from wamlab.models.being.inference import measure_latency
from wamlab.policy import make_policy


@suite("being")
def bench_being(quick: bool) -> dict[str, Any]:
    """Cached-prior expert query vs recomputing the prior, cpu preset, same run."""
    torch.set_num_threads(1)
    torch.manual_seed(0)

    reps = 10 if quick else 40
    pol = make_policy("being", preset="cpu", device="cpu").eval()
    c = pol.config
    out = {
        "preset": "cpu", "device": "cpu", "threads": 1, "batch": 1,
        "num_inference_steps": c.num_inference_steps,
        "prior": f"{c.prior_layers}x{c.prior_dim}", "expert": f"{c.expert_layers}x{c.expert_dim}",
        "prior_tokens": c.window * (c.tokens_per_frame + 1),
        "parameters": pol.num_parameters(),
        **measure_latency(pol, reps=reps),
    }
    out["target_speedup_met"] = out["speedup_x"] >= 5.0
    out["target_under_10ms_met"] = out["cached_query_ms"] < 10.0
    return out
