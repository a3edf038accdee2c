"""Benchmarks: ``wamlab bench SUITE`` prints a table and saves JSON.

Speed and memory targets live here, not in timed unit tests. Each suite is a function
registered with :func:`suite` that returns a dict of measurements; the runner adds the
environment report (versions, CPU/GPU) so numbers from different machines are never
confused. Suites from later modules register themselves on import (see ``_SUITE_MODULES``).
"""

from __future__ import annotations

import importlib
import inspect
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from wamlab.info import environment_report

SuiteFn = Callable[[bool], dict[str, Any]]
SUITES: dict[str, SuiteFn] = {}

# Modules that define suites; imported lazily so `wamlab --help` stays fast.
_SUITE_MODULES = {
    "nn": "wamlab.bench",
    "data": "wamlab.data.bench",
    "sim": "wamlab.sim.bench",
    "train": "wamlab.train_bench",
    "being": "wamlab.models.being.bench",
    "flomo": "wamlab.models.flomo.bench",
    "mimo": "wamlab.models.mimo.bench",
    "last": "wamlab.models.last.bench",
    "rise": "wamlab.models.rise.bench",
    "policies": "wamlab.studies.benchmark.report",
}


def suite(name: str) -> Callable[[SuiteFn], SuiteFn]:
    def register(fn: SuiteFn) -> SuiteFn:
        SUITES[name] = fn
        return fn

    return register


def timeit(fn: Callable[[], Any], *, repeats: int, warmup: int = 2) -> dict[str, float]:
    """Wall time per call (seconds): min / mean / max over ``repeats`` calls after warm-up."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"min_s": min(times), "mean_s": sum(times) / len(times), "max_s": max(times)}


@suite("nn")
def bench_nn(quick: bool) -> dict[str, Any]:
    """Attention (SDPA vs probability-capturing path) and transformer training steps/s."""
    # lazy: torch is not needed for the parser's suite names (`wamlab --help` imports this module)
    import torch

    from wamlab.nn.attention import attention
    from wamlab.nn.transformer import TransformerBlock

    torch.manual_seed(0)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    reps = 5 if quick else 20
    out: dict[str, Any] = {"device": device}
    b, h, n, dh = 32, 4, 64, 32
    q, k, v = (torch.randn(b, h, n, dh, device=device) for _ in range(3))
    fast = timeit(lambda: attention(q, k, v), repeats=reps)
    slow = timeit(lambda: attention(q, k, v, return_probs=True), repeats=reps)
    out["attention_sdpa_ms"] = 1e3 * fast["mean_s"]
    out["attention_with_probs_ms"] = 1e3 * slow["mean_s"]
    out["attention_probs_overhead_x"] = slow["mean_s"] / fast["mean_s"]

    width, layers, seq, batch = 128, 4, 64, 32
    blocks = torch.nn.ModuleList(
        TransformerBlock(width, num_heads=4, cond_dim=width) for _ in range(layers)
    ).to(device)
    opt = torch.optim.AdamW(blocks.parameters(), lr=1e-4)
    x = torch.randn(batch, seq, width, device=device)
    c = torch.randn(batch, width, device=device)

    def train_step() -> None:
        y = x
        for blk in blocks:
            y = blk(y, cond=c)
        loss = y.square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step = timeit(train_step, repeats=reps)
    out["transformer_4x128_train_steps_per_s"] = 1.0 / step["mean_s"]
    out["transformer_config"] = {"width": width, "layers": layers, "seq": seq, "batch": batch}
    return out


def run(name: str, *, out_dir: str | Path = "figures/bench", quick: bool = False, progress: bool = True) -> int:
    """Run one suite (or ``"all"``), print the measurements and save ``<out_dir>/<suite>.json``.

    ``progress`` goes to the suites that take it (a ``progress`` parameter); with
    ``progress=False`` a suite that does not take it is named, as its bars stay on."""
    # lazy: wamlab.io imports torch, which `wamlab --help` does not need
    from wamlab.io import save_json

    names = sorted(_SUITE_MODULES) if name == "all" else [name]
    for n in names:
        if n not in _SUITE_MODULES:
            raise ValueError(f"unknown benchmark suite {n!r} (have: {', '.join(sorted(_SUITE_MODULES))})")
        try:
            importlib.import_module(_SUITE_MODULES[n])
        except ModuleNotFoundError as exc:
            print(f"bench {n}: not available yet ({exc.name} is not implemented)")
            continue
        if n not in SUITES:
            print(f"bench {n}: module {_SUITE_MODULES[n]} defines no suite {n!r}")
            continue
        t0 = time.perf_counter()
        takes_progress = "progress" in inspect.signature(SUITES[n]).parameters
        if not progress and not takes_progress:
            print(f"bench {n}: this suite's progress bars cannot be turned off")
        result = SUITES[n](quick, progress=progress) if takes_progress else SUITES[n](quick)
        record = {"suite": n, "quick": quick, "wall_s": time.perf_counter() - t0,
                  "environment": environment_report(), "results": result}
        print(f"== bench {n} ({record['wall_s']:.1f} s)")
        for key, value in result.items():
            shown = f"{value:.4g}" if isinstance(value, float) else value
            print(f"  {key:>40}: {shown}")
        path = Path(out_dir) / f"{n}.json"
        save_json(path, record)
        print(f"  saved {path}")
    return 0
