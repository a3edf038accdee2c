"""The verdicts of notebook 07 (wamlab.studies.verdicts.flomo_ood): on the committed full run
they give exactly the committed finding table; on synthetic numbers saved as the notebook
saves them, paper-like results agree, contrary ones disagree and mixed ones are partly true. The
success claims read Wilson 95 % intervals, so the synthetic runs use 40 episodes per (model,
condition), enough for the rates below to separate; the few-episode and all-zero runs check that
overlapping intervals stay within noise."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import pytest

from wamlab.studies.findings import AGREES, DISAGREES, NOT_COMPARABLE, PARTLY, WITHIN_NOISE
from wamlab.studies.flomo_ood import MODELS
from wamlab.studies.verdicts import flomo_ood as verdicts
from wamlab.viz.save import save_numbers

COMMITTED_RUN = Path(__file__).resolve().parents[1] / "figures" / "07_flomo_ood"
CONDITIONS = ("in-distribution", *verdicts.OOD_CONDITIONS)
EPISODES = dict.fromkeys(CONDITIONS, 40)
FEW_EPISODES = dict.fromkeys(CONDITIONS, 4)


def test_committed_full_run_gives_the_committed_finding():
    committed = json.loads((COMMITTED_RUN / "finding.json").read_text())
    numbers = verdicts.load(COMMITTED_RUN)
    assert [asdict(claim) for claim in verdicts.claims(numbers)] == committed["claims"]
    episodes = "episodes per condition (ID / object / primitive / task)"
    assert verdicts.episodes_per_condition(numbers) == committed["context"][episodes]
    assert (numbers.summary["seed"], numbers.summary["quick"]) == (committed["context"]["seed"],
                                                                   committed["context"]["quick"])


def test_paper_constants_are_consistent():
    """The per-axis successes add up to the OOD average; the rankings follow the paper's values."""
    successes = sum(count for _axis, count in verdicts.PAPER_FLOMO_OOD_SUCCESSES.values())
    rollouts = verdicts.PAPER_ROLLOUTS * len(verdicts.PAPER_FLOMO_OOD_SUCCESSES)
    assert successes / rollouts == pytest.approx(verdicts.PAPER_OOD_SR["FLOMO"])
    assert set(verdicts.PAPER_FLOMO_OOD_SUCCESSES) == set(verdicts.OOD_CONDITIONS)
    assert verdicts.ID_ORDER == ("FLOMO", "Joint Video-Action", "FLOMO w/ Video", "BC")
    assert verdicts.OOD_ORDER == ("FLOMO", "BC", "Joint Video-Action", "FLOMO w/ Video")
    assert set(verdicts.MODEL_LABELS) == set(MODELS)


def _save_run(folder: Path, results: dict[str, dict[str, tuple[int, float]]], *, quick: bool = False,
              episodes: dict[str, int] = EPISODES) -> Path:
    """Write ood_rows.json / summary.json as the notebook does, from ``{model: {condition:
    (successes, TP)}}`` with ``episodes`` per condition; a condition left out of a model has no
    episodes."""
    rows = []
    for model, by_condition in results.items():
        for condition in CONDITIONS:
            successes, progress = by_condition.get(condition, (0, None))
            count = episodes[condition] if condition in by_condition else 0
            rows.append({"model": model, "condition": condition, "task": "-", "object": "", "episodes": count,
                         "successes": successes, "SR": successes / count if count else None,
                         "TP": progress})
    save_numbers(rows, "ood_rows", folder)
    save_numbers({"quick": quick, "seed": 0}, "summary", folder)
    return folder


def _uniform(successes: dict[str, int], progress: float | None = None,
             episodes: dict[str, int] = EPISODES) -> dict[str, tuple[int, float]]:
    """Per condition (successes, TP); TP defaults to the success rate over ``episodes``."""
    return {c: (n, n / episodes[c] if progress is None else progress) for c, n in successes.items()}


# in distribution FLOMO 40/40 [0.912, 1] > JVA 28/40 [0.546, 0.819] > FLOMO w/ Video 12/40 [0.181, 0.454]
# > BC 0/40 [0, 0.088], each interval above the next; pooled OOD FLOMO 106/120 [0.814, 0.929] > BC
# 50/120 [0.332, 0.506] > JVA 20/120 [0.111, 0.244] > FLOMO w/ Video 0/120 [0, 0.031], and FLOMO
# without human video 0/120; FLOMO's axes 36/40 [0.770, 0.960], 40/40, 30/40 [0.598, 0.858] lie above
# half the paper's 4/5, 5/5, 3/5
PAPER_LIKE = {
    "BC": _uniform({"in-distribution": 0, "unseen object": 20, "unseen motion primitive": 20, "unseen task": 10}),
    "Joint Video-Action": _uniform({"in-distribution": 28, "unseen object": 10, "unseen motion primitive": 5,
                                    "unseen task": 5}),
    "FLOMO w/ Video": _uniform({"in-distribution": 12, "unseen object": 0, "unseen motion primitive": 0,
                                "unseen task": 0}),
    "FLOMO": _uniform({"in-distribution": 40, "unseen object": 36, "unseen motion primitive": 40,
                       "unseen task": 30}),
    "FLOMO (no human video)": _uniform({"in-distribution": 30, "unseen object": 0, "unseen motion primitive": 0,
                                        "unseen task": 0}, progress=0.25),
}


