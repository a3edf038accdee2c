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
5. the error of both signals falls with every increase in data;
6. (with three fractions or more and intervals) the log-log slope of video's error is steeper
   than flow's -- Fig. 4's straight lines converging as the data grows;
7. (when the runs record convergence) no run reached its step cap still improving.

A summary that names its ``interval`` (``summary["interval"]``: what
:func:`wamlab.studies.id_scaling.summarise` writes) is read through the spread over seeds:
every comparison is made seed by seed (the flow and video probes of a seed share their subset,
initial weights and held-out draws; the fractions of a seed are nested subsets), and the
verdict reads the 95 % Student-t interval over seeds of the paired difference
(:func:`wamlab.metrics.seed_interval`): a difference whose interval includes 0
is :data:`~wamlab.studies.findings.WITHIN_NOISE`, and a gap is compared with the paper's
threshold or band by where its whole interval lies (an interval straddling it is within
noise). With a single seed there is no spread and the point values decide. A summary without
an ``interval`` entry is read on its seed means alone (claims 1-5).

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

from wamlab.metrics import seed_interval
from wamlab.studies.findings import (
    AGREES,
    DISAGREES,
    WITHIN_NOISE,
    Claim,
    all_of,
    holds,
    interval_above,
    interval_below,
    interval_reproduced,
    interval_text,
    interval_within,
    ordering,
    reproduced,
)
from wamlab.studies.id_scaling import PAPER, paired_by_seed, seed_slopes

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

    @property
    def intervals(self) -> bool:
        """Whether the summary names its interval over seeds (the claims then read it)."""
        return "interval" in self.summary

    @property
    def records_convergence(self) -> bool:
        """Whether the runs record their convergence verdict (``converged``)."""
        return bool(self.runs) and all("converged" in r for r in self.runs)

    def pairs(self, a: Mapping[str, Any], b: Mapping[str, Any]) -> dict[Any, tuple[float, float]]:
        """``{seed: (min error of a, min error of b)}`` (:func:`wamlab.studies.id_scaling.paired_by_seed`;
        fractions given as the summary's keys are matched as numbers)."""
        def numeric(sel: Mapping[str, Any]) -> dict[str, Any]:
            return {k: float(v) if k == "fraction" else v for k, v in sel.items()}

        return paired_by_seed(self.runs, numeric(a), numeric(b))

    def seed_gaps(self, fraction: str) -> list[float]:
        """Per seed, how much lower its flow probe's error is than its video probe's (1 - flow / video)."""
        pairs = self.pairs({"condition": "flow", "fraction": fraction}, {"condition": "video", "fraction": fraction})
        return [1.0 - flow / video for flow, video in pairs.values() if video > 0]

    def gap_interval(self, fraction: str) -> dict[str, Any]:
        """The per-seed gaps at ``fraction``: mean and interval (:func:`seed_interval`)."""
        return seed_interval(self.seed_gaps(fraction))


def load(figure_dir: str | os.PathLike) -> ScalingNumbers:
    """The numbers a run of notebook 03 saved in ``figure_dir``."""
    folder = Path(figure_dir)
    summary = json.loads((folder / SUMMARY_FILE).read_text())
    runs = json.loads((folder / RUNS_FILE).read_text())["rows"]
    return ScalingNumbers(summary, runs)


def percent(fraction: str | float) -> str:
    """A data fraction as the table writes it: 0.01 -> "1 %"."""
    return f"{100 * float(fraction):g} %"


def _seeds_text(iv: Mapping[str, Any]) -> str:
    return f"{iv['n']} seed{'s' if iv['n'] != 1 else ''}"


