"""The verdicts of notebook 05 (RISE: gating-based transitions and success by horizon): the
numbers a run saved in its figure folder, set beside the RISE paper's
(``papers/rise_responsibility-experts.md``, Kee et al.).

What is checked, and where the paper says it:

* **Table I** (simulation success by subtask horizon, best checkpoint of the training sweep):
  RISE's and GR00T's success averaged over the 2-, 3- and 4-subtask horizons against the
  table's Average row, and the ranking of that row, RISE > RISE w/o warm-up > GR00T (§V-E:
  "RISE achieves the highest average success rate ... The energy-guided warm-up further
  improves the average performance over RISE without warm-up"). The table's numbers are
  those of :mod:`wamlab.studies.gating.paper`.
* **Fig. 5** (success vs training steps): RISE above GR00T at every checkpoint of the sweep
  (§V-E: "maintaining an advantage throughout training").
* **Specialisation** (§IV-C: "Expert 0 and Expert 1 specialize in locomotion- and
  manipulation-dominant behaviors"): RISE's manipulation gate on the manipulation training
  segments against the locomotion ones.
* **Gating-based transitions** (Eq. 23-24, Fig. 7): recall and precision of RISE's own
  gate-triggered transitions against the true subtask boundaries (the paper shows them on a
  rollout and gives no rate), and the gate of RISE w/o warm-up replayed through the same
  detector (§V-F: without the warm-up "the meta-controller fails to produce reliable
  transitions").

The paper states the last three claims in words; the thresholds that turn our numbers into
verdicts (:data:`GATE_MARGIN`, :data:`RELIABLE_RATE`, :data:`PARTLY_RECALL`,
:data:`UNRELIABLE_RECALL`) are ours.

:func:`load` reads the numbers files the notebook saves (``save_numbers``), :func:`claims`
turns them into the rows of the notebook's measured-vs-paper table.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wamlab.studies.findings import (
    ABOVE,
    AGREES,
    BELOW,
    DISAGREES,
    NOT_COMPARABLE,
    PARTLY,
    WITHIN_NOISE,
    Claim,
    Rate,
    compare_intervals,
    holds,
    rate_ordering,
    rate_reproduced,
)
from wamlab.studies.gating.paper import HORIZONS, PAPER_TABLE_I_AVERAGE

__all__ = ["AVERAGE_ROW", "GATE_MARGIN", "LOCOMOTION_SEGMENTS", "MANIPULATION_SEGMENTS", "NOT_CONVERGED",
           "PAPER_CURVE", "PAPER_NO_WARMUP_GATE", "PAPER_NO_WARMUP_GATE_UNMEASURED", "PAPER_RANKING", "PAPER_SETUP",
           "PAPER_SPECIALISATION", "PAPER_TRANSITIONS", "PAPER_TRANSITIONS_UNMEASURED", "PARTLY_RECALL",
           "RELIABLE_RATE", "SUCCESS_METHODS", "UNRELIABLE_RECALL", "GatingNumbers", "average_rate", "claims",
           "convergence_claim", "curve_claim", "horizon_rate", "load",
           "specialisation_claims", "success_claims", "transition_claims"]

# --- the paper's side --------------------------------------------------------------------
#: Table I's methods whose average success is compared one by one with its Average row
SUCCESS_METHODS = ("RISE", "GR00T")
#: Table I's Average row ranks the methods in this order, best first (§V-E)
PAPER_RANKING = ("RISE", "RISE w/o warm-up", "GR00T")
#: Fig. 5, §V-E: RISE above GR00T "throughout training"
PAPER_CURVE = 'all ("throughout training")'
#: §IV-C: expert 0 specialises in locomotion-dominant behaviour, expert 1 in manipulation
PAPER_SPECIALISATION = "expert 1 manipulation, expert 0 locomotion"
#: Fig. 7: RISE advances its instruction from its own gate (shown on a rollout; no rate given);
#: the second text is the paper column when no true boundary was reached
PAPER_TRANSITIONS = "reliable (Fig. 7; no rate)"
PAPER_TRANSITIONS_UNMEASURED = "transitions from the gate"
#: §V-F: without warm-up the meta-controller gives no reliable transitions (its evaluation
#: triggers them by hand); the second text is the paper column when no true boundary was reached
PAPER_NO_WARMUP_GATE = "no reliable transitions"
PAPER_NO_WARMUP_GATE_UNMEASURED = "unreliable"
#: the paper's setup, printed under the table: GR00T-N1.5 initialisation (§V-D), 2,600
#: simulated demonstrations (§V-C), Table I from the best checkpoint of the sweep (§V-E)
PAPER_SETUP = "GR00T-N1.5 fine-tuned on 2,600 demos, Table I from the best checkpoint"

# --- our thresholds and labels -----------------------------------------------------------
#: the specialisation agrees when RISE's lowest manipulation-segment gate exceeds its highest
#: locomotion-segment gate by this margin, partly when only the segment means are that far apart
GATE_MARGIN = 0.2
#: recall and precision at or above which gate-triggered transitions count as reliable
RELIABLE_RATE = 0.75
#: recall at or above which RISE's transitions partly agree when they are not reliable
PARTLY_RECALL = 0.5
#: offline recall below which the gate of RISE w/o warm-up counts as no reliable transition signal
UNRELIABLE_RECALL = 0.5
#: the training segments (``gate_by_training_segment``) of each kind of behaviour
MANIPULATION_SEGMENTS = ("pick", "put in the goal")
LOCOMOTION_SEGMENTS = ("walk to the table", "carry to the goal")
AVERAGE_ROW = "Average"
#: the convergence claim's description (the benchmark's, per method instead of per cell)
NOT_CONVERGED = "methods whose training hit its step cap while still improving (not converged)"


@dataclass(frozen=True)
class GatingNumbers:
    """The numbers files of one run of the notebook, as it saved them in its figure folder."""

    study: Mapping[str, Any]  # study_config: data, config, delta, window
    success_by_horizon: Sequence[Mapping[str, Any]]
    success_vs_steps: Sequence[Mapping[str, Any]]
    transition_detection: Sequence[Mapping[str, Any]]
    gate_by_training_segment: Sequence[Mapping[str, Any]]
    #: ``{method: training record}`` (``training.json``); None when the run saved none
    training: Mapping[str, Mapping[str, Any]] | None = None


def _read_numbers(figure_dir: Path, name: str) -> Any:
    """``name.json`` as ``save_numbers`` wrote it: a list of rows is stored as ``{"rows": [...]}``."""
    data = json.loads((figure_dir / f"{name}.json").read_text())
    return data["rows"] if isinstance(data, dict) and set(data) == {"rows"} else data


def load(figure_dir: str | os.PathLike) -> GatingNumbers:
    """The numbers the notebook saved in ``figure_dir`` (``training.json`` only if it is there)."""
    folder = Path(figure_dir)
    training = _read_numbers(folder, "training") if (folder / "training.json").is_file() else None
    return GatingNumbers(study=_read_numbers(folder, "study_config"),
                         success_by_horizon=_read_numbers(folder, "success_by_horizon"),
                         success_vs_steps=_read_numbers(folder, "success_vs_steps"),
                         transition_detection=_read_numbers(folder, "transition_detection"),
                         gate_by_training_segment=_read_numbers(folder, "gate_by_training_segment"),
                         training=training)


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


def horizon_rate(row: Mapping[str, Any], method: str) -> Rate:
    """The method's successes / rollouts in one row of ``success_by_horizon`` (its SR in % and
    its trial count; no trials or no SR: not measured)."""
    trials, success = int(row.get(f"{method} trials") or 0), row.get(method)
    if not trials or success is None:
        return Rate(0, 0)
    return Rate(round(float(success) * trials / 100), trials)


def average_rate(success_by_horizon: Sequence[Mapping[str, Any]], method: str) -> Rate:
    """The method's rollouts pooled over the horizons (Table I's Average row is the mean of
    the horizons' rates; with the same rollouts per horizon the two are equal)."""
    return Rate.pooled([horizon_rate(row, method) for row in success_by_horizon
                        if row["horizon"] in HORIZONS])


