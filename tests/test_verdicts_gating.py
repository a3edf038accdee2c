"""The verdicts of notebook 05 (wamlab.studies.verdicts.gating): the committed full run's claims
recomputed from its numbers files, and synthetic numbers files (written as the notebook writes
them) whose claims must come out "agrees", "disagrees" or "not comparable"."""

from __future__ import annotations

import ast
import json
from dataclasses import asdict
from pathlib import Path

import pytest

from wamlab.studies.findings import AGREES, DISAGREES, FINDING_JSON, NOT_COMPARABLE, PARTLY
from wamlab.studies.verdicts import gating as verdicts
from wamlab.viz.save import save_numbers

REPO = Path(__file__).resolve().parents[1]
FULL_RUN = REPO / "figures" / "05_gating_transitions"
HORIZON_TASKS = {"2-subtask": "MovePick", "3-subtask": "PickMovePlace", "4-subtask": "MovePickMovePlace"}
SEGMENTS = ("walk to the table", "pick", "carry to the goal", "put in the goal")
CURVE_STEPS = (100, 200, 300)
TRIALS = 4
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


def write_run(folder, *, success, curve, rise_gate, detection):
    """The numbers files of a run, saved with ``save_numbers`` like the notebook does.

    ``success``: ``{method: (SR % at 2, 3, 4 subtasks)}``; ``curve``: ``{method: SR % per
    step of CURVE_STEPS}``; ``rise_gate``: RISE's mean manipulation gate per training segment;
    ``detection``: transition_detection rows (empty: the notebook's placeholder row)."""
    study = {"data": {"episodes": 8, "per_subtask": {str(k): 2 for k in range(4)}, "instructions": []},
             "config": {"seed": 0, "train_steps": 30, "trials": TRIALS, "tolerance": TOLERANCE},
             "delta": 0.7, "window": 5}
    save_numbers(study, "study_config", folder)
    rows = []
    for i, (horizon, task) in enumerate(HORIZON_TASKS.items()):
        row = {"horizon": horizon, "task": task}
        for method, rates in success.items():
            row.update({method: rates[i], f"{method} TP": rates[i], f"{method} trials": TRIALS})
        rows.append(row)
    average = {"horizon": "Average", "task": ""}
    for method, rates in success.items():
        average.update({method: sum(rates) / len(rates), f"{method} TP": sum(rates) / len(rates),
                        f"{method} trials": TRIALS * len(rates)})
    save_numbers([*rows, average], "success_by_horizon", folder)
    save_numbers([{"method": method, "step": step, "task": "MovePick", "trials": TRIALS,
                   "successes": round(rate * TRIALS / 100), "SR": rate, "TP": rate}
                  for method, rates in curve.items() for step, rate in zip(CURVE_STEPS, rates)],
                 "success_vs_steps", folder)
    segments = [{"method": method, "segment": k, "name": name, "frames": 24, "gate_manip": gate, "pseudo_manip": gate}
                for method in ("RISE w/o warm-up", "RISE") for k, (name, gate) in enumerate(zip(SEGMENTS, rise_gate))]
    save_numbers(segments, "gate_by_training_segment", folder)
    save_numbers(detection or [{"method": "-"}], "transition_detection", folder)
    return folder


PAPER_LIKE = {
    "success": {"GR00T": (70, 75, 65), "RISE w/o warm-up": (80, 85, 80), "RISE (energy-guided only)": (60, 50, 40),
                "RISE": (90, 90, 80)},
    "curve": {"GR00T": (25, 50, 75), "RISE": (50, 75, 100)},
    "rise_gate": (0.05, 0.9, 0.1, 0.85),
    "detection": [_detection_row("RISE w/o warm-up", "offline", 10, 1, 1),
                  _detection_row("RISE", "closed loop", 8, 8, 7)],
}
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
    assert claims[0].ours == pytest.approx(260 / 3) and claims[3].ours == "3/3"


def test_reversed_numbers_disagree(tmp_path):
    assert _verdicts(write_run(tmp_path, **REVERSED)) == [DISAGREES] * 7


def test_ties_do_not_count_as_rise_ahead(tmp_path):
    """RISE equal to GR00T at a checkpoint does not beat it; the gate split only in the segment
    means is partly."""
    run = {**PAPER_LIKE, "curve": {"GR00T": (25, 50, 75), "RISE": (50, 50, 100)}, "rise_gate": (0.05, 0.9, 0.6, 0.7)}
    claims = verdicts.claims(verdicts.load(write_run(tmp_path, **run)))
    assert (claims[3].ours, claims[3].verdict) == ("2/3", PARTLY)
    assert claims[4].verdict == PARTLY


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
