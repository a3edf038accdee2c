"""Notebook 02's verdicts: LaST 1.0's claims about the geometry in its predicted latents
(Table III), its success by latent target and under ablations (Fig. 3, Table IV) and its
generalization (Table VI), judged on the numbers a run of ``notebooks/02_ridge_probes.ipynb``
saved.

:func:`load` reads the numbers files the notebook writes in its figure folder:
``core_table.json`` (a row per latent target), ``ablation_table.json`` (the default and one
change each), ``generalization_table.json`` (the default under extra randomization) and
``summary.json`` (the study's settings). :func:`claims` turns them into the measured-vs-paper
rows, in this order:

1. the predicted register latents hold end-effector-to-object geometry: their probe error
   against that of predicting the mean (Table III);
2. the latent targets ranked by the probe error of their predicted latents (Table III);
3. the default policy's closed-loop success (Fig. 3a, Table I);
4. latent supervision beats none, and it adds geometry to the action tokens (Fig. 3a,
   Table IV, §IV-A);
5. the decoupled mask, lambda_lat 0.1 and 4D-RoPE, each against one change (Fig. 3c,
   Table IV, Fig. 3e);
6. success kept under the OOD conditions (Table VI).

Rows 2 to 6 are left out where the run did not produce their numbers (a quick run has fewer
ablations and OOD conditions). The paper ranks policies by success; ours are ranked by
closed-loop success where the rollouts separate them, else by open-loop action error on the
held-out episodes.

The paper's numbers are the constants below, typed from
``shared/papers/last1.0_control-centric-latent-wam.md``: Table III holds probe errors on
RLBench, Fig. 3 and Table IV average success over RLBench's ten tasks, Table VI success on the
real-robot task "Put Object in Bag". They are read from the study's
:data:`wamlab.studies.probes.PAPER` (their one home, which also fills the ``paper_*`` columns of
the notebook's tables), re-keyed below under the names the claims use.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wamlab.studies.findings import (
    ABOVE,
    AGREES,
    BELOW,
    DISAGREES,
    NOT_COMPARABLE,
    WITHIN_NOISE,
    Claim,
    Rate,
    all_of,
    compare_intervals,
    holds,
    ordering,
    rate_above,
    rate_reproduced,
    reproduced,
)
from wamlab.studies.probes import PAPER, PAPER_OOD_NAME

__all__ = ["OOD_CONDITIONS", "OOD_KEPT_FRACTION", "PAPER_ABLATIONS", "PAPER_OOD_SR", "PAPER_PROBE_CM",
           "PAPER_SR_DEFAULT", "PAPER_SR_NO_LATENT", "PAPER_TARGET_LABELS", "PROBE_AGREES_BELOW",
           "PROBE_PARTLY_BELOW", "TARGETS", "ProbeNumbers", "claims", "load"]

#: our variant -> its short name, the stand-in for the Table III target of that name
TARGETS = {"geometry_registers": "registers", "geometry_pooled": "pooled", "reconstruction": "autoencoder",
           "semantic": "semantic"}

# ----------------------------------------------------------------------------------
# the paper's numbers

#: Table III: probe error (cm) of the predicted future latents per latent target, under our short
#: names (the paper's fifth target, Uni3D-g point-cloud latents, has no stand-in here)
PAPER_PROBE_CM = {short: PAPER["table_iii_error_cm"][variant] for variant, short in TARGETS.items()}
#: Table III: how the ranking row names each target (with the paper's encoder where ours differs)
PAPER_TARGET_LABELS = {"registers": "registers", "pooled": "pooled", "autoencoder": "autoencoder (Wan VAE)",
                       "semantic": "semantic (DINOv3)"}
#: Fig. 3a and Table I: success (%) of the default LaST 1.0 (VGGT-Ω registers, lambda_lat 0.1, F 4,
#: decoupled mask, 4D-RoPE, MoE), averaged over RLBench's ten tasks
PAPER_SR_DEFAULT = PAPER["fig3a_sr"]["geometry_registers"]
#: Fig. 3a and Table IV (lambda_lat 0): success (%) without latent supervision
PAPER_SR_NO_LATENT = PAPER["fig3a_sr"]["none"]
#: one change each against the default: our ablation -> (the claim, the paper's success (%), its source)
PAPER_ABLATIONS = {
    "coupled": ("Fig. 3c: decoupled mask beats the coupled one", PAPER["fig3c_mask_sr"]["coupled"], "Fig. 3c"),
    "lambda_1.0": ("Table IV: lambda_lat 0.1 beats 1.0", PAPER["table_iv_lambda_sr"]["1.0"], "Table IV"),
    "rope_1d": ("Fig. 3e: 4D-RoPE beats 1D-RoPE", PAPER["fig3e_rope_sr"]["1d"], "Fig. 3e"),
}
#: Table VI, the LaST 1.0 row: success (%) on "Put Object in Bag" per condition, under our names (the
#: paper's "background" OOD scatters distractors, our ``distractors`` axis; its position OOD has no
#: counterpart in the sim, and our texture-and-lighting ``background`` axis none in the paper)
PAPER_OOD_SR = {ours: PAPER["table_vi_sr"][PAPER_OOD_NAME[ours]] for ours in ("original", "object", "distractors")}

# ----------------------------------------------------------------------------------
# our side: which rows stand in for the paper's, and the thresholds of the verdicts

#: row 1 agrees when the registers' probe error is below this fraction of the mean's error, and is
#: partly true from there up to :data:`PROBE_PARTLY_BELOW` (the claim's text spells both out)
PROBE_AGREES_BELOW = 0.5
PROBE_PARTLY_BELOW = 0.9
#: the OOD conditions of row 6, in the order the row lists them
OOD_CONDITIONS = ("object", "distractors", "background")
#: row 6 agrees when every OOD condition keeps this fraction of the original success
OOD_KEPT_FRACTION = 0.5

Row = Mapping[str, Any]

# ----------------------------------------------------------------------------------
# the numbers of one run


def _number(row: Row | None, key: str) -> float | None:
    """``row[key]`` as a float when it is a finite number (not a bool), else None."""
    value = (row or {}).get(key)
    is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
    return float(value) if is_number and math.isfinite(value) else None


@dataclass(frozen=True)
class ProbeNumbers:
    """What one run of the notebook saved: the rows of its tables by variant (``core``,
    ``ablations``) or by condition (``generalization``), empty where a table's file is missing,
    the study's settings (``ProbeStudy`` as a dict) and whether it was a quick run."""

    core: Mapping[str, Row]
    ablations: Mapping[str, Row]
    generalization: Mapping[str, Row]
    study: Mapping[str, Any]
    quick: bool | None = None

    @property
    def eval_episodes(self) -> float | None:
        """Rollouts per cell, for rows that do not record their own."""
        return _number(self.study, "eval_episodes")


