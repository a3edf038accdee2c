"""The verdicts of notebook 05 (wamlab.studies.verdicts.gating): the committed full run's claims
recomputed from its numbers files, and synthetic numbers files (written as the notebook writes
them) whose claims must come out "agrees", "disagrees", "partly", "within noise" or "not
comparable". The success claims read Wilson 95 % intervals, so the synthetic runs use 40 rollouts
per (method, horizon) and per (method, checkpoint), enough for the paper-like and reversed rates
below to separate; the few-rollout runs check that overlapping intervals stay within noise."""

from __future__ import annotations

import ast
import json
from dataclasses import asdict
from pathlib import Path

import pytest

from wamlab.studies.findings import (
    AGREES,
    DISAGREES,
    FINDING_JSON,
    NOT_COMPARABLE,
    PARTLY,
    WITHIN_NOISE,
)
from wamlab.studies.verdicts import gating as verdicts
from wamlab.viz.save import save_numbers

REPO = Path(__file__).resolve().parents[1]
FULL_RUN = REPO / "figures" / "05_gating_transitions"
HORIZON_TASKS = {"2-subtask": "MovePick", "3-subtask": "PickMovePlace", "4-subtask": "MovePickMovePlace"}
SEGMENTS = ("walk to the table", "pick", "carry to the goal", "put in the goal")
CURVE_STEPS = (100, 200, 300)
TRIALS = 40
TOLERANCE = 20


def test_committed_full_run_round_trips():
    committed = json.loads((FULL_RUN / FINDING_JSON).read_text())
    recomputed = [asdict(c) for c in verdicts.claims(verdicts.load(FULL_RUN))]
    assert [c["what"] for c in recomputed] == [c["what"] for c in committed["claims"]]
    for ours, saved in zip(recomputed, committed["claims"]):
        assert ours == saved  # every field: what, ours, paper, verdict, source, unit, fmt, timing
    assert committed["context"]["paper"] == verdicts.PAPER_SETUP


def _detection_row(method, mode, boundaries, detections, matched):
    """A transition_detection row as wamlab.studies.gating.detection_scores builds it."""
    return {"method": method, "mode": mode, "rollouts": 12, "boundaries": boundaries, "detections": detections,
            "matched": matched, "precision": matched / detections if detections else None,
            "recall": matched / boundaries if boundaries else None, "mean_lag_steps": 1.0 if matched else None}


def training_record(converged, stop_step=2000, step_cap=4000):
    """A training record as wamlab.studies.gating.training_record builds it (``converged``:
    True after a plateau stop, False at the cap while improving, None without validation)."""
    reason = {True: "plateau", False: "max_steps", None: "max_steps"}[converged]
    curve = [] if converged is None else [{"step": s, "train_loss": 1.0 / s, "val_loss": 1.1 / s}
                                          for s in range(100, stop_step + 1, 100)]
    return {"step_cap": step_cap, "stop_step": stop_step, "best_step": stop_step if curve else None,
            "best_val_loss": curve[-1]["val_loss"] if curve else None, "stop_reason": reason,
            "converged": converged, "tested_checkpoint": f"best_{stop_step:08d}", "curve": curve}


