"""MIMO's alpha x k grid (wamlab.studies.alpha_k): its cells are benchmark cells, and its
verdicts follow the Wilson intervals of the rows (synthetic rows; the notebook's quick run
covers the training path)."""

from __future__ import annotations

import itertools

import pytest

from wamlab.errors import ConfigError
from wamlab.metrics import wilson_interval
from wamlab.studies import alpha_k, benchmark
from wamlab.studies.findings import AGREES, DISAGREES, NOT_COMPARABLE, WITHIN_NOISE


def _row(alpha, window, k, n=10, **extra):
    lo, hi = wilson_interval(k, n)
    return {"policy": "mimo", "task": "PushToMark", "status": "ok", "alpha": alpha, "window": window, "k": k, "n": n,
            "success_rate": k / n, "ci_lo": lo, "ci_hi": hi, "converged": True, **extra}


def _results(successes, n=10, **config):
    """Rows of a grid from ``{(alpha, k): successes}``."""
    rows = [_row(a, w, k, n) for (a, w), k in successes.items()]
    return alpha_k.AlphaKResults(config={"task": "PushToMark", **config}, rows=rows)


def _claim(claims, start):
    found = [c for c in claims if c.what.startswith(start)]
    assert len(found) == 1, [c.what for c in claims]
    return found[0]


def test_cells_are_the_benchmark_mimo_cells_with_only_the_changed_overrides():
    cfg = alpha_k.AlphaKConfig.full()
    default = alpha_k.cell_config(cfg, 0.4, 6)  # the cpu preset's alpha and k
    bench = benchmark.BenchmarkConfig.full().restricted(["PushToMark"], ["mimo"])
    assert default.overrides_for("mimo") == bench.overrides_for("mimo")[:len(default.overrides_for("mimo"))]
    assert default.policy_overrides == bench.policy_overrides
    assert (default.steps, default.n_trials, default.select_trials) == (alpha_k.FULL_STEPS, 10, 0)
    assert (default.n_demos, default.eval_seed, default.rollout_factor) == (bench.n_demos, bench.eval_seed,
                                                                           bench.rollout_factor)
    other = alpha_k.cell_config(cfg, 0.0, 8)
    assert other.policy_overrides["mimo"] == (*bench.policy_overrides["mimo"], "alpha=0.0", "window=8")
    assert alpha_k.cell_config(cfg, 0.4, 4).policy_overrides["mimo"][-1] == "window=4"
    quick = alpha_k.cell_config(alpha_k.AlphaKConfig.quick(), 1.0, 6)
    assert quick.n_demos == benchmark.BenchmarkConfig.quick().n_demos and quick.steps == 10


@pytest.mark.parametrize("bad", [{"alphas": (1.5,)}, {"ks": (0,)}, {"ks": (6, 6)}, {"steps": 0}, {"n_trials": True}, {"budget": "paper"}])
def test_config_rejects_bad_fields(bad):
    with pytest.raises(ConfigError, match="AlphaKConfig"):
        alpha_k.AlphaKConfig(**bad)


def test_pooled_sums_successes_and_leaves_alpha_one_out_of_the_k_pool():
    succ = {(a, w): (i * 3 + j) % 11 for i, a in enumerate(alpha_k.ALPHAS) for j, w in enumerate(alpha_k.KS)}
    res = _results(succ)
    by_alpha = alpha_k.pooled(res.rows, by="alpha")
    by_k = alpha_k.pooled(res.rows, by="k")
    for a in alpha_k.ALPHAS:  # brute force
        k = sum(v for (aa, _), v in succ.items() if aa == a)
        assert (by_alpha[a]["k"], by_alpha[a]["n"]) == (k, 30)
        assert (by_alpha[a]["ci_lo"], by_alpha[a]["ci_hi"]) == wilson_interval(k, 30)
    for w in alpha_k.KS:
        k = sum(v for (aa, ww), v in succ.items() if ww == w and aa != 1.0)
        assert (by_k[w]["k"], by_k[w]["n"]) == (k, 50)
    with pytest.raises(ConfigError, match="by must be"):
        alpha_k.pooled(res.rows, by="window")


