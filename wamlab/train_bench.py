"""``wamlab bench train``: the overhead of :func:`wamlab.train.train` for every policy, and
policy inference latency.

For each policy of :data:`POLICIES`, in its ``"cpu"`` preset (built with
:func:`wamlab.policy.make_policy`), two loops train the same model on the same
synthetic in-memory dataset, in the same process, with the same batch size, repeats
alternating (bare, train(), bare, train(), ...) so that machine load affects both alike:

* **bare**: ``DataLoader(shuffle=True, drop_last=True)`` + AdamW + ``zero_grad /
  forward / backward / step``, nothing else;
* **train()**: the full loop (LR schedule, gradient clipping, metric windows,
  ``metrics.csv`` / ``metrics.jsonl`` in a temp folder, the final checkpoint), with
  validation off.

The samples have the keys and per-sample shapes of the policy's training windows
(:func:`sample_spec`): its :meth:`~wamlab.policy.Policy.input_keys` and
:meth:`~wamlab.policy.Policy.target_keys` at the config's sizes, with the observation
history the model declares (:meth:`~wamlab.policy.Policy.observation_history`), and
what its prepare hook (:mod:`wamlab.prepare`) adds to or puts in place of the frames:
Being-M0.7's windows (:mod:`wamlab.models.being.data`), FLOMO's latent windows
(:mod:`wamlab.models.flomo.data`), LaST's future latent targets, RISE's precomputed
``semantic`` tokens. Values are random (timing does not depend on them).

Per policy: ``bare_steps_per_s`` and ``train_steps_per_s`` (wall clock, the best repeat of
each; train()'s step loop without its checkpoint writes, ``TrainResult.save_s``) and
``overhead_x`` against :data:`TARGET_OVERHEAD_X` (``meets_target``). On CPU the bench runs
with one intra-op thread and ``overhead_x`` is the ratio of the loops' **process CPU
seconds** (``TrainResult.loop_cpu_s``): on the shared 2-core machine other processes make
wall-clock ratios swing by 2x between repeats, CPU seconds count only the loops' own work;
``overhead_wall_x`` is the wall-clock ratio beside it. On CUDA ``overhead_x`` is the
wall-clock ratio. Both loops run in float32 (``amp=False``). ``train_call_overhead_x``
compares the whole ``train()`` call (set-up, ``policy.prepare`` and the final checkpoint
included) with the bare loop. Inference latency is measured on BC: ``predict_action_chunk``
at batch 1 (min / mean / max) and ``select_action`` per call with the action queue.

RISE's constructor loads its frozen ``semantic`` encoder from the encoder cache; when it
is missing the bench trains it first, once (as ``wamlab train rise`` does), and reports
that time in ``setup_s``.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from collections.abc import Mapping
from typing import Any

import torch
from tqdm.auto import tqdm

from wamlab import keys
from wamlab.bench import suite, timeit
from wamlab.encoders.registry import build_encoder
from wamlab.models.being import data as bd
from wamlab.models.flomo.config import MASK_FLOW, obs_latent_key
from wamlab.models.flomo.model import FUTURE_KEYS
from wamlab.models.last.model import FUTURE_LATENT
from wamlab.policy import make_policy, policy_class, resolve_device
from wamlab.prepare import feature_key
from wamlab.train import TrainConfig, train

__all__ = ["POLICIES", "TARGET_OVERHEAD_X", "Field", "SyntheticDataset", "bench_policy", "bench_train",
           "sample_spec"]

POLICIES = ("bc", "act", "diffusion", "flow_dit", "bet", "being", "flomo", "mimo", "last", "rise")
TARGET_OVERHEAD_X = 1.25

# bench sizes (a test shrinks them); QUICK overrides for --quick
SIZES: dict[str, Any] = {"policies": POLICIES, "steps": 30, "repeats": 3, "batch": 32, "samples": 256,
                         "latency_repeats": 100}
QUICK: dict[str, Any] = {"steps": 4, "repeats": 3, "samples": 96, "latency_repeats": 20}


@dataclasses.dataclass(frozen=True)
class Field:
    """One key of a synthetic sample: its per-sample ``shape`` and how values are drawn
    (``"normal"``, ``"uniform"`` in [0, 1], ``"false"`` / ``"true"`` bool, ``"index"``
    a float in ``[0, high)``, ``"text"`` the string ``text``)."""

    shape: tuple[int, ...] = ()
    kind: str = "normal"
    high: int = 1
    text: str = ""


def sample_spec(policy: Any) -> dict[str, Field]:
    """Keys and per-sample shapes of ``policy``'s training samples (see the module docstring)."""
    c = policy.config
    name = policy.name
    h, a = c.chunk_size, c.action_dim
    task = Field(kind="text", text="pick up the apple and put it in the bowl")
    action = {keys.ACTION: Field((h, a)), keys.pad_key(keys.ACTION): Field((h,), "false")}
    if name == "being":
        t, p, d = c.window, c.tokens_per_frame, c.latent_dim
        return {bd.WINDOW_LATENTS: Field((t, p, d)), bd.WINDOW_MOTION: Field((t, 22)),
                bd.WINDOW_PAD: Field((t,), "false"), bd.QUERY_LATENT: Field((c.query_tokens, d)),
                bd.QUERY_OFFSET: Field((), "index", high=c.refresh_every), bd.PROGRESS: Field((), "uniform"),
                bd.FEEDBACK: Field((bd.FEEDBACK_DIM,)), keys.OBS_STATE: Field((c.state_dim,)), **action,
                keys.MASK_VIDEO: Field((), "true"), keys.MASK_MOTION: Field((), "true"),
                keys.MASK_ACTION: Field((), "true"), keys.TASK: task}
    if name == "flomo":
        grid = (c.latent_channels, c.latent_size, c.latent_size)
        out = {obs_latent_key(cam): Field(grid) for cam in c.cameras}
        out.update({FUTURE_KEYS[g]: Field((len(c.flow_frames), *grid)) for g in (*c.targets, *c.conditions)})
        out.update({**action, keys.MASK_ACTION: Field((), "true"), MASK_FLOW: Field((), "true"),
                    keys.MASK_VIDEO: Field((), "true"), keys.TASK: task,
                    keys.EMBODIMENT: Field(kind="text", text="robot")})
        return out
    frames = int(policy.observation_history()[0])
    hist = (frames,) if frames > 1 else ()
    out: dict[str, Field] = {}
    for k in policy.input_keys():
        if k == keys.OBS_STATE:
            out[k] = Field((*hist, c.state_dim))
        elif k.startswith(keys.OBS_IMAGES + "."):
            out[k] = Field((*hist, 3, int(c.image_size), int(c.image_size)), "uniform")
        elif k == keys.TASK:
            out[k] = task
            continue
        else:
            raise ValueError(f"bench train: no synthetic values for {name}'s input key {k!r}")
        if frames > 1:
            out[keys.pad_key(k)] = Field((frames,), "false")
    for k in policy.target_keys():
        if k != keys.ACTION:
            raise ValueError(f"bench train: no synthetic values for {name}'s target key {k!r}")
    out.update(action)
    if name == "last" and c.has_latent:
        n_lat = len(c.latent_arms) * c.num_future_frames * c.latent_tokens
        out[FUTURE_LATENT] = Field((n_lat, c.latent_token_dim))
        out[keys.pad_key(FUTURE_LATENT)] = Field((c.num_future_frames,), "false")
    if name == "rise" and getattr(c, "vision", None) == "semantic":
        enc = policy.backbone.frozen_encoder
        tokens = (1 + int(enc.grid_size) ** 2, int(enc.embed_dim))
        out.update({feature_key("semantic", cam): Field(tokens) for cam in c.cameras})
    return out