def success_claims(success_by_horizon: Sequence[Mapping[str, Any]]) -> list[Claim]:
    """Table I: RISE's and GR00T's success pooled over the horizons, with its Wilson interval,
    against the table's Average row (:func:`~wamlab.studies.findings.rate_reproduced`), and the
    ranking of the three methods the table has, ordered only where the intervals separate."""
    by_horizon = {row["horizon"]: row for row in success_by_horizon}
    out = []
    for method in SUCCESS_METHODS:
        per_horizon = " / ".join(_percent(by_horizon[h].get(method)) for h in HORIZONS if h in by_horizon)
        rate, paper = average_rate(success_by_horizon, method), PAPER_TABLE_I_AVERAGE[method]
        out.append(Claim(f"{method} success, pooled over horizons (2 / 3 / 4 subtasks: {per_horizon} %)",
                         rate.text(percent=True), paper, rate_reproduced(rate, paper / 100),
                         "Table I (Average)", unit="%", fmt=".1f"))
    rates = {method: average_rate(success_by_horizon, method) for method in PAPER_RANKING}
    out.append(Claim(f"average success {' / '.join(PAPER_RANKING)} (paper: in this order)",
                     " / ".join(rates[m].text(percent=True) for m in PAPER_RANKING),
                     " / ".join(f"{PAPER_TABLE_I_AVERAGE[m]}" for m in PAPER_RANKING) + " %",
                     rate_ordering(rates, PAPER_RANKING), "Table I"))
    return out


