"""Running the benchmark: the short stage for every policy, the ranking, the long stage for
the promoted ones, cells in spawn processes; and :class:`BenchmarkResults`."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from tqdm.auto import tqdm

from wamlab.cache import STATS
from wamlab.io import plain
from wamlab.parallel import run_jobs
from wamlab.policy import policy_class
from wamlab.sim.tasks import get_task
from wamlab.studies.benchmark.cells import (
    _error_row,
    dataset,
    eval_seeds,
    expert_mean_length,
    run_cell,
)
from wamlab.studies.benchmark.config import BenchmarkConfig

# ----------------------------------------------------------------------------------
# results


@dataclass
class BenchmarkResults:
    """What :func:`run` returns: one row per cell (:func:`run_cell`; failed cells have
    ``status == "error"``), the short-rung ranking and the promoted policies, and the run's
    wall time and cache use."""

    config: dict[str, Any]
    rows: list[dict[str, Any]]
    ranking: list[dict[str, Any]] = field(default_factory=list)
    promoted: list[str] = field(default_factory=list)
    wall_s: float | None = None
    cache: dict[str, Any] = field(default_factory=dict)

    @property
    def cfg(self) -> BenchmarkConfig:
        return BenchmarkConfig.from_dict(self.config)

    @property
    def policies(self) -> list[str]:
        return list(dict.fromkeys(r["policy"] for r in self.rows))

    @property
    def tasks(self) -> list[str]:
        """Tasks in ladder order (the short rungs, then the long ones, then any other)."""
        seen = list(dict.fromkeys(r["task"] for r in self.rows))
        ladder = [*self.config.get("short_tasks", ()), *self.config.get("long_tasks", ())]
        return [t for t in ladder if t in seen] + [t for t in seen if t not in ladder]

    def cell(self, policy: str, task: str) -> dict[str, Any] | None:
        for r in self.rows:
            if r["policy"] == policy and r["task"] == task:
                return r
        return None

    @property
    def errors(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r.get("status") != "ok"]

    def to_dict(self) -> dict[str, Any]:
        return plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> BenchmarkResults:
        return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d})


def rank_policies(rows: Sequence[Mapping[str, Any]], policies: Sequence[str], tasks: Sequence[str]
                  ) -> list[dict[str, Any]]:
    """Policies by mean success over ``tasks`` (a failed or missing cell counts as 0), best
    first; ties by mean task progress, then by their order in ``policies``."""
    out = []
    for i, p in enumerate(policies):
        cells = [r for r in rows if r["policy"] == p and r["task"] in tasks]
        sr = [float(r["success_rate"]) if r.get("status") == "ok" else 0.0 for r in cells]
        tp = [float(r["task_progress"]) if r.get("status") == "ok" else 0.0 for r in cells]
        n = max(len(tasks), 1)
        out.append({"policy": p, "mean_success": sum(sr) / n, "mean_progress": sum(tp) / n, "order": i})
    out.sort(key=lambda r: (-r["mean_success"], -r["mean_progress"], r["order"]))
    for r in out:
        del r["order"]
    return out


def _cache_counts() -> tuple[int, int]:
    return len(STATS.hits), len(STATS.misses)


# ----------------------------------------------------------------------------------
# running


def _cell_job(cfg: BenchmarkConfig, policy: str, task: str, stage: str) -> dict[str, Any]:
    """One cell's row; an exception is recorded in the row (and reported by ``claims()``)."""
    try:
        return run_cell(cfg, policy, task, stage=stage)
    except Exception as exc:  # noqa: BLE001 - recorded in the row and reported by claims()
        return _error_row(policy, task, stage, exc)


def _seeds_job(task: str, n: int, start: int, image_size: int) -> list[int]:
    """A segment's held-out seeds (cached per task: a later cell reads them)."""
    return eval_seeds(task, n, start, image_size=image_size)


