"""The process pool the gating study trains and rolls out in: spawn processes of one torch
thread each."""

from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor

import torch


def process_pool(workers: int) -> ProcessPoolExecutor:
    """``workers`` spawn processes, each with one torch thread."""
    return ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_worker_init)


def _worker_init() -> None:
    torch.set_num_threads(1)
