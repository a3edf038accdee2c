"""Wilson score intervals (``wamlab.evaluate.wilson_interval``) against a slow reference that
solves the score equation by bisection, against textbook values, and ``within_noise``."""

import math

import pytest

from wamlab.evaluate import EpisodeRecord, EvalResult, wilson_interval, within_noise


def _score_bound(k: int, n: int, z: float, upper: bool) -> float:
    """The root of ``(k/n - p)^2 = z^2 p (1 - p) / n`` above (``upper``) or below ``k/n``, by
    bisection on ``[k/n, 1]`` or ``[0, k/n]``; at ``k = n`` (upper) or ``k = 0`` (lower) the bound
    is the end of [0, 1] itself."""
    p_hat = k / n

    def f(p: float) -> float:  # > 0 outside the interval, < 0 inside
        return (p_hat - p) ** 2 - z * z * p * (1 - p) / n

    if upper and k == n:
        return 1.0
    if not upper and k == 0:
        return 0.0
    inside, outside = p_hat, (1.0 if upper else 0.0)
    assert f(inside) <= 0 < f(outside)
    for _ in range(200):
        mid = 0.5 * (inside + outside)
        if f(mid) <= 0:
            inside = mid
        else:
            outside = mid
    return 0.5 * (inside + outside)


@pytest.mark.parametrize("n", [1, 2, 3, 7, 10, 30, 50, 101])
@pytest.mark.parametrize("z", [1.0, 1.96, 2.576])
def test_wilson_matches_the_score_equation_solved_by_bisection(n, z):
    for k in range(n + 1):
        lo, hi = wilson_interval(k, n, z)
        assert lo == pytest.approx(_score_bound(k, n, z, upper=False), abs=1e-12)
        assert hi == pytest.approx(_score_bound(k, n, z, upper=True), abs=1e-12)
        assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_wilson_textbook_values():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=5e-5)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=5e-5)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=5e-5)
    # 27 of 30 (ACT on PushToMark in the measurement): Newcombe's formula by hand
    p, n, z = 0.9, 30, 1.96
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    assert wilson_interval(27, 30) == pytest.approx((c - h, c + h), abs=1e-12)


def test_wilson_interval_is_symmetric_and_shrinks_with_n():
    for n in (4, 9, 30):
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            lo2, hi2 = wilson_interval(n - k, n)
            assert lo == pytest.approx(1 - hi2, abs=1e-12) and hi == pytest.approx(1 - lo2, abs=1e-12)
    widths = [wilson_interval(n // 2, n)[1] - wilson_interval(n // 2, n)[0] for n in (10, 40, 160)]
    assert widths[0] > widths[1] > widths[2]


@pytest.mark.parametrize("args", [(1, 0), (-1, 10), (11, 10), (1.5, 10), (True, 10), (1, 10, 0.0),
                                  (1, 10, float("nan"))])
def test_wilson_rejects_bad_input(args):
    with pytest.raises(ValueError, match="wilson_interval"):
        wilson_interval(*args)


def test_within_noise_is_interval_overlap():
    assert within_noise((0.2, 0.5), (0.4, 0.9))
    assert within_noise((0.4, 0.9), (0.2, 0.5))
    assert within_noise((0.2, 0.5), (0.5, 0.6))  # touching
    assert within_noise((0.0, 1.0), (0.3, 0.3))  # containment, a point as threshold
    assert not within_noise((0.1, 0.3), (0.31, 0.6))
    assert not within_noise((0.31, 0.6), (0.1, 0.3))
    # the example: flow DiT 2/30 with state vs 13/30 without do not overlap
    assert not within_noise(wilson_interval(2, 30), wilson_interval(13, 30))
    assert within_noise(wilson_interval(5, 10), wilson_interval(7, 10))
    with pytest.raises(ValueError, match="lo <= hi"):
        within_noise((0.5, 0.2), (0.1, 0.3))


def _episode(i: int, success: bool) -> EpisodeRecord:
    return EpisodeRecord(index=i, seed=100 + i, success=success, progress=1.0 if success else 0.0, steps=10,
                         subtasks_done=[success], subtask_done_steps=[5 if success else None])


def test_eval_result_success_interval_and_json():
    res = EvalResult(policy="p", task="PushToMark", episodes=[_episode(i, i < 7) for i in range(10)],
                     subtask_kinds=["push"], subtask_names=["push"])
    assert res.success_interval == wilson_interval(7, 10)
    assert res.to_dict()["metrics"]["success_interval"] == list(wilson_interval(7, 10))
    empty = EvalResult(policy="p", task="PushToMark", episodes=[], subtask_kinds=["push"], subtask_names=["push"])
    assert all(math.isnan(x) for x in empty.success_interval)