def write_run(folder, *, success, curve, rise_gate, detection, trials=TRIALS, training=None):
    """The numbers files of a run, saved with ``save_numbers`` like the notebook does.

    ``success``: ``{method: (SR % at 2, 3, 4 subtasks)}``; ``curve``: ``{method: SR % per
    step of CURVE_STEPS}``; ``rise_gate``: RISE's mean manipulation gate per training segment;
    ``detection``: transition_detection rows (empty: the notebook's placeholder row); ``trials``:
    rollouts per (method, horizon) and per (method, checkpoint); ``training``: ``{method:
    training record}`` (None: no ``training.json``, as in a run that saved no records)."""
    study = {"data": {"episodes": 8, "per_subtask": {str(k): 2 for k in range(4)}, "instructions": []},
             "config": {"seed": 0, "train_steps": 30, "trials": trials, "tolerance": TOLERANCE},
             "delta": 0.7, "window": 5}
    save_numbers(study, "study_config", folder)
    rows = []
    for i, (horizon, task) in enumerate(HORIZON_TASKS.items()):
        row = {"horizon": horizon, "task": task}
        for method, rates in success.items():
            row.update({method: rates[i], f"{method} TP": rates[i], f"{method} trials": trials})
        rows.append(row)
    average = {"horizon": "Average", "task": ""}
    for method, rates in success.items():
        average.update({method: sum(rates) / len(rates), f"{method} TP": sum(rates) / len(rates),
                        f"{method} trials": trials * len(rates)})
    save_numbers([*rows, average], "success_by_horizon", folder)
    save_numbers([{"method": method, "step": step, "task": "MovePick", "trials": trials,
                   "successes": round(rate * trials / 100), "SR": rate, "TP": rate}
                  for method, rates in curve.items() for step, rate in zip(CURVE_STEPS, rates)],
                 "success_vs_steps", folder)
    segments = [{"method": method, "segment": k, "name": name, "frames": 24, "gate_manip": gate, "pseudo_manip": gate}
                for method in ("RISE w/o warm-up", "RISE") for k, (name, gate) in enumerate(zip(SEGMENTS, rise_gate))]
    save_numbers(segments, "gate_by_training_segment", folder)
    save_numbers(detection or [{"method": "-"}], "transition_detection", folder)
    if training is not None:
        save_numbers(training, "training", folder)
    return folder


# pooled over the horizons (3 x 40 rollouts): RISE 116/120 [0.917, 0.987], RISE w/o warm-up 92/120
# [0.683, 0.833], GR00T 60/120 [0.412, 0.588] -- each interval above the next, and RISE's and GR00T's
# low bounds above half the paper's 87.3 and 73.6 %; per checkpoint (40 rollouts) RISE 24/40
# [0.446, 0.737], 32/40 [0.652, 0.895], 40/40 [0.912, 1] over GR00T 4/40 [0.040, 0.231], 12/40
# [0.181, 0.454], 20/40 [0.352, 0.648]
PAPER_LIKE = {
    "success": {"GR00T": (55, 50, 45), "RISE w/o warm-up": (80, 75, 75), "RISE (energy-guided only)": (60, 50, 40),
                "RISE": (100, 95, 95)},
    "curve": {"GR00T": (10, 30, 50), "RISE": (60, 80, 100)},
    "rise_gate": (0.05, 0.9, 0.1, 0.85),
    "detection": [_detection_row("RISE w/o warm-up", "offline", 10, 1, 1),
                  _detection_row("RISE", "closed loop", 8, 8, 7)],
}
# RISE and GR00T 0/120 [0, 0.031] (wholly below half the paper's rates, from 0), under RISE w/o
# warm-up's 10/120 [0.046, 0.147]; at the first checkpoint RISE 0/40 [0, 0.088] under GR00T's
# 10/40 [0.142, 0.402]
REVERSED = {
    "success": {"GR00T": (0, 0, 0), "RISE w/o warm-up": (25, 0, 0), "RISE (energy-guided only)": (0, 0, 0),
                "RISE": (0, 0, 0)},
    "curve": {"GR00T": (25, 50, 75), "RISE": (0, 50, 25)},
    "rise_gate": (0.9, 0.1, 0.8, 0.2),
    "detection": [_detection_row("RISE w/o warm-up", "offline", 10, 9, 9),
                  _detection_row("RISE", "closed loop", 8, 2, 2)],
}


def _verdicts(folder):
    return [c.verdict for c in verdicts.claims(verdicts.load(folder))]


