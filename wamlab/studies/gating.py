"""RISE study: gating traces, transition detection and success by horizon (Fig. 5, 7, Table I).

What :func:`run_study` does (``notebooks/05_gating_transitions.ipynb`` calls it):

1. **Segmented data only** (RISE Sec. V-C): the scripted expert's successful
   ``MovePickMovePlace`` episodes recorded *per subtask* (``CollectConfig(segmented=True)``:
   walk to the table / pick / carry to the goal / put in the goal, each from the state the
   expert reaches there, with the subtask's own instruction), through
   :func:`wamlab.cache.cached_dataset`. :func:`assert_segmented` checks it before any
   training: the collection was made in segmented mode, every episode covers exactly one
   subtask and carries that subtask's instruction, never a long-horizon one.
2. **Four methods** (Sec. V-D, :data:`METHODS`), each trained through
   :func:`wamlab.cache.cached` (a rerun reuses the checkpoints; an interrupted training
   resumes): GR00T (one DiT expert, same backbone), RISE w/o warm-up, RISE energy-guided
   only, full RISE. Checkpoints every ``train_steps / curve_points`` steps give Fig. 5.
3. **Long-horizon rollouts** (:func:`wamlab.models.rise.transitions.run_subtask_sequence`)
   on the 2-, 3- and 4-subtask tasks (``MovePick``, ``PickMovePlace``,
   ``MovePickMovePlace``), the policy seeing one subtask instruction at a time. GR00T and
   RISE w/o warm-up advance when the simulator's subtask check first holds (the paper's
   human operator); the energy-only variant and RISE advance on their own gate
   (Eq. 23-24). Each rollout is a :func:`wamlab.cache.cached_json` cell, so an
   interrupted sweep resumes per episode. Evaluation seeds (``eval_seed`` + i) are
   disjoint from the data seeds.
4. **Numbers**: success by horizon per method beside the paper's Table I
   (:func:`success_table`), success vs training steps (:func:`training_curve`),
   transition-detection precision / recall against the true subtask boundaries
   (:func:`detection_scores`; closed loop for the gating methods, and the detector run
   offline on the oracle-driven RISE w/o warm-up gate), the gate per training segment
   (:func:`specialization`), and one RISE rollout with its gate trace, boundaries,
   detections and head-camera frames (Fig. 7, :func:`gate_trace`: of RISE's 4-subtask
   table rollouts, the one that completed most subtasks, first seed on ties) plus a
   Rerun recording of it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from wamlab import keys
from wamlab.cache import POLICY_CODE

__all__ = [
    "HORIZONS",
    "METHODS",
    "PAPER_TABLE_I",
    "PAPER_TABLE_I_AVERAGE",
    "PAPER_TABLE_II_AVERAGE",
    "GatingConfig",
    "assert_segmented",
    "dataset",
    "detection_scores",
    "gate_trace",
    "paper_by_horizon",
    "run_study",
    "specialization",
    "success_table",
    "summarize_cells",
    "train_method",
    "training_curve",
]

STUDY_VERSION = 1  # bump when the training / rollout logic below changes (cache keys)
LONG_TASK = "MovePickMovePlace"

# name -> (RISEConfig overrides, transitions)
METHODS: dict[str, tuple[dict[str, Any], str]] = {
    "GR00T": ({"n_experts": 1, "training_mode": "no_warmup"}, "oracle"),
    "RISE w/o warm-up": ({"training_mode": "no_warmup"}, "oracle"),
    "RISE (energy-guided only)": ({"training_mode": "energy_only"}, "gating"),
    "RISE": ({"training_mode": "rise"}, "gating"),
}
SLUGS = {"GR00T": "groot", "RISE w/o warm-up": "rise_no_warmup", "RISE (energy-guided only)": "rise_energy_only",
         "RISE": "rise"}
HORIZONS: dict[str, str] = {"2-subtask": "MovePick", "3-subtask": "PickMovePlace", "4-subtask": LONG_TASK}

# RISE Table I (simulation success %, best checkpoint of the sweep), the paper's numbers.
PAPER_TABLE_I: list[dict[str, Any]] = [
    {"task": "2-subtask (apple)", "GR00T": 90, "RISE w/o warm-up": 100, "RISE": 100},
    {"task": "2-subtask (bottle)", "GR00T": 40, "RISE w/o warm-up": 80, "RISE": 80},
    {"task": "2-subtask (cup)", "GR00T": 100, "RISE w/o warm-up": 90, "RISE": 100},
    {"task": "3-subtask (apple / sink)", "GR00T": 80, "RISE w/o warm-up": 100, "RISE": 100},
    {"task": "3-subtask (bottle / sink)", "GR00T": 60, "RISE w/o warm-up": 70, "RISE": 80},
    {"task": "3-subtask (cup / sink)", "GR00T": 80, "RISE w/o warm-up": 90, "RISE": 100},
    {"task": "3-subtask (apple / trash bin)", "GR00T": 80, "RISE w/o warm-up": 70, "RISE": 90},
    {"task": "4-subtask (apple / sink)", "GR00T": 90, "RISE w/o warm-up": 100, "RISE": 80},
    {"task": "4-subtask (bottle / sink)", "GR00T": 30, "RISE w/o warm-up": 60, "RISE": 60},
    {"task": "4-subtask (cup / sink)", "GR00T": 90, "RISE w/o warm-up": 80, "RISE": 80},
    {"task": "4-subtask (apple / trash bin)", "GR00T": 70, "RISE w/o warm-up": 90, "RISE": 90},
]
PAPER_TABLE_I_AVERAGE = {"GR00T": 73.6, "RISE w/o warm-up": 84.5, "RISE": 87.3}
# RISE Table II (real world) averages: the only table with the energy-guided-only variant.
PAPER_TABLE_II_AVERAGE = {"GR00T": 30.0, "RISE w/o warm-up": 6.7, "RISE (energy-guided only)": 26.7, "RISE": 50.0}


def paper_by_horizon() -> dict[str, dict[str, float]]:
    """The paper's Table I averaged per horizon: ``{horizon: {method: SR %}}``."""
    out: dict[str, dict[str, float]] = {}
    for h in HORIZONS:
        rows = [r for r in PAPER_TABLE_I if r["task"].startswith(h)]
        out[h] = {m: sum(r[m] for r in rows) / len(rows) for m in ("GR00T", "RISE w/o warm-up", "RISE")}
    return out


