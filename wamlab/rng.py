"""Seeds and random-number-generator state: one home for every global RNG wamlab touches.

:func:`mix_seed` derives stable 63-bit seeds from integers (BLAKE2b, the same in every
process and on every platform); :func:`seed_all` seeds Python's ``random``, NumPy's
global RNG and torch's CPU generator from one seed; :func:`rng_state` /
:func:`set_rng_state` save and restore all of them (plus the CUDA generator of a device)
as tensors and plain containers, so that a checkpoint can hold them and
``torch.load(weights_only=True)`` can read them back; :func:`fixed_rng` runs a block
with every RNG seeded and restores the previous states afterwards.
"""

from __future__ import annotations

import contextlib
import hashlib
import random
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import torch

__all__ = ["fixed_rng", "mix_seed", "rng_state", "seed_all", "set_rng_state"]


def mix_seed(*values: int) -> int:
    """A 63-bit seed from integers (BLAKE2b; stable across processes and platforms)."""
    data = ",".join(str(int(v)) for v in values).encode()
    return int.from_bytes(hashlib.blake2b(data, digest_size=8).digest(), "little") >> 1


def seed_all(seed: int) -> None:
    """Seed Python's ``random``, NumPy's global RNG (``seed mod 2**32``) and torch's CPU RNG."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - the global NumPy RNG that user code may draw from
    torch.manual_seed(seed)


def rng_state(device: torch.device) -> dict[str, Any]:
    """The states of torch's CPU RNG, Python's ``random``, NumPy's global RNG and, for a
    CUDA ``device``, its generator (tensors and plain containers only)."""
    name, keys_, pos, has_gauss, gauss = np.random.get_state()  # noqa: NPY002 - saved for resume
    state = {
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
        "numpy": {"name": name, "keys": torch.from_numpy(keys_.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(gauss)},
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: Mapping[str, Any], device: torch.device) -> None:
    """Restore what :func:`rng_state` returned."""
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"],  # noqa: NPY002
                         n["has_gauss"], n["cached_gaussian"]))
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


@contextlib.contextmanager
def fixed_rng(seed: int, device: torch.device) -> Iterator[None]:
    """Run the block with every RNG (torch CPU, ``device``'s CUDA generator, Python,
    NumPy) seeded from ``seed``; restore their previous states afterwards."""
    saved = rng_state(device)
    try:
        random.seed(seed)
        np.random.seed(seed % 2**32)  # noqa: NPY002 - the global NumPy RNG that user code may draw from
        torch.default_generator.manual_seed(seed)
        if device.type == "cuda":
            with torch.cuda.device(device):
                torch.cuda.manual_seed(seed)
        yield
    finally:
        set_rng_state(saved, device)
