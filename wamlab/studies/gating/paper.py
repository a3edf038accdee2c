"""RISE's paper side of the gating study: the compared methods, the horizons and the
paper's Table I / Table II numbers."""

from __future__ import annotations

from typing import Any

LONG_TASK = "MovePickMovePlace"

# name -> (RISEConfig overrides, transitions)
METHODS: dict[str, tuple[dict[str, Any], str]] = {
    "GR00T": ({"n_experts": 1, "training_mode": "no_warmup"}, "oracle"),
    "RISE w/o warm-up": ({"training_mode": "no_warmup"}, "oracle"),
    "RISE (energy-guided only)": ({"training_mode": "energy_only"}, "gating"),
    "RISE": ({"training_mode": "rise"}, "gating"),
}
SLUGS = {"GR00T": "groot", "RISE w/o warm-up": "rise_no_warmup", "RISE (energy-guided only)": "rise_energy_only",
         "RISE": "rise"}
HORIZONS: dict[str, str] = {"2-subtask": "MovePick", "3-subtask": "PickMovePlace", "4-subtask": LONG_TASK}

# RISE Table I (simulation success %, best checkpoint of the sweep), the paper's numbers.
PAPER_TABLE_I: list[dict[str, Any]] = [
    {"task": "2-subtask (apple)", "GR00T": 90, "RISE w/o warm-up": 100, "RISE": 100},
    {"task": "2-subtask (bottle)", "GR00T": 40, "RISE w/o warm-up": 80, "RISE": 80},
    {"task": "2-subtask (cup)", "GR00T": 100, "RISE w/o warm-up": 90, "RISE": 100},
    {"task": "3-subtask (apple / sink)", "GR00T": 80, "RISE w/o warm-up": 100, "RISE": 100},
    {"task": "3-subtask (bottle / sink)", "GR00T": 60, "RISE w/o warm-up": 70, "RISE": 80},
    {"task": "3-subtask (cup / sink)", "GR00T": 80, "RISE w/o warm-up": 90, "RISE": 100},
    {"task": "3-subtask (apple / trash bin)", "GR00T": 80, "RISE w/o warm-up": 70, "RISE": 90},
    {"task": "4-subtask (apple / sink)", "GR00T": 90, "RISE w/o warm-up": 100, "RISE": 80},
    {"task": "4-subtask (bottle / sink)", "GR00T": 30, "RISE w/o warm-up": 60, "RISE": 60},
    {"task": "4-subtask (cup / sink)", "GR00T": 90, "RISE w/o warm-up": 80, "RISE": 80},
    {"task": "4-subtask (apple / trash bin)", "GR00T": 70, "RISE w/o warm-up": 90, "RISE": 90},
]
PAPER_TABLE_I_AVERAGE = {"GR00T": 73.6, "RISE w/o warm-up": 84.5, "RISE": 87.3}
# RISE Table II (real world) averages: the only table with the energy-guided-only variant.
PAPER_TABLE_II_AVERAGE = {"GR00T": 30.0, "RISE w/o warm-up": 6.7, "RISE (energy-guided only)": 26.7, "RISE": 50.0}


def paper_by_horizon() -> dict[str, dict[str, float]]:
    """The paper's Table I averaged per horizon: ``{horizon: {method: SR %}}``."""
    out: dict[str, dict[str, float]] = {}
    for h in HORIZONS:
        rows = [r for r in PAPER_TABLE_I if r["task"].startswith(h)]
        out[h] = {m: sum(r[m] for r in rows) / len(rows) for m in ("GR00T", "RISE w/o warm-up", "RISE")}
    return out
