"""``wamlab bench mimo``: ECM-Net vs softmax-attention encoder cost over sequence length, and
the Table III analogue (inference latency min / avg / max and parameter counts, ACT vs MIMO).

* **Encoder scaling** (MIMO §III-B.2, "linear computational complexity"): one forward pass of
  :class:`~wamlab.models.mimo.ecm.ECMEncoder` (``"ecm"``, and the ``"softmax"`` ACT-style
  encoder, plus Fastformer / SwiftFormer) at sequence lengths 64 .. 4096 (batch 4, width 64,
  one layer), all in one run. The exponent ``b`` of ``time ~ N^b`` is fitted by least squares
  in log-log over the lengths >= 512 (where fixed per-call overheads no longer dominate)
  and, for reference, over all lengths. Targets (issue 8): ECM <= 1.15, softmax ~ 2. The
  whole softmax encoder also has linear parts (embeddings, projections, feed-forward), so
  its exponent sits below 2 at these lengths; the token-mixing step alone
  (:func:`mixing_scaling`: additive attention vs SDPA) shows the asymptotic orders.
* **Table III**: ``select_action`` latency of the cpu presets of ACT and MIMO (temporal
  ensembling, one chunk per call, as both run in closed loop) on the same synthetic
  observation, in the same process, min / avg / max over ``calls`` calls; parameter counts
  of the cpu and paper presets (paper presets are built on the meta device: no memory).
"""

from __future__ import annotations

import math
import time
from typing import Any

import torch

from wamlab import keys
from wamlab.bench import suite, timeit
from wamlab.models.mimo.ecm import AdditiveAttention, ECMEncoder
from wamlab.nn.attention import Attention
from wamlab.policy import make_config, make_policy, policy_class

LENGTHS = (64, 128, 256, 512, 1024, 2048, 4096)


def fit_exponent(lengths, times) -> float:
    """Least-squares slope of ``log(time)`` against ``log(length)``."""
    xs = [math.log(n) for n in lengths]
    ys = [math.log(t) for t in times]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)


def encoder_scaling(kinds=("ecm", "softmax", "fastformer", "swiftformer"), lengths=LENGTHS, *, batch: int = 4,
                    dim: int = 64, repeats: int = 5, fit_from: int = 512) -> dict[str, Any]:
    """Per-kind forward time (ms) at each length and the fitted exponents."""
    torch.manual_seed(0)
    out: dict[str, Any] = {"lengths": list(lengths), "batch": batch, "dim": dim}
    for kind in kinds:
        enc = ECMEncoder(kind, state_dim=35, action_dim=16, dim=dim, latent_dim=16, n_layers=1, n_heads=4,
                         max_len=max(lengths)).eval()
        ms = []
        for n in lengths:
            s, a = torch.randn(batch, 35), torch.randn(batch, n, 16)
            with torch.inference_mode():
                t = timeit(lambda enc=enc, s=s, a=a: enc(s, a), repeats=repeats, warmup=1)
            ms.append(1e3 * t["min_s"])
        out[f"{kind}_ms"] = ms
        big = [(n, t) for n, t in zip(lengths, ms) if n >= fit_from]
        out[f"{kind}_exponent"] = fit_exponent(*zip(*big))
        out[f"{kind}_exponent_all_lengths"] = fit_exponent(lengths, ms)
    return out


def mixing_scaling(lengths=LENGTHS, *, batch: int = 4, dim: int = 64, heads: int = 4, repeats: int = 5,
                   fit_from: int = 512) -> dict[str, Any]:
    """The token-mixing operation alone: ECM's additive attention vs 4-head softmax attention
    (SDPA) on ``[batch, N, dim]`` (no embeddings, convs, feed-forwards)."""
    torch.manual_seed(0)
    mods = {"ecm": AdditiveAttention(dim).eval(), "softmax": Attention(dim, heads).eval()}
    out: dict[str, Any] = {}
    for kind, mod in mods.items():
        ms = []
        for n in lengths:
            x = torch.randn(batch, n, dim)
            with torch.inference_mode():
                ms.append(1e3 * timeit(lambda mod=mod, x=x: mod(x), repeats=repeats, warmup=1)["min_s"])
        out[f"{kind}_mixing_ms"] = ms
        out[f"{kind}_mixing_exponent"] = fit_exponent(*zip(*[(n, t) for n, t in zip(lengths, ms) if n >= fit_from]))
    return out


def _obs(cfg, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    obs = {keys.OBS_STATE: torch.randn(1, cfg.state_dim, generator=g)}
    for cam in cfg.cameras:
        obs[keys.image_key(cam)] = torch.rand(1, 3, cfg.image_size, cfg.image_size, generator=g)
    return obs


def latency_table(calls: int = 200, names=("act", "mimo")) -> dict[str, Any]:
    """Table III analogue on this machine (ms per ``select_action`` call) and parameter counts."""
    out: dict[str, Any] = {}
    for name in names:
        pol = make_policy(name, device="cpu", action_dim=16, state_dim=35).eval()
        obs = _obs(pol.config)
        pol.reset()
        lat = []
        with torch.inference_mode():
            for _ in range(5):
                pol.select_action(obs)
            pol.reset()
            for _ in range(calls):
                t0 = time.perf_counter_ns()
                pol.select_action(obs)
                lat.append((time.perf_counter_ns() - t0) / 1e6)
        out[name] = {"latency_min_ms": min(lat), "latency_avg_ms": sum(lat) / len(lat),
                     "latency_max_ms": max(lat), "calls": calls, "params_cpu": pol.num_parameters()}
        cfg = make_config(name, "paper", device="cpu", action_dim=16, state_dim=35)
        with torch.device("meta"):
            out[name]["params_paper"] = policy_class(name)(cfg).num_parameters()
    return out


@suite("mimo")
def bench_mimo(quick: bool) -> dict[str, Any]:
    torch.set_num_threads(1)
    sc = encoder_scaling(kinds=("ecm", "softmax") if quick else ("ecm", "softmax", "fastformer", "swiftformer"),
                         repeats=2 if quick else 5)
    out: dict[str, Any] = {"encoder_lengths": sc["lengths"]}
    sc.update(mixing_scaling(repeats=2 if quick else 5))
    for k, v in sc.items():
        if k.endswith("_ms") or "exponent" in k:
            out[f"encoder_{k}"] = v
    lt = latency_table(calls=50 if quick else 300)
    for name, row in lt.items():
        for k, v in row.items():
            out[f"{name}_{k}"] = v
    out["mimo_vs_act_params_paper_pct"] = 100.0 * (lt["mimo"]["params_paper"] / lt["act"]["params_paper"] - 1.0)
    out["mimo_vs_act_latency_avg_pct"] = 100.0 * (lt["mimo"]["latency_avg_ms"] / lt["act"]["latency_avg_ms"] - 1.0)
    return out