def _smallest_fraction_claim(numbers: ScalingNumbers) -> Claim:
    smallest = numbers.fractions[0]
    flow, video = numbers.mean_error("flow", smallest), numbers.mean_error("video", smallest)
    gap = numbers.gap(smallest)
    where = ("" if float(smallest) == PAPER_SMALLEST_FRACTION
             else f" (the smallest fraction of this run; the paper's is {percent(PAPER_SMALLEST_FRACTION)})")
    what = (f"Fig. 4: min held-out action error, flow vs video, at {percent(smallest)} of the data{where}; "
            f"agrees from half the paper's gap, partly above {percent(SMALL_DATA_GAP_FLOOR)} "
            "(the paper's large-data gap)")
    paper = f"{PAPER_FLOW_ERROR_AT_1PCT:.3f} vs {PAPER_VIDEO_ERROR_AT_1PCT:.3f} ({100 * PAPER_GAP_AT_1PCT:.0f} % lower)"
    if not numbers.intervals:
        return Claim(what, f"{flow:.3f} vs {video:.3f} (flow lower by {100 * gap:.1f} %)", paper,
                     reproduced(100 * gap, 100 * PAPER_GAP_AT_1PCT, floor=100 * SMALL_DATA_GAP_FLOOR,
                                fraction=SMALL_DATA_SHARE_OF_PAPER_GAP),
                     f"§4.4, Fig. 4 ({percent(PAPER_SMALLEST_FRACTION)})")
    iv = numbers.gap_interval(smallest)
    return Claim(
        what + "; the gap paired by seed, within noise when its 95 % interval includes 0",
        f"{flow:.3f} vs {video:.3f} (flow lower by {interval_text(iv, '.1f', 100, ' %')}"
        + (f" over {_seeds_text(iv)})" if iv["lo"] is not None else ")"),
        paper,
        interval_reproduced({k: (100 * v if k in ('mean', 'lo', 'hi') and v is not None else v)
                             for k, v in iv.items()}, 100 * PAPER_GAP_AT_1PCT, floor=100 * SMALL_DATA_GAP_FLOOR,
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
    band_low, band_high = LARGE_DATA_GAP_BAND
    paper_low, paper_high = PAPER_LARGE_DATA_GAP
    what = (f"Fig. 4: flow-vs-video gap at {percent(PAPER_LARGE_DATA_FROM)} of the data and above "
            f"(agrees within {100 * band_low:g}-{100 * band_high:g} %, "
            f"i.e. {100 * paper_low:g}-{100 * paper_high:g} % +- {100 * LARGE_DATA_GAP_TOLERANCE:g} pt)")
    if not numbers.intervals:
        gaps = [numbers.gap(f) for f in large]
        within = [band_low <= g <= band_high for g in gaps]
        return Claim(what, ", ".join(f"{100 * g:.1f} % at {percent(f)}" for f, g in zip(large, gaps)),
                     _paper_large_data_gap(), holds(all(within), partly=any(within) and not all(within)),
                     "§4.4 text")
    intervals = {f: numbers.gap_interval(f) for f in large}
    return Claim(
        what + "; per fraction, the 95 % interval of the gap over seeds inside the band (straddling an edge: "
               "within noise)",
        ", ".join(f"{interval_text(iv, '.1f', 100, ' %')} at {percent(f)}" for f, iv in intervals.items()),
        _paper_large_data_gap(),
        all_of([interval_within(iv, LARGE_DATA_GAP_BAND) for iv in intervals.values()]),
        "§4.4 text")


def _narrowing_claim(numbers: ScalingNumbers) -> Claim | None:
    if len(numbers.fractions) < 2:
        return None
    gap_by_fraction = {percent(f): numbers.gap(f) for f in numbers.fractions}
    larger = " and ".join(percent(f) for f in PAPER_FRACTIONS[1:])
    paper = f"{100 * PAPER_GAP_AT_1PCT:.0f} % at {percent(PAPER_SMALLEST_FRACTION)} > {_paper_large_data_gap()} at {larger}"
    if not numbers.intervals:
        # the paper's order: the largest gap at the smallest fraction, narrowing as the data grows
        paper_order = list(gap_by_fraction)
        verdict = (DISAGREES if len(set(gap_by_fraction.values())) < 2
                   else ordering(gap_by_fraction, paper_order, lower_is_better=False))
        widest_first = sorted(gap_by_fraction, key=gap_by_fraction.get, reverse=True)
        return Claim(
            "Fig. 4: the gap is largest at the smallest fraction and narrows with data",
            " > ".join(f"{100 * gap_by_fraction[k]:.1f} % at {k}" for k in widest_first), paper, verdict, "Fig. 4")
    smallest, *rest = numbers.fractions
    small_gaps = dict(zip(*_seeded_gaps(numbers, smallest)))
    drops = {}
    for f in rest:
        gaps = dict(zip(*_seeded_gaps(numbers, f)))
        drops[f] = seed_interval([small_gaps[s] - gaps[s] for s in small_gaps if s in gaps])
    return Claim(
        f"Fig. 4: the gap is largest at the smallest fraction: the gap at {percent(smallest)} minus the gap at each "
        "larger fraction, paired by seed (agrees when its 95 % interval lies above 0)",
        ", ".join(f"{interval_text(iv, '+.1f', 100, ' pt')} vs {percent(f)}" for f, iv in drops.items()),
        paper, all_of([interval_above(iv) for iv in drops.values()]), "Fig. 4")


def _seeded_gaps(numbers: ScalingNumbers, fraction: str) -> tuple[list[Any], list[float]]:
    pairs = numbers.pairs({"condition": "flow", "fraction": fraction}, {"condition": "video", "fraction": fraction})
    seeds = [s for s, (_, video) in pairs.items() if video > 0]
    return seeds, [1.0 - pairs[s][0] / pairs[s][1] for s in seeds]


def _run_pairs_claim(numbers: ScalingNumbers) -> Claim:
    pairs: dict[tuple[Any, Any], dict[str, float]] = {}
    for run in numbers.runs:
        pairs.setdefault((run["fraction"], run["seed"]), {})[run["condition"]] = run["min_error"]
    complete = [p for p in pairs.values() if "flow" in p and "video" in p]
    flow_wins = sum(p["flow"] < p["video"] for p in complete)
    if not numbers.intervals:
        return Claim(
            "Fig. 4: flow error below video error, per (fraction, seed) run pair",
            f"{flow_wins}/{len(complete)}", "flow below video at every scale",
            holds(flow_wins == len(complete) > 0, partly=0 < flow_wins < len(complete)), "Fig. 4")
    verdicts = {}
    for f in numbers.fractions:
        both = numbers.pairs({"condition": "flow", "fraction": f}, {"condition": "video", "fraction": f})
        verdicts[f] = interval_above(seed_interval([video - flow for flow, video in both.values()]))
    counts = {v: sum(x == v for x in verdicts.values()) for v in (AGREES, WITHIN_NOISE, DISAGREES)}
    return Claim(
        "Fig. 4: flow error below video error, per fraction: video minus flow paired by seed (agrees when its "
        "95 % interval lies above 0, within noise when it includes 0)",
        f"flow lower at {counts[AGREES]}/{len(verdicts)} fractions, within noise at {counts[WITHIN_NOISE]}, "
        f"higher at {counts[DISAGREES]}; {flow_wins}/{len(complete)} run pairs",
        "flow below video at every scale", all_of(list(verdicts.values())), "Fig. 4")


def _falling_error_claim(numbers: ScalingNumbers) -> Claim:
    fractions = numbers.fractions
    means = ", ".join(f"{c}: " + " > ".join(f"{numbers.mean_error(c, f):.3f}" for f in fractions)
                      for c in CONDITIONS)
    if not numbers.intervals:
        falls = {c: all(numbers.mean_error(c, smaller) > numbers.mean_error(c, larger)
                        for smaller, larger in zip(fractions, fractions[1:]))
                 for c in CONDITIONS}
        return Claim(
            "Fig. 4: held-out error falls with every increase in data, for both signals "
            "(more data also gets more steps here)",
            means, "decreasing (log-log)",
            holds(all(falls.values()), partly=any(falls.values()) and not all(falls.values())),
            "Fig. 4")
    steps = []
    for c in CONDITIONS:
        for smaller, larger in zip(fractions, fractions[1:]):
            both = numbers.pairs({"condition": c, "fraction": smaller}, {"condition": c, "fraction": larger})
            steps.append(interval_above(seed_interval([a - b for a, b in both.values()])))
    falls = sum(v == AGREES for v in steps)
    return Claim(
        "Fig. 4: held-out error falls with every increase in data, for both signals (each step of data paired by "
        "seed; agrees when the fall's 95 % interval lies above 0)",
        f"{means} (mean over seeds); {falls}/{len(steps)} falls outside noise",
        "decreasing (log-log)", all_of(steps), "Fig. 4")


def _slope_claim(numbers: ScalingNumbers) -> Claim | None:
    """Video's log-log slope steeper than flow's (Fig. 4: the lines converge with data)."""
    if not numbers.intervals or len(numbers.fractions) < 3:
        return None
    slopes = {c: seed_slopes(numbers.runs, c) for c in CONDITIONS}
    if not all(slopes.values()):
        return None
    both = [s for s in slopes["flow"] if s in slopes["video"]]
    difference = seed_interval([slopes["video"][s] - slopes["flow"][s] for s in both])
    per_signal = ", ".join(f"{c} {interval_text(seed_interval(list(slopes[c].values())), '.3f')}"
                           for c in CONDITIONS)
    return Claim(
        "Fig. 4 (log-log): slope of log min held-out error on log training windows, fitted per seed; video's "
        "steeper than flow's (the gap narrows; agrees when the 95 % interval of video minus flow over seeds "
        "lies below 0)",
        f"{per_signal}; video - flow {interval_text(difference, '+.3f')}",
        "video steeper than flow (the lines converge)", interval_below(difference), "Fig. 4")


def _convergence_claim(numbers: ScalingNumbers) -> Claim | None:
    """Runs that reached their step cap while the held-out error was still improving."""
    if not numbers.records_convergence:
        return None
    runs = numbers.runs
    open_runs = [r for r in runs if r["converged"] is False]
    unknown = sum(r["converged"] is None for r in runs)
    names = "; ".join(f"{r['condition']} {percent(r['fraction'])} seed {r['seed']}" for r in open_runs[:6])
    ours = f"{len(open_runs)}/{len(runs)} not converged" + (f" ({names}{' ...' if len(open_runs) > 6 else ''})"
                                                           if open_runs else "")
    if unknown:
        ours += f"; {unknown} without a verdict"
    return Claim(
        "every probe trained to its held-out plateau: runs that reached their step cap still improving "
        "(not converged)", ours, "minimum held-out error of each trained probe",
        holds(not open_runs and not unknown), "§4.4")


def claims(numbers: ScalingNumbers) -> list[Claim]:
    """The measured-vs-paper claims of notebook 03, in the table's order (the large-data and
    narrowing claims only where the run has the fractions they need; the slope claim with
    intervals and three fractions or more; the convergence claim when the runs record it)."""
    found = [_smallest_fraction_claim(numbers), _large_data_claim(numbers), _narrowing_claim(numbers),
             _run_pairs_claim(numbers), _falling_error_claim(numbers), _slope_claim(numbers),
             _convergence_claim(numbers)]
    return [c for c in found if c is not None]


def run_context(numbers: ScalingNumbers) -> dict[str, Any]:
    """The run's budgets printed under the table: seeds, windows per fraction, held-out
    windows, and either the steps per fraction with the runs whose best checkpoint is the
    last (runs of a fixed length) or the step cap, the stop steps per fraction, the runs not
    converged and the interval (runs trained to a plateau)."""
    summary, runs = numbers.summary, numbers.runs
    windows = sorted(summary["n_train_windows"].items(), key=lambda item: float(item[0]))
    context: dict[str, Any] = {
        "seeds": ", ".join(str(s) for s in summary["seeds"]),
        "training windows": ", ".join(f"{percent(f)} = {n}" for f, n in windows),
    }
    if runs and all("stop_step" in r for r in runs):
        by_fraction: dict[str, list[int]] = {}
        for r in runs:
            by_fraction.setdefault(str(r["fraction"]), []).append(int(r["stop_step"]))
        context["step cap"] = ", ".join(sorted({str(r["step_cap"]) for r in runs}, key=int))
        context["stop steps (min-max)"] = ", ".join(
            f"{percent(f)}: {min(v)}-{max(v)}" for f, v in sorted(by_fraction.items(), key=lambda item: float(item[0])))
        context["held-out windows"] = summary["n_test_windows"]
        context["not converged"] = f"{sum(r.get('converged') is False for r in runs)}/{len(runs)}"
        if numbers.intervals:
            interval = summary["interval"]
            context["interval"] = f"{100 * interval['level']:g} % {interval['method']}"
    else:
        steps = sorted({str(r["fraction"]): r["steps"] for r in runs}.items(), key=lambda item: float(item[0]))
        best_at_last = sum(r["best_step"] == r["steps"] for r in runs)
        context["steps"] = ", ".join(f"{percent(f)}: {s}" for f, s in steps)
        context["held-out windows"] = summary["n_test_windows"]
        context["runs whose best checkpoint is the last"] = f"{best_at_last}/{len(runs)}"
    context["error"] = ERROR_NOTE
    context["quick"] = summary["quick"]
    return context


__all__ = ["PAPER_FRACTIONS", "PAPER_SMALLEST_FRACTION", "PAPER_FLOW_ERROR_AT_1PCT", "PAPER_VIDEO_ERROR_AT_1PCT",
           "PAPER_GAP_AT_1PCT", "PAPER_LARGE_DATA_FROM", "PAPER_LARGE_DATA_GAP", "SMALL_DATA_SHARE_OF_PAPER_GAP",
           "SMALL_DATA_GAP_FLOOR", "LARGE_DATA_GAP_TOLERANCE", "LARGE_DATA_GAP_BAND", "ScalingNumbers", "load",
           "percent", "claims", "run_context"]