def _rows_by(path: Path, key: str) -> dict[str, Row]:
    if not path.is_file():
        return {}
    return {row[key]: row for row in json.loads(path.read_text())["rows"]}


def load(figure_dir: str | os.PathLike) -> ProbeNumbers:
    """The numbers files of one run from its figure folder (``summary.json`` must be there)."""
    folder = Path(figure_dir)
    summary = json.loads((folder / "summary.json").read_text())
    return ProbeNumbers(core=_rows_by(folder / "core_table.json", "variant"),
                        ablations=_rows_by(folder / "ablation_table.json", "variant"),
                        generalization=_rows_by(folder / "generalization_table.json", "condition"),
                        study=summary["study"], quick=summary.get("quick"))


# ----------------------------------------------------------------------------------
# text of the measured values


def _text(value: float | None, fmt: str = ".2f") -> str:
    return "n/a" if value is None else format(value, fmt)


def _rate(row: Row | None, episodes: float | None) -> Rate:
    """A row's closed-loop success as a :class:`Rate` over its own rollouts (else
    ``episodes``); no trials when the row has no success rate or no count."""
    rate = _number(row, "sr")
    count = _number(row, "eval_episodes") or episodes
    if rate is None or not count:
        return Rate(0, 0)
    return Rate(round(rate * count), int(count))


def _success_text(row: Row | None, episodes: float | None) -> str:
    """A row's success as "k/n [lo, hi]" over its own rollouts (else ``episodes``), as a
    percentage when neither count is known, "n/a" when it has no success rate."""
    rate = _number(row, "sr")
    if rate is None:
        return "n/a"
    counted = _rate(row, episodes)
    return counted.text() if counted.measured else f"{100 * rate:.0f} %"