def curve_claim(success_vs_steps: Sequence[Mapping[str, Any]]) -> Claim:
    """Fig. 5: at the checkpoints both methods were tested at, is RISE's success above
    GR00T's? Agrees when RISE's Wilson interval lies above GR00T's at every checkpoint,
    disagrees when it lies below at one, partly when above at some, else within noise."""
    rates = {(row["method"], int(row["step"])): Rate(row["successes"], row["trials"]) for row in success_vs_steps}
    steps = sorted({step for _, step in rates if ("RISE", step) in rates and ("GR00T", step) in rates})
    order = [compare_intervals(rates["RISE", s].interval, rates["GR00T", s].interval) for s in steps]
    above, below = order.count(ABOVE), order.count(BELOW)
    if not steps:
        verdict = NOT_COMPARABLE
    elif below:
        verdict = DISAGREES
    else:
        verdict = AGREES if above == len(steps) else PARTLY if above else WITHIN_NOISE
    return Claim(f"checkpoints ({'/'.join(map(str, steps))} steps) where RISE's success is above GR00T's, "
                 f"Wilson intervals apart (RISE {', '.join(rates['RISE', s].text() for s in steps)}; "
                 f"GR00T {', '.join(rates['GR00T', s].text() for s in steps)})",
                 f"above at {above}/{len(steps)}, below at {below}", PAPER_CURVE, verdict, "Fig. 5, §V-E")


def specialisation_claims(gate_by_training_segment: Sequence[Mapping[str, Any]]) -> list[Claim]:
    """§IV-C: RISE's mean manipulation gate per training segment, the manipulation segments'
    lowest against the locomotion segments' highest (no claim without both kinds)."""
    gate = {row["name"]: float(row["gate_manip"]) for row in gate_by_training_segment if row["method"] == "RISE"}
    manipulation = [gate[name] for name in MANIPULATION_SEGMENTS if name in gate]
    locomotion = [gate[name] for name in LOCOMOTION_SEGMENTS if name in gate]
    if not (manipulation and locomotion):
        return []
    separated = min(manipulation) > max(locomotion) + GATE_MARGIN
    means_apart = sum(manipulation) / len(manipulation) > sum(locomotion) / len(locomotion) + GATE_MARGIN
    return [Claim("RISE manipulation gate on manipulation vs locomotion training segments (min vs max)",
                  f"{min(manipulation):.2f} vs {max(locomotion):.2f}", PAPER_SPECIALISATION,
                  holds(separated, partly=not separated and means_apart), "§IV-C, Fig. 7")]


def _has_boundaries(row: Mapping[str, Any] | None) -> bool:
    return row is not None and bool(row.get("boundaries"))