def test_paper_like_numbers_agree(tmp_path):
    claims = verdicts.claims(verdicts.load(write_run(tmp_path, **PAPER_LIKE)))
    assert [c.verdict for c in claims] == [AGREES] * 7, [(c.what, c.verdict) for c in claims]
    assert [c.source for c in claims] == ["Table I (Average)", "Table I (Average)", "Table I", "Fig. 5, §V-E",
                                          "§IV-C, Fig. 7", "Fig. 7, §V-F", "§V-F"]
    assert [c.paper for c in claims[:3]] == [87.3, 73.6, "87.3 / 84.5 / 73.6 %"]
    assert [c.ours for c in claims[:4]] == ["116/120 [92, 99] %", "60/120 [41, 59] %",
                                            "116/120 [92, 99] % / 92/120 [68, 83] % / 60/120 [41, 59] %",
                                            "above at 3/3, below at 0"]


def test_reversed_numbers_disagree(tmp_path):
    assert _verdicts(write_run(tmp_path, **REVERSED)) == [DISAGREES] * 7


def test_ties_do_not_count_as_rise_ahead(tmp_path):
    """RISE equal to GR00T at a checkpoint (12/40 each) does not beat it: above at the other two
    only is partly; the gate split only in the segment means is partly."""
    run = {**PAPER_LIKE, "curve": {"GR00T": (10, 30, 50), "RISE": (60, 30, 100)}, "rise_gate": (0.05, 0.9, 0.6, 0.7)}
    claims = verdicts.claims(verdicts.load(write_run(tmp_path, **run)))
    assert (claims[3].ours, claims[3].verdict) == ("above at 2/3, below at 0", PARTLY)
    assert claims[4].verdict == PARTLY


def test_few_rollouts_are_within_noise(tmp_path):
    """4 rollouts per cell: the point estimates rank as the paper does and RISE leads at every
    checkpoint, but the intervals overlap. Pooled over the horizons RISE 6/12 [0.254, 0.746] and
    GR00T 3/12 [0.089, 0.532] straddle half the paper's rates (0.437, 0.368) and overlap RISE w/o
    warm-up's 5/12 [0.193, 0.680]; per checkpoint RISE 3/4 [0.301, 0.954], 3/4, 4/4 [0.510, 1]
    overlap GR00T 1/4 [0.046, 0.699], 2/4 [0.150, 0.850], 2/4."""
    run = {**PAPER_LIKE, "success": {"GR00T": (25, 25, 25), "RISE w/o warm-up": (50, 50, 25),
                                     "RISE (energy-guided only)": (25, 25, 25), "RISE": (50, 50, 50)},
           "curve": {"GR00T": (25, 50, 50), "RISE": (75, 75, 100)}}
    claims = verdicts.claims(verdicts.load(write_run(tmp_path, **run, trials=4)))
    assert [c.verdict for c in claims[:4]] == [WITHIN_NOISE] * 4
    assert [c.ours for c in claims[:4]] == ["6/12 [25, 75] %", "3/12 [9, 53] %",
                                            "6/12 [25, 75] % / 5/12 [19, 68] % / 3/12 [9, 53] %",
                                            "above at 0/3, below at 0"]
    assert [c.verdict for c in claims[4:]] == [AGREES] * 3  # the gate claims do not read the rollouts


def test_tied_zero_rates_are_within_noise(tmp_path):
    """Every method 0/10 at every horizon and checkpoint: no comparison of two rates decides
    (the ranking and the curve are within noise), while against the paper 0/30 [0, 0.114] lies
    wholly below half its rates, from 0: disagrees."""
    zeros = (0, 0, 0)
    run = {**PAPER_LIKE, "success": dict.fromkeys(PAPER_LIKE["success"], zeros),
           "curve": {"GR00T": zeros, "RISE": zeros}}
    claims = verdicts.claims(verdicts.load(write_run(tmp_path, **run, trials=10)))
    assert [c.verdict for c in claims[:4]] == [DISAGREES, DISAGREES, WITHIN_NOISE, WITHIN_NOISE]
    assert [c.ours for c in claims[:4]] == ["0/30 [0, 11] %", "0/30 [0, 11] %",
                                            "0/30 [0, 11] % / 0/30 [0, 11] % / 0/30 [0, 11] %",
                                            "above at 0/3, below at 0"]


