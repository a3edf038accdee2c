"""Fixtures shared by every test folder. Test modules cannot import this file
(``--import-mode=importlib``); they request its fixtures by name, e.g. a whole module with
``pytestmark = pytest.mark.usefixtures("one_thread")``."""

from __future__ import annotations

import pytest


def _with_threads(n: int):
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@pytest.fixture
def one_thread():
    """One intra-op torch thread during the test (the previous count restored after it): on the
    shared 2-core machine a busy second core makes every OpenMP region wait for it (tiny models
    ran ~70x slower with 2 threads under load)."""
    yield from _with_threads(1)


@pytest.fixture(scope="module")
def one_thread_per_module():
    """:func:`one_thread` once around a whole module, its module-scoped fixtures included."""
    yield from _with_threads(1)
