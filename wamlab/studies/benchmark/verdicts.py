"""The benchmark's targets (:data:`~wamlab.studies.benchmark.config.TARGETS`) as computed
verdicts: a rate agrees with a threshold when its whole Wilson interval is at or above it."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from wamlab.sim.tasks import get_task
from wamlab.studies.benchmark.config import (
    PAPER_MODELS,
    SEGMENTS,
    SHORT_TASKS,
    TARGETS,
    BenchmarkConfig,
)
from wamlab.studies.benchmark.ladder import BenchmarkResults
from wamlab.studies.findings import (
    AGREES,
    DISAGREES,
    NOT_COMPARABLE,
    WITHIN_NOISE,
    Claim,
    threshold_verdict,
)


def _rate_text(row: Mapping[str, Any] | None) -> str:
    if row is None:
        return "not run"
    if row.get("status") != "ok":
        return "failed"
    return f"{row['success_rate']:.2f} ({row['k']}/{row['n']}, [{row['ci_lo']:.2f}, {row['ci_hi']:.2f}])"


def _count_verdict(agree: int, possible: int, needed: int) -> str:
    """Verdict of "at least ``needed`` cells reach a threshold": ``agree`` cells do for sure
    (whole interval above), ``possible`` might (interval reaches it)."""
    if agree >= needed:
        return AGREES
    if possible < needed:
        return DISAGREES
    return WITHIN_NOISE


def claims(results: BenchmarkResults, include_timing: bool = True) -> list[Claim]:
    """The targets (:data:`TARGETS`) as computed verdicts on ``results`` (one Claim each):

    * each baseline of ``TARGETS["baselines"]`` on each of ``baseline_tasks`` at least
      ``baseline_rate``;
    * each paper model at least ``paper_rate`` on at least ``paper_rungs`` short rungs;
    * the best paper model at least ``long_rate`` on a rung of ``long_subtasks`` or more;
    * RISE at least ``segment_rate`` on each segment;
    * cells whose training hit its cap while still improving, and cells that failed;
    * with ``include_timing``, the run's wall time against ``budget_min`` (a timing claim:
      meaningful for a cold full run only).

    A cell that was not run, or failed, makes its claim "not comparable".
    """
    T = TARGETS
    out: list[Claim] = []
    src = "benchmark target"

    for p in T["baselines"]:
        for t in T["baseline_tasks"]:
            row = results.cell(p, t)
            ok = row is not None and row.get("status") == "ok"
            verdict = threshold_verdict((row["ci_lo"], row["ci_hi"]), T["baseline_rate"]) if ok else NOT_COMPARABLE
            out.append(Claim(f"{p} success on {t}", _rate_text(row), f">= {T['baseline_rate']:.2f}", verdict, src))

    ladder = list(SHORT_TASKS)  # the target counts the ladder's rungs, whatever part of it was run
    for p in PAPER_MODELS:
        cells = [(t, results.cell(p, t)) for t in ladder]
        run_ = [(t, r) for t, r in cells if r is not None and r.get("status") == "ok"]
        if not run_:
            out.append(Claim(f"{p}: short rungs at >= {T['paper_rate']:.2f}", "not run" if all(
                r is None for _, r in cells) else "failed", f">= {T['paper_rungs']} rungs", NOT_COMPARABLE, src))
            continue
        agree = sum(r["ci_lo"] >= T["paper_rate"] for _, r in run_)
        possible = sum(r["ci_hi"] >= T["paper_rate"] for _, r in run_)
        text = f"{agree} sure, {possible} possible of {len(run_)}: " + "; ".join(
            f"{t} {_rate_text(r)}" for t, r in run_)
        verdict = _count_verdict(agree, possible, T["paper_rungs"])
        if verdict == DISAGREES and possible + len(ladder) - len(run_) >= T["paper_rungs"]:
            verdict = NOT_COMPARABLE  # the missing rungs could still make it
        out.append(Claim(f"{p}: short rungs at >= {T['paper_rate']:.2f}", text, f">= {T['paper_rungs']} rungs",
                         verdict, src))

    long_rows = [r for r in results.rows if r["policy"] in PAPER_MODELS and r.get("status") == "ok"
                 and len(get_task(r["task"]).subtasks) >= T["long_subtasks"]]
    what = f"best paper model on a rung of >= {T['long_subtasks']} subtasks"
    if long_rows:
        best = max(long_rows, key=lambda r: (r["success_rate"], r["ci_lo"]))
        verdict = _count_verdict(sum(r["ci_lo"] >= T["long_rate"] for r in long_rows),
                                 sum(r["ci_hi"] >= T["long_rate"] for r in long_rows), 1)
        out.append(Claim(what, f"{best['policy']} on {best['task']}: {_rate_text(best)}",
                         f">= {T['long_rate']:.2f}", verdict, src))
    else:
        out.append(Claim(what, "not run", f">= {T['long_rate']:.2f}", NOT_COMPARABLE, src))

    seg_model = T["segment_model"]
    for t in SEGMENTS:
        row = results.cell(seg_model, t)
        ok = row is not None and row.get("status") == "ok"
        verdict = threshold_verdict((row["ci_lo"], row["ci_hi"]), T["segment_rate"]) if ok else NOT_COMPARABLE
        out.append(Claim(f"{seg_model} success on segment {t}", _rate_text(row), f">= {T['segment_rate']:.2f}",
                         verdict, src))

    known = [r for r in results.rows if r.get("status") == "ok" and r.get("converged") is not None]
    not_conv = [f"{r['policy']}/{r['task']}" for r in known if r["converged"] is False]
    if known:
        text = f"{len(not_conv)} of {len(known)}" + (f": {', '.join(not_conv)}" if not_conv else "")
        out.append(Claim("cells whose training hit its step cap while still improving (not converged)", text, "0",
                         AGREES if not not_conv else DISAGREES, src))
    else:
        out.append(Claim("cells whose training hit its step cap while still improving (not converged)",
                         "training reports no convergence", "0", NOT_COMPARABLE, src))
    failed = results.errors
    out.append(Claim("cells that failed to run", f"{len(failed)} of {len(results.rows)}" + (
        ": " + "; ".join(f"{r['policy']}/{r['task']}: {r['error']}" for r in failed) if failed else ""), "0",
        AGREES if not failed else DISAGREES, src))
    if include_timing and results.wall_s is not None:
        minutes = results.wall_s / 60.0
        built = int(results.cache.get("built") or 0)
        full = dataclasses.replace(results.cfg, seed=0) == BenchmarkConfig.full()
        cold = built >= 2 * len(results.rows)  # at least every cell's training and evaluation built now
        parts = sorted({str(r["part"]) for r in results.rows if r.get("part") is not None})
        merged = len(parts) > 1  # benchmark.merge: the parts' wall times summed, never one cold run
        verdict = (AGREES if minutes <= T["budget_min"] else DISAGREES) if full and cold and not merged else NOT_COMPARABLE
        what = f"summed wall time of {len(parts)} merged runs" if merged else "wall time of this run"
        out.append(Claim(f"{what} ({'full' if full else 'not the full'} config, {built} cached "
                         f"artifacts built, {results.cache.get('hits')} reused; the target is for a cold full run)",
                         round(minutes, 1), f"<= {T['budget_min']:.0f}", verdict, src, unit="min", fmt=".1f",
                         timing=True))
    return out
