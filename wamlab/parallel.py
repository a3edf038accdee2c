"""Independent jobs spread over spawn processes of one torch thread each.

Every study that trains or rolls out many independent things (cells of a grid, seeds,
methods, data fractions) runs them here:

* **spawn, one torch thread**: a worker starts from a fresh interpreter (no forked OpenMP
  or MuJoCo state) and uses one intra-op thread, so ``workers`` processes fill ``workers``
  cores without oversubscribing them. With ``workers <= 1`` (or a single job) the jobs run
  in this process with its own threads: the result is the same, only slower or faster.
* **one copy of the shared data per worker**: ``shared`` (the windows of a study, say) is
  sent to each worker once, at its start, and handed to every job as its first argument,
  instead of being pickled into every job.
* **cache events come home**: the :data:`wamlab.cache.STATS` hits and misses a job causes in
  a worker are added to this process's, so a notebook's cache report counts them.

The jobs' results come back in job order; ``done(i, result)`` is called as each finishes
(in completion order), e.g. to advance a progress bar or log. A job that raises cancels the
jobs not yet started and re-raises here.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

import torch

from wamlab.cache import STATS

__all__ = ["Job", "process_pool", "run_jobs"]

Job = tuple[Callable[..., Any], tuple]
"""``(fn, args)``: a module-level function (picklable) and its positional arguments."""

_SHARED: list[Any] = []  # a worker's copy of the pool's shared data (set by its initializer)


def process_pool(workers: int, *, shared: Any = None) -> ProcessPoolExecutor:
    """``workers`` spawn processes, each with one torch thread (and its copy of ``shared``)."""
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"process_pool: workers must be an int >= 1, got {workers!r}")
    return ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                               initargs=(shared,))


def _worker_init(shared: Any) -> None:
    torch.set_num_threads(1)
    _SHARED[:] = [shared]


def _traced(fn: Callable[..., Any], args: tuple, with_shared: bool) -> tuple[Any, list[str], list[str], float]:
    """Run one job in a worker; returns its result with the cache events it caused there."""
    h0, m0, b0 = len(STATS.hits), len(STATS.misses), STATS.build_s
    value = fn(_SHARED[0], *args) if with_shared else fn(*args)
    return value, STATS.hits[h0:], STATS.misses[m0:], STATS.build_s - b0


def run_jobs(jobs: Sequence[Job], *, workers: int, shared: Any = None,
             done: Callable[[int, Any], None] | None = None) -> list[Any]:
    """The results of ``fn(*args)`` (``fn(shared, *args)`` when ``shared`` is given) for every
    job, in job order, computed in ``workers`` spawn processes (``<= 1``: here)."""
    jobs = list(jobs)
    results: list[Any] = [None] * len(jobs)
    with_shared = shared is not None
    if workers <= 1 or len(jobs) <= 1:
        for i, (fn, args) in enumerate(jobs):
            results[i] = fn(shared, *args) if with_shared else fn(*args)
            if done is not None:
                done(i, results[i])
        return results
    with process_pool(min(workers, len(jobs)), shared=shared) as pool:
        futures = {pool.submit(_traced, fn, tuple(args), with_shared): i for i, (fn, args) in enumerate(jobs)}
        try:
            for fut in as_completed(futures):
                value, hits, misses, build_s = fut.result()
                STATS.hits.extend(hits)
                STATS.misses.extend(misses)
                STATS.build_s += build_s
                i = futures[fut]
                results[i] = value
                if done is not None:
                    done(i, value)
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise
    return results