class SyntheticDataset(torch.utils.data.Dataset):
    """``n`` random samples of a :func:`sample_spec`, held in memory (one tensor per key)."""

    def __init__(self, spec: Mapping[str, Field], n: int, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        self.n = int(n)
        self.tensors: dict[str, torch.Tensor] = {}
        self.texts: dict[str, str] = {}
        for k, f in spec.items():
            shape = (self.n, *f.shape)
            if f.kind == "text":
                self.texts[k] = f.text
            elif f.kind == "normal":
                self.tensors[k] = torch.randn(shape, generator=g)
            elif f.kind == "uniform":
                self.tensors[k] = torch.rand(shape, generator=g)
            elif f.kind in ("false", "true"):
                self.tensors[k] = torch.full(shape, f.kind == "true", dtype=torch.bool)
            elif f.kind == "index":
                self.tensors[k] = torch.randint(0, max(1, f.high), shape, generator=g).float()
            else:
                raise ValueError(f"SyntheticDataset: unknown value kind {f.kind!r} for {k!r}")

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, Any]:
        out: dict[str, Any] = {k: v[i] for k, v in self.tensors.items()}
        out.update(self.texts)
        return out


def _bare_loop(policy, dataset, steps: int, batch_size: int, lr: float, device) -> tuple[float, float]:
    """``(wall seconds, process CPU seconds)`` of ``steps`` bare steps."""
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=True, drop_last=True)
    opt = torch.optim.AdamW(policy.parameters(), lr=lr)
    policy.train()
    done = 0
    t0, c0 = time.perf_counter(), time.process_time()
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
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - t0, time.process_time() - c0


