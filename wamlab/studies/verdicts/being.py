"""The verdicts of notebook 06 (Being-M0.7, a latent world-action model for humanoid
loco-manipulation): closed-loop success against the paper's Table 1, the data ablations in
closed loop and in the prior's predicted future, and the cached prior's query time.

The paper is ``shared/papers/being-m0.7_latent-wam-humanoid.md``. The numbers taken from it:

* **Table 1** (real Unitree G1; Mirror Near, Mirror Far and Fish, 5 trials each): overall
  successes of Being-M0.7 and of GR00T-N1.6, the baseline our flow DiT stands in for. The
  table reports success only, no task progress.
* **App. A.5**: the prior is refreshed every 3.5 s and the expert queried every 0.4 s, so one
  prior rollout serves about nine queries (the paper gives no speed-up ratio; the ">= 5x"
  target is wamlab's), and one expert query takes less than 0.01 s, on the single RTX 4090 of
  §4.1.1 with the prior of Table 2 (App. A.1; 0.89 B parameters as wamlab's ``paper`` preset
  counts them).
* The data ablations are the paper's premise (§1, §3.2, §3.4: pretraining, and the human
  video-motion, video-only and motion-only streams, make the prior a better predictor); it
  reports no ablation and no number for them.

Our side is read from the numbers the notebook saves in its figure folder (:func:`load`):
``eval_cells`` (successes, trials and task progress per method and task),
``motion_prediction`` (errors of the predicted future on held-out windows), ``cached_prior_timing``,
``training`` and ``summary``. :func:`claims` turns them into the measured-vs-paper rows and
:func:`context` into the run description printed under the table. A quick run leaves out the
timing claims: wall time changes from run to run.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wamlab.studies.being import PAPER_TABLE1
from wamlab.studies.findings import (
    NOT_COMPARABLE,
    Claim,
    Rate,
    holds,
    ordering,
    rate_above,
    rate_reproduced,
)

#: Table 1, "Overall" column: successes out of the trials of the three task settings
#: (read from :data:`wamlab.studies.being.PAPER_TABLE1`, their one home)
PAPER_BEING_SUCCESSES, PAPER_TRIALS = map(int, PAPER_TABLE1["Being-M0.7"]["Overall"].split("/"))
PAPER_GR00T_SUCCESSES = int(PAPER_TABLE1["GR00T-N1.6"]["Overall"].split("/")[0])
#: App. A.5: one prior rollout is reused for approximately this many action-expert queries
PAPER_QUERIES_PER_PRIOR = 9
#: App. A.5: "a single action-expert query requires less than 0.01 seconds"
PAPER_QUERY_MS = 10.0
#: where that time was measured: the RTX 4090 of §4.1.1, the prior of Table 2
PAPER_QUERY_SETTING = "RTX 4090, 0.89 B prior"
#: wamlab's target for the speed-up of a cached-prior query over recomputing the prior
SPEEDUP_TARGET = 5.0

#: the methods of ``eval_cells`` / ``motion_prediction``; ``constant`` is the stand-still
#: reference of the prediction (it repeats the last context frame)
BEING, GR00T_LIKE, NO_HUMAN, NO_PRETRAIN, STAND_STILL = (
    "being", "flow_dit", "being_no_human", "being_no_pretrain", "constant")
#: the prediction metrics compared, each with whether lower is better
PREDICTION_METRICS = (("head_ade_m", True), ("hands_err_m", True), ("latent_cos", False))


@dataclass(frozen=True)
class BeingNumbers:
    """The saved numbers the claims are computed from."""

    cells: Sequence[Mapping[str, Any]]  # eval_cells: one row per (method, task)
    prediction: Mapping[str, Mapping[str, float]]  # motion_prediction metrics per method
    prediction_windows: int
    timing: Mapping[str, float]  # cached_prior_timing
    training: Mapping[str, Mapping[str, Any]]  # training rows by job
    run: Mapping[str, Any]  # summary: seed, quick, trials per cell


def _read(figure_dir: Path, name: str) -> Any:
    """``<name>.json`` as :func:`wamlab.viz.save.save_numbers` wrote it: the rows of a table,
    else the mapping."""
    data = json.loads((figure_dir / f"{name}.json").read_text())
    return data["rows"] if set(data) == {"rows"} else data


def load(figure_dir: str | os.PathLike) -> BeingNumbers:
    """The numbers notebook 06 saved in ``figure_dir``."""
    folder = Path(figure_dir)
    prediction = _read(folder, "motion_prediction")
    return BeingNumbers(
        cells=_read(folder, "eval_cells"),
        prediction=prediction["metrics"],
        prediction_windows=prediction["windows"],
        timing=_read(folder, "cached_prior_timing"),
        training={row["job"]: row for row in _read(folder, "training")},
        run=_read(folder, "summary"),
    )


def overall(cells: Sequence[Mapping[str, Any]], method: str) -> tuple[int, int, float | None]:
    """(successes, trials, mean task progress over tasks) of one method; (0, 0, None) if it
    was not evaluated."""
    rows = [row for row in cells if row["method"] == method]
    successes = sum(row["successes"] for row in rows)
    trials = sum(row["trials"] for row in rows)
    return successes, trials, (sum(row["tp"] for row in rows) / len(rows) if rows else None)


def predicts_better(prediction: Mapping[str, Mapping[str, float]], ours: str, reference: str,
                    metrics: Sequence[tuple[str, bool]]) -> str:
    """Verdict of "``ours`` predicts better than ``reference``" over (metric, lower is better)
    pairs: agrees if better on all, partly if on some, disagrees if on none (a tie is not better)."""
    wins = [prediction[ours][name] < prediction[reference][name] if lower
            else prediction[ours][name] > prediction[reference][name] for name, lower in metrics]
    return holds(all(wins), partly=any(wins) and not all(wins))


def _prediction_text(prediction: Mapping[str, Mapping[str, float]], ours: str, reference: str) -> str:
    a, b = prediction[ours], prediction[reference]
    return (f"head ADE {a['head_ade_m']:.3f} vs {b['head_ade_m']:.3f} m, hands {a['hands_err_m']:.3f} vs "
            f"{b['hands_err_m']:.3f} m, latent cos {a['latent_cos']:.2f} vs {b['latent_cos']:.2f}")


def _success_claims(cells: Sequence[Mapping[str, Any]]) -> list[Claim]:
    """Table 1: Being's overall success against the paper's
    (:func:`~wamlab.studies.findings.rate_reproduced`), and Being above the GR00T-like
    baseline, both read off the Wilson intervals; task progress (no interval: the rows hold
    its mean per task) compared as numbers, a tie not comparable."""
    being_successes, being_trials, being_progress = overall(cells, BEING)
    baseline_successes, baseline_trials, baseline_progress = overall(cells, GR00T_LIKE)
    being, baseline = Rate(being_successes, being_trials), Rate(baseline_successes, baseline_trials)
    paper_being = f"{PAPER_BEING_SUCCESSES}/{PAPER_TRIALS}"
    paper_baseline = f"{PAPER_GR00T_SUCCESSES}/{PAPER_TRIALS}"
    progress_missing = being_progress is None or baseline_progress is None
    return [
        Claim("Being-M0.7 overall success (both long-horizon tasks)", being.text(), paper_being,
              rate_reproduced(being, PAPER_BEING_SUCCESSES / PAPER_TRIALS), "Table 1"),
        Claim("Being above the GR00T-like baseline (flow DiT), overall success",
              f"{being.text()} vs {baseline.text()}", f"{paper_being} vs {paper_baseline}",
              rate_above(being, baseline), "Table 1 (GR00T-N1.6)"),
        Claim("Being above the GR00T-like baseline, mean task progress",
              "not run" if progress_missing else f"{being_progress:.2f} vs {baseline_progress:.2f}", None,
              NOT_COMPARABLE if progress_missing
              else ordering({BEING: being_progress, GR00T_LIKE: baseline_progress}, (BEING, GR00T_LIKE),
                            lower_is_better=False),
              "Table 1 reports SR only"),
    ]


def _ablation_claims(cells: Sequence[Mapping[str, Any]]) -> list[Claim]:
    """The data ablations in closed loop (the paper has none): does each data source add task
    progress? Empty unless all three variants were evaluated."""
    order = [BEING, NO_HUMAN, NO_PRETRAIN]
    progress = {method: overall(cells, method)[2] for method in order}
    if None in progress.values():
        return []
    return [Claim("mean task progress: Being > w/o human & motion-only data > w/o pretraining",
                  " / ".join(f"{progress[method]:.2f}" for method in order), None,
                  ordering(progress, order, lower_is_better=False),
                  "§3.2, §3.4 (premise; no ablation reported)")]


def _prediction_claims(prediction: Mapping[str, Mapping[str, float]]) -> list[Claim]:
    """The prior's predicted future on held-out windows against the paper's premise. Empty
    unless the three Being variants were measured."""
    if not {BEING, NO_PRETRAIN, NO_HUMAN} <= set(prediction):
        return []
    return [
        Claim("pretraining improves the predicted future (Being vs w/o pretraining)",
              _prediction_text(prediction, BEING, NO_PRETRAIN), None,
              predicts_better(prediction, BEING, NO_PRETRAIN, PREDICTION_METRICS), "§3.4 (premise, no number)"),
        Claim("human video-motion, video-only & motion-only data improve it (Being vs robot-only pretraining)",
              _prediction_text(prediction, BEING, NO_HUMAN), None,
              predicts_better(prediction, BEING, NO_HUMAN, PREDICTION_METRICS), "§1, §3.2 (premise, no number)"),
        Claim("predicted future head path beats a stand-still reference (Being vs constant)",
              f"{prediction[BEING]['head_ade_m']:.3f} vs {prediction[STAND_STILL]['head_ade_m']:.3f} m", None,
              predicts_better(prediction, BEING, STAND_STILL, (("head_ade_m", True),)),
              "§3.1 (the prior predicts motion)"),
    ]


def _timing_claims(timing: Mapping[str, float]) -> list[Claim]:
    """App. A.5: the cached prior's speed-up and the time of one cached query."""
    return [
        Claim("expert query reusing the cached prior vs recomputing the prior (speed-up)",
              f"{timing['speedup_x']:.1f}x", None, holds(timing["speedup_x"] >= SPEEDUP_TARGET),
              f"App. A.5 (prior reused for ~{PAPER_QUERIES_PER_PRIOR} queries; no ratio given; "
              f"wamlab target >= {SPEEDUP_TARGET:g}x)", timing=True),
        Claim("one expert query with the cached prior", timing["cached_query_ms"],
              f"< {PAPER_QUERY_MS:g} ms ({PAPER_QUERY_SETTING})", holds(timing["cached_query_ms"] < PAPER_QUERY_MS),
              "App. A.5", unit="ms", timing=True),
    ]