def test_compare_rates_orders_only_separated_intervals():
    assert alpha_k.compare_rates(_row(0, 6, 10), _row(0, 6, 0)) == "above"
    assert alpha_k.compare_rates(_row(0, 6, 0), _row(0, 6, 10)) == "below"
    assert alpha_k.compare_rates(_row(0, 6, 6), _row(0, 6, 4)) == WITHIN_NOISE


def test_claims_agree_when_the_papers_cell_and_mixing_stand_out():
    succ = {(a, w): 1 for a, w in itertools.product(alpha_k.ALPHAS, alpha_k.KS)}
    succ[0.4, 6] = 10
    for w in alpha_k.KS:
        succ[0.4, w] = 10
        succ[0.2, 6] = succ[0.6, 6] = succ[0.8, 6] = 10
    claims = alpha_k.claims(_results(succ, steps=1000, n_trials=10))
    assert _claim(claims, "best cell's success on PushToMark").verdict == AGREES
    assert _claim(claims, "the paper's cell").verdict == WITHIN_NOISE  # tied with (0.4, 4) and others
    assert _claim(claims, "mixing beats").verdict == AGREES
    assert _claim(claims, "k = 6").verdict == AGREES  # k 6 pools 40/50, k 4 and 8 pool 13/50
    assert _claim(claims, "best cell's success (ours").verdict == NOT_COMPARABLE  # another task than the paper's
    assert _claim(claims, "cells that failed").verdict == AGREES


def test_claims_disagree_when_a_pure_path_wins():
    succ = {(a, w): 2 for a, w in itertools.product(alpha_k.ALPHAS, alpha_k.KS)}
    for w in alpha_k.KS:
        succ[1.0, w] = 10  # global attention only is best
    succ[0.8, 4] = 10
    claims = alpha_k.claims(_results(succ))
    assert _claim(claims, "mixing beats").verdict == DISAGREES
    paper_cell = _claim(claims, "the paper's cell")
    assert paper_cell.verdict == DISAGREES and "alpha 1 k 4" in paper_cell.what
    assert _claim(claims, "k = 6").verdict == WITHIN_NOISE  # (0.8, 4) alone cannot separate k 4 from k 6


def test_claims_say_when_the_grid_cannot_answer_and_what_was_not_run():
    res = _results({(0.0, 6): 0, (1.0, 6): 1})  # the quick grid, at a budget where nothing acts
    res.rows.append({"policy": "mimo", "task": "PushToMark", "status": "error", "error": "boom", "alpha": 0.4,
                     "window": 6})
    res.rows[0]["converged"] = False
    claims = alpha_k.claims(res)
    assert _claim(claims, "best cell's success on PushToMark").verdict == DISAGREES
    assert _claim(claims, "the paper's cell").verdict == NOT_COMPARABLE
    assert _claim(claims, "mixing beats").verdict == NOT_COMPARABLE
    assert _claim(claims, "k = 6").verdict == NOT_COMPARABLE
    assert _claim(claims, "cells that failed").verdict == DISAGREES
    capped = _claim(claims, "cells whose training hit")
    assert capped.verdict == DISAGREES and capped.ours == "1 of 2"


def test_results_round_trip_and_figures_draw(tmp_path):
    succ = {(a, w): (3 * i + w) % 11 for i, a in enumerate(alpha_k.ALPHAS) for w in alpha_k.KS}
    res = _results(succ, steps=1000, n_trials=10)
    for r in res.rows:
        r["curve"] = [{"step": s, "val_loss": 1.0 / s} for s in (100, 200, 300)]
        r["best_step"] = 300
    back = alpha_k.AlphaKResults.from_dict(res.to_dict())
    assert back == res
    figs = alpha_k.figures(back, tmp_path)
    assert set(figs) == {"alpha_k_success", "alpha_k_pooled", "alpha_k_curves"}
    assert all((tmp_path / f"{name}.png").is_file() for name in figs)
