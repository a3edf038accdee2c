"""The competence benchmark: every policy on one task ladder, closed loop, one budget.

``wamlab bench policies`` and ``notebooks/08_policy_benchmark.ipynb`` run it; the studies
reuse its trained policies through the cache (:func:`trained_policy` is the one key).

The ladder
----------
* segments (single subtasks of ``MovePickMovePlace``, recorded from the state where the
  scripted expert leaves the parent task): ``Move``, ``Pick``, ``Place``;
* one subtask: ``PushToMark``, ``CloseCabinet``; two: ``PutInBowl``, ``MovePick``;
* three or more: ``PickMovePlace``, and the paper studies' own tasks (RISE's
  ``MovePickMovePlace``, MIMO's ``BoxStowing``).

Every policy gets the **short rungs** (:data:`SHORT_TASKS`). The ``top_k`` policies by mean
short-rung success (ties: mean task progress, then the order of ``policies``) get the
**long rungs** (:data:`LONG_TASKS`), and each paper model also gets its own study's tasks
(:data:`OWN_TASKS`), whatever its rank.

One cell = (policy, task)
-------------------------
1. **Demonstrations**: ``n_demos`` successful scripted-expert episodes
   (``CollectConfig(task, n_demos, seed=0, only_success=True)`` through
   :func:`wamlab.cache.cached_dataset`; attempt seeds from 0 up), collected once per task
   and shared by every policy; the policies of ``tracks_policies`` (FLOMO, which learns
   scene flow) train on the same episodes collected with point tracks.
2. **Training**: the path of ``wamlab train NAME --data DIR`` --
   :func:`wamlab.train_entry.train_cli` with the policy's ``preset``, at most ``steps`` optimizer
   steps, the overrides ``train_overrides`` + ``policy_overrides[NAME]`` +
   ``train.seed=<seed>``, into a cached run folder (:func:`trained_policy`;
   ``wamlab.cache.cached`` keyed by the policy, preset, dataset, step cap, overrides and the
   source of the training code and of the model's package, so a killed training resumes
   from its last checkpoint). ``train_cli`` holds out part of the demonstrations and stops
   on a held-out plateau where its training config asks for it; the cell records the
   stop step, the best step, the stop reason, whether it converged (False: it hit the
   cap while still improving) and the learning curve, read from the ``TrainResult`` and
   the run's ``training_summary.json`` (None where training does not report them).
3. **Choice of checkpoint** (with ``select_trials``): the training keeps a checkpoint every
   ``select_every`` steps; each, and the best-loss one, is rolled out for ``select_trials``
   episodes on validation seeds from ``select_seed`` up (apart from the demonstration and
   test seeds), and the one with the most successes is tested (:func:`select_checkpoint`,
   :mod:`wamlab.selection`; the best-loss checkpoint is tested too, for comparison).
   Without it, the run's best-loss checkpoint is tested.
4. **Closed loop**: :func:`wamlab.evaluate.evaluate` on that checkpoint (without a choice: the
   run folder, its best checkpoint when it kept one, else its last) for ``n_trials`` episodes on held-out
   seeds from ``eval_seed`` up (checked to be disjoint from every demonstration seed;
   for a segment task, seeds whose start state the expert cannot reach are skipped, the
   same for every policy: :func:`eval_seeds`), each capped at ``ceil(rollout_factor *
   the demonstrations' mean episode length)`` control steps (:func:`rollout_cap`;
   :data:`ROLLOUT_FACTOR` says why 3x). The evaluation is cached too
   (``wamlab.cache.cached_json``), per run folder and settings.
5. **The row**: successes ``k`` of ``n`` trials, the success rate with its Wilson 95 %
   interval (:func:`wamlab.evaluate.wilson_interval`), task progress, per-subtask
   success, the training fields above, training and evaluation wall time, demos, the
   expert's mean length, the rollout cap, the run folder, the step at which each
   successful trial ended, and ``by_cap``: the same rates within each shorter cap of
   ``report_factors`` (1.5x by default), read off the same rollouts
   (:func:`eval_fields`); with a choice, ``selection`` (every candidate's validation score),
   ``selected_step`` and ``by_loss`` (the best-loss checkpoint's test rate).

Cells run in ``workers`` spawn processes with one torch thread each (two independent
1-thread trainings are ~1.7x faster than one 2-thread training on a 2-core machine); the
datasets are collected first, in this process, with ``workers`` collection processes. A
cell that raises is recorded with its error (and retried by the next run: nothing of it
is cached) so one broken policy does not stop the ladder; :func:`claims` reports it.

Verdicts
--------
:func:`claims` turns the targets (:data:`TARGETS`) into computed verdicts. A rate is
compared with a threshold through its interval: ``agrees`` when the whole interval is at
or above it, ``disagrees`` when the whole interval is below it, ``within noise`` when it
straddles it (:func:`threshold_verdict`).

Budget of :meth:`BenchmarkConfig.full`
--------------------------------------
Costs measured on the shared 2-core machine, in CPU seconds of one process with one torch
thread (= wall seconds on an idle machine; two such processes together run about twice as
fast as one):

* **training**: ACT about 7 steps/s at batch 32 through ``train_cli``; relative to ACT, under
  the same load: BC 1.7x, BeT 1.3x, MIMO 0.9x, LaST and flow DiT 0.8x, RISE 0.7x, Diffusion
  and FLOMO 0.6x, Being 0.4x (the paper models' prepare steps first train and cache their
  frozen encoders, once). The mean over the ten is about 0.2 s per step, so a cell at the
  400-step cap with a held-out evaluation every 50 steps is about 90 s (setup included); a
  plateau stop ends it earlier;
* **rollouts**: about 24 ms per control step (ACT on PushToMark: half physics and rendering)
  plus 0.3-0.6 s to build each episode's env; a short-rung cell (30 trials, caps of 97-131
  steps, successes ending earlier) is about 75 s;
* **collection**: about 46 ms per recorded frame, a fifth more for the ``only_success``
  probes, 1.7x with point tracks (FLOMO's copies of its tasks); a ``Place`` start state costs
  about 2.5 s of scripted fast-forward.

These are the costs of the 400-step cap this section was first measured at. At the full
config's 4000-step cap with the checkpoint choice, measured on ACT and MIMO (CloseCabinet,
PutInBowl, MovePick, PushToMark; two cells at a time): a training stops on its plateau at 2900-3900 steps (or runs to the cap) after
about 13 min, the choice rolls out its 9 candidates for 10 trials each (about 4 min) and
the test evaluates the chosen and the best-loss checkpoint (about 3 min), so about 20 min
per cell, 10 min per cell with two processes: the short stage alone is about 7 h, and the
ladder is run in parts (:mod:`~wamlab.studies.benchmark.merge`).

At the 400-step cap, the short stage was about 40 x 165 s of cells (about 60 min on two processes) plus about
18 min of collection (the four tasks and FLOMO's track copies): about 80 min. The long stage
(the top 3 on six long rungs, plus the paper models' own tasks not among them: about 20-24
cells) is dominated by rollouts that run to their cap -- ``BoxStowing`` is 30 x 632 steps,
about 8 min per cell -- and by its datasets (about 45k frames): about 75 min more. A full cold
run is therefore about 2.5 h on this machine, twice the 75-minute target; training is about a
third of it, so a smaller step cap buys little: fewer long rungs or a smaller ``top_k`` do.
The run's own wall time and cache use are in :attr:`BenchmarkResults.wall_s` / ``cache``.

Modules
-------
:mod:`~wamlab.studies.benchmark.config` (the ladder, targets and :class:`BenchmarkConfig`),
:mod:`~wamlab.studies.benchmark.cells` (one cell and its cached builds),
:mod:`~wamlab.studies.benchmark.ladder` (:func:`run`),
:mod:`~wamlab.studies.benchmark.reevaluate` (a saved record's policies rolled out again under
new closed-loop settings), :mod:`~wamlab.studies.benchmark.report` (table, figures,
``wamlab bench policies``) and :mod:`~wamlab.studies.benchmark.verdicts`
(:func:`claims`). The names of ``__all__`` are imported from them on first use, so that a
cached cell depends on what it runs (``cells``, ``config`` and what they import) and not on
the report, its plots or the verdicts (:mod:`wamlab.codekey`: this file runs whenever a
submodule is imported, but only its imports at module level run with it).
"""