def claims(numbers: BeingNumbers) -> list[Claim]:
    """Notebook 06's measured-vs-paper rows, in the order of its table: success (Table 1), the
    closed-loop ablation, the predicted future, and (full runs only) the cached-prior timing."""
    rows = _success_claims(numbers.cells) + _ablation_claims(numbers.cells)
    rows += _prediction_claims(numbers.prediction)
    if not numbers.run["quick"]:
        rows += _timing_claims(numbers.timing)
    return rows


def context(numbers: BeingNumbers) -> dict[str, Any]:
    """The run description stored with the claims and printed under the table."""
    quick = numbers.run["quick"]
    return {
        "seed": numbers.run["seed"], "quick": quick,
        "closed-loop trials per (method, task)": numbers.run["trials_per_cell"],
        "pretraining / post-training steps": f"{numbers.training.get('pretrain_full', {}).get('steps')} / "
                                             f"{numbers.training.get(BEING, {}).get('steps')}",
        "held-out prediction windows": numbers.prediction_windows,
        "timing": "shared 2-core CPU, 1 thread" if not quick else "not reported in quick runs",
    }


__all__ = ["PAPER_TRIALS", "PAPER_BEING_SUCCESSES", "PAPER_GR00T_SUCCESSES", "PAPER_QUERIES_PER_PRIOR",
           "PAPER_QUERY_MS", "PAPER_QUERY_SETTING", "SPEEDUP_TARGET", "PREDICTION_METRICS", "BeingNumbers",
           "load", "overall", "predicts_better", "claims", "context"]