def transition_claims(transition_detection: Sequence[Mapping[str, Any]], tolerance: int) -> list[Claim]:
    """Eq. 23-24: RISE's gate-triggered transitions in closed loop (recall and precision against
    the true boundaries, matched within ``tolerance`` control steps), and the recorded gate of
    the oracle-driven RISE w/o warm-up replayed offline: unreliable when its recall is low and
    below RISE's. Without a true boundary reached, a row is not comparable."""
    detection = {(row.get("method"), row.get("mode")): row for row in transition_detection}
    out = []
    rise = detection.get(("RISE", "closed loop"))
    if not _has_boundaries(rise):
        out.append(Claim("RISE gate-triggered transitions: recall / precision", "no true boundary reached",
                         PAPER_TRANSITIONS_UNMEASURED, NOT_COMPARABLE, "Fig. 7, §IV-C"))
    else:
        # precision is None when the gate never fired; it then counts as 0
        recall, precision = float(rise["recall"]), float(rise["precision"] or 0.0)
        reliable = recall >= RELIABLE_RATE and precision >= RELIABLE_RATE
        precision_text = "-" if rise["precision"] is None else f"{precision:.2f}"
        out.append(Claim(f"RISE gate-triggered transitions (closed loop): recall / precision "
                         f"({rise['matched']} of {rise['boundaries']} boundaries, {rise['detections']} detections, "
                         f"tolerance {tolerance} steps)", f"{recall:.2f} / {precision_text}", PAPER_TRANSITIONS,
                         holds(reliable, partly=recall >= PARTLY_RECALL and not reliable), "Fig. 7, §V-F"))
    no_warmup = detection.get(("RISE w/o warm-up", "offline"))
    if not _has_boundaries(no_warmup):
        out.append(Claim("RISE w/o warm-up gate as a transition signal (offline recall)", "no true boundary reached",
                         PAPER_NO_WARMUP_GATE_UNMEASURED, NOT_COMPARABLE, "§V-F"))
    else:
        recall_no_warmup = float(no_warmup["recall"])
        recall_rise = float(rise["recall"]) if _has_boundaries(rise) else None
        unreliable = recall_no_warmup < UNRELIABLE_RECALL and (recall_rise is None or recall_no_warmup < recall_rise)
        out.append(Claim(f"RISE w/o warm-up gate as a transition signal: offline recall ({no_warmup['matched']} of "
                         f"{no_warmup['boundaries']} boundaries, {no_warmup['detections']} detections)",
                         round(recall_no_warmup, 2), PAPER_NO_WARMUP_GATE, holds(unreliable), "§V-F", fmt=".2f"))
    return out


def convergence_claim(training: Mapping[str, Mapping[str, Any]]) -> Claim:
    """The methods whose training reached its step cap while its held-out loss was still
    improving (``converged`` False), by name: agrees when none did, disagrees when one did;
    not comparable when no training reports convergence (no held-out evaluation)."""
    known = {method: record for method, record in training.items() if record.get("converged") is not None}
    capped = [f"{method} (stopped at {record.get('stop_step')} of {record.get('step_cap')})"
              for method, record in known.items() if record["converged"] is False]
    if not known:
        return Claim(NOT_CONVERGED, "training reports no convergence", "0", NOT_COMPARABLE, "study protocol")
    text = f"{len(capped)} of {len(known)}" + (f": {', '.join(capped)}" if capped else "")
    return Claim(NOT_CONVERGED, text, "0", AGREES if not capped else DISAGREES, "study protocol")


def claims(numbers: GatingNumbers) -> list[Claim]:
    """The notebook's measured-vs-paper claims, in table order: Table I, Fig. 5, the
    specialisation, the transitions, and (for a run that saved its training records) the
    methods whose training did not converge."""
    out = [*success_claims(numbers.success_by_horizon),
           curve_claim(numbers.success_vs_steps),
           *specialisation_claims(numbers.gate_by_training_segment),
           *transition_claims(numbers.transition_detection, numbers.study["config"]["tolerance"])]
    if numbers.training is not None:
        out.append(convergence_claim(numbers.training))
    return out
