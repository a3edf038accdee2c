"""Hardening, issue 12 item 2: kill -9 at random points, rerun, nothing lost.

A small version of ``scripts/kill_resume_all.py`` (one kill each of ``wamlab train``, a
``wamlab.cache`` sweep and ``wamlab figures``; ``wamlab collect`` has its own small
version in tests/data/test_collect.py). The full version's result is in the issue's
closing note.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("kill_resume_all", ROOT / "scripts/kill_resume_all.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_kill_resume_small(tmp_path):
    mod = _script()
    logs: list[str] = []
    report = mod.run_all(tmp_path, only=("train", "sweep", "figures"), kills=1, rng_seed=3, small=True,
                         log=logs.append)
    for name, r in report["scenarios"].items():
        assert r["ok"], (name, r, logs)
        for e in r["kills"]:
            assert not e["problems"] and not e.get("surviving_children"), (name, e)
    train = report["scenarios"]["train"]["comparison"]
    assert train["weights_bit_exact"] and train["optimizer_state_bit_exact"] and train["metrics_equal"]
    assert report["scenarios"]["sweep"]["identical"]
    assert not report["scenarios"]["figures"]["differing"]
