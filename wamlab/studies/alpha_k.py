"""MIMO's Fig. 7 where MIMO acts: closed-loop success over the fusion ratio alpha and the
window k, every cell a benchmark cell.

The question (MIMO §IV-D, Fig. 7): how does success depend on alpha, the share of the
MRF-Net decoder's heads that attend globally (GRF) rather than inside k x k windows (LRF),
and on k? The paper's answer: best at alpha = 0.4, k = 6 (0.64 on Box Stowing, 50 trials
per cell), both pure paths (alpha = 0: local only; alpha = 1: global only) worse.

Where it is asked
-----------------
On Box Stowing no policy of ours completes the first grasp at a CPU budget, so every cell
would read 0 and the grid could not rank anything. The grid runs on the task where the
benchmark's MIMO acts (:data:`TASK`; notebook 08: PushToMark is MIMO's best short rung),
and :func:`claims` checks that the best cell reaches :data:`ANSWERABLE` (else the grid
cannot answer and the table says so).

One cell
--------
A cell is the benchmark's MIMO cell on that task (:func:`cell_config`: the same
demonstrations, the same ``wamlab train`` path with its held-out plateau stop, the same
held-out test seeds and rollout cap, :func:`wamlab.studies.benchmark.run_cell`) with
``alpha`` and ``window`` set; a cell at the preset's own alpha and k carries no extra
override, so it is the benchmark's MIMO cell at this budget (one cache key). The budget
(:meth:`AlphaKConfig.full`) is smaller than the benchmark's: 18 cells, each at most
:data:`FULL_STEPS` steps and tested on 10 trials (the best-loss checkpoint, no checkpoint
choice), fit one session of the 2-core machine.

Protocol
--------
:class:`AlphaKConfig` (``quick()`` / ``full()``), :func:`run` (cached per cell, resumable,
two processes), :func:`claims` (the verdicts, computed from the rows: rates compared
through their Wilson intervals, :func:`compare_rates`) and :func:`figures`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from wamlab.errors import ConfigError
from wamlab.metrics import wilson_interval
from wamlab.studies.findings import (
    AGREES,
    DISAGREES,
    NOT_COMPARABLE,
    WITHIN_NOISE,
    Claim,
    compare_intervals,
)

__all__ = ["ALPHAS", "ANSWERABLE", "FULL_STEPS", "KS", "PAPER", "TASK", "AlphaKConfig", "AlphaKResults",
           "cell_config", "claims", "compare_rates", "figures", "grid", "pooled", "run"]

ALPHAS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)  # Fig. 7's alpha axis
KS = (4, 6, 8)  # windows that fit the cpu preset's 8 x 8 image-token map (the paper's is larger)
TASK = "PushToMark"
FULL_STEPS = 1000
#: the study can answer its question where its best cell reaches this success rate (the
#: study protocol's rule: a grid of zeros ranks nothing)
ANSWERABLE = 0.5
#: what the paper states about Fig. 7 (the grid's values are only in the image)
PAPER = {"best_alpha": 0.4, "best_k": 6, "best_success_rate": 0.64, "trials_per_cell": 50, "task": "BoxStowing",
         "source": "Fig. 7, §IV-D"}
POLICY = "mimo"


@dataclass(frozen=True)
class AlphaKConfig:
    """The grid and its budget.

    Args:
        task: the task of every cell.
        alphas, ks: the grid (alpha in [0, 1]; k >= 1).
        steps: training step cap of each cell (held-out plateau stop as the benchmark's).
        n_trials: closed-loop test trials per cell (held-out seeds, the benchmark's).
        budget: ``"full"``: the cells are the full benchmark's; ``"quick"``: the quick
            benchmark's (3 demos, rollouts capped at 40 steps), every code path at a tiny budget.
        workers: cell processes.
    """

    task: str = TASK
    alphas: tuple[float, ...] = ALPHAS
    ks: tuple[int, ...] = KS
    steps: int = FULL_STEPS
    n_trials: int = 10
    budget: str = "full"
    workers: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.alphas or any(not 0.0 <= float(a) <= 1.0 for a in self.alphas):
            raise ConfigError(f"AlphaKConfig.alphas must be numbers in [0, 1], got {self.alphas!r}")
        if not self.ks or any(isinstance(k, bool) or not isinstance(k, int) or k < 1 for k in self.ks):
            raise ConfigError(f"AlphaKConfig.ks must be integers >= 1, got {self.ks!r}")
        if len(set(self.alphas)) != len(self.alphas) or len(set(self.ks)) != len(self.ks):
            raise ConfigError(f"AlphaKConfig: duplicate alphas or ks: {self.alphas!r}, {self.ks!r}")
        if self.budget not in ("full", "quick"):
            raise ConfigError(f"AlphaKConfig.budget must be 'full' or 'quick', got {self.budget!r}")
        for name in ("steps", "n_trials", "workers"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"AlphaKConfig.{name} must be an integer >= 1, got {v!r}")

    @classmethod
    def full(cls) -> AlphaKConfig:
        """Fig. 7's grid (6 alphas x 3 windows) on :data:`TASK`, :data:`FULL_STEPS` steps and
        10 trials per cell."""
        return cls()

    @classmethod
    def quick(cls) -> AlphaKConfig:
        """Both pure paths at one k, the benchmark's quick budget (CI)."""
        return cls(alphas=(0.0, 1.0), ks=(6,), steps=10, n_trials=3, budget="quick")

    def to_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "alphas": list(self.alphas), "ks": list(self.ks)}

    @property
    def cells(self) -> list[tuple[float, int]]:
        return [(float(a), int(k)) for a in self.alphas for k in self.ks]


def _bench():
    from wamlab.studies import benchmark  # lazy: the benchmark's cells import the sim and training

    return benchmark


def cell_config(cfg: AlphaKConfig, alpha: float, k: int):
    """The :class:`~wamlab.studies.benchmark.BenchmarkConfig` of cell (``alpha``, ``k``): the
    benchmark's (full, or quick) MIMO cell on ``cfg.task`` at this study's budget, with
    ``alpha`` / ``window`` added to MIMO's overrides where they differ from the preset's."""
    from wamlab.policy import make_config  # lazy: the policy registry imports every model

    bench = _bench()
    base = bench.BenchmarkConfig.quick() if cfg.budget == "quick" else bench.BenchmarkConfig.full()
    base = base.restricted([cfg.task], [POLICY])
    preset = make_config(POLICY, base.preset)
    extra = tuple(item for item, default in ((f"alpha={float(alpha)!r}", float(preset.alpha) == float(alpha)),
                                             (f"window={int(k)}", int(preset.window) == int(k))) if not default)
    overrides = {POLICY: (*base.policy_overrides.get(POLICY, ()), *extra)}
    return dataclasses.replace(base, steps=cfg.steps, n_trials=cfg.n_trials, select_trials=0, seed=cfg.seed,
                               workers=cfg.workers, policy_overrides=overrides)


@dataclass
class AlphaKResults:
    """One row per cell (a benchmark row, ``k`` of ``n`` successes, with the cell's ``alpha``
    and ``window``), the config and the wall time."""

    config: dict[str, Any]
    rows: list[dict[str, Any]]
    wall_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> AlphaKResults:
        return cls(config=dict(d["config"]), rows=[dict(r) for r in d["rows"]], wall_s=d.get("wall_s"))


def run(cfg: AlphaKConfig, progress: bool = True) -> AlphaKResults:
    """Every cell of the grid (cached per cell: a second run reads them back, an interrupted
    one resumes), the demonstrations collected first."""
    if not isinstance(cfg, AlphaKConfig):
        raise TypeError(f"run: cfg must be an AlphaKConfig, got {type(cfg).__name__}")
    bench = _bench()
    t0 = time.perf_counter()
    jobs = [(cell_config(cfg, a, k), POLICY, cfg.task) for a, k in cfg.cells]
    bench.dataset(cfg.task, jobs[0][0], workers=cfg.workers, progress=progress)
    rows = bench.run_cells(jobs, workers=cfg.workers, stage="alpha_k", progress=progress, desc="alpha x k")
    for (a, k), row in zip(cfg.cells, rows):
        row["alpha"], row["window"] = a, k
    return AlphaKResults(config=cfg.to_dict(), rows=rows, wall_s=time.perf_counter() - t0)


# ----------------------------------------------------------------------------------
# reading the grid


def _ok(rows: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    return [r for r in rows if r.get("status") == "ok"]


def grid(rows: Sequence[Mapping[str, Any]]) -> tuple[list[float], list[int], dict[tuple[float, int], Mapping]]:
    """``(alphas, ks, {(alpha, k): row})`` of the finished cells."""
    cells = {(float(r["alpha"]), int(r["window"])): r for r in _ok(rows)}
    return sorted({a for a, _ in cells}), sorted({k for _, k in cells}), cells


def pooled(rows: Sequence[Mapping[str, Any]], *, by: str) -> dict[Any, dict[str, Any]]:
    """Successes and trials summed over the other axis, per alpha (``by="alpha"``) or per k
    (``by="k"``; the alpha = 1 cells are left out: with no LRF head, k changes nothing), each
    with its rate and Wilson interval."""
    if by not in ("alpha", "k"):
        raise ConfigError(f"pooled: by must be 'alpha' or 'k', got {by!r}")
    sums: dict[Any, list[int]] = {}
    for r in _ok(rows):
        if by == "k" and float(r["alpha"]) == 1.0:
            continue
        key = float(r["alpha"]) if by == "alpha" else int(r["window"])
        acc = sums.setdefault(key, [0, 0])
        acc[0] += int(r["k"])
        acc[1] += int(r["n"])
    out = {}
    for key in sorted(sums):
        k, n = sums[key]
        lo, hi = wilson_interval(k, n)
        out[key] = {"k": k, "n": n, "rate": k / n, "ci_lo": lo, "ci_hi": hi}
    return out


def compare_rates(a: Mapping[str, Any], b: Mapping[str, Any]) -> str:
    """:func:`~wamlab.studies.findings.compare_intervals` of two rows or pooled entries (their
    ``ci_lo`` / ``ci_hi``): ``"above"``, ``"below"`` or ``"within noise"``."""
    return compare_intervals((a["ci_lo"], a["ci_hi"]), (b["ci_lo"], b["ci_hi"]))


def _rate(r: Mapping[str, Any]) -> str:
    return f"{r['k']}/{r['n']} [{r['ci_lo']:.2f}, {r['ci_hi']:.2f}]"


def _best_of(entries: Mapping[Any, Mapping[str, Any]], keys: Sequence[Any]) -> Any:
    """The key of the highest rate among ``keys`` (ties: the first)."""
    return max(keys, key=lambda key: (entries[key]["k"] / entries[key]["n"], -list(keys).index(key)))


def claims(results: AlphaKResults | Mapping[str, Any]) -> list[Claim]:
    """Fig. 7's claims checked on the grid. Rates are ordered only where their Wilson
    intervals separate (:func:`compare_rates`); a claim the grid cannot decide is
    ``within noise``, one it cannot test (a missing alpha or k) ``not comparable``."""
    res = results if isinstance(results, AlphaKResults) else AlphaKResults.from_dict(results)
    rows = res.rows
    task = res.config.get("task", TASK)
    alphas, ks, cells = grid(rows)
    out: list[Claim] = []
    failed = [r for r in rows if r.get("status") != "ok"]
    out.append(Claim("cells that failed to run", len(failed), 0, AGREES if not failed else DISAGREES,
                     "study protocol"))
    if not cells:
        return out
    best_key = _best_of(cells, sorted(cells))
    best = cells[best_key]
    trials = "/".join(str(n) for n in sorted({int(r["n"]) for r in cells.values()}))
    answerable = (AGREES if best["ci_lo"] >= ANSWERABLE else DISAGREES if best["ci_hi"] < ANSWERABLE
                  else WITHIN_NOISE)
    out.append(Claim(f"best cell's success on {task} (alpha {best_key[0]:g}, k {best_key[1]}; {trials} trials per "
                     f"cell): can the grid answer Fig. 7's question?", _rate(best), f">= {ANSWERABLE:.2f}",
                     answerable, "study protocol (the best cell reaches 50 %)"))
    out.append(Claim(f"best cell's success (ours on {task}, the paper's on {PAPER['task']})", best["success_rate"],
                     PAPER["best_success_rate"], NOT_COMPARABLE, PAPER["source"], fmt=".2f"))

    paper_key = (float(PAPER["best_alpha"]), int(PAPER["best_k"]))
    if paper_key in cells:
        mine = cells[paper_key]
        others = [c for c in cells if c != paper_key]
        above = [c for c in others if compare_rates(cells[c], mine) == "above"]
        below = [c for c in others if compare_rates(mine, cells[c]) == "above"]
        verdict = (DISAGREES if above else AGREES if others and len(below) == len(others) else WITHIN_NOISE)
        detail = (f"; above it: {', '.join(f'alpha {a:g} k {k}' for a, k in above)}" if above else
                  f"; separated above {len(below)} of {len(others)} other cells")
        out.append(Claim(f"the paper's cell (alpha {paper_key[0]:g}, k {paper_key[1]}) is the best cell{detail}",
                         _rate(mine), "best of the grid", verdict, PAPER["source"]))
    else:
        out.append(Claim("the paper's cell (alpha 0.4, k 6) is the best cell", f"not run (alphas {alphas}, ks {ks})",
                         "best of the grid", NOT_COMPARABLE, PAPER["source"]))

    by_alpha = pooled(rows, by="alpha")
    inner = [a for a in by_alpha if 0.0 < a < 1.0]
    if 0.0 in by_alpha and 1.0 in by_alpha and inner:
        a_best = _best_of(by_alpha, inner)
        vs = [compare_rates(by_alpha[a_best], by_alpha[edge]) for edge in (0.0, 1.0)]
        verdict = AGREES if vs == ["above", "above"] else DISAGREES if "below" in vs else WITHIN_NOISE
        out.append(Claim("mixing beats both pure paths: the best mixed alpha, pooled over k, vs alpha 0 (local only) "
                         "and alpha 1 (global only)",
                         f"alpha {a_best:g}: {_rate(by_alpha[a_best])}; alpha 0: {_rate(by_alpha[0.0])}; "
                         f"alpha 1: {_rate(by_alpha[1.0])}", "0 and 1 worse", verdict, PAPER["source"]))
    else:
        out.append(Claim("mixing beats both pure paths", f"alphas run: {alphas}", "0 and 1 worse", NOT_COMPARABLE,
                         PAPER["source"]))

    by_k = pooled(rows, by="k")
    if PAPER["best_k"] in by_k and len(by_k) >= 2:
        six = by_k[PAPER["best_k"]]
        others = [k for k in by_k if k != PAPER["best_k"]]
        vs = [compare_rates(six, by_k[k]) for k in others]
        verdict = AGREES if all(v == "above" for v in vs) else DISAGREES if "below" in vs else WITHIN_NOISE
        out.append(Claim("k = 6 is the best window, pooled over alpha < 1",
                         "; ".join(f"k {k}: {_rate(v)}" for k, v in by_k.items()), "6", verdict, PAPER["source"]))
    else:
        out.append(Claim("k = 6 is the best window", f"ks run: {ks}", "6", NOT_COMPARABLE, PAPER["source"]))

    capped = [c for c, r in cells.items() if r.get("converged") is False]
    out.append(Claim("cells whose training hit its step cap while still improving (not converged)",
                     f"{len(capped)} of {len(cells)}", 0, AGREES if not capped else DISAGREES, "study protocol"))
    return out


def figures(results: AlphaKResults, figure_dir=None) -> dict[str, Any]:
    """The grid's figures (:mod:`wamlab.studies.plots.alpha_k`), saved into ``figure_dir``
    when given: ``{name: figure}``."""
    from wamlab.studies.plots import alpha_k as plots  # lazy: matplotlib only when drawn
    from wamlab.viz.save import save_figure

    figs = {"alpha_k_success": plots.success_grid(results), "alpha_k_pooled": plots.pooled_rates(results),
            "alpha_k_curves": plots.learning_curves(results)}
    figs = {name: fig for name, fig in figs.items() if fig is not None}
    if figure_dir is not None:
        for name, fig in figs.items():
            save_figure(fig, name, figure_dir)
    return figs
