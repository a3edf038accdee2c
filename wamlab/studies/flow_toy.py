"""Flow matching on 2-D toy distributions: the tour of wamlab's shared core.

This study exercises exactly the pieces every model uses (``wamlab.nn.flow`` and
``wamlab.nn.embed``) on a problem small enough to see: a velocity MLP learns
``u = eps - x0`` on a 2-D data distribution, and Euler sampling with N steps and an
optional timestep shift (DESIGN.md, "Flow matching") maps noise back to data.

Measured quantity: the sliced 2-Wasserstein distance between generated and held-out
data samples, next to the distance between two independent data samples of the same
size (the finite-sample floor — a perfect sampler cannot go below it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from wamlab.nn.embed import TimestepEmbedder
from wamlab.nn.flow import euler_sample, flow_loss, interpolate, sample_time, velocity_target

DISTRIBUTIONS = ("eight_gaussians", "two_moons", "checkerboard")


def toy_samples(name: str, n: int, generator: torch.Generator | None = None) -> Tensor:
    """``n`` samples [n, 2] of a named 2-D distribution (roughly unit scale)."""
    g = generator
    if name == "eight_gaussians":
        k = torch.randint(0, 8, (n,), generator=g)
        angle = k.float() * (2 * math.pi / 8)
        centres = 2.0 * torch.stack([torch.cos(angle), torch.sin(angle)], dim=1)
        return centres + 0.15 * torch.randn(n, 2, generator=g)
    if name == "two_moons":
        upper = torch.rand(n, generator=g) < 0.5
        t = math.pi * torch.rand(n, generator=g)
        x = torch.where(upper, torch.cos(t), 1.0 - torch.cos(t))
        y = torch.where(upper, torch.sin(t), 0.5 - torch.sin(t))
        pts = torch.stack([x - 0.5, y - 0.25], dim=1) * 1.6
        return pts + 0.06 * torch.randn(n, 2, generator=g)
    if name == "checkerboard":
        x1 = 4 * torch.rand(n, generator=g) - 2
        x2 = torch.rand(n, generator=g) - torch.randint(0, 2, (n,), generator=g).float() * 2
        x2 = x2 + (torch.floor(x1) % 2)
        return torch.stack([x1, x2], dim=1)
    raise ValueError(f"unknown toy distribution {name!r} (have: {', '.join(DISTRIBUTIONS)})")


class VelocityMLP(nn.Module):
    """u_hat(x, tau): an MLP on [x, DiT timestep embedding of tau]."""

    def __init__(self, dim: int = 2, hidden: int = 128, depth: int = 3, time_dim: int = 64) -> None:
        super().__init__()
        self.time = TimestepEmbedder(time_dim, freq_dim=64)
        layers: list[nn.Module] = [nn.Linear(dim + time_dim, hidden), nn.SiLU()]
        for _ in range(depth - 1):
            layers += [nn.Linear(hidden, hidden), nn.SiLU()]
        layers.append(nn.Linear(hidden, dim))
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor, tau: Tensor) -> Tensor:
        return self.net(torch.cat([x, self.time(tau)], dim=-1))


@dataclass
class ToyRun:
    model: VelocityMLP
    losses: list[float]
    distribution: str
    schedule: str


def train_toy_flow(
    distribution: str = "eight_gaussians",
    *,
    steps: int = 2000,
    batch_size: int = 256,
    lr: float = 2e-3,
    schedule: str = "uniform",
    seed: int = 0,
) -> ToyRun:
    """Train a velocity MLP by flow matching (``x_tau = (1-tau) x0 + tau eps``, ``u = eps - x0``)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = VelocityMLP()
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps)
    losses = []
    for _ in range(steps):
        x0 = toy_samples(distribution, batch_size, g)
        eps = torch.randn(x0.shape, generator=g)
        tau = sample_time(batch_size, schedule=schedule, generator=g)
        loss = flow_loss(model(interpolate(x0, eps, tau), tau), velocity_target(x0, eps))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    return ToyRun(model.eval(), losses, distribution, schedule)


def sliced_wasserstein(a: Tensor, b: Tensor, *, n_projections: int = 256, seed: int = 0) -> float:
    """Sliced 2-Wasserstein distance between equal-size point sets a, b [n, d].

    ``SW_2(a, b)^2 = E_theta[W_2^2(theta.a, theta.b)]`` over random unit directions;
    the 1-D W_2 between equal-size empirical sets is the RMS difference of sorted values.
    """
    if a.ndim != 2 or a.shape != b.shape:
        raise ValueError(f"a and b must both be [n, d] of one shape, got {tuple(a.shape)} and {tuple(b.shape)}")
    g = torch.Generator().manual_seed(seed)
    theta = torch.randn(a.shape[1], n_projections, generator=g, dtype=a.dtype)
    theta = theta / theta.norm(dim=0, keepdim=True)
    pa, _ = torch.sort(a @ theta, dim=0)
    pb, _ = torch.sort(b @ theta, dim=0)
    return float((pa - pb).square().mean().sqrt())


@torch.no_grad()
def generate(model: VelocityMLP, n: int, *, num_steps: int, shift: float = 1.0, seed: int = 0,
             return_trajectory: bool = False):
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(n, 2, generator=g)
    return euler_sample(model, noise, num_steps, shift=shift, return_trajectory=return_trajectory)


def sampling_sweep(
    run: ToyRun,
    *,
    steps_list: tuple[int, ...] = (1, 2, 4, 8, 16, 32),
    shifts: tuple[float, ...] = (1.0, 3.0),
    n: int = 2000,
    seed: int = 0,
) -> list[dict]:
    """Sliced W2 of generated vs held-out data for each (N steps, shift), plus the floor."""
    g = torch.Generator().manual_seed(seed + 1)
    ref = toy_samples(run.distribution, n, g)
    floor = sliced_wasserstein(toy_samples(run.distribution, n, g), ref)
    rows = []
    for shift in shifts:
        for num_steps in steps_list:
            x = generate(run.model, n, num_steps=num_steps, shift=shift, seed=seed + 2)
            rows.append({
                "distribution": run.distribution,
                "schedule": run.schedule,
                "shift": shift,
                "num_steps": num_steps,
                "sliced_w2": sliced_wasserstein(x, ref),
                "floor_sliced_w2": floor,
            })
    return rows
