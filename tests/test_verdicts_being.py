"""The verdicts of notebook 06 (wamlab.studies.verdicts.being): the committed full run's
claims round-trip exactly, and synthetic numbers written as the notebook saves them come out
"agrees", "disagrees", "partly", "within noise" and "not comparable" where they must. The
success claims read Wilson 95 % intervals, so the synthetic runs use 40 trials per (method,
task), enough for the paper-like and contrary rates to separate; the few-trial and all-zero runs
check that overlapping intervals stay within noise."""

from __future__ import annotations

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
from wamlab.studies.verdicts import being
from wamlab.viz.save import save_numbers

COMMITTED_RUN = Path(__file__).resolve().parents[1] / "figures" / "06_being_latent_wam"
TASKS = ("MovePick", "PickMovePlace")
TRIALS = 40


def test_committed_run_round_trips():
    committed = json.loads((COMMITTED_RUN / FINDING_JSON).read_text())
    numbers = being.load(COMMITTED_RUN)
    assert [asdict(c) for c in being.claims(numbers)] == committed["claims"]
    assert being.context(numbers) == committed["context"]


def _write_run(folder: Path, *, successes: dict[str, int], progress: dict[str, float],
               prediction: dict[str, tuple[float, float, float]], speedup: float = 8.0,
               cached_ms: float = 6.0, quick: bool = False, trials: int = TRIALS) -> Path:
    """A figure folder as notebook 06 saves it: ``successes`` and ``progress`` per method (the
    same on both tasks, ``trials`` each), ``prediction`` as (head ADE, hands error, latent cos)."""
    cells = [{"method": method, "task": task, "trials": trials, "successes": successes[method],
              "sr": successes[method] / trials, "tp": progress[method]} for method in successes for task in TASKS]
    save_numbers(cells, "eval_cells", folder)
    metrics = {method: {"head_ade_m": head, "head_fde_m": 2 * head, "hands_err_m": hands, "latent_cos": cos}
               for method, (head, hands, cos) in prediction.items()}
    save_numbers({"metrics": metrics, "windows": 12}, "motion_prediction", folder)
    timing = {"cached_query_ms": cached_ms, "recompute_query_ms": cached_ms * speedup,
              "prior_refresh_ms": cached_ms * (speedup - 1), "speedup_x": speedup}
    save_numbers(timing, "cached_prior_timing", folder)
    save_numbers([{"job": "pretrain_full", "loss": 1.0, "steps": 40}, {"job": "being", "loss": 1.0, "steps": 30}],
                 "training", folder)
    save_numbers({"quick": quick, "seed": 3, "trials_per_cell": trials, "timing": timing}, "summary", folder)
    return folder


def _verdicts(folder: Path) -> dict[str, str]:
    return {c.what: c.verdict for c in being.claims(being.load(folder))}


# Being 40/80 [0.393, 0.607]: wholly above half the paper's 7/15 (0.233) and above the flow DiT's
# 8/80 [0.051, 0.185]
PAPER_LIKE = {
    "successes": {"being": 20, "flow_dit": 4, "being_no_human": 10, "being_no_pretrain": 0},
    "progress": {"being": 0.6, "flow_dit": 0.2, "being_no_human": 0.4, "being_no_pretrain": 0.3},
    "prediction": {"constant": (0.20, 0.05, 0.90), "being_no_pretrain": (0.15, 0.08, 0.60),
                   "being_no_human": (0.10, 0.06, 0.70), "being": (0.05, 0.04, 0.80)},
}


def test_paper_like_numbers_agree(tmp_path):
    verdicts = _verdicts(_write_run(tmp_path, **PAPER_LIKE))
    assert list(verdicts.values()) == [AGREES] * 9


def test_contrary_numbers_disagree(tmp_path):
    """Being 0/80 [0, 0.046] (wholly below half the paper's rate, from 0) under the flow DiT's
    20/80 [0.168, 0.355]."""
    run = _write_run(tmp_path, successes={"being": 0, "flow_dit": 10, "being_no_human": 10, "being_no_pretrain": 20},
                     progress={"being": 0.1, "flow_dit": 0.3, "being_no_human": 0.2, "being_no_pretrain": 0.4},
                     prediction={"constant": (0.05, 0.02, 0.95), "being_no_pretrain": (0.08, 0.03, 0.80),
                                 "being_no_human": (0.06, 0.02, 0.90), "being": (0.10, 0.05, 0.50)},
                     speedup=3.0, cached_ms=25.0)
    claims = being.claims(being.load(run))
    assert [c.verdict for c in claims] == [DISAGREES] * 9
    assert claims[0].ours == "0/80 [0.00, 0.05]" and claims[0].paper == "7/15"
    assert claims[1].ours == "0/80 [0.00, 0.05] vs 20/80 [0.17, 0.35]" and claims[1].paper == "7/15 vs 2/15"
    assert claims[-1].ours == 25.0 and claims[-1].paper == "< 10 ms (RTX 4090, 0.89 B prior)"


