"""Verdicts of notebook 07 (FLOMO, §4.2-4.3, Fig. 3, Tables 1 and 5): does our closed-loop
success rank the prediction targets as the paper does, in distribution and out of it, and
does the human video carry FLOMO's out-of-distribution success?

The claims are computed from the two files the notebook saves in its figure folder:
``ood_rows.json`` (one row per model and condition: episodes, successes, SR, TP; a row with
no episodes is skipped, as quick runs leave some conditions empty) and ``summary.json`` (the
run's seed and quick flag). Our conditions stand in for the paper's OOD axes: the cup for the
unseen object (the paper's highlighter), closing the cabinet for the unseen motion primitive
(close cabinet) and pushing the block onto the mark for the unseen task (pull string).

The paper's numbers (FLOMO paper, /work/shared/papers/flomo_scene-flow-wam.md):

* in-distribution average SR per model: Fig. 3 and the results paragraph of §4.2, over 3
  tasks x 5 rollouts; taken from :data:`wamlab.studies.flomo_ood.PAPER`;
* out-of-distribution average SR per model: Table 1 (3 axes x 5 rollouts) and, for FLOMO
  without human video, Table 5; also from :data:`wamlab.studies.flomo_ood.PAPER`;
* FLOMO's successes per OOD axis: Table 1 (row "FLOMO (ours)");
* FLOMO's OOD average task progress with and without human video: Table 5 (column "Average
  TP").
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wamlab.studies.findings import (
    NOT_COMPARABLE,
    Claim,
    Rate,
    all_of,
    ordering,
    rate_above,
    rate_ordering,
    rate_reproduced,
)
from wamlab.studies.flomo_ood import CONDITIONS, PAPER

__all__ = ["PAPER_ID_SR", "PAPER_OOD_SR", "PAPER_FLOMO_OOD_SUCCESSES", "PAPER_OOD_TP", "PAPER_ROLLOUTS",
           "PAPER_ID_TASKS", "RunNumbers", "load", "claims", "episodes_per_condition", "pooled_rate"]

FLOMO = "FLOMO"
NO_HUMAN_VIDEO = "FLOMO (no human video)"
IN_DISTRIBUTION = "in-distribution"
OOD_CONDITIONS = tuple(name for name, _task, _object in CONDITIONS if name != IN_DISTRIBUTION)
"""The out-of-distribution conditions, in the study's order: unseen object, motion primitive, task."""

PAPER_ROLLOUTS = 5
"""Real-robot rollouts per task (§4.2) and per OOD axis (§4.3)."""
PAPER_ID_TASKS = 3
"""In-distribution tasks: Oven, Toolbox, Corn (§4.2)."""

PAPER_ID_SR: Mapping[str, float] = PAPER["in-distribution SR"]
"""In-distribution average SR per model (Fig. 3, §4.2)."""
PAPER_OOD_SR: Mapping[str, float] = PAPER["OOD average SR"]
"""OOD average SR per model (Table 1; FLOMO without human video: Table 5)."""
PAPER_FLOMO_OOD_SUCCESSES: Mapping[str, tuple[str, int]] = {
    "unseen object": ("highlighter", 4),
    "unseen motion primitive": ("close cabinet", 5),
    "unseen task": ("pull string", 3),
}
"""FLOMO's successes out of :data:`PAPER_ROLLOUTS` per OOD axis, with the paper's name for the
axis (Table 1)."""
PAPER_OOD_TP: Mapping[str, float] = {FLOMO: 0.80, NO_HUMAN_VIDEO: 0.30}
"""OOD average task progress, with and without the human video (Table 5, "Average TP")."""

ID_ORDER = tuple(sorted(PAPER_ID_SR, key=PAPER_ID_SR.__getitem__, reverse=True))
"""The paper's in-distribution ranking, best first: FLOMO, JVA, FLOMO w/ Video, BC."""
OOD_ORDER = tuple(sorted((m for m in PAPER_OOD_SR if m != NO_HUMAN_VIDEO), key=PAPER_OOD_SR.__getitem__,
                         reverse=True))
"""The paper's OOD ranking of the Table 1 models, best first: FLOMO, BC, JVA, FLOMO w/ Video."""

MODEL_LABELS = {"BC": "BC", "Joint Video-Action": "JVA", "FLOMO w/ Video": "FLOMO w/ Video", FLOMO: "FLOMO",
                NO_HUMAN_VIDEO: "FLOMO no-human"}
"""The short names the claims use for the models."""
OUR_AXIS_NAMES = {"unseen object": "cup", "unseen motion primitive": "cabinet", "unseen task": "push"}
"""Our stand-in for each OOD axis."""

Row = Mapping[str, Any]


@dataclass(frozen=True)
class RunNumbers:
    """What the notebook saved: the (model, condition) rows and the run summary."""

    rows: Sequence[Row]
    summary: Mapping[str, Any]