def _better(row: Row, other: Row, episodes: float | None) -> tuple[str, str]:
    """Is the policy of ``row`` better than that of ``other``? By closed-loop success where the
    Wilson intervals separate them (:func:`~wamlab.studies.findings.rate_above`), else by
    open-loop action MSE (not comparable when either MSE is missing); the verdict with the
    comparison as text."""
    rate, other_rate = _rate(row, episodes), _rate(other, episodes)
    both_rolled_out = rate.measured and other_rate.measured
    success = f"SR {_success_text(row, episodes)} vs {_success_text(other, episodes)}"
    by_success = rate_above(rate, other_rate)
    if by_success in (AGREES, DISAGREES):
        return by_success, success
    mse, other_mse = _number(row, "open_loop_mse"), _number(other, "open_loop_mse")
    verdict = (NOT_COMPARABLE if mse is None or other_mse is None
               else ordering({"ours": mse, "other": other_mse}, ("ours", "other")))
    text = f"open-loop MSE {_text(mse, '.4f')} vs {_text(other_mse, '.4f')}"
    return verdict, text + (f"; {success} (within noise)" if both_rolled_out else "")


def _paper_vs_default(paper_sr: float) -> str:
    return f"SR {PAPER_SR_DEFAULT:.1f} vs {paper_sr:.1f} %"


# ----------------------------------------------------------------------------------
# the claims, one function per row (or pair of rows) of the docstring's list


def _geometry_of_predicted_latents(numbers: ProbeNumbers) -> list[Claim]:
    """Row 1, Table III: do the predicted register latents hold end-effector-to-object geometry
    (on held-out episodes, against predicting the mean)?"""
    registers = numbers.core["geometry_registers"]
    latent_cm, mean_cm = _number(registers, "probe_latent_cm"), _number(registers, "probe_mean_baseline_cm")
    ratio = latent_cm / mean_cm if latent_cm is not None and mean_cm else None
    verdict = holds(ratio is not None and ratio < PROBE_AGREES_BELOW,
                    partly=ratio is not None and PROBE_AGREES_BELOW <= ratio < PROBE_PARTLY_BELOW)
    return [Claim(f"Table III: probe error of the predicted register latents on held-out episodes (predicting the "
                  f"mean: {_text(mean_cm)} cm; agrees below half of it, partly below 90 % of it)",
                  latent_cm if latent_cm is not None else "n/a", PAPER_PROBE_CM["registers"], verdict,
                  "Table III (RLBench)", unit="cm", fmt=".2f")]


def _target_ranking(numbers: ProbeNumbers) -> list[Claim]:
    """Row 2, Table III: the latent targets ranked by the probe error of their predicted latents."""
    probe_cm = {short: _number(numbers.core.get(variant), "probe_latent_cm") for variant, short in TARGETS.items()}
    if any(value is None for value in probe_cm.values()):
        return []
    ours = " < ".join(f"{name} {probe_cm[name]:.2f}" for name in sorted(probe_cm, key=probe_cm.get))
    paper_order = sorted(PAPER_PROBE_CM, key=PAPER_PROBE_CM.get)
    paper = " < ".join(f"{PAPER_TARGET_LABELS[name]} {PAPER_PROBE_CM[name]:.2f}" for name in paper_order)
    return [Claim("Table III: latent targets ranked by probe error of their predicted latents (best first)",
                  ours, paper, ordering(probe_cm, paper_order), "Table III")]


def _default_success(numbers: ProbeNumbers) -> list[Claim]:
    """Row 3, Fig. 3a / Table I: closed-loop success of the default policy (and the best of all
    variants, for scale)."""
    registers = numbers.core["geometry_registers"]
    rate = _number(registers, "sr")
    if rate is None:
        return []
    counted = _rate(registers, numbers.eval_episodes)
    best = max((_number(row, "sr") or 0.0) for row in [*numbers.core.values(), *numbers.ablations.values()])
    return [Claim(f"Fig. 3a: closed-loop success of the default LaST policy (registers; best of all variants: "
                  f"{100 * best:.0f} %)",
                  f"{_success_text(registers, numbers.eval_episodes)} ({100 * rate:.0f} %)",
                  f"{PAPER_SR_DEFAULT:.1f} % (RLBench, 10 tasks)",
                  rate_reproduced(counted, PAPER_SR_DEFAULT / 100) if counted.measured
                  else reproduced(100 * rate, PAPER_SR_DEFAULT),
                  "Fig. 3a, Table I")]


