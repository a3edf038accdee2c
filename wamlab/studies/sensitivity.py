"""MIMO's alpha / k sensitivity study (Fig. 7) and the runs behind Tables I and III.

Every measurement is a **cell**: train one policy on scripted-expert demonstrations of a
task, then roll it out in closed loop. A cell is a plain dict (:func:`cell`)::

    {"task", "policy", "overrides", "episodes", "steps", "batch_size", "lr", "seed",
     "trials", "max_steps", "eval_seed"}

and :func:`run_cell` computes it:

1. **data**: ``wamlab.cache.cached_dataset(CollectConfig(task, episodes, seed=0))``
   (collected once, reused by every cell and by later runs); the last episode is held
   out of training;
2. **training**: :func:`train_policy` -- the policy's ``cpu`` preset plus ``overrides``,
   on ``WindowDataset`` windows of the other episodes, state and action normalised with
   the dataset's q01/q99 (as ``wamlab train``), through ``wamlab.train.train`` inside
   ``wamlab.cache.cached`` (a second run reuses the checkpoint; an interrupted one
   resumes);
3. **held-out L1**: the mean L1 of the predicted chunk (``z = 0`` for the CVAEs) against
   the demonstrated one on every window of the held-out episode (normalised action
   space) -- a dense, cheap companion of the success rate;
4. **closed loop**: ``wamlab.evaluate.evaluate`` for ``trials`` episodes with seeds
   ``eval_seed, eval_seed + 1, ...`` (disjoint from the demonstration seeds), each capped
   at ``max_steps`` control steps: success rate, task progress, per-subtask success and
   ``select_action`` latency.

The result is cached per cell with ``wamlab.cache.cached_json`` (the config above, plus
the source of the model, training, evaluation, sim and data code), so a sweep that is
interrupted resumes from its finished cells. :func:`run_cells` runs cells in parallel
``spawn`` processes (one torch thread each); datasets are collected first, in the
parent. The number of trials of every cell is part of its result and is shown
wherever a rate is.

:func:`sweep_cells` builds the Fig. 7 grid (MIMO with ``alpha`` x ``window``),
:func:`heatmap_grid` arranges its results, and :func:`heatmap_figures`
(:mod:`wamlab.studies.plots.sensitivity`) draws it (matplotlib PNG + interactive plotly).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wamlab import keys
from wamlab.cache import STATS, cached, cached_dataset, cached_json, manifest, policy_module
from wamlab.data.collect import CollectConfig
from wamlab.data.normalize import Normalizer
from wamlab.data.reader import WamDataset
from wamlab.data.windows import WindowDataset, collate
from wamlab.evaluate import evaluate, load_for_eval
from wamlab.parallel import run_jobs
from wamlab.policy import make_config, make_policy
from wamlab.seeds import HELD_OUT_SEED
from wamlab.train import TrainConfig, train

__all__ = [
    "ALPHAS",
    "EVAL_SEED",
    "PAPER_FIG7",
    "cell",
    "cell_label",
    "collect_datasets",
    "heatmap_grid",
    "heldout_l1",
    "run_cell",
    "run_cells",
    "sweep_cells",
    "train_policy",
]

ALPHAS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)  # Fig. 7's alpha axis
EVAL_SEED = HELD_OUT_SEED  # evaluation seeds start here; demonstrations use 0 .. episodes - 1
# what the paper's text states about Fig. 7 (the grid itself is only in the image)
PAPER_FIG7 = {"best_success_rate": 0.64, "best_alpha": 0.4, "best_k": 6, "trials_per_cell": 50,
              "task": "BoxStowing"}


def cell_code(policy: str) -> tuple[str, ...]:
    """Cache roots of a cell's policy and result: this study (it defines the builds) and the
    module of ``policy``, which the builds reach by name through the policy registry."""
    return (__name__, policy_module(policy))


def cell(task: str, policy: str, overrides: Mapping[str, Any] | None = None, *, episodes: int, steps: int,
         trials: int, max_steps: int | None = None, batch_size: int = 16, lr: float = 5e-4, seed: int = 0,
         eval_seed: int = EVAL_SEED) -> dict[str, Any]:
    """One cell's config (validated: at least 2 episodes, one of them held out)."""
    if episodes < 2:
        raise ValueError(f"cell: episodes must be >= 2 (the last one is held out), got {episodes}")
    if trials < 0 or steps < 1:
        raise ValueError(f"cell: trials must be >= 0 (0: no rollouts) and steps >= 1, got trials={trials}, "
                         f"steps={steps}")
    if eval_seed < episodes:
        raise ValueError(f"cell: eval_seed {eval_seed} overlaps the demonstration seeds 0..{episodes - 1}")
    return {"task": task, "policy": policy, "overrides": dict(sorted((overrides or {}).items())),
            "episodes": int(episodes), "steps": int(steps), "batch_size": int(batch_size), "lr": float(lr),
            "seed": int(seed), "trials": int(trials), "max_steps": max_steps, "eval_seed": int(eval_seed)}


