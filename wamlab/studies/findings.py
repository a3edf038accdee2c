"""Measured-versus-paper tables that a study notebook computes from its own numbers.

A study closes with claims: what was measured, our value (computed from the numbers the
notebook has just produced, never typed in), the paper's value (typed from the paper, with
the table or figure it comes from) and a verdict on whether the two agree *in the sense the
paper makes its claim* — a direction, an ordering or a ratio, rarely an absolute value at
CPU scale. :func:`report` renders the claims as a Markdown table, writes ``finding.md`` and
``finding.json`` beside the notebook's figures and returns the table for display. The
gallery (:func:`wamlab.figures.write_gallery`) shows that table above the notebook's written
finding, so the numbers it prints are always those of the run that produced the figures.

Verdicts are computed too, with the helpers below:

* :func:`holds` — a claim that is a condition on our numbers ("flow error < video error").
* :func:`ordering` — the paper ranks several items; do ours rank the same way?
* :func:`reproduced` — a success rate / score the paper reports as clearly above a floor.

Closed-loop success rates come from a finite number of trials, so their verdicts read the
Wilson 95 % interval (:class:`Rate`), never the point estimate alone: a rate *reaches* a
threshold when its whole interval is at or above it (:func:`threshold_verdict`), one rate is
*above* another when their intervals are disjoint (:func:`compare_intervals`), and a
comparison the trials cannot decide -- overlapping intervals, an interval straddling the
threshold, two methods that both scored 0 -- is :data:`WITHIN_NOISE`, never agreement or
disagreement. :func:`rate_above`, :func:`rate_ordering` and :func:`rate_reproduced` are the
interval forms of :func:`holds`, :func:`ordering` and :func:`reproduced`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from wamlab.io import atomic_write, save_json
from wamlab.metrics import wilson_interval, within_noise

AGREES, PARTLY, DISAGREES, NOT_COMPARABLE = "agrees", "partly", "disagrees", "not comparable"
#: a comparison of rates whose Wilson intervals overlap (or straddle a threshold): the trials
#: cannot tell the two apart, so it is neither agreement nor disagreement
WITHIN_NOISE = "within noise"
VERDICTS = (AGREES, PARTLY, DISAGREES, WITHIN_NOISE, NOT_COMPARABLE)
FINDING_MD, FINDING_JSON = "finding.md", "finding.json"

Value = float | int | str | None


def _check_value(v: Value, what: str, field: str) -> None:
    if v is None or isinstance(v, str):
        return
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(f"claim {what!r}: {field} must be a number, a string or None, got {type(v).__name__}")
    if isinstance(v, float) and not math.isfinite(v):
        raise ValueError(f"claim {what!r}: {field} is {v} (not finite); report it as a string if it is expected")


@dataclass(frozen=True)
class Claim:
    """One row of a study's measured-vs-paper table.

    ``ours`` and ``paper`` are numbers (formatted with ``fmt`` and ``unit``) or text
    (``"0/10"``, ``"lowest at depth"``); ``paper=None`` means the paper gives no number.
    ``source`` names where the paper's value comes from ("Table III", "Fig. 5").
    ``timing=True`` marks a claim about measured wall time: it changes from run to run (and
    with the machine's load), so ``wamlab compare-figures`` leaves it out and the table says so.
    """

    what: str
    ours: Value
    paper: Value = None
    verdict: str = NOT_COMPARABLE
    source: str = ""
    unit: str = ""
    fmt: str = ".3g"
    timing: bool = False

    def __post_init__(self) -> None:
        if not self.what.strip():
            raise ValueError("claim needs a description (what)")
        if self.verdict not in VERDICTS:
            raise ValueError(f"claim {self.what!r}: verdict must be one of {VERDICTS}, got {self.verdict!r}")
        _check_value(self.ours, self.what, "ours")
        _check_value(self.paper, self.what, "paper")
        if self.ours is None:
            raise ValueError(f"claim {self.what!r}: ours is None; every claim reports a measured value")


def format_value(v: Value, fmt: str = ".3g", unit: str = "") -> str:
    """``v`` as table text: numbers through ``fmt`` (then ``unit``), text as is, None as '-'."""
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
    text = format(v, fmt) if isinstance(v, float) else str(v)
    if not unit:
        return text
    return f"{text}{unit}" if unit == "%" else f"{text} {unit}"


def holds(condition: bool, *, partly: bool = False) -> str:
    """Verdict of a claim that is a condition on our numbers (``partly`` for a mixed result)."""
    if partly:
        return PARTLY
    return AGREES if bool(condition) else DISAGREES


def ordering(ours: Mapping[str, float], paper_order: Sequence[str], *, lower_is_better: bool = True) -> str:
    """Do ``ours`` rank as ``paper_order`` (best first)? ``agrees`` when every item is strictly
    better than the next, ``partly`` when only the paper's best item is strictly our best,
    ``not comparable`` when all our values are equal (e.g. every success rate 0), else
    ``disagrees``. A tie never counts as agreement."""
    missing = [k for k in paper_order if k not in ours]
    if missing:
        raise KeyError(f"ordering: no measured value for {missing} (have {sorted(ours)})")
    score = [float(ours[k]) * (1.0 if lower_is_better else -1.0) for k in paper_order]
    if len(set(score)) == 1:
        return NOT_COMPARABLE
    if all(a < b for a, b in zip(score, score[1:])):
        return AGREES
    return PARTLY if all(score[0] < b for b in score[1:]) else DISAGREES


def reproduced(ours: float, paper: float, *, floor: float = 0.0, fraction: float = 0.5) -> str:
    """Verdict for a score the paper reports: ``agrees`` when ours reaches ``fraction`` of the
    paper's gain over ``floor``, ``partly`` when ours is above the floor, else ``disagrees``."""
    if paper <= floor:
        return NOT_COMPARABLE
    if ours - floor >= fraction * (paper - floor):
        return AGREES
    return PARTLY if ours > floor else DISAGREES


@dataclass(frozen=True)
class Rate:
    """``k`` successes out of ``n`` trials, with its Wilson 95 % interval (``n = 0``: not
    measured; its interval is the whole of [0, 1], so it never decides a comparison)."""

    k: int
    n: int

    def __post_init__(self) -> None:
        if not (0 <= int(self.k) <= int(self.n)):
            raise ValueError(f"Rate: need 0 <= k <= n, got k={self.k}, n={self.n}")
        object.__setattr__(self, "k", int(self.k))
        object.__setattr__(self, "n", int(self.n))

    @classmethod
    def pooled(cls, rates: Sequence[Rate]) -> Rate:
        """The successes and trials of ``rates`` summed (one rate over all their trials)."""
        return cls(sum(r.k for r in rates), sum(r.n for r in rates))

    @property
    def measured(self) -> bool:
        return self.n > 0

    @property
    def value(self) -> float | None:
        return self.k / self.n if self.n else None

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.k, self.n) if self.n else (0.0, 1.0)

    def text(self, percent: bool = False) -> str:
        """``"k/n [lo, hi]"`` (bounds as fractions, or whole percentages with ``percent``);
        ``"not run"`` without trials."""
        if not self.n:
            return "not run"
        lo, hi = self.interval
        bounds = f"[{100 * lo:.0f}, {100 * hi:.0f}] %" if percent else f"[{lo:.2f}, {hi:.2f}]"
        return f"{self.k}/{self.n} {bounds}"


