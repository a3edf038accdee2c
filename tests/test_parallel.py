"""wamlab.parallel: jobs in spawn workers give what they give here, in job order, with the
shared data and the workers' cache events brought home. The job functions are picklable
library callables (a spawn worker cannot import a test module)."""

import operator
from functools import partial

import pytest

from wamlab import cache
from wamlab.parallel import process_pool, run_jobs


def test_results_in_job_order_with_shared_data_in_workers_and_here():
    shared = [10, 20, 30, 40, 50]
    jobs = [(operator.getitem, (i,)) for i in (4, 0, 3, 1, 2)]
    seen = []
    in_workers = run_jobs(jobs, workers=2, shared=shared, done=lambda i, v: seen.append((i, v)))
    here = run_jobs(jobs, workers=1, shared=shared)
    assert in_workers == here == [50, 10, 40, 20, 30]
    assert sorted(seen) == [(0, 50), (1, 10), (2, 40), (3, 20), (4, 30)]
    assert run_jobs([(operator.mul, (6, 7)), (pow, (2, 5))], workers=2) == [42, 32]


def test_cache_events_of_workers_are_counted_here(monkeypatch, tmp_path):
    monkeypatch.setenv("WAMLAB_CACHE", str(tmp_path / "cache"))  # inherited by the spawn workers
    jobs = [(cache.cached_json, ("test/parallel", {"i": i}, partial(operator.mul, i, 7))) for i in range(3)]
    h0, m0 = len(cache.STATS.hits), len(cache.STATS.misses)
    assert run_jobs(jobs, workers=2) == [0, 7, 14]
    assert (len(cache.STATS.hits) - h0, len(cache.STATS.misses) - m0) == (0, 3)
    assert run_jobs(jobs, workers=2) == [0, 7, 14]  # built by the workers, read back by new ones
    assert (len(cache.STATS.hits) - h0, len(cache.STATS.misses) - m0) == (3, 3)


def test_a_failing_job_raises_here():
    with pytest.raises(ZeroDivisionError):
        run_jobs([(operator.truediv, (1, 1)), (operator.truediv, (1, 0))], workers=2)
    with pytest.raises(ValueError, match="workers"):
        process_pool(0)