def cell_label(c: Mapping[str, Any]) -> str:
    ov = ",".join(f"{k}={v}" for k, v in c["overrides"].items())
    return f"{c['task']}/{c['policy']}" + (f"[{ov}]" if ov else "")


def sweep_cells(alphas: Sequence[float] = ALPHAS, ks: Sequence[int] = (4, 6, 8), *, task: str = "BoxStowing",
                **kw: Any) -> list[dict[str, Any]]:
    """The Fig. 7 grid: MIMO (cpu preset) with every ``alpha`` x ``window = k``."""
    return [cell(task, "mimo", {"alpha": float(a), "window": int(k)}, **kw) for a in alphas for k in ks]


# ----------------------------------------------------------------------------------
# data and training


def _collect_config(task: str, episodes: int):
    return CollectConfig(task=task, episodes=int(episodes), seed=0)


def collect_datasets(cells: Iterable[Mapping[str, Any]], *, workers: int = 2) -> dict[tuple[str, int], Path]:
    """Collect (or find in the cache) every dataset the cells need; ``{(task, episodes): path}``."""
    out = {}
    for task, episodes in sorted({(c["task"], c["episodes"]) for c in cells}):
        out[task, episodes] = cached_dataset(_collect_config(task, episodes), workers=workers, progress=False)
    return out


def _train_config(c: Mapping[str, Any]) -> dict[str, Any]:
    keys_ = ("task", "policy", "overrides", "episodes", "steps", "batch_size", "lr", "seed")
    return {k: c[k] for k in keys_}


def _build_policy(name: str, overrides: Mapping[str, Any], ds) -> Any:
    feats = ds.features
    inferred = {"action_dim": int(np.prod(feats[keys.ACTION].shape)),
                "state_dim": int(np.prod(feats[keys.OBS_STATE].shape)), "device": "cpu"}
    cfg = make_config(name, "cpu", **{**inferred, **dict(overrides)})
    return make_policy(name, cfg)