ABOVE, BELOW = "above", "below"


def compare_intervals(a: Sequence[float], b: Sequence[float]) -> str:
    """:data:`ABOVE` when interval ``a = (lo, hi)`` lies wholly above ``b``, :data:`BELOW` when
    wholly below, else :data:`WITHIN_NOISE` (they overlap: the trials cannot order them)."""
    if within_noise(a, b):
        return WITHIN_NOISE
    return ABOVE if float(a[0]) > float(b[1]) else BELOW


def threshold_verdict(interval: Sequence[float], threshold: float) -> str:
    """``agrees`` if the interval ``(lo, hi)`` lies at or above ``threshold``, ``disagrees`` if
    it lies below, else :data:`WITHIN_NOISE` (it straddles it)."""
    lo, hi = float(interval[0]), float(interval[1])
    if lo >= threshold:
        return AGREES
    if hi < threshold:
        return DISAGREES
    return WITHIN_NOISE


def rate_above(ours: Rate, other: Rate) -> str:
    """Verdict of "``ours`` succeeds more often than ``other``": agrees when its interval lies
    above, disagrees when below, within noise when they overlap, not comparable when either
    has no trials."""
    if not (ours.measured and other.measured):
        return NOT_COMPARABLE
    order = compare_intervals(ours.interval, other.interval)
    return AGREES if order == ABOVE else DISAGREES if order == BELOW else WITHIN_NOISE