def test_mixed_numbers_partly(tmp_path):
    """A success rate above zero but under half the paper's (8/80 [0.051, 0.185]: the interval
    lies below 0.233 and above 0); a variant better on some metrics only."""
    successes = {**PAPER_LIKE["successes"], "being": 4}
    prediction = {**PAPER_LIKE["prediction"], "being_no_human": (0.04, 0.06, 0.85)}
    progress = {**PAPER_LIKE["progress"], "being_no_human": 0.7}  # first by task progress: ordering fails
    verdicts = _verdicts(_write_run(tmp_path, successes=successes, progress=progress, prediction=prediction))
    assert verdicts["Being-M0.7 overall success (both long-horizon tasks)"] == PARTLY
    assert verdicts["mean task progress: Being > w/o human & motion-only data > w/o pretraining"] == DISAGREES
    assert verdicts["human video-motion, video-only & motion-only data improve it "
                    "(Being vs robot-only pretraining)"] == PARTLY


def test_quick_run_leaves_out_timing_and_ties_are_not_agreement(tmp_path):
    """Every method 0/80 [0, 0.046] and every task progress 0.25: Being's success lies wholly
    below half the paper's (disagrees), the tied zero rates are within noise, the tied progress
    not comparable."""
    progress = dict.fromkeys(PAPER_LIKE["progress"], 0.25)
    run = _write_run(tmp_path, successes=dict.fromkeys(PAPER_LIKE["successes"], 0), progress=progress,
                     prediction=PAPER_LIKE["prediction"], quick=True)
    numbers = being.load(run)
    claims = being.claims(numbers)
    assert not any(c.timing for c in claims) and len(claims) == 7
    assert [c.verdict for c in claims[:4]] == [DISAGREES, WITHIN_NOISE, NOT_COMPARABLE, NOT_COMPARABLE]
    assert claims[1].ours == "0/80 [0.00, 0.05] vs 0/80 [0.00, 0.05]"
    assert being.context(numbers) == {
        "seed": 3, "quick": True, "closed-loop trials per (method, task)": TRIALS,
        "pretraining / post-training steps": "40 / 30", "held-out prediction windows": 12,
        "timing": "not reported in quick runs"}


def test_methods_not_run_are_not_compared(tmp_path):
    run = _write_run(tmp_path, successes={"flow_dit": 0}, progress={"flow_dit": 0.2},
                     prediction={"constant": (0.2, 0.05, 0.9), "being": (0.1, 0.04, 0.8)})
    claims = being.claims(being.load(run))
    assert [(c.ours, c.verdict) for c in claims[:3]] == [
        ("not run", NOT_COMPARABLE), ("not run vs 0/80 [0.00, 0.05]", NOT_COMPARABLE), ("not run", NOT_COMPARABLE)]
    assert len(claims) == 5  # no ablation, no prediction claims; the two timing claims


def test_few_trials_are_within_noise(tmp_path):
    """4 trials per (method, task): Being 4/8 [0.215, 0.785] straddles half the paper's rate
    (0.233) and overlaps the flow DiT's 2/8 [0.072, 0.591], though its point estimates clear both;
    the task progress (no interval) still orders."""
    run = _write_run(tmp_path, successes={"being": 2, "flow_dit": 1, "being_no_human": 1, "being_no_pretrain": 0},
                     progress=PAPER_LIKE["progress"], prediction=PAPER_LIKE["prediction"], trials=4)
    claims = being.claims(being.load(run))
    assert [c.verdict for c in claims[:3]] == [WITHIN_NOISE, WITHIN_NOISE, AGREES]
    assert [c.ours for c in claims[:2]] == ["4/8 [0.22, 0.78]", "4/8 [0.22, 0.78] vs 2/8 [0.07, 0.59]"]


@pytest.mark.parametrize("speedup, cached_ms, expected", [(5.0, 9.99, AGREES), (4.99, 10.0, DISAGREES)])
def test_timing_thresholds(tmp_path, speedup, cached_ms, expected):
    claims = being.claims(being.load(_write_run(tmp_path, **PAPER_LIKE, speedup=speedup, cached_ms=cached_ms)))
    assert [c.verdict for c in claims if c.timing] == [expected, expected]