def load(figure_dir: str | os.PathLike) -> RunNumbers:
    """Read ``ood_rows.json`` and ``summary.json`` from the notebook's figure folder."""
    folder = Path(figure_dir)
    rows = json.loads((folder / "ood_rows.json").read_text())["rows"]
    summary = json.loads((folder / "summary.json").read_text())
    return RunNumbers(rows=rows, summary=summary)


def percent(value: float | None) -> str:
    """A rate as a whole percentage ("n/a" for a rate that was not measured)."""
    return "n/a" if value is None else f"{100 * value:.0f}%"


def measured_row(rows: Sequence[Row], model: str, condition: str) -> Row | None:
    """The (model, condition) row if it had episodes, else None."""
    return next((row for row in rows if row["model"] == model and row["condition"] == condition
                 and row["episodes"]), None)


def measured_rows(rows: Sequence[Row], model: str, conditions: Sequence[str]) -> list[Row]:
    """The model's rows with episodes among ``conditions``, in the order of ``conditions``."""
    found = (measured_row(rows, model, condition) for condition in conditions)
    return [row for row in found if row is not None]


def mean_over(rows: Sequence[Row], model: str, conditions: Sequence[str], metric: str) -> float | None:
    """The model's mean SR (successes / episodes) or TP over the conditions that had episodes;
    None if none had. Each condition weighs the same, whatever its number of episodes."""
    measured = measured_rows(rows, model, conditions)
    if not measured:
        return None
    if metric == "SR":
        values = [row["successes"] / row["episodes"] for row in measured]
    else:
        values = [row["TP"] for row in measured]
    return sum(values) / len(values)


def pooled_rate(rows: Sequence[Row], model: str, conditions: Sequence[str]) -> Rate:
    """The model's successes / episodes summed over its measured ``conditions`` (no trials if
    none was measured)."""
    return Rate.pooled([Rate(row["successes"], row["episodes"]) for row in measured_rows(rows, model, conditions)])


def success_count(rows: Sequence[Row], model: str, conditions: Sequence[str]) -> str:
    """Successes / episodes summed over the model's measured conditions, with the Wilson
    interval ("no episodes" if none)."""
    rate = pooled_rate(rows, model, conditions)
    return rate.text() if rate.measured else "no episodes"


def ranking_text(values: Mapping[str, float | None], order: Sequence[str]) -> str:
    """The models of ``order`` that have a value, best first, joined by ">" (or "=" for a tie)."""
    ranked = sorted((m for m in order if values.get(m) is not None), key=lambda m: -values[m])
    if not ranked:
        return "not run"
    text = f"{MODEL_LABELS[ranked[0]]} {percent(values[ranked[0]])}"
    for better, next_model in zip(ranked, ranked[1:]):
        sign = "=" if values[better] == values[next_model] else ">"
        text += f" {sign} {MODEL_LABELS[next_model]} {percent(values[next_model])}"
    return text


def ranking_verdict(rates: Mapping[str, Rate], paper_order: Sequence[str]) -> str:
    """:func:`~wamlab.studies.findings.rate_ordering` over the models of ``paper_order``
    measured here, ordered only where their Wilson intervals separate; not comparable with
    fewer than two."""
    return rate_ordering(rates, paper_order)


