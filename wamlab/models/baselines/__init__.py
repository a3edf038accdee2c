"""Baselines: policies without a world model, for comparison.

Modules:
    config  :class:`BCConfig` and its "cpu" / "paper" presets
    bc      :class:`BCPolicy` (registered as ``"bc"``): action-chunk regression
"""

from wamlab.models.baselines.bc import BCPolicy
from wamlab.models.baselines.config import BCConfig

__all__ = ["BCConfig", "BCPolicy"]