def run_cells(jobs: Sequence[tuple[BenchmarkConfig, str, str]], *, workers: int, stage: str,
              progress: bool = True, desc: str = "cells") -> list[dict[str, Any]]:
    """Rows of the cells ``(config, policy, task)`` (in order), each under its own config, in
    ``workers`` spawn processes: a study whose cells differ in their overrides (the MIMO
    alpha x k grid) runs them as benchmark cells. Their datasets must be collected first
    (:func:`~wamlab.studies.benchmark.cells.dataset`): workers would collect them side by side."""
    rows: list[dict[str, Any] | None] = [None] * len(jobs)
    bar = tqdm(total=len(jobs), desc=desc, unit="cell", disable=not progress, dynamic_ncols=True)

    def done(i: int, row: dict[str, Any]) -> None:
        rows[i] = row
        bar.update(1)
        if row["status"] == "ok":
            bar.set_postfix_str(f"{row['policy']}/{row['task']}: {row['k']}/{row['n']}")
        else:
            tqdm.write(f"{desc}: {row['policy']} on {row['task']} failed: {row['error']}")

    try:
        run_jobs([(_cell_job, (cfg, policy, task, stage)) for cfg, policy, task in jobs], workers=workers,
                 done=done)
    finally:
        bar.close()
    return rows  # type: ignore[return-value]


def _run_stage(cfg: BenchmarkConfig, cells: Sequence[tuple[str, str]], stage: str, progress: bool
               ) -> list[dict[str, Any]]:
    """Rows of ``cells`` (in order): datasets and segment seeds first, then the cells, the
    longest rollouts first so that the two processes finish together."""
    if not cells:
        return []
    tasks = list(dict.fromkeys(t for _, t in cells))
    needed = list(dict.fromkeys((t, p in cfg.tracks_policies) for p, t in cells))
    cost: dict[str, float] = {}  # the expert's mean length: the cell's rollout cost
    for t, tracks in needed:  # collected here, with cfg.workers collection processes
        data = dataset(t, cfg, tracks=tracks, workers=cfg.workers, progress=progress)
        cost.setdefault(t, expert_mean_length(data))
    segs = [t for t in tasks if get_task(t).segment_of is not None and get_task(t).segment]
    run_jobs([(_seeds_job, (t, cfg.n_trials, cfg.eval_seed, cfg.image_size)) for t in segs], workers=cfg.workers)
    order = sorted(range(len(cells)), key=lambda i: -cost[cells[i][1]])
    done = run_cells([(cfg, *cells[i]) for i in order], workers=cfg.workers, stage=stage, progress=progress,
                     desc=f"benchmark ({stage} rungs)")
    rows: list[dict[str, Any] | None] = [None] * len(cells)
    for j, row in zip(order, done):
        rows[j] = row
    return rows  # type: ignore[return-value]


def run(cfg: BenchmarkConfig, progress: bool = True) -> BenchmarkResults:
    """Run the benchmark (see the module docstring); every part is cached, so a second run
    reads the results back and an interrupted one resumes."""
    if not isinstance(cfg, BenchmarkConfig):
        raise TypeError(f"run: cfg must be a BenchmarkConfig, got {type(cfg).__name__}")
    for p in cfg.policies:
        policy_class(p)  # ConfigError naming the unknown policy
    t0 = time.perf_counter()
    h0, m0 = _cache_counts()
    short = [(p, t) for t in cfg.short_tasks for p in cfg.policies]
    rows = _run_stage(cfg, short, "short", progress)
    ranking = rank_policies(rows, cfg.policies, cfg.short_tasks)
    promoted = [r["policy"] for r in ranking[:cfg.top_k]]
    rows += _run_stage(cfg, cfg.long_cells(promoted), "long", progress)
    h1, m1 = _cache_counts()
    return BenchmarkResults(config=cfg.to_dict(), rows=rows, ranking=ranking, promoted=promoted,
                            wall_s=time.perf_counter() - t0, cache={"hits": h1 - h0, "built": m1 - m0})
