"""The verdict of notebook 03 (wamlab.studies.verdicts.id_scaling): the committed full run's
numbers give exactly its committed finding.json, and synthetic numbers, saved the way the
notebook saves them, give the verdicts they must."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from wamlab.codekey import module_closure
from wamlab.studies import id_scaling as study
from wamlab.studies.findings import AGREES, DISAGREES, FINDING_JSON, PARTLY, Claim
from wamlab.studies.verdicts import id_scaling as verdicts
from wamlab.viz.save import save_numbers

COMMITTED_RUN = Path(__file__).resolve().parents[1] / "figures" / "03_inverse_dynamics_scaling"
CLAIM_FIELDS = [f.name for f in dataclasses.fields(Claim)]


def test_the_committed_run_gives_its_committed_finding():
    committed = json.loads((COMMITTED_RUN / FINDING_JSON).read_text())
    numbers = verdicts.load(COMMITTED_RUN)
    ours = [dataclasses.asdict(c) for c in verdicts.claims(numbers)]
    assert all(list(c) == CLAIM_FIELDS for c in committed["claims"])
    assert len(ours) == len(committed["claims"])
    for computed, saved in zip(ours, committed["claims"]):
        for field in CLAIM_FIELDS:
            assert computed[field] == saved[field], f"{saved['what']!r}: {field}"
    assert verdicts.run_context(numbers) == committed["context"]


def test_the_paper_values_are_the_papers():
    claim = verdicts.claims(verdicts.load(COMMITTED_RUN))[0]
    assert claim.paper == "0.058 vs 0.074 (22 % lower)"
    assert verdicts.PAPER_GAP_AT_1PCT == pytest.approx(0.216, abs=1e-3)
    assert verdicts.LARGE_DATA_GAP_BAND == (0.0, 0.03)


def test_the_study_modules_code_key_does_not_follow_its_verdict():
    closure = module_closure(["wamlab.studies.id_scaling"])
    assert not [m for m in closure if m.startswith("wamlab.studies.verdicts")]


def _save_run(folder: Path, errors: dict[tuple[str, float], float], seeds=(0, 1), quick=False) -> Path:
    """Save ``{(condition, fraction): min error}`` (the same for every seed but for a small
    shift common to both conditions) as the notebook saves a run: the rows of
    ``id_scaling_runs`` and ``summary.json`` built by the study's ``summarise``."""
    fractions = sorted({f for _, f in errors})
    rows = []
    for (condition, fraction), error in errors.items():
        for seed in seeds:
            steps = int(40 * (1 + fractions.index(fraction)))
            rows.append({"condition": condition, "fraction": fraction, "seed": seed,
                         "n_train_windows": max(1, round(200 * fraction)), "steps": steps,
                         "min_error": error * (1 + 0.01 * seed), "final_error": error * (1 + 0.01 * seed),
                         "best_step": steps, "n_test_windows": 40})
    save_numbers(rows, "id_scaling_runs", folder)
    summary = study.summarise(rows)
    result = {"quick": quick, "seeds": list(seeds), "fractions": fractions,
              "n_train_windows": {str(f): max(1, round(200 * f)) for f in fractions},
              "n_test_windows": 40, **summary, "wall_s": 1.0}
    save_numbers(result, "summary", folder)
    return folder


def _errors(flow: list[float], video: list[float], fractions=(0.01, 0.1, 1.0)):
    return {**{("flow", f): e for f, e in zip(fractions, flow)},
            **{("video", f): e for f, e in zip(fractions, video)}}


def test_a_run_like_the_papers_agrees_on_every_claim(tmp_path):
    # gaps: 1 - 0.058 / 0.074 (the paper's) at 1 %, 2 % at 10 %, 1 % at 100 %
    folder = _save_run(tmp_path, _errors(flow=[0.058, 0.0392, 0.0198], video=[0.074, 0.04, 0.02]))
    found = verdicts.claims(verdicts.load(folder))
    assert [c.verdict for c in found] == [AGREES] * 5
    assert found[3].ours == "6/6"
    assert "smallest fraction of this run" not in found[0].what


def test_a_gap_that_grows_with_data_disagrees(tmp_path):
    # the committed run's shape: no gap at 1 %, then a gap that widens past the paper's 1-2 %
    folder = _save_run(tmp_path, _errors(flow=[0.91, 0.56, 0.40], video=[0.90, 0.58, 0.46]))
    found = verdicts.claims(verdicts.load(folder))
    assert [c.verdict for c in found] == [DISAGREES, DISAGREES, DISAGREES, PARTLY, AGREES]
    assert found[3].ours == "4/6"


def test_video_better_everywhere_and_rising_errors_disagree(tmp_path):
    folder = _save_run(tmp_path, _errors(flow=[0.5, 0.6, 0.7], video=[0.4, 0.5, 0.6]))
    found = verdicts.claims(verdicts.load(folder))
    assert [c.verdict for c in found] == [DISAGREES] * 5
    assert found[3].ours == "0/6"


@pytest.mark.parametrize(("flow_at_1pct", "verdict"), [
    (0.88, AGREES),  # a 12 % gap: more than half the paper's gap above the 2 % floor
    (0.95, PARTLY),  # 5 %: above the floor, short of half the paper's gap
    (0.99, DISAGREES),  # 1 %: no more than the paper's large-data gap
])
def test_the_small_data_gap_is_judged_against_half_the_papers(tmp_path, flow_at_1pct, verdict):
    folder = _save_run(tmp_path, _errors(flow=[flow_at_1pct, 0.49, 0.3], video=[1.0, 0.5, 0.305]))
    assert verdicts.claims(verdicts.load(folder))[0].verdict == verdict


def test_a_large_data_gap_inside_and_outside_the_band_is_partly(tmp_path):
    folder = _save_run(tmp_path, _errors(flow=[0.7, 0.49, 0.27], video=[1.0, 0.5, 0.3]))
    large = verdicts.claims(verdicts.load(folder))[1]
    assert large.ours == "2.0 % at 10 %, 10.0 % at 100 %"
    assert large.verdict == PARTLY


def test_a_quick_run_compares_its_smallest_fraction_and_says_so(tmp_path):
    folder = _save_run(tmp_path, _errors(flow=[0.39, 0.297], video=[0.5, 0.3], fractions=(0.1, 1.0)),
                       seeds=(0,), quick=True)
    numbers = verdicts.load(folder)
    found = verdicts.claims(numbers)
    assert len(found) == 5
    assert "at 10 % of the data (the smallest fraction of this run; the paper's is 1 %)" in found[0].what
    assert found[1].ours == "1.0 % at 100 %"
    assert [c.verdict for c in found] == [AGREES] * 5
    assert verdicts.run_context(numbers) == {
        "seeds": "0", "training windows": "10 % = 20, 100 % = 200", "steps": "10 %: 40, 100 %: 80",
        "held-out windows": 40, "runs whose best checkpoint is the last": "4/4", "error": verdicts.ERROR_NOTE,
        "quick": True}