def rate_ordering(rates: Mapping[str, Rate], paper_order: Sequence[str]) -> str:
    """Do the rates rank as ``paper_order`` (best first)? Over the items measured here (not
    comparable with fewer than two): ``agrees`` when every item's interval lies above the
    next one's, ``disagrees`` when some pair lies the other way round (an item wholly below
    one the paper ranks after it), ``partly`` when only the paper's best item lies above all
    the others, else ``within noise``."""
    items = [name for name in paper_order if name in rates and rates[name].measured]
    if len(items) < 2:
        return NOT_COMPARABLE
    iv = {name: rates[name].interval for name in items}
    if any(compare_intervals(iv[a], iv[b]) == BELOW for i, a in enumerate(items) for b in items[i + 1:]):
        return DISAGREES
    if all(compare_intervals(iv[a], iv[b]) == ABOVE for a, b in zip(items, items[1:])):
        return AGREES
    if all(compare_intervals(iv[items[0]], iv[b]) == ABOVE for b in items[1:]):
        return PARTLY
    return WITHIN_NOISE


def rate_reproduced(ours: Rate, paper: float, *, floor: float = 0.0, fraction: float = 0.5) -> str:
    """:func:`reproduced` read off the interval: ``agrees`` when the whole interval reaches
    ``fraction`` of the paper's gain over ``floor``; below that mark, ``partly`` when the
    interval lies above the floor and ``disagrees`` when it does not; ``within noise`` when it
    straddles the mark. Not comparable without trials or when the paper is at the floor."""
    if not ours.measured or paper <= floor:
        return NOT_COMPARABLE
    mark = floor + fraction * (paper - floor)
    verdict = threshold_verdict(ours.interval, mark)
    if verdict != DISAGREES:
        return verdict
    return PARTLY if ours.interval[0] > floor else DISAGREES


# Verdicts of a number measured over training seeds, read off its Student-t interval
# (:func:`wamlab.metrics.seed_interval`: ``{"mean", "lo", "hi", "n"}``, no bounds with one seed).


def interval_text(iv: Mapping[str, Any], fmt: str = ".3f", scale: float = 1.0, unit: str = "") -> str:
    """``mean [lo, hi]`` of a :func:`~wamlab.metrics.seed_interval` (each times ``scale``, then ``unit``); one
    seed: ``mean (1 seed)``."""
    if iv["lo"] is None:
        return f"{format(scale * iv['mean'], fmt)}{unit} ({iv['n']} seed)"
    lo, hi = format(scale * iv["lo"], fmt), format(scale * iv["hi"], fmt)
    return f"{format(scale * iv['mean'], fmt)}{unit} [{lo}, {hi}]"


def interval_above(iv: Mapping[str, Any], threshold: float = 0.0) -> str:
    """Does the quantity lie above ``threshold``? ``agrees`` when its whole interval does,
    ``disagrees`` when it lies wholly below, else within noise; one seed: its value decides."""
    if iv["lo"] is None:
        return holds(iv["mean"] > threshold)
    return threshold_verdict((iv["lo"], iv["hi"]), threshold) if iv["lo"] != threshold else WITHIN_NOISE


def interval_below(iv: Mapping[str, Any], threshold: float = 0.0) -> str:
    """Does the quantity lie below ``threshold``? (:func:`interval_above` of its negative)."""
    flipped = {**iv, "mean": -iv["mean"], "lo": None if iv["hi"] is None else -iv["hi"],
               "hi": None if iv["lo"] is None else -iv["lo"]}
    return interval_above(flipped, -threshold)


def interval_within(iv: Mapping[str, Any], band: Sequence[float]) -> str:
    """``agrees`` when the whole interval lies inside ``band = (low, high)``, ``disagrees`` when
    it lies wholly outside, else within noise (it straddles an edge); one seed: its value decides."""
    low, high = band
    if iv["lo"] is None:
        return holds(low <= iv["mean"] <= high)
    if low <= iv["lo"] and iv["hi"] <= high:
        return AGREES
    if iv["hi"] < low or iv["lo"] > high:
        return DISAGREES
    return WITHIN_NOISE


