"""The verdict of notebook 03: FLOMO's inverse-dynamics scaling (§4.4, Fig. 4) against a run's numbers.

FLOMO trains an inverse-dynamics probe on ground-truth future scene flow ("flow") or future RGB
("video") with 1 %, 10 % and 100 % of a robot dataset and reports the minimum held-out action
error. It claims that motion is the more sample-efficient signal: at 1 % of the data flow's error
is about 22 % lower than video's (0.058 vs 0.074), and above 10 % the gap collapses to about
1-2 %. The claims below check, on the numbers :mod:`wamlab.studies.id_scaling` saved
(``summary.json`` and ``id_scaling_runs.json`` in the notebook's figure folder):

1. the gap at the run's smallest fraction against the paper's 1 % gap;
2. the gap at 10 % of the data and above against the paper's 1-2 %;
3. the gap is largest at the smallest fraction and narrows as the data grows;
4. flow's error is below video's in every (fraction, seed) pair of runs;
5. the error of both signals falls with every increase in data.

The paper's values come from FLOMO (``/work/shared/papers/flomo_scene-flow-wam.md``), typed once
in :data:`wamlab.studies.id_scaling.PAPER` and named below:
the §4.4 text gives the two errors at 1 % and the large-data gap, and Fig. 4's caption gives the
shape of the curves. Our absolute errors are a flow-matching loss on another action space and are
not comparable to the paper's; the verdicts compare relative gaps, orderings and directions.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wamlab.studies.findings import DISAGREES, Claim, holds, ordering, reproduced
from wamlab.studies.id_scaling import PAPER

#: §4.4: the probes are trained on {1%, 10%, 100%} of the MolmoAct2-BimanualYAM subset
PAPER_FRACTIONS = (0.01, 0.1, 1.0)
PAPER_SMALLEST_FRACTION = PAPER_FRACTIONS[0]
#: §4.4 text and Fig. 4: the minimum held-out action error at 1 % of the data
#: ("roughly 22% lower action error than video (0.058 vs. 0.074)")
PAPER_FLOW_ERROR_AT_1PCT = PAPER["flow_1pct"]
PAPER_VIDEO_ERROR_AT_1PCT = PAPER["video_1pct"]
#: how much lower flow's error is than video's at 1 % (1 - flow / video: the §4.4 text's "22%")
PAPER_GAP_AT_1PCT = PAPER["gap_1pct"]
#: §4.4 text: "the gap collapses to roughly 1% – 2% at scales above 10% of the dataset"
PAPER_LARGE_DATA_FROM = 0.1
PAPER_LARGE_DATA_GAP = tuple(PAPER["gap_above_10pct"])

#: the small-data gap agrees when ours reaches this share of the paper's gap above the floor
#: (the paper's large-data gap: a smaller gap is no sample-efficiency advantage)
SMALL_DATA_SHARE_OF_PAPER_GAP = 0.5
SMALL_DATA_GAP_FLOOR = PAPER_LARGE_DATA_GAP[1]
#: the large-data gap agrees within the paper's 1-2 % widened by this much on either side
LARGE_DATA_GAP_TOLERANCE = 0.01
LARGE_DATA_GAP_BAND = (PAPER_LARGE_DATA_GAP[0] - LARGE_DATA_GAP_TOLERANCE,
                       PAPER_LARGE_DATA_GAP[1] + LARGE_DATA_GAP_TOLERANCE)

SUMMARY_FILE = "summary.json"
RUNS_FILE = "id_scaling_runs.json"
CONDITIONS = ("flow", "video")
ERROR_NOTE = "action flow-matching loss (not comparable in absolute value to the paper's)"


@dataclass(frozen=True)
class ScalingNumbers:
    """What the notebook saved: ``summary`` is ``summary.json`` (per-condition mean errors by
    fraction, seeds, window counts) and ``runs`` the rows of ``id_scaling_runs.json`` (one per
    condition, fraction and seed)."""

    summary: Mapping[str, Any]
    runs: Sequence[Mapping[str, Any]]

    @property
    def fractions(self) -> list[str]:
        """The run's data fractions as the summary's keys ("0.01", "0.1", "1.0"), smallest first."""
        return sorted(self.summary["per_condition"]["flow"], key=float)

    def mean_error(self, condition: str, fraction: str) -> float:
        """The mean over seeds of the minimum held-out error of ``condition`` at ``fraction``."""
        return self.summary["per_condition"][condition][fraction]["mean"]

    def gap(self, fraction: str) -> float:
        """How much lower the flow probes' mean error is than the video probes' (1 - flow / video)."""
        flow, video = self.mean_error("flow", fraction), self.mean_error("video", fraction)
        return 1.0 - flow / video if video > 0 else 0.0


def load(figure_dir: str | os.PathLike) -> ScalingNumbers:
    """The numbers a run of notebook 03 saved in ``figure_dir``."""
    folder = Path(figure_dir)
    summary = json.loads((folder / SUMMARY_FILE).read_text())
    runs = json.loads((folder / RUNS_FILE).read_text())["rows"]
    return ScalingNumbers(summary, runs)


def percent(fraction: str | float) -> str:
    """A data fraction as the table writes it: 0.01 -> "1 %"."""
    return f"{100 * float(fraction):g} %"


def _smallest_fraction_claim(numbers: ScalingNumbers) -> Claim:
    smallest = numbers.fractions[0]
    flow, video = numbers.mean_error("flow", smallest), numbers.mean_error("video", smallest)
    gap = numbers.gap(smallest)
    where = ("" if float(smallest) == PAPER_SMALLEST_FRACTION
             else f" (the smallest fraction of this run; the paper's is {percent(PAPER_SMALLEST_FRACTION)})")
    return Claim(
        f"Fig. 4: min held-out action error, flow vs video, at {percent(smallest)} of the data{where}; "
        f"agrees from half the paper's gap, partly above {percent(SMALL_DATA_GAP_FLOOR)} "
        "(the paper's large-data gap)",
        f"{flow:.3f} vs {video:.3f} (flow lower by {100 * gap:.1f} %)",
        f"{PAPER_FLOW_ERROR_AT_1PCT:.3f} vs {PAPER_VIDEO_ERROR_AT_1PCT:.3f} ({100 * PAPER_GAP_AT_1PCT:.0f} % lower)",
        reproduced(100 * gap, 100 * PAPER_GAP_AT_1PCT, floor=100 * SMALL_DATA_GAP_FLOOR,
                   fraction=SMALL_DATA_SHARE_OF_PAPER_GAP),
        f"§4.4, Fig. 4 ({percent(PAPER_SMALLEST_FRACTION)})")


def _paper_large_data_gap() -> str:
    low, high = PAPER_LARGE_DATA_GAP
    return f"~{100 * low:g}-{100 * high:g} %"


def _large_data_claim(numbers: ScalingNumbers) -> Claim | None:
    fractions = numbers.fractions
    large = [f for f in fractions if float(f) >= PAPER_LARGE_DATA_FROM and f != fractions[0]]
    if not large:
        return None
    gaps = [numbers.gap(f) for f in large]
    band_low, band_high = LARGE_DATA_GAP_BAND
    within = [band_low <= g <= band_high for g in gaps]
    paper_low, paper_high = PAPER_LARGE_DATA_GAP
    return Claim(
        f"Fig. 4: flow-vs-video gap at {percent(PAPER_LARGE_DATA_FROM)} of the data and above "
        f"(agrees within {100 * band_low:g}-{100 * band_high:g} %, "
        f"i.e. {100 * paper_low:g}-{100 * paper_high:g} % +- {100 * LARGE_DATA_GAP_TOLERANCE:g} pt)",
        ", ".join(f"{100 * g:.1f} % at {percent(f)}" for f, g in zip(large, gaps)),
        _paper_large_data_gap(),
        holds(all(within), partly=any(within) and not all(within)),
        "§4.4 text")


def _narrowing_claim(numbers: ScalingNumbers) -> Claim | None:
    if len(numbers.fractions) < 2:
        return None
    gap_by_fraction = {percent(f): numbers.gap(f) for f in numbers.fractions}
    # the paper's order: the largest gap at the smallest fraction, narrowing as the data grows
    paper_order = list(gap_by_fraction)
    verdict = (DISAGREES if len(set(gap_by_fraction.values())) < 2
               else ordering(gap_by_fraction, paper_order, lower_is_better=False))
    widest_first = sorted(gap_by_fraction, key=gap_by_fraction.get, reverse=True)
    larger = " and ".join(percent(f) for f in PAPER_FRACTIONS[1:])
    return Claim(
        "Fig. 4: the gap is largest at the smallest fraction and narrows with data",
        " > ".join(f"{100 * gap_by_fraction[k]:.1f} % at {k}" for k in widest_first),
        f"{100 * PAPER_GAP_AT_1PCT:.0f} % at {percent(PAPER_SMALLEST_FRACTION)} > "
        f"{_paper_large_data_gap()} at {larger}",
        verdict, "Fig. 4")


def _run_pairs_claim(numbers: ScalingNumbers) -> Claim:
    pairs: dict[tuple[Any, Any], dict[str, float]] = {}
    for run in numbers.runs:
        pairs.setdefault((run["fraction"], run["seed"]), {})[run["condition"]] = run["min_error"]
    complete = [p for p in pairs.values() if "flow" in p and "video" in p]
    flow_wins = sum(p["flow"] < p["video"] for p in complete)
    return Claim(
        "Fig. 4: flow error below video error, per (fraction, seed) run pair",
        f"{flow_wins}/{len(complete)}", "flow below video at every scale",
        holds(flow_wins == len(complete) > 0, partly=0 < flow_wins < len(complete)), "Fig. 4")


def _falling_error_claim(numbers: ScalingNumbers) -> Claim:
    fractions = numbers.fractions
    falls = {c: all(numbers.mean_error(c, smaller) > numbers.mean_error(c, larger)
                    for smaller, larger in zip(fractions, fractions[1:]))
             for c in CONDITIONS}
    return Claim(
        "Fig. 4: held-out error falls with every increase in data, for both signals "
        "(more data also gets more steps here)",
        ", ".join(f"{c}: " + " > ".join(f"{numbers.mean_error(c, f):.3f}" for f in fractions)
                  for c in CONDITIONS),
        "decreasing (log-log)",
        holds(all(falls.values()), partly=any(falls.values()) and not all(falls.values())),
        "Fig. 4")


def claims(numbers: ScalingNumbers) -> list[Claim]:
    """The measured-vs-paper claims of notebook 03, in the table's order (the large-data and
    narrowing claims only where the run has the fractions they need)."""
    found = [_smallest_fraction_claim(numbers), _large_data_claim(numbers), _narrowing_claim(numbers),
             _run_pairs_claim(numbers), _falling_error_claim(numbers)]
    return [c for c in found if c is not None]


def run_context(numbers: ScalingNumbers) -> dict[str, Any]:
    """The run's budgets printed under the table: seeds, windows and steps per fraction, and
    how many runs had their best checkpoint at the last step."""
    summary, runs = numbers.summary, numbers.runs
    windows = sorted(summary["n_train_windows"].items(), key=lambda item: float(item[0]))
    steps = sorted({str(r["fraction"]): r["steps"] for r in runs}.items(), key=lambda item: float(item[0]))
    best_at_last = sum(r["best_step"] == r["steps"] for r in runs)
    return {
        "seeds": ", ".join(str(s) for s in summary["seeds"]),
        "training windows": ", ".join(f"{percent(f)} = {n}" for f, n in windows),
        "steps": ", ".join(f"{percent(f)}: {s}" for f, s in steps),
        "held-out windows": summary["n_test_windows"],
        "runs whose best checkpoint is the last": f"{best_at_last}/{len(runs)}",
        "error": ERROR_NOTE,
        "quick": summary["quick"],
    }


__all__ = ["PAPER_FRACTIONS", "PAPER_SMALLEST_FRACTION", "PAPER_FLOW_ERROR_AT_1PCT", "PAPER_VIDEO_ERROR_AT_1PCT",
           "PAPER_GAP_AT_1PCT", "PAPER_LARGE_DATA_FROM", "PAPER_LARGE_DATA_GAP", "SMALL_DATA_SHARE_OF_PAPER_GAP",
           "SMALL_DATA_GAP_FLOOR", "LARGE_DATA_GAP_TOLERANCE", "LARGE_DATA_GAP_BAND", "ScalingNumbers", "load",
           "percent", "claims", "run_context"]
