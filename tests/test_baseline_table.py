"""scripts/baseline_table.py: seed check and table assembly (no training, no sim)."""

import argparse
import importlib.util
import json
from pathlib import Path

import pytest

from wamlab.evaluate import EpisodeRecord, EvalResult

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "baseline_table.py"


def _module():
    spec = importlib.util.spec_from_file_location("baseline_table", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_eval_seeds_must_not_overlap_training_seeds():
    with pytest.raises(SystemExit):
        _module().main(["--episodes", "50", "--eval-seed", "10", "--table-only"])


def test_write_table(tmp_path):
    mod = _module()
    eps = [EpisodeRecord(index=i, seed=100 + i, success=i == 0, progress=float(i == 0), steps=50,
                         subtasks_done=[i == 0], subtask_done_steps=[None]) for i in range(2)]
    res = EvalResult(policy="bc", task="PushToMark", episodes=eps, subtask_kinds=["push"],
                     subtask_names=["push it"], num_parameters=123)
    args = argparse.Namespace(out=str(tmp_path), task="PushToMark", episodes=2, steps=10, eval_episodes=2,
                              eval_seed=100)
    mod.write_table(args, [(res, {"train_steps": 10, "train_wall_s": 60.0})], {}, None, [], 1.0)
    md = (tmp_path / "PushToMark.md").read_text()
    assert "| bc | PushToMark | 2 | 0.50 |" in md and md.rstrip().endswith("10 | 1.0 |")
    row = json.loads((tmp_path / "PushToMark.json").read_text())["rows"][0]
    assert row["SR"] == 0.5 and row["train_steps"] == 10 and row["params"] == 123
    assert "train_wall_min" in (tmp_path / "PushToMark.csv").read_text().splitlines()[0]