def train_policy(c: Mapping[str, Any], data: str | os.PathLike | None = None) -> Path:
    """The trained checkpoint folder of cell ``c`` (built once, cached, resumable)."""
    tc = _train_config(c)
    data = Path(data) if data is not None else cached_dataset(_collect_config(c["task"], c["episodes"]),
                                                              progress=False)

    def build(work: Path) -> dict[str, Any]:
        torch.manual_seed(c["seed"])
        ds = WamDataset(data)
        policy = _build_policy(c["policy"], c["overrides"], ds)
        obs_keys = [k for k in policy.input_keys() if k != keys.TASK]
        windows = WindowDataset(ds, horizon=policy.config.chunk_size, keys=obs_keys,
                                episodes=range(ds.num_episodes - 1))
        norm = Normalizer(ds.stats, {keys.OBS_STATE: "quantile", keys.ACTION: "quantile"})
        cfg = TrainConfig(steps=c["steps"], batch_size=c["batch_size"], lr=c["lr"],
                          warmup_steps=min(50, c["steps"] // 10), seed=c["seed"], out_dir=os.fspath(work),
                          progress=False, device="cpu", log_every=max(1, c["steps"] // 10))
        t0 = time.perf_counter()
        res = train(policy, windows, cfg, normalizer=norm, collate_fn=collate)
        return {"train_wall_s": time.perf_counter() - t0, "final_metrics": res.metrics,
                "num_parameters": policy.num_parameters(), "windows": len(windows)}

    return cached(f"mimo/policies/{c['policy']}", tc, build, code=cell_code(c["policy"]))


def heldout_l1(checkpoint: str | os.PathLike, data: str | os.PathLike, *, max_windows: int = 128) -> float:
    """Mean L1 (normalised actions, unpadded steps) of the predicted chunk on the held-out
    (last) episode's windows, evenly subsampled to at most ``max_windows``."""
    policy, norm, _ = load_for_eval(checkpoint, device="cpu")
    ds = WamDataset(data)
    obs_keys = [k for k in policy.input_keys() if k != keys.TASK]
    win = WindowDataset(ds, horizon=policy.config.chunk_size, keys=obs_keys, episodes=[ds.num_episodes - 1])
    idx = np.unique(np.linspace(0, len(win) - 1, min(max_windows, len(win))).round().astype(int))
    total, count = 0.0, 0.0
    torch.manual_seed(0)
    for start in range(0, len(idx), 32):
        batch = norm.normalize(collate([win[int(i)] for i in idx[start:start + 32]]))
        with torch.inference_mode():
            pred = policy.predict_action_chunk(batch)
        valid = (~batch[keys.pad_key(keys.ACTION)].bool()).unsqueeze(-1).float()
        err = (pred.float() - batch[keys.ACTION].float()).abs() * valid
        total += float(err.sum())
        count += float(valid.sum()) * pred.shape[-1]
    return total / max(count, 1.0)


# ----------------------------------------------------------------------------------
# one cell, many cells


def _compute_cell(c: Mapping[str, Any]) -> dict[str, Any]:
    data = cached_dataset(_collect_config(c["task"], c["episodes"]), progress=False)
    ckpt = train_policy(c, data)
    info = manifest(ckpt).get("result") or {}
    l1 = heldout_l1(ckpt, data)
    if c["trials"] == 0:  # offline only (e.g. the encoder ablation)
        return {"cell": dict(c), "label": cell_label(c), "trials": 0, "success_rate": None, "task_progress": None,
                "subtask_success": [], "heldout_l1": l1, "num_parameters": info.get("num_parameters"),
                "train_wall_s": info.get("train_wall_s"), "final_train_metrics": info.get("final_metrics")}
    res = evaluate(os.fspath(ckpt), c["task"], episodes=c["trials"], seed=c["eval_seed"], max_steps=c["max_steps"],
                   workers=1, progress=False, device="cpu")
    lat = res.latency_ms
    return {"cell": dict(c), "label": cell_label(c), "trials": res.n, "success_rate": res.success_rate,
            "task_progress": res.task_progress, "subtask_success": res.subtask_success,
            "subtask_kinds": list(res.subtask_kinds), "mean_steps": res.mean_steps,
            "latency_min_ms": lat.get("min"), "latency_avg_ms": lat.get("avg"), "latency_max_ms": lat.get("max"),
            "latency_calls": lat.get("calls"), "heldout_l1": l1, "num_parameters": res.num_parameters,
            "train_wall_s": info.get("train_wall_s"), "final_train_metrics": info.get("final_metrics"),
            "eval_wall_s": res.wall_s,
            "episodes": [{"seed": e.seed, "success": e.success, "progress": e.progress, "steps": e.steps,
                          "subtasks_done": e.subtasks_done, "error": e.error} for e in res.episodes]}


def _dry_cell(c: Mapping[str, Any]) -> dict[str, Any]:
    """A deterministic stand-in result (tests of the sweep machinery: no training, no sim)."""
    a = float(c["overrides"].get("alpha", 0.5))
    k = int(c["overrides"].get("window", 6))
    sr = max(0.0, 1.0 - abs(a - 0.4) - 0.1 * abs(k - 6))
    return {"cell": dict(c), "label": cell_label(c), "trials": c["trials"], "success_rate": sr,
            "task_progress": sr, "subtask_success": [sr], "subtask_kinds": ["pick"], "heldout_l1": 1.0 - sr,
            "latency_min_ms": 1.0, "latency_avg_ms": 2.0, "latency_max_ms": 3.0, "num_parameters": 1, "pid": os.getpid()}


def run_cell(c: Mapping[str, Any], *, dry: bool = False) -> dict[str, Any]:
    """The (cached) result of one cell; ``dry`` uses :func:`_dry_cell` (its own cache kind)."""
    compute = (lambda: _dry_cell(c)) if dry else (lambda: _compute_cell(c))
    kind = "mimo/cells_dry" if dry else "mimo/cells"
    return cached_json(kind, dict(c), compute, code=[__name__] if dry else cell_code(c["policy"]))


def _cell_job(c: Mapping[str, Any], dry: bool) -> dict[str, Any]:
    return run_cell(c, dry=dry)


def run_cells(cells: Sequence[Mapping[str, Any]], *, workers: int = 2, dry: bool = False,
              log: Callable[[str], None] | None = print) -> list[dict[str, Any]]:
    """Results of ``cells`` in order, computed in ``workers`` spawn processes (1: in this one).

    Finished cells come from the cache; the others are computed (datasets first, here).
    Cache hits and misses of the workers are added to this process's ``wamlab.cache.STATS``.
    """
    if not dry:
        collect_datasets(cells, workers=workers)
    t0 = time.perf_counter()
    results: list[dict[str, Any] | None] = [None] * len(cells)

    built = [len(STATS.misses)]  # run_jobs counts a job's cache events here before calling done

    def done(i: int, res: dict[str, Any]) -> None:
        results[i] = res
        cached_cell = len(STATS.misses) == built[0]
        built[0] = len(STATS.misses)
        if log is not None:
            sr = res.get("success_rate")
            sr_txt = "-" if sr is None else f"{sr:.2f}"
            log(f"[{time.perf_counter() - t0:6.0f} s] {res['label']}: SR {sr_txt} over {res['trials']} trial(s), "
                f"held-out L1 {res.get('heldout_l1', float('nan')):.3f}" + (" (cached)" if cached_cell else ""))

    run_jobs([(_cell_job, (dict(c), dry)) for c in cells], workers=workers, done=done)
    return results  # type: ignore[return-value]


# ----------------------------------------------------------------------------------
# the heatmap


def heatmap_grid(results: Sequence[Mapping[str, Any]], metric: str = "success_rate"
                 ) -> tuple[list[float], list[int], np.ndarray, np.ndarray]:
    """``(alphas, ks, values [n_alpha, n_k], trials [n_alpha, n_k])`` from sweep results
    (NaN where a cell is missing)."""
    alphas = sorted({float(r["cell"]["overrides"]["alpha"]) for r in results})
    ks = sorted({int(r["cell"]["overrides"]["window"]) for r in results})
    vals = np.full((len(alphas), len(ks)), np.nan)
    trials = np.zeros((len(alphas), len(ks)), dtype=int)
    for r in results:
        i = alphas.index(float(r["cell"]["overrides"]["alpha"]))
        j = ks.index(int(r["cell"]["overrides"]["window"]))
        vals[i, j] = r[metric]
        trials[i, j] = r["trials"]
    return alphas, ks, vals, trials


def __getattr__(name: str) -> Any:
    """``heatmap_figures`` lives in :mod:`wamlab.studies.plots.sensitivity`."""
    if name == "heatmap_figures":
        # lazy: display code, and a cycle (wamlab.studies.plots.sensitivity imports this module)
        from wamlab.studies.plots import sensitivity as plots

        return plots.heatmap_figures
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