def test_paper_like_numbers_agree(tmp_path):
    claims = verdicts.claims(verdicts.load(_save_run(tmp_path, PAPER_LIKE)))
    assert [c.verdict for c in claims] == [AGREES] * 7
    assert claims[0].ours == "40/40 [0.91, 1.00] (100%)"
    assert claims[1].ours == "FLOMO 100% > JVA 70% > FLOMO w/ Video 30% > BC 0%"
    assert claims[2].ours == "106/120 [0.81, 0.93] (88%)"
    assert claims[3].ours == "cup 36/40 [0.77, 0.96], cabinet 40/40 [0.91, 1.00], push 30/40 [0.60, 0.86]"
    assert claims[4].ours == "FLOMO 88% > BC 42% > JVA 17% > FLOMO w/ Video 0%"
    assert claims[5].ours == "106/120 [0.81, 0.93] vs 0/120 [0.00, 0.03]"
    assert claims[6].ours == "88% vs 25%"
    assert [c.paper for c in claims] == [
        "87%", "FLOMO 87% > JVA 47% > FLOMO w/ Video 40% > BC 7%", "12/15 (80%)",
        "highlighter 4/5, close cabinet 5/5, pull string 3/5", "FLOMO 80% > BC 27% > JVA 20% > FLOMO w/ Video 0%",
        "80% vs 7%", "80% vs 30%"]


def test_contrary_numbers_disagree(tmp_path):
    """FLOMO fails everywhere (0/40 [0, 0.088] per condition, 0/120 [0, 0.031] OOD) while the
    baselines and FLOMO without human video (60/120 [0.412, 0.588] OOD) succeed."""
    contrary = {
        "BC": _uniform({"in-distribution": 40, "unseen object": 40, "unseen motion primitive": 40,
                        "unseen task": 40}),
        "Joint Video-Action": _uniform({"in-distribution": 30, "unseen object": 20, "unseen motion primitive": 20,
                                        "unseen task": 20}),
        "FLOMO w/ Video": _uniform({"in-distribution": 20, "unseen object": 20, "unseen motion primitive": 20,
                                    "unseen task": 0}),
        "FLOMO": _uniform({"in-distribution": 0, "unseen object": 0, "unseen motion primitive": 0,
                           "unseen task": 0}),
        "FLOMO (no human video)": _uniform({"in-distribution": 20, "unseen object": 20, "unseen motion primitive": 20,
                                            "unseen task": 20}),
    }
    claims = verdicts.claims(verdicts.load(_save_run(tmp_path, contrary)))
    assert [c.verdict for c in claims] == [DISAGREES] * 7
    assert claims[1].ours == "BC 100% > JVA 75% > FLOMO w/ Video 50% > FLOMO 0%"


def test_mixed_numbers_are_partly(tmp_path):
    """FLOMO clearly best, but below half the paper's success and failing one axis: in
    distribution 8/40 [0.105, 0.348], above 0 and the others' 0/40 [0, 0.088] but wholly under half
    of 87 %; axes 30/40 [0.598, 0.858], 0/40, 30/40 against half of 4/5, 5/5, 3/5."""
    mixed = dict(PAPER_LIKE)
    mixed["FLOMO"] = _uniform({"in-distribution": 8, "unseen object": 30, "unseen motion primitive": 0,
                               "unseen task": 30})
    for baseline in ("Joint Video-Action", "FLOMO w/ Video"):
        mixed[baseline] = _uniform({"in-distribution": 0, "unseen object": 0, "unseen motion primitive": 0,
                                    "unseen task": 0})
    claims = verdicts.claims(verdicts.load(_save_run(tmp_path, mixed)))
    assert claims[0].verdict == PARTLY  # 20% in distribution: above zero, under half of 87%
    assert claims[1].verdict == PARTLY  # FLOMO above all, but the other three tie at 0%
    assert claims[1].ours == "FLOMO 20% > JVA 0% = FLOMO w/ Video 0% = BC 0%"
    assert claims[3].verdict == PARTLY  # two of three axes


