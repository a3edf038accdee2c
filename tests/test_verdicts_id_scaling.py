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
from wamlab.studies.findings import AGREES, DISAGREES, FINDING_JSON, PARTLY, WITHIN_NOISE, Claim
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
    assert [c.verdict for c in found] == [AGREES] * 6  # the five claims and video's steeper log-log slope
    assert found[3].ours == "flow lower at 3/3 fractions, within noise at 0, higher at 0; 6/6 run pairs"
    assert "smallest fraction of this run" not in found[0].what


def test_a_gap_that_grows_with_data_disagrees(tmp_path):
    # the committed run's shape: no gap at 1 %, then a gap that widens past the paper's 1-2 %
    folder = _save_run(tmp_path, _errors(flow=[0.91, 0.56, 0.40], video=[0.90, 0.58, 0.46]))
    found = verdicts.claims(verdicts.load(folder))
    assert [c.verdict for c in found] == [DISAGREES, DISAGREES, DISAGREES, PARTLY, AGREES, DISAGREES]
    assert found[3].ours.endswith("; 4/6 run pairs")


def test_video_better_everywhere_and_rising_errors_disagree(tmp_path):
    folder = _save_run(tmp_path, _errors(flow=[0.5, 0.6, 0.7], video=[0.4, 0.5, 0.6]))
    found = verdicts.claims(verdicts.load(folder))
    assert [c.verdict for c in found] == [DISAGREES] * 6
    assert found[3].ours.endswith("; 0/6 run pairs")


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
    assert large.ours == "2.0 % [2.0, 2.0] at 10 %, 10.0 % [10.0, 10.0] at 100 %"  # seeds share the gap
    assert large.verdict == PARTLY


def test_a_quick_run_compares_its_smallest_fraction_and_says_so(tmp_path):
    folder = _save_run(tmp_path, _errors(flow=[0.39, 0.297], video=[0.5, 0.3], fractions=(0.1, 1.0)),
                       seeds=(0,), quick=True)
    numbers = verdicts.load(folder)
    found = verdicts.claims(numbers)
    assert len(found) == 5
    assert "at 10 % of the data (the smallest fraction of this run; the paper's is 1 %)" in found[0].what
    assert found[1].ours == "1.0 % (1 seed) at 100 %"
    assert [c.verdict for c in found] == [AGREES] * 5
    assert verdicts.run_context(numbers) == {
        "seeds": "0", "training windows": "10 % = 20, 100 % = 200", "steps": "10 %: 40, 100 %: 80",
        "held-out windows": 40, "runs whose best checkpoint is the last": "4/4", "error": verdicts.ERROR_NOTE,
        "quick": True}


# runs trained to a held-out plateau, as study.run_on_windows records them

PLATEAU_FRACTIONS = (0.01, 0.03, 0.1, 0.3, 1.0)
TRAIN_WINDOWS = 2000


def _save_plateau_run(folder: Path, errors: dict[tuple[str, float], list[float]], not_converged=()) -> Path:
    """Save ``{(condition, fraction): [min error of seed 0, 1, ...]}`` as the notebook saves runs
    trained to a plateau (``not_converged``: the (condition, fraction, seed) runs that reached
    the cap still improving)."""
    rows = []
    for (condition, fraction), per_seed in errors.items():
        for seed, error in enumerate(per_seed):
            open_run = (condition, fraction, seed) in not_converged
            rows.append({"condition": condition, "fraction": fraction, "seed": seed,
                         "n_train_windows": max(1, round(TRAIN_WINDOWS * fraction)), "n_test_windows": 240,
                         "step_cap": 4000, "stop_step": 4000 if open_run else 1100,
                         "best_step": 4000 if open_run else 600,
                         "stop_reason": "max_steps" if open_run else "plateau", "converged": not open_run,
                         "min_error": error, "final_error": error * 1.01})
    save_numbers(rows, "id_scaling_runs", folder)
    fractions = sorted({f for _, f in errors})
    seeds = sorted({r["seed"] for r in rows})
    save_numbers({"quick": False, "seeds": seeds, "fractions": fractions,
                  "n_train_windows": {str(f): max(1, round(TRAIN_WINDOWS * f)) for f in fractions},
                  "n_test_windows": 240, **study.summarise(rows), "wall_s": 1.0}, "summary", folder)
    return folder


def _paper_like(seeds=5) -> dict[tuple[str, float], list[float]]:
    """Video's error a power law of the training windows, flow's lower by the paper's gap at 1 % and
    by 1.5-2 % above 10 %; each seed scales both signals alike, and flow by a little more."""
    gaps = dict(zip(PLATEAU_FRACTIONS, (verdicts.PAPER_GAP_AT_1PCT, 0.08, 0.02, 0.015, 0.015)))
    out = {}
    for f in PLATEAU_FRACTIONS:
        video = 0.074 * (TRAIN_WINDOWS * f / 20) ** -0.3
        scale = [1 + 0.02 * (s - 2) for s in range(seeds)]
        out[("video", f)] = [video * k for k in scale]
        out[("flow", f)] = [video * (1 - gaps[f]) * k * (1 + 0.001 * (s - 2)) for s, k in enumerate(scale)]
    return out


def test_a_paper_like_run_of_converged_probes_agrees_on_every_claim(tmp_path):
    numbers = verdicts.load(_save_plateau_run(tmp_path, _paper_like()))
    found = verdicts.claims(numbers)
    assert [c.verdict for c in found] == [AGREES] * 7
    assert found[-1].ours == "0/50 not converged"
    assert "[" in found[0].ours and "over 5 seeds" in found[0].ours
    context = verdicts.run_context(numbers)
    assert context["step cap"] == "4000" and context["not converged"] == "0/50"
    assert context["stop steps (min-max)"].startswith("1 %: 1100-1100")
    assert context["interval"] == "95 % student-t over seeds"


def test_a_run_that_reached_its_cap_still_improving_disagrees(tmp_path):
    folder = _save_plateau_run(tmp_path, _paper_like(), not_converged={("flow", 1.0, 2), ("video", 0.3, 4)})
    claim = verdicts.claims(verdicts.load(folder))[-1]
    assert claim.what.endswith("(not converged)")
    assert claim.verdict == DISAGREES
    assert claim.ours == "2/50 not converged (video 30 % seed 4; flow 100 % seed 2)"


def test_a_gap_whose_interval_over_seeds_includes_zero_is_within_noise(tmp_path):
    errors = _paper_like()
    # at 1 %: flow below video in some seeds and above in others, mean gap near 0
    errors[("video", 0.01)] = [0.60, 0.50, 0.55, 0.55, 0.55]
    errors[("flow", 0.01)] = [0.50, 0.60, 0.55, 0.45, 0.64]
    found = verdicts.claims(verdicts.load(_save_plateau_run(tmp_path, errors)))
    assert found[0].verdict == WITHIN_NOISE
    assert found[3].verdict == PARTLY  # flow lower at 4 fractions, within noise at 1 %
    assert found[3].ours.startswith("flow lower at 4/5 fractions, within noise at 1, higher at 0")


def test_one_seed_reads_the_point_values(tmp_path):
    one_seed = {k: v[:1] for k, v in _paper_like().items()}
    found = verdicts.claims(verdicts.load(_save_plateau_run(tmp_path, one_seed)))
    assert [c.verdict for c in found] == [AGREES] * 7
    assert "(1 seed)" in found[0].ours