@pytest.mark.parametrize(("boundaries", "detections", "matched", "expected"), [
    (8, 16, 7, PARTLY),  # finds the boundaries, fires too often
    (8, 4, 4, PARTLY),  # half the boundaries, every detection right
    (8, 0, 0, DISAGREES),  # never fires: no precision
])
def test_rise_transitions_between_reliable_and_failing(tmp_path, boundaries, detections, matched, expected):
    run = {**PAPER_LIKE, "detection": [_detection_row("RISE", "closed loop", boundaries, detections, matched)]}
    claims = verdicts.claims(verdicts.load(write_run(tmp_path, **run)))
    assert claims[5].verdict == expected
    assert claims[5].ours.endswith(" / -") == (detections == 0)
    assert claims[6].verdict == NOT_COMPARABLE  # no offline row for RISE w/o warm-up


def test_no_boundary_reached_is_not_comparable(tmp_path):
    run = {**PAPER_LIKE, "detection": [_detection_row("RISE w/o warm-up", "offline", 0, 0, 0)]}
    claims = verdicts.claims(verdicts.load(write_run(tmp_path, **run)))
    assert [(c.ours, c.verdict) for c in claims[5:]] == [("no true boundary reached", NOT_COMPARABLE)] * 2
    claims = verdicts.claims(verdicts.load(write_run(tmp_path / "empty", **{**PAPER_LIKE, "detection": []})))
    assert [c.verdict for c in claims[5:]] == [NOT_COMPARABLE] * 2


def test_a_method_stopped_by_its_cap_while_improving_is_named(tmp_path):
    training = {"GR00T": training_record(True, 2300), "RISE w/o warm-up": training_record(True, 1800),
                "RISE (energy-guided only)": training_record(False, 4000), "RISE": training_record(True, 2900)}
    claims = verdicts.claims(verdicts.load(write_run(tmp_path, **PAPER_LIKE, training=training)))
    assert [c.verdict for c in claims[:7]] == [AGREES] * 7  # the other claims do not read the records
    last = claims[-1]
    assert len(claims) == 8 and last.what == verdicts.NOT_CONVERGED and last.source == "study protocol"
    assert (last.ours, last.paper, last.verdict) == ("1 of 4: RISE (energy-guided only) (stopped at 4000 of 4000)",
                                                     "0", DISAGREES)


def test_every_training_converged_agrees(tmp_path):
    training = {m: training_record(True, 1000 + 500 * i) for i, m in enumerate(PAPER_LIKE["success"])}
    claims = verdicts.claims(verdicts.load(write_run(tmp_path, **PAPER_LIKE, training=training)))
    assert (claims[-1].what, claims[-1].ours, claims[-1].verdict) == (verdicts.NOT_CONVERGED, "0 of 4", AGREES)


def test_convergence_claim_without_records_or_without_validation(tmp_path):
    without = verdicts.load(write_run(tmp_path / "none", **PAPER_LIKE))
    assert without.training is None
    assert verdicts.NOT_CONVERGED not in [c.what for c in verdicts.claims(without)]  # left out, not failed
    unvalidated = {m: training_record(None, 900, 900) for m in PAPER_LIKE["success"]}
    claims = verdicts.claims(verdicts.load(write_run(tmp_path / "unvalidated", **PAPER_LIKE, training=unvalidated)))
    assert (claims[-1].ours, claims[-1].verdict) == ("training reports no convergence", NOT_COMPARABLE)


def test_no_study_module_imports_the_verdicts():
    """A study module is a root of its cached builds' code keys: none imports this package."""
    package = REPO / "wamlab"
    for path in package.rglob("*.py"):
        if (package / "studies" / "verdicts") in path.parents:
            continue
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.startswith("wamlab.studies.verdicts") for n in names), path
