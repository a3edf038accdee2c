"""The verdicts of notebook 07 (wamlab.studies.verdicts.flomo_ood): on the committed full run
they give exactly the committed finding table; on synthetic numbers saved as the notebook
saves them, paper-like results agree and contrary ones disagree."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import pytest

from wamlab.studies.findings import AGREES, DISAGREES, NOT_COMPARABLE, PARTLY
from wamlab.studies.flomo_ood import MODELS
from wamlab.studies.verdicts import flomo_ood as verdicts
from wamlab.viz.save import save_numbers

COMMITTED_RUN = Path(__file__).resolve().parents[1] / "figures" / "07_flomo_ood"
CONDITIONS = ("in-distribution", *verdicts.OOD_CONDITIONS)
EPISODES = {"in-distribution": 4, "unseen object": 2, "unseen motion primitive": 2, "unseen task": 2}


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


def _save_run(folder: Path, results: dict[str, dict[str, tuple[int, float]]], *, quick: bool = False) -> Path:
    """Write ood_rows.json / summary.json as the notebook does, from ``{model: {condition:
    (successes, TP)}}``; a condition left out of a model has no episodes."""
    rows = []
    for model, by_condition in results.items():
        for condition in CONDITIONS:
            successes, progress = by_condition.get(condition, (0, None))
            episodes = EPISODES[condition] if condition in by_condition else 0
            rows.append({"model": model, "condition": condition, "task": "-", "object": "", "episodes": episodes,
                         "successes": successes, "SR": successes / episodes if episodes else None,
                         "TP": progress})
    save_numbers(rows, "ood_rows", folder)
    save_numbers({"quick": quick, "seed": 0}, "summary", folder)
    return folder


def _uniform(successes: dict[str, int], progress: float | None = None) -> dict[str, tuple[int, float]]:
    """Per condition (successes, TP); TP defaults to the success rate."""
    return {c: (n, n / EPISODES[c] if progress is None else progress) for c, n in successes.items()}


PAPER_LIKE = {
    "BC": _uniform({"in-distribution": 0, "unseen object": 1, "unseen motion primitive": 1, "unseen task": 0}),
    "Joint Video-Action": _uniform({"in-distribution": 2, "unseen object": 1, "unseen motion primitive": 0,
                                    "unseen task": 0}),
    "FLOMO w/ Video": _uniform({"in-distribution": 1, "unseen object": 0, "unseen motion primitive": 0,
                                "unseen task": 0}),
    "FLOMO": _uniform({"in-distribution": 4, "unseen object": 2, "unseen motion primitive": 2, "unseen task": 1}),
    "FLOMO (no human video)": _uniform({"in-distribution": 3, "unseen object": 0, "unseen motion primitive": 0,
                                        "unseen task": 0}, progress=0.25),
}


def test_paper_like_numbers_agree(tmp_path):
    claims = verdicts.claims(verdicts.load(_save_run(tmp_path, PAPER_LIKE)))
    assert [c.verdict for c in claims] == [AGREES] * 7
    assert claims[0].ours == "4/4 (100%)"
    assert claims[1].ours == "FLOMO 100% > JVA 50% > FLOMO w/ Video 25% > BC 0%"
    assert claims[2].ours == "5/6 (83%)"
    assert claims[3].ours == "cup 2/2, cabinet 2/2, push 1/2"
    assert claims[4].ours == "FLOMO 83% > BC 33% > JVA 17% > FLOMO w/ Video 0%"
    assert claims[5].ours == "83% vs 0%"
    assert claims[6].ours == "83% vs 25%"
    assert [c.paper for c in claims] == [
        "87%", "FLOMO 87% > JVA 47% > FLOMO w/ Video 40% > BC 7%", "12/15 (80%)",
        "highlighter 4/5, close cabinet 5/5, pull string 3/5", "FLOMO 80% > BC 27% > JVA 20% > FLOMO w/ Video 0%",
        "80% vs 7%", "80% vs 30%"]


def test_contrary_numbers_disagree(tmp_path):
    """FLOMO fails everywhere while the baselines and FLOMO without human video succeed."""
    contrary = {
        "BC": _uniform({"in-distribution": 4, "unseen object": 2, "unseen motion primitive": 2, "unseen task": 2}),
        "Joint Video-Action": _uniform({"in-distribution": 3, "unseen object": 1, "unseen motion primitive": 1,
                                        "unseen task": 1}),
        "FLOMO w/ Video": _uniform({"in-distribution": 2, "unseen object": 1, "unseen motion primitive": 1,
                                    "unseen task": 0}),
        "FLOMO": _uniform({"in-distribution": 0, "unseen object": 0, "unseen motion primitive": 0,
                           "unseen task": 0}),
        "FLOMO (no human video)": _uniform({"in-distribution": 2, "unseen object": 1, "unseen motion primitive": 1,
                                            "unseen task": 1}),
    }
    claims = verdicts.claims(verdicts.load(_save_run(tmp_path, contrary)))
    assert [c.verdict for c in claims] == [DISAGREES] * 7
    assert claims[1].ours == "BC 100% > JVA 75% > FLOMO w/ Video 50% > FLOMO 0%"


def test_mixed_numbers_are_partly(tmp_path):
    """FLOMO clearly best, but below half the paper's success and failing one axis."""
    mixed = dict(PAPER_LIKE)
    mixed["FLOMO"] = _uniform({"in-distribution": 1, "unseen object": 1, "unseen motion primitive": 0,
                               "unseen task": 1})
    for baseline in ("Joint Video-Action", "FLOMO w/ Video"):
        mixed[baseline] = _uniform({"in-distribution": 0, "unseen object": 0, "unseen motion primitive": 0,
                                    "unseen task": 0})
    claims = verdicts.claims(verdicts.load(_save_run(tmp_path, mixed)))
    assert claims[0].verdict == PARTLY  # 25% in distribution: above zero, under half of 87%
    assert claims[1].verdict == PARTLY  # FLOMO first, but the other three tie at 0%
    assert claims[1].ours == "FLOMO 25% > JVA 0% = FLOMO w/ Video 0% = BC 0%"
    assert claims[3].verdict == PARTLY  # two of three axes


def test_quick_run_without_the_no_human_model(tmp_path):
    """A quick run (BC and FLOMO, two conditions): rankings over the two, no human-video claim."""
    quick = {"BC": _uniform({"in-distribution": 0, "unseen motion primitive": 0}),
             "FLOMO": _uniform({"in-distribution": 1, "unseen motion primitive": 0})}
    numbers = verdicts.load(_save_run(tmp_path, quick, quick=True))
    claims = verdicts.claims(numbers)
    assert len(claims) == 6
    assert claims[1].ours == "FLOMO 25% > BC 0%" and claims[1].verdict == AGREES
    assert claims[3].ours == "cabinet 0/2" and claims[3].verdict == DISAGREES
    assert claims[4].verdict == NOT_COMPARABLE  # both at 0%
    assert claims[5].ours == "not run" and claims[5].verdict == NOT_COMPARABLE
    assert verdicts.episodes_per_condition(numbers) == "4 / 0 / 2 / 0"


def test_no_flomo_rows_are_not_comparable(tmp_path):
    only_bc = {"BC": _uniform({"in-distribution": 1, "unseen object": 1})}
    claims = verdicts.claims(verdicts.load(_save_run(tmp_path, only_bc)))
    assert [c.ours for c in claims[:4]] == ["not run", "BC 25%", "no OOD episodes", "no OOD episodes"]
    assert {c.verdict for c in claims} == {NOT_COMPARABLE}