def _train_loop(policy, dataset, steps: int, batch_size: int, lr: float, device, seed: int
                ) -> tuple[float, float, float]:
    """``(wall seconds, process CPU seconds)`` of one train() run's step loop without its
    checkpoint writes, and the wall seconds of the whole call."""
    with tempfile.TemporaryDirectory() as tmp:
        tc = TrainConfig(steps=steps, batch_size=batch_size, lr=lr, warmup_steps=min(5, steps), log_every=10,
                         out_dir=tmp, progress=False, seed=seed, device=str(device), amp=False, eval_every=0)
        res = train(policy, dataset, tc, resume=False)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return res.loop_s - res.save_s - res.val_s, res.loop_cpu_s, res.wall_s


def _build(name: str, device) -> tuple[Any, float]:
    """The policy in its cpu preset and the seconds it took (a missing frozen encoder that
    the constructor loads is trained and cached first)."""
    t0 = time.perf_counter()
    cfg = policy_class(name).config_class.from_preset("cpu", device=str(device))
    if name == "rise" and getattr(cfg, "vision", None) == "semantic" and cfg.cameras:
        build_encoder("semantic", cfg.encoder_preset)  # the constructor only loads it
    torch.manual_seed(0)
    policy = make_policy(name, cfg)
    return policy, time.perf_counter() - t0


def bench_policy(name: str, sz: Mapping[str, Any], device) -> tuple[dict[str, Any], Any, SyntheticDataset]:
    """One policy's record (see the module docstring), the trained policy and its dataset."""
    steps, repeats, batch = int(sz["steps"]), int(sz["repeats"]), int(sz["batch"])
    policy, setup_s = _build(name, device)
    spec = sample_spec(policy)
    dataset = SyntheticDataset(spec, max(int(sz["samples"]), batch), seed=0)
    lr = 1e-4
    # warm-up of both paths (allocator, kernels, lazily loaded text encoders, prepare hooks)
    _train_loop(policy, dataset, 2, batch, lr, device, seed=0)
    _bare_loop(policy, dataset, 2, batch, lr, device)
    bare_s, bare_cpu, loop_s, loop_cpu, call_s = [], [], [], [], []
    for r in range(repeats):
        wall, cpu = _bare_loop(policy, dataset, steps, batch, lr, device)
        bare_s.append(wall)
        bare_cpu.append(cpu)
        wall, cpu, call = _train_loop(policy, dataset, steps, batch, lr, device, seed=r + 1)
        loop_s.append(wall)
        loop_cpu.append(cpu)
        call_s.append(call)
    wall_x = min(loop_s) / min(bare_s)
    cpu_x = min(loop_cpu) / min(bare_cpu)
    overhead = cpu_x if device.type == "cpu" else wall_x
    record = {
        "policy": name, "preset": "cpu", "params": policy.num_parameters(), "batch_size": batch,
        "steps_per_repeat": steps, "repeats": repeats, "setup_s": setup_s,
        "sample_shapes": {k: list(f.shape) if f.kind != "text" else "str" for k, f in spec.items()},
        "bare_steps_per_s": steps / min(bare_s), "train_steps_per_s": steps / min(loop_s),
        "overhead_x": overhead, "overhead_wall_x": wall_x, "overhead_cpu_x": cpu_x,
        "train_call_overhead_x": min(call_s) / min(bare_s),
        "meets_target": overhead <= TARGET_OVERHEAD_X,
        "bare_s": bare_s, "train_loop_s": loop_s, "bare_cpu_s": bare_cpu, "train_loop_cpu_s": loop_cpu,
        "train_call_s": call_s,
    }
    return record, policy, dataset


