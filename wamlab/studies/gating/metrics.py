"""The gating study's numbers: success by horizon (Table I), success vs training steps
(Fig. 5), transition-detection precision / recall, the gate per training segment and each
method's training record (learning curve, stop)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from wamlab import keys
from wamlab.data.windows import collate
from wamlab.models.rise.losses import energy_pseudo_responsibility
from wamlab.models.rise.transitions import match_transitions, transition_events
from wamlab.studies.gating.config import GatingConfig
from wamlab.studies.gating.paper import HORIZONS, METHODS, PAPER_TABLE_I_AVERAGE, paper_by_horizon
from wamlab.studies.gating.rollouts import load_run
from wamlab.studies.gating.training import (
    build_frozen_encoder,
    policy_config,
    tested_checkpoint,
    training_data,
    training_record,
)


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
    """Fig. 5 analogue: SR / TP (%) per (method, checkpoint step), from the rollouts of the
    kept step checkpoints."""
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
    """Mean manipulation gate ``g^(1)`` and energy pseudo-responsibility ``r~^(1)`` of the tested
    checkpoint per training segment (walk / pick / carry / place) on up to ``per_segment``
    frames each (of every episode, held-out ones included)."""
    build_frozen_encoder(policy_config(cfg, "RISE"))  # the methods differ in experts and training only
    policy, norm = load_run(str(run), tested_checkpoint(run))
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


TRAINING_COLUMNS = ("step_cap", "stop_step", "best_step", "best_val_loss", "stop_reason", "converged",
                    "tested_checkpoint", "best_in_warmup", "warmup_steps", "train_episodes", "evaluated_windows", "held_out_windows",
                    "steps_per_s", "wall_s")


def training_rows(training: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per method of :func:`training_records` (its stop, best step, convergence and
    tested checkpoint; the learning curve left out): the notebook's training table."""
    return [{"method": m, **{k: r.get(k) for k in TRAINING_COLUMNS}} for m, r in training.items()]


def training_records(cfg: GatingConfig, runs: Mapping[str, str | os.PathLike]) -> dict[str, dict[str, Any]]:
    """``{method: record}``: each trained method's :func:`~wamlab.studies.gating.training.training_record`
    (the held-out learning curve, stop step, best step, stop reason, ``converged``, the
    tested checkpoint), in :data:`METHODS` order. ``best_in_warmup``: for full RISE, whether
    its best held-out-loss checkpoint (the tested one) is from the energy-guided warm-up
    (``best_step <= warmup_steps``: no step of the main objective, Eq. 22); None for the
    methods without a warm-up."""
    out = {}
    for method in (m for m in METHODS if m in runs):
        record = training_record(cfg, runs[method])
        warms = METHODS[method][0].get("training_mode") == "rise"
        best = record["best_step"]
        record["best_in_warmup"] = (best is not None and best <= cfg.warmup_steps) if warms else None
        out[method] = record
    return out