def claims(numbers: RunNumbers) -> list[Claim]:
    """The measured-vs-paper claims of notebook 07, in the order of its table."""
    rows = numbers.rows
    models = list(dict.fromkeys(row["model"] for row in rows))
    id_sr = {m: mean_over(rows, m, (IN_DISTRIBUTION,), "SR") for m in models}
    ood_sr = {m: mean_over(rows, m, OOD_CONDITIONS, "SR") for m in models}
    ood_tp = {m: mean_over(rows, m, OOD_CONDITIONS, "TP") for m in models}
    id_rates = {m: pooled_rate(rows, m, (IN_DISTRIBUTION,)) for m in models}
    ood_rates = {m: pooled_rate(rows, m, OOD_CONDITIONS) for m in models}
    found: list[Claim] = []

    # in distribution: FLOMO's success, and the ranking of the prediction targets (Fig. 3)
    flomo_id = id_sr.get(FLOMO)
    found.append(Claim(
        what="FLOMO in-distribution SR (apple in the bowl)",
        ours="not run" if flomo_id is None
        else f"{success_count(rows, FLOMO, (IN_DISTRIBUTION,))} ({percent(flomo_id)})",
        paper=percent(PAPER_ID_SR[FLOMO]),
        verdict=rate_reproduced(id_rates.get(FLOMO, Rate(0, 0)), PAPER_ID_SR[FLOMO]),
        source=f"Fig. 3, §4.2 ({PAPER_ID_TASKS} tasks x {PAPER_ROLLOUTS} rollouts)"))
    found.append(Claim(
        what="in-distribution SR ranking: " + " > ".join(MODEL_LABELS[m] for m in ID_ORDER),
        ours=ranking_text(id_sr, ID_ORDER),
        paper=ranking_text(PAPER_ID_SR, ID_ORDER),
        verdict=ranking_verdict(id_rates, ID_ORDER),
        source="Fig. 3, §4.2"))

    # out of distribution: FLOMO's average, and its success on each axis (Table 1)
    flomo_ood = ood_sr.get(FLOMO)
    paper_successes = sum(successes for _axis, successes in PAPER_FLOMO_OOD_SUCCESSES.values())
    paper_rollouts = PAPER_ROLLOUTS * len(PAPER_FLOMO_OOD_SUCCESSES)
    found.append(Claim(
        what="FLOMO OOD average SR (unseen object / primitive / task)",
        ours="no OOD episodes" if flomo_ood is None
        else f"{success_count(rows, FLOMO, OOD_CONDITIONS)} ({percent(flomo_ood)})",
        paper=f"{paper_successes}/{paper_rollouts} ({percent(PAPER_OOD_SR[FLOMO])})",
        verdict=rate_reproduced(ood_rates.get(FLOMO, Rate(0, 0)), PAPER_OOD_SR[FLOMO]),
        source="Table 1 / Table 5"))
    flomo_axes = [(condition, measured_row(rows, FLOMO, condition)) for condition in OOD_CONDITIONS]
    flomo_axes = [(condition, row) for condition, row in flomo_axes if row is not None]
    axis_verdicts = [rate_reproduced(Rate(row["successes"], row["episodes"]),
                                     PAPER_FLOMO_OOD_SUCCESSES[condition][1] / PAPER_ROLLOUTS)
                     for condition, row in flomo_axes]
    found.append(Claim(
        what="FLOMO SR per OOD axis (unseen object / motion primitive / task)",
        ours=", ".join(f"{OUR_AXIS_NAMES[condition]} {Rate(row['successes'], row['episodes']).text()}"
                       for condition, row in flomo_axes) or "no OOD episodes",
        paper=", ".join(f"{axis} {successes}/{PAPER_ROLLOUTS}"
                        for axis, successes in (PAPER_FLOMO_OOD_SUCCESSES[c] for c in OOD_CONDITIONS)),
        verdict=all_of(axis_verdicts),
        source="Table 1"))

    # out of distribution: every target that predicts video degrades (Table 1 averages)
    found.append(Claim(
        what="OOD average SR ranking: " + " > ".join(MODEL_LABELS[m] for m in OOD_ORDER),
        ours=ranking_text(ood_sr, OOD_ORDER),
        paper=ranking_text(PAPER_OOD_SR, OOD_ORDER),
        verdict=ranking_verdict(ood_rates, OOD_ORDER),
        source="Table 1, §4.3"))

    # without the human video, FLOMO's OOD success and task progress fall (Table 5)
    sr_what = "human video raises FLOMO's OOD SR (with vs without human video)"
    paper_sr = f"{percent(PAPER_OOD_SR[FLOMO])} vs {percent(PAPER_OOD_SR[NO_HUMAN_VIDEO])}"
    no_human_ood = ood_sr.get(NO_HUMAN_VIDEO)
    if flomo_ood is None or no_human_ood is None:
        found.append(Claim(what=sr_what, ours="not run", paper=paper_sr, verdict=NOT_COMPARABLE,
                           source="Table 5"))
        return found
    found.append(Claim(
        what=sr_what,
        ours=f"{ood_rates[FLOMO].text()} vs {ood_rates[NO_HUMAN_VIDEO].text()}",
        paper=paper_sr,
        verdict=rate_above(ood_rates[FLOMO], ood_rates[NO_HUMAN_VIDEO]),
        source="Table 5"))
    found.append(Claim(
        what="human video raises FLOMO's OOD task progress (with vs without)",
        ours=f"{percent(ood_tp[FLOMO])} vs {percent(ood_tp[NO_HUMAN_VIDEO])}",
        paper=f"{percent(PAPER_OOD_TP[FLOMO])} vs {percent(PAPER_OOD_TP[NO_HUMAN_VIDEO])}",
        verdict=ordering({FLOMO: ood_tp[FLOMO], NO_HUMAN_VIDEO: ood_tp[NO_HUMAN_VIDEO]}, (FLOMO, NO_HUMAN_VIDEO),
                         lower_is_better=False),
        source="Table 5"))
    return found


def episodes_per_condition(numbers: RunNumbers) -> str:
    """The first model's episodes per condition (in distribution, then each OOD axis), as
    "4 / 2 / 2 / 2"; a condition without episodes counts 0, and no rows give ""."""
    rows = numbers.rows
    if not rows:
        return ""
    first_model = rows[0]["model"]
    counts = []
    for condition in (IN_DISTRIBUTION, *OOD_CONDITIONS):
        row = measured_row(rows, first_model, condition)
        counts.append(str(row["episodes"]) if row else "0")
    return " / ".join(counts)