from __future__ import annotations

from typing import Any

_NAMES = {
    "cells": ("dataset", "dataset_config", "eval_fields", "eval_seeds", "evaluate_run", "expert_mean_length",
              "rollout_cap", "run_cell", "select_checkpoint", "trained_policy", "training_info"),
    "config": ("BASE_VELOCITY_HIDDEN", "BENCH_FILE", "FLOW_HEADS", "HIDDEN_STATE_OVERRIDE", "INSTRUCTION_ON_REQUEST",
               "INSTRUCTION_OVERRIDE", "LONG_TASKS", "OWN_TASKS", "PAPER_MODELS", "POLICIES", "ROLLOUT_FACTOR", "SEGMENTS", "SHORT_TASKS", "TARGETS",
               "BenchmarkConfig"),
    "ladder": ("BenchmarkResults", "rank_policies", "run", "run_cells"),
    "reevaluate": ("EVAL_SETTINGS", "reevaluate"),
    "report": ("bench_policies", "bench_record", "compare_budgets", "figures", "summary", "summary_markdown", "table"),
    "verdicts": ("WITHIN_NOISE", "claims", "threshold_verdict"),
}
"""The submodule that defines each name of the package's API."""

__all__ = sorted(name for names in _NAMES.values() for name in names)


def __getattr__(name: str) -> Any:
    """``benchmark.NAME`` for the names of ``__all__``, from the submodule that defines it,
    imported on first use (so that a cell's key holds only what it runs: module docstring)."""
    if name in _NAMES["cells"]:
        from wamlab.studies.benchmark import cells as module  # lazy: on first use
    elif name in _NAMES["config"]:
        from wamlab.studies.benchmark import config as module  # lazy: on first use
    elif name in _NAMES["ladder"]:
        from wamlab.studies.benchmark import ladder as module  # lazy: on first use
    elif name in _NAMES["reevaluate"]:
        from wamlab.studies.benchmark import reevaluate as module  # lazy: on first use
    elif name in _NAMES["report"]:
        from wamlab.studies.benchmark import report as module  # lazy: on first use
    elif name in _NAMES["verdicts"]:
        from wamlab.studies.benchmark import verdicts as module  # lazy: on first use
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(module, name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