@dataclasses.dataclass(frozen=True)
class GatingConfig:
    """Settings of the study (``quick()``: the CI-sized version that runs every code path).

    Attributes:
        episodes_per_subtask: segmented demonstrations per subtask (x4 subtasks).
        data_seed: first collection seed; ``eval_seed``: first evaluation seed.
        preset: RISEConfig preset; ``policy_overrides``: extra (field, value) pairs.
        train_steps, batch_size, lr, lr_warmup: training; ``warmup_steps``: RISE's
            energy-guided warm-up (Eq. 21) in optimizer steps.
        curve_points: checkpoints for Fig. 5 (evenly spaced, the last = ``train_steps``).
        curve_task: the horizon Fig. 5 is measured on.
        trials: rollouts per (method, horizon) cell.
        max_steps: per-task step limits of the rollouts.
        tolerance: steps within which a detection matches a true boundary.
        workers: processes for training (one method each) and rollouts.
        seed: training seed.
    """

    episodes_per_subtask: int = 10
    data_seed: int = 0
    preset: str = "cpu"
    policy_overrides: tuple[tuple[str, Any], ...] = ()
    train_steps: int = 900
    batch_size: int = 32
    lr: float = 3e-4
    lr_warmup: int = 50
    warmup_steps: int = 300
    curve_points: int = 3
    curve_task: str = "MovePick"
    trials: int = 4
    eval_seed: int = 10_000
    max_steps: tuple[tuple[str, int], ...] = (("MovePick", 110), ("PickMovePlace", 200), (LONG_TASK, 270))
    tolerance: int = 20
    workers: int = 2
    seed: int = 0

    @classmethod
    def quick(cls, seed: int = 0) -> GatingConfig:
        """Tiny: one demonstration per subtask, a few steps, one short rollout per cell."""
        return cls(episodes_per_subtask=1, train_steps=6, batch_size=4, lr_warmup=0, warmup_steps=3,
                   curve_points=2, trials=1, max_steps=(("MovePick", 10), ("PickMovePlace", 10), (LONG_TASK, 12)),
                   workers=1, seed=seed)

    def steps_for(self, task: str) -> int:
        return dict(self.max_steps)[task]

    def checkpoint_steps(self) -> list[int]:
        every = max(1, self.train_steps // self.curve_points)
        steps = [every * i for i in range(1, self.curve_points)] + [self.train_steps]
        return sorted(set(s for s in steps if 0 < s <= self.train_steps))

    def collect_config(self):
        from wamlab.data.collect import CollectConfig

        return CollectConfig(task=LONG_TASK, episodes=4 * self.episodes_per_subtask, segmented=True,
                             only_success=True, seed=self.data_seed)


# ----------------------------------------------------------------------------------
# data


def dataset(cfg: GatingConfig, progress: bool = False) -> Path:
    """The segmented dataset's root (collected once, cached), checked by :func:`assert_segmented`."""
    from wamlab.cache import cached_dataset

    root = cached_dataset(cfg.collect_config(), workers=cfg.workers, progress=progress)
    assert_segmented(root)
    return root


def assert_segmented(root: str | os.PathLike) -> dict[str, Any]:
    """Raise AssertionError unless ``root`` holds segmented demonstrations only.

    Checks: ``meta/collection.json`` says ``segmented`` (or names a segment task); every
    episode has a single ``subtask_index`` and one instruction, that subtask's own (its
    ``subtask`` label), which is no long-horizon instruction of a RISE task. Returns
    ``{"episodes", "per_subtask": {index: count}, "instructions": [...]}``.
    """
    from wamlab.data.collect import read_collection
    from wamlab.data.reader import WamDataset
    from wamlab.sim.tasks import get_task

    root = Path(root)
    meta = read_collection(root)
    settings = meta["settings"]
    spec = get_task(settings["task"])
    if not (settings.get("segmented") or spec.segment_of is not None):
        raise AssertionError(f"{root}: not a segmented collection (settings: task {settings['task']!r}, "
                             f"segmented={settings.get('segmented')}); RISE trains on segmented data only")
    long_texts = set()
    for name in HORIZONS.values():
        t = get_task(name)
        for obj in ("apple", "bottle", "cup", "can"):
            for goal in ("sink", "trash"):
                long_texts.add(t.instantiate({"object": obj, "goal": goal})[1])
    ds = WamDataset(root)
    per: dict[int, int] = {}
    texts = set()
    for e in range(ds.num_episodes):
        d = ds.episode(e, [keys.SUBTASK_INDEX, keys.SUBTASK, keys.TASK])
        idx = set(int(i) for i in np.asarray(d[keys.SUBTASK_INDEX]).reshape(-1))
        if len(idx) != 1:
            raise AssertionError(f"{root}: episode {e} spans subtasks {sorted(idx)}: a long-horizon demonstration")
        tasks = set(str(t) for t in d[keys.TASK])
        labels = set(str(t) for t in d[keys.SUBTASK])
        if len(tasks) != 1 or tasks != labels:
            raise AssertionError(f"{root}: episode {e} has instructions {sorted(tasks)} but subtask labels "
                                 f"{sorted(labels)}")
        if tasks & long_texts:
            raise AssertionError(f"{root}: episode {e} carries a long-horizon instruction {sorted(tasks)}")
        k = idx.pop()
        per[k] = per.get(k, 0) + 1
        texts |= tasks
    return {"episodes": ds.num_episodes, "per_subtask": dict(sorted(per.items())), "instructions": sorted(texts)}


def training_data(root: str | os.PathLike, config):
    """``(WindowDataset, Normalizer)`` for a policy config: current frame, ``chunk_size`` actions;
    quantile normalization of state and action (stats saved with the checkpoint)."""
    from wamlab.data.normalize import Normalizer
    from wamlab.data.reader import WamDataset
    from wamlab.data.windows import WindowDataset

    ds = WamDataset(root)
    win = WindowDataset(ds, horizon=config.chunk_size,
                        keys=[keys.OBS_STATE] + [keys.image_key(c) for c in config.cameras])
    norm = Normalizer(ds.stats, {keys.ACTION: "quantile", keys.OBS_STATE: "quantile"})
    return win, norm


# ----------------------------------------------------------------------------------
# training


def policy_config(cfg: GatingConfig, method: str):
    from wamlab.models.rise.config import RISEConfig

    overrides, _ = METHODS[method]
    values = {"warmup_steps": cfg.warmup_steps, "device": "cpu", **dict(cfg.policy_overrides), **overrides}
    return RISEConfig.from_preset(cfg.preset, **values)


def _train_config(cfg: GatingConfig):
    from wamlab.train import TrainConfig

    return TrainConfig(steps=cfg.train_steps, batch_size=cfg.batch_size, lr=cfg.lr,
                       warmup_steps=min(cfg.lr_warmup, cfg.train_steps - 1), schedule="cosine",
                       min_lr_ratio=0.1, seed=cfg.seed, log_every=max(1, min(25, cfg.train_steps)),
                       save_every=max(1, cfg.train_steps // cfg.curve_points), progress=False, device="cpu")


# modules whose source keys the cached checkpoints / rollouts (docs-only modules left out)
TRAIN_CODE = (*POLICY_CODE, "wamlab.models.rise.model", "wamlab.models.rise.losses", "wamlab.models.rise.config",
              "wamlab.models.baselines.flow_dit", "wamlab.sim")
ROLLOUT_CODE = TRAIN_CODE + ("wamlab.models.rise.transitions", "wamlab.evaluate")


def _train_identity(cfg: GatingConfig, method: str) -> dict[str, Any]:
    from wamlab.encoders.registry import effective_preset

    pcfg = policy_config(cfg, method)
    ident = {"study": STUDY_VERSION, "data": cfg.collect_config().identity(),
             "episodes": 4 * cfg.episodes_per_subtask, "policy": pcfg.to_dict(),
             "train": _train_config(cfg).to_dict(), "normalizer": "quantile(action, state)"}
    if pcfg.vision == "semantic" and effective_preset(pcfg.encoder_preset) != pcfg.encoder_preset:
        ident["frozen_encoder"] = effective_preset(pcfg.encoder_preset)  # e.g. quick runs' test encoder
    return ident


def train_method(cfg: GatingConfig, method: str, root: str | os.PathLike | None = None) -> Path:
    """The trained run folder of ``method`` (cached; ``checkpoints/step_*`` inside)."""
    import torch

    from wamlab.cache import cached
    from wamlab.encoders.registry import get_encoder
    from wamlab.policy import make_policy
    from wamlab.train import train

    if method not in METHODS:
        raise ValueError(f"unknown method {method!r} (have: {list(METHODS)})")

    def build(work: Path) -> dict[str, Any]:
        torch.set_num_threads(1)
        data_root = Path(root) if root is not None else dataset(cfg)
        assert_segmented(data_root)  # RISE learns from segmented demonstrations only
        pcfg = policy_config(cfg, method)
        win, norm = training_data(data_root, pcfg)
        get_encoder("semantic", pcfg.encoder_preset)  # the frozen encoder RISE loads (cached)
        policy = make_policy("rise", pcfg)
        res = train(policy, win, dataclasses.replace(_train_config(cfg), out_dir=str(work)), normalizer=norm)
        return {"steps": res.step, "loop_s": res.loop_s, "metrics": res.metrics}

    return cached(f"studies/gating/train/{SLUGS[method]}", _train_identity(cfg, method), build, code=TRAIN_CODE)


def _train_job(cfg: GatingConfig, method: str, root: str) -> str:
    return str(train_method(cfg, method, root))


def _pool(workers: int):
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_worker_init)


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)


def train_all(cfg: GatingConfig, root: str | os.PathLike) -> dict[str, Path]:
    """Every method trained (in ``cfg.workers`` processes when > 1)."""
    if cfg.workers <= 1:
        return {m: train_method(cfg, m, root) for m in METHODS}
    with _pool(cfg.workers) as pool:
        futures = {m: pool.submit(_train_job, cfg, m, str(root)) for m in METHODS}
        return {m: Path(f.result()) for m, f in futures.items()}


def training_history(run: str | os.PathLike) -> list[dict[str, Any]]:
    """The run's logged metric rows (``metrics.jsonl``)."""
    path = Path(run) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


# ----------------------------------------------------------------------------------
# rollouts

_LOADED: dict[tuple[str, int], Any] = {}


def _load(run: str, step: int):
    from wamlab.data.normalize import Normalizer
    from wamlab.train import load_policy

    key = (run, step)
    if key not in _LOADED:
        policy, norm = load_policy(Path(run) / "checkpoints" / f"step_{step:08d}", use_ema=False, device="cpu")
        policy.eval()
        _LOADED.clear()
        _LOADED[key] = (policy, Normalizer.from_state_dict(norm))
    return _LOADED[key]


def rollout(cfg: GatingConfig, method: str, task: str, seed: int, step: int | None = None,
            run: str | os.PathLike | None = None) -> dict[str, Any]:
    """One long-horizon rollout of ``method`` at checkpoint ``step`` (default: the last), cached."""
    from wamlab.cache import cached_json
    from wamlab.models.rise.transitions import run_subtask_sequence

    step = cfg.train_steps if step is None else int(step)
    _, transitions = METHODS[method]
    path = str(run) if run is not None else str(train_method(cfg, method))
    # keyed by the checkpoint's artifact key too: retrained weights (new code) give new rollouts
    ident = {"train": _train_identity(cfg, method), "checkpoint": Path(path).name, "step": step, "task": task,
             "seed": int(seed), "transitions": transitions, "max_steps": cfg.steps_for(task)}

    def compute() -> dict[str, Any]:
        import torch

        torch.set_num_threads(1)
        policy, norm = _load(path, step)
        trace = run_subtask_sequence(policy, task, seed=int(seed), transitions=transitions, normalizer=norm,
                                     max_steps=cfg.steps_for(task))
        fed = {trace.instructions[i] for i in trace.instruction_index}
        if trace.long_instruction in fed:
            raise AssertionError(f"{task}: the long-horizon instruction reached the policy")
        return {"method": method, "step": step, **trace.to_dict()}

    return cached_json(f"studies/gating/rollout/{SLUGS[method]}", ident, compute, code=ROLLOUT_CODE)


def _rollout_job(cfg: GatingConfig, method: str, task: str, seed: int, step: int, run: str) -> dict[str, Any]:
    return rollout(cfg, method, task, seed, step, run)


def run_rollouts(cfg: GatingConfig, jobs: Sequence[tuple[str, str, int, int]], runs: Mapping[str, Path]
                 ) -> list[dict[str, Any]]:
    """``jobs`` of (method, task, seed, step) -> rollout dicts in job order."""
    if cfg.workers <= 1:
        return [rollout(cfg, m, t, s, st, runs[m]) for m, t, s, st in jobs]
    with _pool(cfg.workers) as pool:
        futures = [pool.submit(_rollout_job, cfg, m, t, s, st, str(runs[m])) for m, t, s, st in jobs]
        return [f.result() for f in futures]


def eval_seeds(cfg: GatingConfig) -> list[int]:
    return [cfg.eval_seed + i for i in range(cfg.trials)]


def table_jobs(cfg: GatingConfig) -> list[tuple[str, str, int, int]]:
    return [(m, t, s, cfg.train_steps) for m in METHODS for t in HORIZONS.values() for s in eval_seeds(cfg)]


def curve_jobs(cfg: GatingConfig) -> list[tuple[str, str, int, int]]:
    return [(m, cfg.curve_task, s, st) for m in ("GR00T", "RISE") for st in cfg.checkpoint_steps()
            for s in eval_seeds(cfg)]


# ----------------------------------------------------------------------------------
# numbers


def summarize_cells(traces: Sequence[Mapping[str, Any]], by: Sequence[str]) -> list[dict[str, Any]]:
    """Group rollouts by the keys ``by`` -> rows with ``trials``, ``successes``, ``SR`` (%),
    ``TP`` (mean task progress, %), in first-seen order."""
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for t in traces:
        groups.setdefault(tuple(t[k] for k in by), []).append(t)
    rows = []
    for key, ts in groups.items():
        n = len(ts)
        wins = sum(bool(t["success"]) for t in ts)
        rows.append({**dict(zip(by, key)), "trials": n, "successes": wins, "SR": 100.0 * wins / n,
                     "TP": 100.0 * sum(float(t["progress"]) for t in ts) / n})
    return rows


def success_table(traces: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Table I analogue: one row per horizon, SR (%) per method, the paper's per-horizon
    average beside it (``paper <method>``), and an ``Average`` row."""
    cells = {(r["method"], r["task"]): r for r in summarize_cells(traces, ("method", "task"))}
    paper = paper_by_horizon()
    rows = []
    for h, task in HORIZONS.items():
        row: dict[str, Any] = {"horizon": h, "task": task}
        for m in METHODS:
            c = cells.get((m, task))
            row[m] = None if c is None else c["SR"]
            row[f"{m} TP"] = None if c is None else c["TP"]
            row[f"{m} trials"] = None if c is None else c["trials"]
        for m, v in paper[h].items():
            row[f"paper {m}"] = v
        rows.append(row)
    avg: dict[str, Any] = {"horizon": "Average", "task": ""}
    for m in METHODS:
        vals = [r[m] for r in rows if r[m] is not None]
        avg[m] = sum(vals) / len(vals) if vals else None
        tps = [r[f"{m} TP"] for r in rows if r[f"{m} TP"] is not None]
        avg[f"{m} TP"] = sum(tps) / len(tps) if tps else None
        avg[f"{m} trials"] = sum(r[f"{m} trials"] or 0 for r in rows)
    for m, v in PAPER_TABLE_I_AVERAGE.items():
        avg[f"paper {m}"] = v
    rows.append(avg)
    return rows


def training_curve(traces: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Fig. 5 analogue: SR / TP (%) per (method, checkpoint step)."""
    return sorted(summarize_cells(traces, ("method", "step", "task")), key=lambda r: (r["method"], r["step"]))


def detection_scores(traces: Sequence[Mapping[str, Any]], tolerance: int, delta: float, window: int
                     ) -> list[dict[str, Any]]:
    """Transition-detection precision / recall against the true subtask boundaries.

    ``closed loop``: the rollouts whose instruction the gate advanced (their advances vs
    the steps at which the world's subtasks were completed). ``offline``: Eq. 23-24 run on
    the recorded gate of oracle-driven two-expert rollouts (the world's boundaries are the
    reference; that policy's instruction was advanced by the oracle). Pooled over
    rollouts: ``precision = TP / detections``, ``recall = TP / boundaries``.
    """
    from wamlab.models.rise.transitions import match_transitions, transition_events

    pools: dict[tuple[str, str], dict[str, Any]] = {}
    for t in traces:
        gate = np.asarray(t["gate"], np.float64)
        if gate.ndim != 2 or gate.shape[1] != 2:
            continue  # single expert: no gate
        if t["transitions"] == "gating":
            kind, det = "closed loop", t["detections"]
        else:
            kind, det = "offline", transition_events(1.0 - gate[:, 0], delta, window)
        p = pools.setdefault((t["method"], kind), {"tp": 0, "fp": 0, "fn": 0, "lags": [], "rollouts": 0})
        m = match_transitions(det, t["boundaries"], tolerance)
        for k in ("tp", "fp", "fn"):
            p[k] += m[k]
        p["lags"] += m["lags"]
        p["rollouts"] += 1
    rows = []
    for (method, kind), p in pools.items():
        det, bnd = p["tp"] + p["fp"], p["tp"] + p["fn"]
        rows.append({"method": method, "mode": kind, "rollouts": p["rollouts"], "boundaries": bnd,
                     "detections": det, "matched": p["tp"],
                     "precision": p["tp"] / det if det else None, "recall": p["tp"] / bnd if bnd else None,
                     "mean_lag_steps": float(np.mean(p["lags"])) if p["lags"] else None})
    return rows


def specialization(cfg: GatingConfig, run: str | os.PathLike, root: str | os.PathLike,
                   per_segment: int = 24) -> list[dict[str, Any]]:
    """Mean manipulation gate ``g^(1)`` and energy pseudo-responsibility ``r~^(1)`` per
    training segment (walk / pick / carry / place) on up to ``per_segment`` frames each."""
    import torch

    from wamlab.data.windows import collate
    from wamlab.models.rise.losses import energy_pseudo_responsibility

    policy, norm = _load(str(run), cfg.train_steps)
    win, _ = training_data(root, policy.config)
    by: dict[int, list[int]] = {}
    for i in range(len(win)):
        ep, _ = win.locate(i)
        by.setdefault(ep % 4, []).append(i)
    rows = []
    names = ["walk to the table", "pick", "carry to the goal", "put in the goal"]
    rng = np.random.default_rng(0)
    for k in sorted(by):
        idx = sorted(rng.choice(by[k], size=min(per_segment, len(by[k])), replace=False).tolist())
        batch = norm.normalize(collate([win[i] for i in idx]))
        with torch.no_grad():
            g = policy.gate(batch)
            a = batch[keys.ACTION].float()
            valid = ~batch[keys.pad_key(keys.ACTION)].bool()
            pseudo = energy_pseudo_responsibility(a, valid, policy.energy_stats(), policy.config.alpha,
                                                  policy.upper, policy.lower)
        loco = policy.config.locomotion_expert
        rows.append({"segment": k, "name": names[k] if k < 4 else str(k), "frames": len(idx),
                     "gate_manip": float(1.0 - g[:, loco].mean()), "pseudo_manip": float(pseudo[:, 1].mean())})
    return rows


def gate_trace(cfg: GatingConfig, run: str | os.PathLike, method: str = "RISE", task: str = LONG_TASK,
               seed: int | None = None, rrd: str | os.PathLike | None = None) -> dict[str, Any]:
    """One rollout kept with every head-camera frame (Fig. 7), cached as an artifact
    (``trace.json`` + ``frames.npz``); with ``rrd`` also written as a Rerun recording with the
    gate as a time series."""
    from wamlab.cache import cached
    from wamlab.models.rise.transitions import RolloutTrace, rerun_episode, run_subtask_sequence

    seed = cfg.eval_seed if seed is None else int(seed)
    _, transitions = METHODS[method]
    ident = {"train": _train_identity(cfg, method), "checkpoint": Path(run).name, "task": task, "seed": seed,
             "transitions": transitions, "max_steps": cfg.steps_for(task)}

    def build(work: Path) -> None:
        import torch

        torch.set_num_threads(1)
        policy, norm = _load(str(run), cfg.train_steps)
        tr = run_subtask_sequence(policy, task, seed=seed, transitions=transitions, normalizer=norm,
                                  max_steps=cfg.steps_for(task), keep_frames=True, frame_stride=1)
        (work / "trace.json").write_text(json.dumps({"method": method, **tr.to_dict()}))
        np.savez_compressed(work / "frames.npz", frames=np.stack(tr.frames))

    path = cached(f"studies/gating/trace/{SLUGS[method]}", ident, build, code=ROLLOUT_CODE)
    trace = json.loads((path / "trace.json").read_text())
    frames = np.load(path / "frames.npz")["frames"]
    if rrd is not None:
        from wamlab.sim.world import CONTROL_DT
        from wamlab.viz.rerun_log import log_episode, open_recording

        fields = {f.name for f in dataclasses.fields(RolloutTrace)}
        tr = RolloutTrace(**{k: v for k, v in trace.items() if k in fields})
        tr.frames = list(frames)
        rec = open_recording("wamlab-rise-gating", save=rrd)
        log_episode(rec, rerun_episode(tr), fps=1.0 / CONTROL_DT, prefix=f"{SLUGS[method]}_{task}")
        rec.flush()
    trace["frames"] = frames
    return trace


# ----------------------------------------------------------------------------------
# the whole study


def run_study(cfg: GatingConfig, *, rrd: str | os.PathLike | None = None, log=print) -> dict[str, Any]:
    """Everything the notebook shows (see the module docstring); returns plain data."""
    import time

    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    root = dataset(cfg)
    seg = assert_segmented(root)
    log(f"data: {seg['episodes']} segmented episodes, per subtask {seg['per_subtask']} "
        f"({time.perf_counter() - t0:.0f} s)")
    runs = train_all(cfg, root)
    log(f"trained {len(runs)} methods ({time.perf_counter() - t0:.0f} s)")
    table_traces = run_rollouts(cfg, table_jobs(cfg), runs)
    log(f"{len(table_traces)} table rollouts ({time.perf_counter() - t0:.0f} s)")
    extra = [j for j in curve_jobs(cfg) if j[3] != cfg.train_steps]
    curve_traces = run_rollouts(cfg, extra, runs)
    finals = [t for t in table_traces if t["method"] in ("GR00T", "RISE") and t["task"] == cfg.curve_task]
    log(f"{len(curve_traces)} curve rollouts ({time.perf_counter() - t0:.0f} s)")
    pcfg = policy_config(cfg, "RISE")
    # Fig. 7: RISE's table rollout on the longest horizon that got furthest (ties: the first seed)
    long = [t for t in table_traces if t["method"] == "RISE" and t["task"] == LONG_TASK]
    shown = min(long, key=lambda t: (-float(t["progress"]), int(t["seed"])))["seed"] if long else None
    trace = gate_trace(cfg, runs["RISE"], seed=shown, rrd=rrd)
    return {
        "config": dataclasses.asdict(cfg),
        "data": seg,
        "runs": {m: str(p) for m, p in runs.items()},
        "histories": {m: training_history(p) for m, p in runs.items()},
        "traces": table_traces,
        "table": success_table(table_traces),
        "curve": training_curve(curve_traces + finals),
        "detection": detection_scores(table_traces, cfg.tolerance, pcfg.transition_delta, pcfg.transition_window),
        "specialization": {m: specialization(cfg, runs[m], root) for m in METHODS if m != "GR00T"},
        "trace": trace,
        "delta": pcfg.transition_delta,
        "window": pcfg.transition_window,
        "wall_s": time.perf_counter() - t0,
    }


# ----------------------------------------------------------------------------------
# figures


def plot_gate_trace(trace: Mapping[str, Any], delta: float, n_frames: int = 6):
    """Fig. 7 analogue (matplotlib): the manipulation gate and its moving average over a
    rollout, the delta bands, true boundaries, detected transitions, and aligned frames."""
    import matplotlib.pyplot as plt

    gate = np.asarray(trace["gate"], np.float64)
    g1 = 1.0 - gate[:, 0]
    gbar = np.asarray(trace["gbar"], np.float64)
    frames = trace.get("frames")
    T = len(g1)
    fig = plt.figure(figsize=(11, 5.2))
    ax = fig.add_axes([0.07, 0.42, 0.9, 0.52])
    t = np.arange(T)
    ax.axhspan(0, 1 - delta, color="tab:blue", alpha=0.08, label="locomotion-confident")
    ax.axhspan(delta, 1, color="tab:orange", alpha=0.08, label="manipulation-confident")
    ax.plot(t, g1, color="0.6", lw=1, label="$g^{(1)}_t$")
    ax.plot(t, gbar, color="k", lw=1.8, label=r"$\bar g^{(1)}_t$ (moving average)")
    for i, b in enumerate(trace["boundaries"]):
        ax.axvline(b, color="tab:green", ls="--", lw=1.2, label="true boundary" if i == 0 else None)
    for i, d in enumerate(trace["detections"]):
        ax.axvline(d, color="tab:red", lw=1.2, alpha=0.8, label="detected transition" if i == 0 else None)
    inst = np.asarray(trace["instruction_index"])
    for k in range(len(trace["instructions"])):
        sel = np.flatnonzero(inst == k)
        if sel.size:
            ax.text(sel.mean(), 0.97, f"S{k + 1}", ha="center", va="top", fontsize=9, weight="bold",
                    transform=ax.get_xaxis_transform())
    ax.set_xlim(0, max(T - 1, 1))
    ax.set_ylim(0, 1)
    ax.set_xlabel("control step (20 Hz)")
    ax.set_ylabel("manipulation gate")
    ok = "success" if trace["success"] else f"failed (progress {trace['progress']:.2f})"
    ax.set_title(f"{trace['method']} on {trace['task']} (seed {trace['seed']}): {ok}", fontsize=10)
    ax.legend(fontsize=7, ncol=3, loc="lower right")
    if frames is not None and len(frames):
        idx = np.linspace(0, len(frames) - 1, n_frames).round().astype(int)
        for j, i in enumerate(idx):
            fa = fig.add_axes([0.07 + j * 0.9 / n_frames, 0.02, 0.9 / n_frames - 0.01, 0.28])
            fa.imshow(frames[i])
            fa.set_xticks([])
            fa.set_yticks([])
            k = inst[min(i, len(inst) - 1)]
            fa.set_title(f"t={i}: {trace['instructions'][k][:22]}", fontsize=7)
    return fig


def plot_gate_trace_plotly(trace: Mapping[str, Any], delta: float):
    """Interactive version of :func:`plot_gate_trace` (plotly)."""
    import plotly.graph_objects as go

    gate = np.asarray(trace["gate"], np.float64)
    t = np.arange(len(gate))
    fig = go.Figure()
    fig.add_hrect(y0=0, y1=1 - delta, fillcolor="blue", opacity=0.07, line_width=0)
    fig.add_hrect(y0=delta, y1=1, fillcolor="orange", opacity=0.07, line_width=0)
    fig.add_trace(go.Scatter(x=t, y=1.0 - gate[:, 0], name="g1", line={"color": "gray", "width": 1}))
    fig.add_trace(go.Scatter(x=t, y=trace["gbar"], name="moving average", line={"color": "black"}))
    text = [trace["instructions"][k] for k in trace["instruction_index"]]
    fig.add_trace(go.Scatter(x=t, y=[1.02] * len(t), mode="markers", marker={"size": 2, "color": "white"},
                             text=text, hoverinfo="text", name="instruction"))
    for b in trace["boundaries"]:
        fig.add_vline(x=b, line_dash="dash", line_color="green")
    for d in trace["detections"]:
        fig.add_vline(x=d, line_color="red")
    fig.update_layout(title=f"{trace['method']} gate on {trace['task']} (green: true boundaries, red: detected)",
                      xaxis_title="control step", yaxis_title="manipulation gate", yaxis_range=[0, 1.05])
    return fig


def plot_success_table(table: Sequence[Mapping[str, Any]]):
    """Bars of SR per horizon and method, ours (solid) beside the paper's Table I (hatched)."""
    import matplotlib.pyplot as plt

    rows = list(table)
    methods = list(METHODS)
    x = np.arange(len(rows))
    w = 0.8 / (len(methods) + 3)
    fig, ax = plt.subplots(figsize=(10, 4))
    colors = ["tab:gray", "tab:blue", "tab:purple", "tab:red"]
    for i, m in enumerate(methods):
        ax.bar(x + i * w, [r[m] if r[m] is not None else 0 for r in rows], w, color=colors[i], label=f"{m} (ours)")
    for j, m in enumerate(["GR00T", "RISE w/o warm-up", "RISE"]):
        ax.bar(x + (len(methods) + j) * w, [r.get(f"paper {m}", 0) for r in rows], w, color=colors[[0, 1, 3][j]],
               alpha=0.35, hatch="//", label=f"{m} (paper Table I)")
    ax.set_xticks(x + 0.4 - w / 2)
    ax.set_xticklabels([r["horizon"] for r in rows])
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("Success by subtask horizon (trained on segmented demonstrations only)")
    return fig


def plot_training_curve(curve: Sequence[Mapping[str, Any]], histories: Mapping[str, Sequence[Mapping[str, Any]]]):
    """Fig. 5 analogue: SR vs training step (left) and the training losses (right)."""
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))
    for m, c in (("GR00T", "tab:gray"), ("RISE", "tab:red")):
        rows = [r for r in curve if r["method"] == m]
        a.plot([r["step"] for r in rows], [r["SR"] for r in rows], "o-", color=c, label=f"{m} SR")
        a.plot([r["step"] for r in rows], [r["TP"] for r in rows], "s--", color=c, alpha=0.6, label=f"{m} TP")
    a.set_xlabel("training step")
    a.set_ylabel("%")
    a.set_ylim(-3, 103)
    a.set_title(f"Success vs training steps ({curve[0]['task'] if curve else ''})", fontsize=10)
    a.legend(fontsize=8)
    for m, h in histories.items():
        b.plot([r["step"] for r in h], [r.get("flow", math.nan) for r in h], label=m)
    b.set_yscale("log")
    b.set_xlabel("training step")
    b.set_ylabel("flow loss of the gated mixture")
    b.legend(fontsize=8)
    return fig
