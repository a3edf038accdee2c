"""The verdicts of notebook 04's offline and cost claims (wamlab.studies.mimo_tables.claims) on
synthetic numbers, including cases that must come out "disagrees"."""

from __future__ import annotations

import pytest

from wamlab.studies import mimo_tables
from wamlab.studies.findings import AGREES, DISAGREES, NOT_COMPARABLE, PARTLY


def _scaling(b_ecm, b_softmax=1.9):
    return {"lengths": [512, 1024, 2048, 4096], "ecm_exponent": b_ecm, "softmax_exponent": b_softmax,
            "ecm_ms": [1.0, 2.0, 4.0, 8.0], "softmax_ms": [4.0, 16.0, 64.0, 256.0]}


def _grid(l1):
    """Box Stowing grid rows from ``{(alpha, k): l1}``."""
    return [{"alpha": a, "k": k, "heldout_l1": v} for (a, k), v in l1.items()]


def _table1(l1_by_method):
    """table1_rows-shaped rows, offline (no trials), from ``{method: l1 on every task}``."""
    rows = []
    for m, v in l1_by_method.items():
        row = {"method": m}
        for t in mimo_tables.TASKS:
            row.update({f"{t} heldout L1": v, f"{t} trials": 0, f"{t} SR": None, f"{t} TP": None})
        rows.append(row)
    return rows


def _table3(params_rel, latency_rel):
    return [{"metric": "params_M", "detail": "paper preset", "task": "-", "ACT": 100.0, "MIMO": 100.0 + params_rel,
             "MIMO vs ACT %": params_rel},
            {"metric": "latency_ms", "detail": "avg", "task": "same process, synthetic obs", "ACT": 2.0,
             "MIMO": 2.0 * (1 + latency_rel / 100), "MIMO vs ACT %": latency_rel}]


def _by_start(claims, start):
    found = [c for c in claims if c.what.startswith(start)]
    assert len(found) == 1, [c.what for c in claims]
    return found[0]


GRID_PAPER_LIKE = {(a, k): 0.3 + abs(a - 0.4) / 10 + abs(k - 6) / 100 for a in (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
                   for k in (4, 6, 8)}


def test_paper_like_numbers_agree():
    claims = mimo_tables.claims(_scaling(1.02), _grid(GRID_PAPER_LIKE),
                                _table1({"BeT": 0.5, "DP": 0.8, "ACT": 0.31, "ECM-Net Only": 0.32,
                                         "MRF-Net Only": 0.33, "MIMO": 0.30}), _table3(-2.0, -3.0))
    assert [c.timing for c in claims] == [True] + [False] * (len(claims) - 2) + [True]
    assert _by_start(claims, "ECM-Net encoder time").verdict == AGREES
    assert _by_start(claims, "Box Stowing: best alpha").verdict == AGREES
    assert _by_start(claims, "Box Stowing: best k").verdict == AGREES
    assert _by_start(claims, "tasks on which MIMO's held-out L1 is below both").verdict == AGREES
    assert _by_start(claims, "tasks on which MIMO's held-out L1 is below ACT").verdict == AGREES
    assert _by_start(claims, "parameters").verdict == AGREES
    assert _by_start(claims, "parameters").paper == pytest.approx(-2.3)  # 103.77M vs 106.26M
    assert _by_start(claims, "avg latency").verdict == AGREES
    assert _by_start(claims, "MIMO final success").verdict == NOT_COMPARABLE  # offline: not rolled out


def test_contrary_numbers_disagree():
    grid = {key: 1.0 - v for key, v in GRID_PAPER_LIKE.items()}  # best at the edges, k 6 worst
    claims = mimo_tables.claims(_scaling(1.9, 1.95), _grid(grid),
                                _table1({"ACT": 0.2, "ECM-Net Only": 0.25, "MRF-Net Only": 0.1, "MIMO": 0.3}),
                                _table3(+5.0, +30.0))
    assert _by_start(claims, "ECM-Net encoder time").verdict == DISAGREES
    assert _by_start(claims, "Box Stowing: best alpha").verdict == DISAGREES
    assert _by_start(claims, "Box Stowing: best k").verdict == DISAGREES
    assert _by_start(claims, "tasks on which MIMO's held-out L1 is below both").verdict == DISAGREES
    assert _by_start(claims, "tasks on which MIMO's held-out L1 is below ACT").verdict == DISAGREES
    assert _by_start(claims, "parameters").verdict == DISAGREES
    assert _by_start(claims, "avg latency").verdict == DISAGREES


def test_partial_and_quick_cases():
    grid = dict(GRID_PAPER_LIKE)
    grid[0.2, 6] = 0.1  # an interior alpha other than the paper's is best
    claims = mimo_tables.claims(_scaling(1.3), _grid(grid),
                                _table1({"ACT": 0.2, "ECM-Net Only": 0.25, "MRF-Net Only": 0.1, "MIMO": 0.3}),
                                _table3(-1.0, -1.0), quick=True)
    assert not any(c.timing for c in claims)  # quick runs leave the wall-time claims out
    assert _by_start(claims, "Box Stowing: best alpha").verdict == PARTLY
    quick_grid = {(0.0, 6): 0.3, (1.0, 6): 0.31}  # the quick grid: nothing to rank
    claims = mimo_tables.claims(_scaling(1.0), _grid(quick_grid), _table1({"ACT": 0.2, "MIMO": 0.3}),
                                _table3(-1.0, -1.0))
    assert _by_start(claims, "Box Stowing: best alpha").verdict == NOT_COMPARABLE
    assert _by_start(claims, "Box Stowing: best k").verdict == NOT_COMPARABLE
    assert _by_start(claims, "ECM-Net encoder time").verdict == AGREES