def interval_reproduced(iv: Mapping[str, Any], paper: float, *, floor: float, fraction: float) -> str:
    """:func:`reproduced` read off an interval over seeds, as
    :func:`rate_reproduced` reads a Wilson interval: ``agrees`` when
    the whole interval reaches ``fraction`` of the paper's gain over ``floor``, within noise
    when it straddles that mark, below it ``partly`` when the interval lies above the floor and
    ``disagrees`` otherwise; an interval that includes 0 is within noise. One seed: its value."""
    if iv["lo"] is None:
        return reproduced(iv["mean"], paper, floor=floor, fraction=fraction)
    if iv["lo"] <= 0 <= iv["hi"]:
        return WITHIN_NOISE
    mark = floor + fraction * (paper - floor)
    verdict = threshold_verdict((iv["lo"], iv["hi"]), mark)
    if verdict != DISAGREES:
        return verdict
    return PARTLY if iv["lo"] > floor else DISAGREES


def all_of(verdicts: Sequence[str]) -> str:
    """One verdict for a claim made of several parts ("on every axis", "under every condition"),
    over the parts that could be compared: not comparable without any, the common verdict when they share one, partly when some
    agree (or partly agree) and some do not, otherwise disagrees if a part disagrees, else
    within noise."""
    verdicts = [v for v in verdicts if v != NOT_COMPARABLE]
    if not verdicts:
        return NOT_COMPARABLE
    if len(set(verdicts)) == 1:
        return verdicts[0]
    if AGREES in verdicts or PARTLY in verdicts:
        return PARTLY
    return DISAGREES if DISAGREES in verdicts else WITHIN_NOISE


def to_markdown(claims: Sequence[Claim], title: str | None = None) -> str:
    """The claims as a Markdown table (ours beside the paper's, with the verdict)."""
    if not claims:
        raise ValueError("no claims to report")
    lines = [f"**{title}**", ""] if title else []
    lines += ["| measured | ours | paper | paper source | verdict |", "|---|---|---|---|---|"]
    for c in claims:
        what = c.what + (" (wall-clock timing; varies from run to run)" if c.timing else "")
        cells = [what, format_value(c.ours, c.fmt, c.unit), format_value(c.paper, c.fmt, c.unit),
                 c.source or "-", c.verdict]
        lines.append("| " + " | ".join(s.replace("|", "\\|").replace("\n", " ") for s in cells) + " |")
    return "\n".join(lines) + "\n"


def report(claims: Sequence[Claim], figure_dir: str | os.PathLike | None = None, *,
           title: str = "Measured in this run vs the paper", context: Mapping[str, Any] | None = None) -> Any:
    """Render ``claims``; with ``figure_dir``, also write ``finding.md`` / ``finding.json`` there
    (atomically). Returns an IPython Markdown object when IPython is present (so a notebook cell
    ending in ``report(...)`` shows the table), else the Markdown text. ``context`` (the run's
    budgets, trial counts) is stored in the JSON and printed under the table."""
    md = to_markdown(claims, title)
    if context:
        md += "\n" + "; ".join(f"{k}: {v}" for k, v in context.items()) + "\n"
    if figure_dir is not None:
        out = Path(figure_dir)
        out.mkdir(parents=True, exist_ok=True)
        with atomic_write(out / FINDING_MD, "w") as f:
            f.write(md)
        save_json(out / FINDING_JSON, {"title": title, "claims": [asdict(c) for c in claims],
                                       "context": dict(context or {})})
    try:
        from IPython.display import Markdown  # lazy: IPython only to show the table in a notebook
    except ImportError:  # pragma: no cover - IPython ships with the dev extras
        return md
    return Markdown(md)


__all__ = ["Claim", "VERDICTS", "AGREES", "PARTLY", "DISAGREES", "WITHIN_NOISE", "NOT_COMPARABLE", "FINDING_MD",
           "FINDING_JSON", "ABOVE", "BELOW", "Rate", "compare_intervals", "threshold_verdict", "rate_above",
           "rate_ordering", "rate_reproduced", "all_of", "interval_text",
           "interval_above", "interval_below", "interval_within", "interval_reproduced", "format_value", "holds", "ordering", "reproduced", "to_markdown",
           "report"]
