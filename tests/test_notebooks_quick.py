"""Every study notebook runs end to end in quick mode (what CI executes), and quick runs are
deterministic: the same seed gives the same numbers, and the same figure bytes, after
rebuilding every artifact.

This is the CI form of ``wamlab figures --quick`` (issue 11): a failing notebook fails here
with the notebook and cell named. The determinism re-run (``fresh=True``: datasets, encoders
and checkpoints rebuilt) covers the notebooks whose quick run took under
``DETERMINISM_BUDGET_S`` seconds, so CI stays inside its time budget; ``wamlab figures
--quick --fresh`` twice plus ``wamlab.figures.compare_numbers`` checks the rest by hand.
"""

import json
from pathlib import Path

import pytest

from wamlab import figures

ROOT = Path(__file__).resolve().parents[1]
DETERMINISM_BUDGET_S = 60.0
NUMERIC_RTOL = 1e-9
"""How far two runs' numbers may differ and still count as the same. A cell reused from the
cache may have been computed on another CPU or with another BLAS thread count, which reorders
floating-point reductions (a ridge probe's error moved by 1e-15 relative between CI machines);
a changed seed, sample or code path moves the same numbers by 1e-3 or more."""


@pytest.mark.slow
def test_every_notebook_runs_quick_and_is_deterministic(tmp_path):
    nb_dir = ROOT / "notebooks"
    first, second = tmp_path / "a", tmp_path / "b"
    rc = figures.run(quick=True, notebooks_dir=nb_dir, figures_dir=first, seed=0)
    index = json.loads((first / "_quick" / "index.json").read_text())
    failed = [r["error"] for r in index["notebooks"] if r["status"] != "ok"]
    assert rc == 0 and not failed, "\n".join(failed)
    assert {r["name"] for r in index["notebooks"]} == {p.stem for p in nb_dir.glob("*.ipynb")}
    # every study closes with a measured-vs-paper table computed from its own numbers
    no_table = [r["name"] for r in index["notebooks"]
                if not (first / "_quick" / r["name"] / "finding.json").is_file()]
    assert not no_table, f"notebooks without a computed finding table (wamlab.studies.findings): {no_table}"

    cheap = [r["name"] for r in index["notebooks"] if r["wall_s"] < DETERMINISM_BUDGET_S]
    assert cheap, "no notebook is cheap enough for the determinism re-run"
    assert figures.run(quick=True, notebooks_dir=nb_dir, figures_dir=second, seed=0,
                       only=cheap, fresh=True) == 0
    problems = []
    for name in cheap:
        diffs = figures.compare_numbers(first / "_quick" / name, second / "_quick" / name, rtol=NUMERIC_RTOL)
        diffs += figures.compare_files(first / "_quick" / name, second / "_quick" / name)
        if diffs:
            problems.append(f"{name}: quick run not deterministic:\n  " + "\n  ".join(diffs[:10]))
    assert not problems, "\n".join(problems)
