import numpy as np
import pytest
import torch

from wamlab import keys
from wamlab.models.being import data as bd
from wamlab.policy import make_policy


@pytest.fixture(autouse=True)
def _one_thread_here(one_thread):
    """Every test of this folder runs with one torch thread (tests/conftest.py)."""


class FakeEncoder(torch.nn.Module):
    """Stands in for the frozen semantic encoder in unit tests: ``[B, 1 + 4, D]`` tokens from a
    fixed random projection of the 2 x 2 mean colours (no checkpoint needed)."""

    def __init__(self, dim: int = 96):
        super().__init__()
        self.proj = torch.nn.Linear(3, dim)
        torch.nn.init.normal_(self.proj.weight, generator=torch.Generator().manual_seed(0))
        for p in self.parameters():
            p.requires_grad_(False)

    def forward(self, x):
        x = x.float() / (255.0 if x.max() > 1.5 else 1.0)
        cells = torch.nn.functional.adaptive_avg_pool2d(x, 2).flatten(2).transpose(1, 2)  # [B, 4, 3]
        return self.proj(torch.cat([x.mean((2, 3))[:, None], cells], 1))


def make_test_policy(**kw):
    torch.manual_seed(0)
    pol = make_policy("being", preset="test", device="cpu", **kw)
    pol._encoder = FakeEncoder(pol.config.latent_dim)
    return pol


def randomize_zero_init(policy, seed: int = 1) -> None:
    """Give the zero-initialised adaLN and output layers random weights (so that every path is live)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _name, p in policy.named_parameters():
            if p.abs().sum() == 0:
                p.copy_(0.1 * torch.randn(p.shape, generator=g))


def make_batch(config, b: int = 4, seed: int = 0, video=None, motion=None):
    g = torch.Generator().manual_seed(seed)
    T, P, D, H = config.window, config.tokens_per_frame, config.latent_dim, config.chunk_size
    video = torch.ones(b, dtype=torch.bool) if video is None else torch.as_tensor(video, dtype=torch.bool)
    motion = torch.ones(b, dtype=torch.bool) if motion is None else torch.as_tensor(motion, dtype=torch.bool)
    m = 0.05 * torch.randn(b, T, 22, generator=g)
    m[..., 2] += 1.2
    return {bd.WINDOW_LATENTS: torch.randn(b, T, P, D, generator=g), bd.WINDOW_MOTION: m,
            bd.WINDOW_PAD: torch.zeros(b, T, dtype=torch.bool),
            keys.MASK_VIDEO: video, keys.MASK_MOTION: motion, keys.MASK_ACTION: torch.ones(b, dtype=torch.bool),
            keys.ACTION: torch.randn(b, H, config.action_dim, generator=g),
            keys.pad_key(keys.ACTION): torch.zeros(b, H, dtype=torch.bool),
            bd.QUERY_LATENT: torch.randn(b, P, D, generator=g),
            bd.QUERY_OFFSET: torch.randint(0, config.refresh_every, (b,), generator=g).float(),
            bd.PROGRESS: torch.rand(b, generator=g), bd.FEEDBACK: 0.1 * torch.randn(b, 22, generator=g),
            keys.OBS_STATE: torch.randn(b, config.state_dim, generator=g),
            keys.TASK: ["Walk to the table and pick up the apple."] * b}


def walk_keypoints(T: int, seed: int = 0):
    """A body walking and turning with moving hands: world keypoints ``[T, ...]``."""
    from wamlab.sim.embodiment import Keypoints

    rng = np.random.default_rng(seed)
    yaw = 0.3 + np.cumsum(rng.normal(0, 0.05, T))
    pos = np.cumsum(np.stack([0.03 * np.cos(yaw), 0.03 * np.sin(yaw), np.zeros(T)], -1), 0)
    pos[:, 2] = 1.3 + 0.01 * np.sin(np.arange(T))
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((T, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    hands = pos[:, None] + np.array([[0.3, 0.2, -0.3], [0.3, -0.2, -0.3]]) + rng.normal(0, 0.02, (T, 2, 3))
    feet = pos[:, None] + np.array([[0.0, 0.1, -1.3], [0.0, -0.1, -1.3]]) + rng.normal(0, 0.02, (T, 2, 3))
    return Keypoints(head_pos=pos, head_rot=R, hands=hands, feet=feet)


@pytest.fixture
def h():
    """The helpers above (``--import-mode=importlib``: test modules cannot import conftest)."""
    from types import SimpleNamespace

    return SimpleNamespace(make_test_policy=make_test_policy, randomize_zero_init=randomize_zero_init,
                           make_batch=make_batch, walk_keypoints=walk_keypoints)