def _latent_supervision(numbers: ProbeNumbers) -> list[Claim]:
    """Rows 4: the registers target against no latent supervision (lambda_lat 0), in the policy's
    actions (Fig. 3a / Table IV) and in the geometry its action tokens hold (§IV-A: the
    regularizer "injects geometric priors within the policy representation")."""
    registers, no_latent = numbers.core["geometry_registers"], numbers.core.get("none")
    if no_latent is None:
        return []
    better, text = _better(registers, no_latent, numbers.eval_episodes)
    action_cm, action_cm_no_latent = _number(registers, "probe_action_cm"), _number(no_latent, "probe_action_cm")
    adds_geometry = (NOT_COMPARABLE if action_cm is None or action_cm_no_latent is None
                     else ordering({"registers": action_cm, "none": action_cm_no_latent}, ("registers", "none")))
    return [Claim("Fig. 3a / Table IV: registers latent target beats no latent supervision (lambda 0)", text,
                  _paper_vs_default(PAPER_SR_NO_LATENT), better, "Fig. 3a, Table IV"),
            Claim("latent supervision adds geometry to the action pathway: probe of the action tokens, registers vs "
                  "no latent", f"{_text(action_cm)} vs {_text(action_cm_no_latent)} cm", "qualitative (no number)",
                  adds_geometry, "§IV-A results text")]


def _ablations(numbers: ProbeNumbers) -> list[Claim]:
    """Rows 5, Fig. 3c / Table IV / Fig. 3e: the default against each ablation the run trained."""
    default = numbers.ablations.get("geometry_registers", numbers.core["geometry_registers"])
    out = []
    for name, (what, paper_sr, source) in PAPER_ABLATIONS.items():
        if name in numbers.ablations:
            better, text = _better(default, numbers.ablations[name], numbers.eval_episodes)
            out.append(Claim(what, text, _paper_vs_default(paper_sr), better, source))
    return out


def _paper_ood_text() -> str:
    """Table VI's LaST 1.0 row as text: each OOD condition with its drop from the original."""
    original = PAPER_OOD_SR["original"]
    drops = [f"{condition} {sr:.0f} (-{100 * (original - sr) / original:.0f} %)"
             for condition, sr in PAPER_OOD_SR.items() if condition != "original"]
    return ", ".join([f"original {original:.0f}", *drops])


def _kept_verdict(ood: Rate, base: Rate) -> str:
    """Does a condition keep :data:`OOD_KEPT_FRACTION` of the base success? Its Wilson interval
    against the base's scaled by that fraction: agrees when wholly above, disagrees when wholly
    below, else within noise (not comparable when either was not rolled out)."""
    if not (ood.measured and base.measured):
        return NOT_COMPARABLE
    lo, hi = base.interval
    order = compare_intervals(ood.interval, (OOD_KEPT_FRACTION * lo, OOD_KEPT_FRACTION * hi))
    return AGREES if order == ABOVE else DISAGREES if order == BELOW else WITHIN_NOISE


def _generalization(numbers: ProbeNumbers) -> list[Claim]:
    """Row 6, Table VI: is success kept under each OOD condition the run evaluated?"""
    rows = numbers.generalization
    original = _number(rows.get("original"), "sr")
    ood_sr = {condition: _number(rows.get(condition), "sr") for condition in OOD_CONDITIONS if condition in rows}
    if original is None or not ood_sr:
        return []
    text = ", ".join(f"{condition} {_success_text(rows[condition], numbers.eval_episodes)}"
                     for condition in ["original", *ood_sr])
    if original > 0:
        base = _rate(rows["original"], numbers.eval_episodes)
        verdict = all_of([_kept_verdict(_rate(rows[condition], numbers.eval_episodes), base) for condition in ood_sr])
    else:
        text += " (no success at the base, so no drop to measure)"
        verdict = NOT_COMPARABLE
    return [Claim("Table VI: success kept under OOD (agrees if every condition's interval lies above half the base's)", text,
                  _paper_ood_text(), verdict, "Table VI (real robot)")]


def claims(numbers: ProbeNumbers) -> list[Claim]:
    """The notebook's measured-vs-paper rows (the module docstring's list) from :func:`load`'s
    numbers."""
    return [*_geometry_of_predicted_latents(numbers), *_target_ranking(numbers), *_default_success(numbers),
            *_latent_supervision(numbers), *_ablations(numbers), *_generalization(numbers)]
