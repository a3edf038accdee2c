"""RISE study: gating traces, transition detection and success by horizon (Fig. 5, 7, Table I).

What :func:`run_study` does (``notebooks/05_gating_transitions.ipynb`` calls it):

1. **Segmented data only** (RISE Sec. V-C): the scripted expert's successful
   ``MovePickMovePlace`` episodes recorded *per subtask* (``CollectConfig(segmented=True)``:
   walk to the table / pick / carry to the goal / put in the goal, each from the state the
   expert reaches there, with the subtask's own instruction), through
   :func:`wamlab.cache.cached_dataset`. :func:`assert_segmented` checks it before any
   training: the collection was made in segmented mode, every episode covers exactly one
   subtask and carries that subtask's instruction, never a long-horizon one. With
   ``val_fraction > 0``, :func:`split_demonstrations` holds out that share of each
   subtask's episodes.
2. **Four methods** (Sec. V-D, :data:`METHODS`), each trained through
   :func:`wamlab.cache.cached` (a rerun reuses the run folder; an interrupted training
   resumes): GR00T (one DiT expert, same backbone), RISE w/o warm-up, RISE energy-guided
   only, full RISE. Each trains to ``train_steps`` or, with held-out episodes, until its
   held-out loss stops improving (:func:`wamlab.train.train`'s plateau stop); its record
   (learning curve, stop step, best step, stop reason, ``converged``) is
   :func:`training_records`. A checkpoint every ``GatingConfig.checkpoint_every`` steps is
   kept: the points of Fig. 5.
3. **Long-horizon rollouts** (:func:`wamlab.models.rise.transitions.run_subtask_sequence`)
   on the 2-, 3- and 4-subtask tasks (``MovePick``, ``PickMovePlace``,
   ``MovePickMovePlace``), the policy seeing one subtask instruction at a time. GR00T and
   RISE w/o warm-up advance when the simulator's subtask check first holds (the paper's
   human operator); the energy-only variant and RISE advance on their own gate
   (Eq. 23-24). Table I, the transitions, the specialisation and Fig. 7 use each method's
   tested checkpoint (:func:`tested_checkpoint`: the best held-out-loss one, the last one
   without a held-out split); Fig. 5 rolls out every kept step checkpoint of GR00T and
   RISE. Each rollout is a :func:`wamlab.cache.cached_json` cell, so an interrupted sweep
   resumes per episode. Evaluation seeds (``eval_seed`` + i) are checked against the
   collection's seeds (:func:`check_eval_seeds`); each task's step cap is
   :func:`rollout_caps` (a multiple of the expert's mean episode length measured on the
   demonstrations, or fixed caps).
4. **Numbers**: success by horizon per method beside the paper's Table I
   (:func:`success_table`), success vs training steps (:func:`training_curve`),
   transition-detection precision / recall against the true subtask boundaries
   (:func:`detection_scores`; closed loop for the gating methods, and the detector run
   offline on the oracle-driven RISE w/o warm-up gate), the gate per training segment
   (:func:`specialization`), each method's training record (:func:`training_records`),
   and one RISE rollout with its gate trace, boundaries, detections and head-camera frames
   (Fig. 7, :func:`gate_trace`: of RISE's 4-subtask table rollouts, the one that completed
   most subtasks, first seed on ties) plus a Rerun recording of it.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any

import torch

from wamlab.studies.gating.config import GatingConfig
from wamlab.studies.gating.metrics import (
    detection_scores,
    specialization,
    success_table,
    summarize_cells,
    training_curve,
    training_records,
    training_rows,
)
from wamlab.studies.gating.paper import (
    HORIZONS,
    LONG_TASK,
    METHODS,
    PAPER_TABLE_I,
    PAPER_TABLE_I_AVERAGE,
    PAPER_TABLE_II_AVERAGE,
    SLUGS,
    paper_by_horizon,
)
from wamlab.studies.gating.rollouts import (
    check_eval_seeds,
    curve_jobs,
    demonstration_seeds,
    eval_seeds,
    expert_mean_lengths,
    gate_trace,
    rollout,
    rollout_caps,
    run_rollouts,
    table_jobs,
    task_segments,
)
from wamlab.studies.gating.training import (
    assert_segmented,
    build_frozen_encoder,
    dataset,
    kept_checkpoints,
    policy_config,
    split_demonstrations,
    tested_checkpoint,
    train_all,
    train_method,
    training_data,
    training_history,
    training_record,
)

__all__ = [
    "HORIZONS",
    "LONG_TASK",
    "METHODS",
    "PAPER_TABLE_I",
    "PAPER_TABLE_I_AVERAGE",
    "PAPER_TABLE_II_AVERAGE",
    "SLUGS",
    "GatingConfig",
    "assert_segmented",
    "build_frozen_encoder",
    "check_eval_seeds",
    "curve_jobs",
    "dataset",
    "demonstration_seeds",
    "detection_scores",
    "eval_seeds",
    "expert_mean_lengths",
    "gate_trace",
    "kept_checkpoints",
    "paper_by_horizon",
    "policy_config",
    "rollout",
    "rollout_caps",
    "run_rollouts",
    "run_study",
    "specialization",
    "split_demonstrations",
    "success_table",
    "summarize_cells",
    "table_jobs",
    "task_segments",
    "tested_checkpoint",
    "train_all",
    "train_method",
    "training_curve",
    "training_data",
    "training_history",
    "training_record",
    "training_records",
    "training_rows",
]

_PLOTS = ("plot_gate_trace", "plot_gate_trace_plotly", "plot_learning_curves", "plot_success_table",
          "plot_training_curve")


def __getattr__(name: str) -> Any:
    """The study's figures (``gating.plot_*``) live in :mod:`wamlab.studies.plots.gating`."""
    if name in _PLOTS:
        # lazy: display code, and a cycle (wamlab.studies.plots.gating imports this package)
        from wamlab.studies.plots import gating as plots

        return getattr(plots, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def run_study(cfg: GatingConfig, *, rrd: str | os.PathLike | None = None, log=print) -> dict[str, Any]:
    """Everything the notebook shows (see the module docstring); returns plain data."""
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    root = dataset(cfg)
    seg = assert_segmented(root)
    check_eval_seeds(cfg, root)
    caps = rollout_caps(cfg, root)
    log(f"data: {seg['episodes']} segmented episodes, per subtask {seg['per_subtask']}; rollout caps {caps} "
        f"({time.perf_counter() - t0:.0f} s)")
    runs = train_all(cfg, root)
    training = training_records(cfg, runs)
    log(f"trained {len(runs)} methods, stopped at " + ", ".join(f"{m} {r['stop_step']}" for m, r in training.items())
        + f" ({time.perf_counter() - t0:.0f} s)")
    table_traces = run_rollouts(cfg, table_jobs(cfg, runs, caps), runs)
    log(f"{len(table_traces)} table rollouts ({time.perf_counter() - t0:.0f} s)")
    curve_traces = run_rollouts(cfg, curve_jobs(cfg, runs, caps), runs)
    log(f"{len(curve_traces)} curve rollouts ({time.perf_counter() - t0:.0f} s)")
    pcfg = policy_config(cfg, "RISE")
    # Fig. 7: RISE's table rollout on the longest horizon that got furthest (ties: the first seed)
    long = [t for t in table_traces if t["method"] == "RISE" and t["task"] == LONG_TASK]
    shown = min(long, key=lambda t: (-float(t["progress"]), int(t["seed"])))["seed"] if long else None
    trace = gate_trace(cfg, runs["RISE"], seed=shown, rrd=rrd, max_steps=caps[LONG_TASK])
    return {
        "config": dataclasses.asdict(cfg),
        "data": seg,
        "rollout_caps": caps,
        "expert_mean_length": expert_mean_lengths(seg["mean_length"]),
        "runs": {m: str(p) for m, p in runs.items()},
        "histories": {m: training_history(p) for m, p in runs.items()},
        "training": training,
        "traces": table_traces,
        "table": success_table(table_traces),
        "curve": training_curve(curve_traces),
        "detection": detection_scores(table_traces, cfg.tolerance, pcfg.transition_delta, pcfg.transition_window),
        "specialization": {m: specialization(cfg, runs[m], root) for m in METHODS if m != "GR00T"},
        "trace": trace,
        "delta": pcfg.transition_delta,
        "window": pcfg.transition_window,
        "wall_s": time.perf_counter() - t0,
    }