def test_quick_run_without_the_no_human_model(tmp_path):
    """A quick run (BC and FLOMO, two conditions): rankings over the two, no human-video claim.
    In distribution FLOMO 10/40 [0.142, 0.402] lies above BC's 0/40 [0, 0.088]; OOD both score
    0/40, a tie the trials cannot order."""
    quick = {"BC": _uniform({"in-distribution": 0, "unseen motion primitive": 0}),
             "FLOMO": _uniform({"in-distribution": 10, "unseen motion primitive": 0})}
    numbers = verdicts.load(_save_run(tmp_path, quick, quick=True))
    claims = verdicts.claims(numbers)
    assert len(claims) == 6
    assert claims[1].ours == "FLOMO 25% > BC 0%" and claims[1].verdict == AGREES
    assert claims[3].ours == "cabinet 0/40 [0.00, 0.09]" and claims[3].verdict == DISAGREES
    assert claims[4].ours == "FLOMO 0% = BC 0%" and claims[4].verdict == WITHIN_NOISE  # both at 0/40
    assert claims[5].ours == "not run" and claims[5].verdict == NOT_COMPARABLE
    assert verdicts.episodes_per_condition(numbers) == "40 / 0 / 40 / 0"


def test_few_episodes_are_within_noise(tmp_path):
    """4 episodes per condition, the point estimates in the paper's order: FLOMO 2/4 [0.150, 0.850]
    in distribution and 5/12 [0.193, 0.681] OOD straddle half the paper's 87 % and 80 %; its axes
    2/4, 2/4, 1/4 [0.046, 0.699] straddle half of 4/5, 5/5, 3/5; no two models' intervals separate
    (in distribution 2/4, 1/4, 1/4, 0/4 [0, 0.490]; OOD 5/12, 2/12 [0.047, 0.448], 1/12 [0.015,
    0.354], 0/12 [0, 0.243]), nor FLOMO's 5/12 from the 1/12 without human video. Task progress has
    no interval and still orders."""
    few = {
        "BC": _uniform({"in-distribution": 0, "unseen object": 1, "unseen motion primitive": 1, "unseen task": 0},
                       episodes=FEW_EPISODES),
        "Joint Video-Action": _uniform({"in-distribution": 1, "unseen object": 1, "unseen motion primitive": 0,
                                        "unseen task": 0}, episodes=FEW_EPISODES),
        "FLOMO w/ Video": _uniform({"in-distribution": 1, "unseen object": 0, "unseen motion primitive": 0,
                                    "unseen task": 0}, episodes=FEW_EPISODES),
        "FLOMO": _uniform({"in-distribution": 2, "unseen object": 2, "unseen motion primitive": 2, "unseen task": 1},
                          episodes=FEW_EPISODES),
        "FLOMO (no human video)": _uniform({"in-distribution": 3, "unseen object": 0, "unseen motion primitive": 0,
                                            "unseen task": 1}, progress=0.25, episodes=FEW_EPISODES),
    }
    claims = verdicts.claims(verdicts.load(_save_run(tmp_path, few, episodes=FEW_EPISODES)))
    assert [c.verdict for c in claims] == [WITHIN_NOISE] * 6 + [AGREES]
    assert claims[0].ours == "2/4 [0.15, 0.85] (50%)"
    assert claims[3].ours == "cup 2/4 [0.15, 0.85], cabinet 2/4 [0.15, 0.85], push 1/4 [0.05, 0.70]"
    assert claims[5].ours == "5/12 [0.19, 0.68] vs 1/12 [0.01, 0.35]"


def test_tied_zero_ood_rates_are_within_noise(tmp_path):
    """FLOMO with and without human video both 0/120 [0, 0.031] OOD at the same task progress: the
    success comparison is within noise, the progress tie not comparable; FLOMO's own 0/120 lies
    wholly below half the paper's 80 % (disagrees) and both rankings, every model 40/40 in
    distribution and 0/120 OOD, are within noise."""
    zero_ood = {"in-distribution": 40, "unseen object": 0, "unseen motion primitive": 0, "unseen task": 0}
    run = {model: _uniform(zero_ood, progress=0.1) for model in PAPER_LIKE}
    claims = verdicts.claims(verdicts.load(_save_run(tmp_path, run)))
    assert [c.verdict for c in claims] == [AGREES, WITHIN_NOISE, DISAGREES, DISAGREES, WITHIN_NOISE, WITHIN_NOISE,
                                           NOT_COMPARABLE]
    assert claims[5].ours == "0/120 [0.00, 0.03] vs 0/120 [0.00, 0.03]"
    assert claims[6].ours == "10% vs 10%"


def test_no_flomo_rows_are_not_comparable(tmp_path):
    only_bc = {"BC": _uniform({"in-distribution": 10, "unseen object": 10})}
    claims = verdicts.claims(verdicts.load(_save_run(tmp_path, only_bc)))
    assert [c.ours for c in claims[:4]] == ["not run", "BC 25%", "no OOD episodes", "no OOD episodes"]
    assert {c.verdict for c in claims} == {NOT_COMPARABLE}
