"""wamlab.studies.sensitivity / mimo_tables: cells, resumable parallel sweep, heatmap, tables."""

import math
import os

import numpy as np
import pytest

from wamlab import cache
from wamlab.studies import mimo_tables as T
from wamlab.studies import sensitivity as S


@pytest.fixture
def tmp_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("WAMLAB_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("WAMLAB_FRESH", raising=False)
    cache.STATS.reset()
    yield tmp_path / "cache"
    cache.STATS.reset()


def test_cells_validate_and_cover_the_grid():
    cells = S.sweep_cells(S.ALPHAS, (4, 6), episodes=3, steps=5, trials=2)
    assert len(cells) == 12 and {c["overrides"]["alpha"] for c in cells} == set(S.ALPHAS)
    assert all(c["policy"] == "mimo" and c["trials"] == 2 and c["task"] == "BoxStowing" for c in cells)
    with pytest.raises(ValueError, match="held out"):
        S.cell("BoxStowing", "mimo", episodes=1, steps=1, trials=1)
    with pytest.raises(ValueError, match="overlaps"):
        S.cell("BoxStowing", "mimo", episodes=5, steps=1, trials=1, eval_seed=3)


def test_sweep_runs_cells_in_processes_and_resumes(tmp_cache):
    cells = S.sweep_cells((0.0, 0.4, 1.0), (4, 6), episodes=3, steps=5, trials=2)
    first = S.run_cells(cells, workers=2, dry=True, log=None)
    assert len(cache.STATS.misses) == 6 and not cache.STATS.hits
    assert [r["cell"] for r in first] == cells  # results in cell order
    assert all(r["pid"] != os.getpid() for r in first)  # computed in the worker processes
    cache.STATS.reset()
    again = S.run_cells(cells[:4] + [S.cell("BoxStowing", "mimo", {"alpha": 0.2, "window": 6}, episodes=3,
                                             steps=5, trials=2)], workers=1, dry=True, log=None)
    assert len(cache.STATS.hits) == 4 and len(cache.STATS.misses) == 1  # finished cells are reused
    assert [r["success_rate"] for r in again[:4]] == [r["success_rate"] for r in first[:4]]


def test_heatmap_grid_and_figures(tmp_cache):
    cells = S.sweep_cells((0.0, 0.4, 1.0), (4, 6), episodes=3, steps=5, trials=2)
    res = S.run_cells(cells[:-1], workers=1, dry=True, log=None)  # one cell missing
    alphas, ks, vals, trials = S.heatmap_grid(res)
    assert alphas == [0.0, 0.4, 1.0] and ks == [4, 6]
    assert vals[1, 1] == pytest.approx(1.0) and math.isnan(vals[2, 1]) and trials[0, 0] == 2 and trials[2, 1] == 0
    assert int(np.nanargmax(vals)) == 3  # alpha 0.4, k 6 is the dry optimum
    fig, pf = S.heatmap_figures(res)
    assert len(fig.axes) >= 3 and len(pf.data) == 3
    assert "0.64" in pf.layout.title.text  # the paper's number is shown beside ours


def _fake(method, task, sub, lat=(1.0, 2.0, 3.0), params=100):
    name, ov = T.METHODS[method]
    c = S.cell(task, name, ov, episodes=3, steps=5, trials=4)
    return {"cell": c, "trials": 4, "subtask_success": sub, "success_rate": sub[-1], "task_progress": 0.5,
            "heldout_l1": 0.25, "latency_min_ms": lat[0], "latency_avg_ms": lat[1], "latency_max_ms": lat[2],
            "num_parameters": params}


def test_table1_maps_subtasks_and_shows_paper_numbers():
    rows = T.table1_rows([_fake("MIMO", "ObjectSorting", [1.0, 0.75, 0.5, 0.5, 0.25]),
                          _fake("ACT", "BoxStowing", [0.5, 0.25, 0.0])])
    assert [r["method"] for r in rows] == ["ACT", "MIMO"]  # the paper's row order
    mimo = rows[1]
    assert mimo["ObjectSorting Identify"] == 100.0 and mimo["ObjectSorting Move"] == 75.0
    assert mimo["ObjectSorting Place"] == 25.0 and mimo["paper ObjectSorting Place"] == 80
    assert rows[0]["BoxStowing Transfer"] == 0.0 and rows[0]["paper BoxStowing Grasp"] == 76
    assert mimo["ObjectSorting trials"] == 4
    cells = T.table1_cells(episodes={"BoxStowing": 3, "BoxTransport": 4, "ObjectSorting": 5}, steps=5, trials=1)
    assert len(cells) == 18 and {c["episodes"] for c in cells} == {3, 4, 5}


def test_table3_relative_change_and_paper_values():
    res = [_fake("ACT", "BoxTransport", [0, 0, 0], (1.0, 2.0, 4.0), 200),
           _fake("MIMO", "BoxTransport", [0, 0, 0], (1.0, 1.5, 5.0), 150)]
    rows = T.table3_rows(res, params_paper={"act": 100e6, "mimo": 90e6})
    avg = next(r for r in rows if r["detail"] == "avg")
    assert avg["MIMO vs ACT %"] == -25.0 and avg["paper ACT"] == 1.94 and avg["paper MIMO"] == 1.89
    paper = rows[-1]
    assert paper["MIMO vs ACT %"] == -10.0 and paper["paper MIMO"] == 103.77
