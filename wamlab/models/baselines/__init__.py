"""Baselines: policies without a world model, for comparison.

Modules (each registered with :func:`wamlab.policy.register_policy`):
    config     the config dataclasses and their "cpu" / "paper" presets
    bc         :class:`BCPolicy` ("bc"): action-chunk regression (FLOMO's BC)
    act        :class:`ACTPolicy` ("act"): CVAE transformer + temporal ensembling (MIMO's ACT)
    diffusion  :class:`DiffusionPolicy` ("diffusion"): DP-style 1-D U-Net, flow-matching trained
    flow_dit   :class:`FlowDiTPolicy` ("flow_dit"): GR00T-style single-expert flow DiT head
               over the trunk of :mod:`wamlab.models.dit` (what RISE's M experts reuse)
    bet        :class:`BeTPolicy` ("bet"): k-means action bins + offsets (call ``prepare`` first)

The names of ``__all__`` are imported from their modules on first use: the policy registry
imports one baseline's module by name (``wamlab.policy``), which runs this file too, and a
cached build of one baseline then depends on that baseline's code only, not on the four others
(:mod:`wamlab.codekey`: a package run as a parent contributes only its imports at module level).
"""

from __future__ import annotations

from typing import Any

_NAMES = {
    "act": ("ACTPolicy",),
    "bc": ("BCPolicy",),
    "bet": ("BeTPolicy",),
    "config": ("ACTConfig", "BCConfig", "BeTConfig", "DiffusionConfig", "FlowDiTConfig"),
    "diffusion": ("DiffusionPolicy",),
    "flow_dit": ("FlowDiTPolicy",),
}
"""The module that defines each name of the package's API."""

__all__ = sorted(name for names in _NAMES.values() for name in names)


def __getattr__(name: str) -> Any:
    """``baselines.NAME`` for the names of ``__all__``, from the module that defines it,
    imported on first use (module docstring)."""
    if name in _NAMES["act"]:
        from wamlab.models.baselines import act as module  # lazy: on first use
    elif name in _NAMES["bc"]:
        from wamlab.models.baselines import bc as module  # lazy: on first use
    elif name in _NAMES["bet"]:
        from wamlab.models.baselines import bet as module  # lazy: on first use
    elif name in _NAMES["config"]:
        from wamlab.models.baselines import config as module  # lazy: on first use
    elif name in _NAMES["diffusion"]:
        from wamlab.models.baselines import diffusion as module  # lazy: on first use
    elif name in _NAMES["flow_dit"]:
        from wamlab.models.baselines import flow_dit as module  # lazy: on first use
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(module, name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
