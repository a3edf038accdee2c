"""Shared fixtures of the study tests."""

import pytest
import torch

from wamlab import keys
from wamlab.models.flomo.config import (
    FUTURE_FLOW_LATENT,
    FUTURE_VIDEO_LATENT,
    FlomoConfig,
    obs_latent_key,
)
from wamlab.models.flomo.data import LatentWindows


def _latent_windows(n_robot=16, n_human=0, per_episode=4, *, episodes_apart=True, config=None):
    """Synthetic FLOMO latent windows: ``n_robot`` robot windows, then ``n_human`` human ones
    (no action supervision), ``per_episode`` windows per episode, random latents and actions
    from a fixed seed. ``episodes_apart``: the human episodes are numbered from 0 on their own
    (else the numbering runs on from the robot's)."""
    c = config or FlomoConfig.from_preset("test")
    n = n_robot + n_human
    g = torch.Generator().manual_seed(0)
    frames, channels, size = len(c.flow_frames), c.latent_channels, c.latent_size
    episodes = (torch.cat([torch.arange(n_robot) // per_episode, torch.arange(n_human) // per_episode])
                if episodes_apart else torch.arange(n) // per_episode)
    tensors = {obs_latent_key("head"): torch.randn(n, channels, size, size, generator=g),
               FUTURE_FLOW_LATENT: torch.randn(n, frames, channels, size, size, generator=g),
               FUTURE_VIDEO_LATENT: torch.randn(n, frames, channels, size, size, generator=g),
               keys.ACTION: torch.randn(n, c.chunk_size, c.action_dim, generator=g),
               keys.pad_key(keys.ACTION): torch.zeros(n, c.chunk_size, dtype=torch.bool),
               keys.MASK_ACTION: torch.tensor([True] * n_robot + [False] * n_human),
               keys.EPISODE_INDEX: episodes}
    sources = ["robot"] * n_robot + ["human"] * n_human
    return LatentWindows(tensors, {keys.TASK: ["t"] * n, keys.EMBODIMENT: sources, keys.SOURCE: list(sources)})


@pytest.fixture
def latent_windows():
    """The builder of synthetic FLOMO latent windows (:func:`_latent_windows`)."""
    return _latent_windows