def _latency(policy, dataset: SyntheticDataset, repeats: int, device) -> dict[str, float]:
    policy.eval()
    obs = {k: (v.unsqueeze(0).to(device) if isinstance(v, torch.Tensor) else v)
           for k, v in dataset[0].items() if not k.startswith(keys.ACTION)}
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    def chunk() -> None:
        policy.predict_action_chunk(obs)
        sync()

    out = {}
    t = timeit(chunk, repeats=repeats, warmup=3)
    out["predict_chunk_ms_min"] = 1e3 * t["min_s"]
    out["predict_chunk_ms_mean"] = 1e3 * t["mean_s"]
    out["predict_chunk_ms_max"] = 1e3 * t["max_s"]
    policy.reset()

    def act() -> None:
        policy.select_action(obs)
        sync()

    t = timeit(act, repeats=2 * repeats, warmup=0)
    out["select_action_ms_min"] = 1e3 * t["min_s"]
    out["select_action_ms_mean"] = 1e3 * t["mean_s"]
    out["select_action_ms_max"] = 1e3 * t["max_s"]
    return out


@suite("train")
def bench_train(quick: bool, progress: bool = True) -> dict[str, Any]:
    """train() vs a bare PyTorch loop per policy (steps/s, overhead ratio) and BC inference latency."""
    device = resolve_device("auto")
    sz = {**SIZES, **(QUICK if quick else {})}
    names = tuple(sz["policies"])
    unknown = [n for n in names if n not in POLICIES]
    if unknown:
        raise ValueError(f"bench train: unknown policies {unknown} (have: {', '.join(POLICIES)})")
    records: dict[str, dict[str, Any]] = {}
    latency, latency_model = None, None
    threads = torch.get_num_threads()
    if device.type == "cpu":
        torch.set_num_threads(1)  # one intra-op thread: CPU time then measures the loop's own work
    try:
        for name in tqdm(names, desc="bench train", dynamic_ncols=True, disable=not progress):
            record, policy, dataset = bench_policy(name, sz, device)
            records[name] = record
            if latency is None and name == "bc":
                latency = _latency(policy, dataset, int(sz["latency_repeats"]), device)
                latency_model = f"bc (cpu preset, batch 1, {policy.config.image_size} px head camera)"
        bench_threads = torch.get_num_threads()
    finally:
        torch.set_num_threads(threads)
    worst = max(records.values(), key=lambda r: r["overhead_x"])
    out: dict[str, Any] = {
        "device": str(device), "threads": bench_threads, "batch_size": int(sz["batch"]),
        "steps_per_repeat": int(sz["steps"]), "repeats": int(sz["repeats"]), "validation": "off",
        "overhead_measure": ("process CPU seconds (1 thread; independent of other load)" if device.type == "cpu"
                             else "wall seconds (synchronized)"),
        "target_overhead_x": TARGET_OVERHEAD_X,
        "meets_target": all(r["meets_target"] for r in records.values()),
        "worst_policy": worst["policy"], "worst_overhead_x": worst["overhead_x"],
    }
    for name, r in records.items():
        out[f"{name}_overhead_x"] = r["overhead_x"]
        out[f"{name}_overhead_wall_x"] = r["overhead_wall_x"]
        out[f"{name}_train_steps_per_s"] = r["train_steps_per_s"]
    if latency is not None:
        out["latency_policy"] = latency_model
        out.update(latency)
    out["policies"] = records
    return out
