"""Baselines: policies without a world model, for comparison.

Modules (each registered with :func:`wamlab.policy.register_policy`):
    config     the config dataclasses and their "cpu" / "paper" presets
    bc         :class:`BCPolicy` ("bc"): action-chunk regression (FLOMO's BC)
    act        :class:`ACTPolicy` ("act"): CVAE transformer + temporal ensembling (MIMO's ACT)
    diffusion  :class:`DiffusionPolicy` ("diffusion"): DP-style 1-D U-Net, flow-matching trained
    flow_dit   :class:`FlowDiTPolicy` ("flow_dit"): GR00T-style single-expert flow DiT head
               over the trunk of :mod:`wamlab.models.dit` (what RISE's M experts reuse)
    bet        :class:`BeTPolicy` ("bet"): k-means action bins + offsets (call ``prepare`` first)
"""

from wamlab.models.baselines.act import ACTPolicy
from wamlab.models.baselines.bc import BCPolicy
from wamlab.models.baselines.bet import BeTPolicy
from wamlab.models.baselines.config import (
    ACTConfig,
    BCConfig,
    BeTConfig,
    DiffusionConfig,
    FlowDiTConfig,
)
from wamlab.models.baselines.diffusion import DiffusionPolicy
from wamlab.models.baselines.flow_dit import FlowDiTPolicy

__all__ = [
    "ACTConfig", "ACTPolicy", "BCConfig", "BCPolicy", "BeTConfig", "BeTPolicy", "DiffusionConfig",
    "DiffusionPolicy", "FlowDiTConfig", "FlowDiTPolicy",
]
