"""Flow matching: the one convention wamlab uses, stated once.

Convention (Being-M0.7 Sec. 3.4 / App. A.5, FLOMO Sec. 3, LaST 1.0 Sec. III-E)
-----------------------------------------------------------------------------
* ``tau = 0`` is data, ``tau = 1`` is noise.
* Linear (rectified-flow) probability path::

      x_tau = (1 - tau) * x0 + tau * eps,        eps ~ N(0, I)

* Target velocity (the time derivative of the path, independent of tau)::

      u = d x_tau / d tau = eps - x0

* Sampling starts from noise at ``tau = 1`` and integrates the ODE down to ``tau = 0``
  with explicit Euler steps on a grid ``1 = tau_0 > tau_1 > ... > tau_N = 0``::

      x <- x - u_hat(x, tau_n) * dtau,           dtau = tau_n - tau_{n+1} > 0

* The clean-sample estimate implied by a velocity (Being-M0.7 App. A.3, ``m_hat_0``)::

      x0_hat = x_tau - tau * u_hat

The opposite convention (pi0, GR00T, RISE Sec. IV-A) writes ``tau' = 1 - tau``: there
``tau' = 1`` is data, ``x_tau' = tau' * x0 + (1 - tau') * eps`` and the velocity is
``x0 - eps = -u``. Models written in that convention convert at their boundary with
:func:`to_pi0_time` / :func:`from_pi0_time` and :func:`to_pi0_velocity` /
:func:`from_pi0_velocity`; nothing else in wamlab uses it.

Time samplers (:func:`sample_time`)
-----------------------------------
``"uniform"``: ``tau ~ U[eps, 1)`` (Being-M0.7 trains with ``tau ~ U(0, 1)``).

``"beta"``: the pi0 / RISE sampler. RISE (Sec. IV-B, under Eq. 13) and pi0 draw
``xi ~ Beta(1.5, 1)`` and set ``tau' = s * (1 - xi)`` with ``s = 0.999`` in the
pi0 convention. In wamlab's convention ``tau = 1 - tau'``, so::

      tau = 1 - s * (1 - xi) = (1 - s) + s * xi,   tau in [1 - s, 1]

``Beta(1.5, 1)`` has density ``1.5 * xi**0.5``, increasing in ``xi``: the sampler
emphasises the **noisy end** (``tau`` near 1) and never samples below ``1 - s``
(0.001). This matches LaST 1.0, which samples ``u ~ Beta(1.5, 1)`` directly in the same
convention as wamlab. The CDF is ``P(tau <= t) = ((t - (1 - s)) / s) ** alpha`` for
``beta = 1``.

Sampler (:func:`euler_sample`, :func:`euler_sample_streams`)
-------------------------------------------------------------
Euler with ``N`` steps on :func:`time_grid`, optionally warped by the timestep shift
``shift_time(t, s) = s * t / (1 + (s - 1) * t)`` (``s > 1`` spends more steps near the
noise end; FLOMO samples with shift 5). A ``callback`` sees every step's
``(step, tau, x, u_hat)``: it is the hook for capturing per-step states (Being-M0.7
App. A.5 caches the prior's hidden states ``H_n`` at each denoising step ``tau_n`` and
reuses them at the same step of the action expert).

Several streams (:func:`euler_sample_streams`, :meth:`FlowMatching.noisy_streams`)
----------------------------------------------------------------------------------
A model that denoises several targets jointly (Being-M0.7's future latents and motion,
FLOMO's scene flow, video and actions, LaST's latents and actions) keeps them as a dict
``{name: Tensor[B, ...]}`` of *streams* with **one flow time per sample shared by every
stream** (Being-M0.7 Sec. 3.4, FLOMO Sec. 3.5, LaST Sec. III-E)::

      x_tau[name] = (1 - tau) * x0[name] + tau * eps[name],   u[name] = eps[name] - x0[name]

Each stream has its own shape; the Euler update is applied to every stream with the same
``dtau``. The single-tensor functions are the one-stream case of these: same draws, same
arithmetic, bit for bit. Random draws happen in a fixed order: ``tau`` first, then one
``eps`` per stream in the dict's order (training); one prior sample per stream in the
dict's order (inference).

Loss (:func:`flow_loss`)
------------------------
Masked per-token MSE between predicted and target velocity: supervision only on valid
tokens whose modality is present (Being-M0.7 Sec. 3.4, ``L_V`` / ``L_M`` averaged over
the valid set ``Omega``; FLOMO's per-head loss masking; padded action chunks).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = [
    "FlowMatching",
    "clean_estimate",
    "euler_sample",
    "euler_sample_streams",
    "flow_loss",
    "from_pi0_time",
    "from_pi0_velocity",
    "interpolate",
    "sample_time",
    "shift_time",
    "time_grid",
    "to_pi0_time",
    "to_pi0_velocity",
    "velocity_target",
]

SCHEDULES = ("uniform", "beta")
REDUCTIONS = ("mean", "sum", "none", "per_sample")

VelocityFn = Callable[[Tensor, Tensor], Tensor]
Callback = Callable[[int, Tensor, Tensor, Tensor], None]
StreamVelocityFn = Callable[[dict[str, Tensor], Tensor, int], Mapping[str, Tensor]]
StreamCallback = Callable[[int, Tensor, dict[str, Tensor], dict[str, Tensor]], None]

_ONE = "x"  # the stream name of the single-tensor API


# ----------------------------------------------------------------------------------
# time sampling


def _sample_beta(n: int, alpha: float, beta: float, *, device, dtype, generator) -> Tensor:
    """Draw ``n`` samples of Beta(alpha, beta) that honour ``generator``.

    ``torch.distributions.Beta`` takes no generator, so:
    * ``beta == 1``: exact inverse CDF, ``Beta(a, 1)`` has CDF ``x**a`` -> ``U**(1/a)``;
    * ``alpha == 1``: by symmetry ``1 - U**(1/b)``;
    * otherwise: ``Ga / (Ga + Gb)`` with ``Ga ~ Gamma(alpha)``, ``Gb ~ Gamma(beta)`` from
      ``torch._standard_gamma`` (a private op, but it takes ``generator``).
    Computed in float32 at least (low-precision pow / gamma is poor); returned in that
    working precision.
    """
    work = torch.float64 if dtype == torch.float64 else torch.float32
    if beta == 1.0:
        u = torch.rand(n, device=device, dtype=work, generator=generator)
        xi = u.pow(1.0 / alpha)
    elif alpha == 1.0:
        u = torch.rand(n, device=device, dtype=work, generator=generator)
        xi = 1.0 - u.pow(1.0 / beta)
    else:
        ga = torch._standard_gamma(
            torch.full((n,), alpha, device=device, dtype=work), generator=generator
        )
        gb = torch._standard_gamma(
            torch.full((n,), beta, device=device, dtype=work), generator=generator
        )
        xi = ga / (ga + gb).clamp_min(torch.finfo(work).tiny)
    return xi


def sample_time(
    batch_size: int,
    *,
    schedule: str = "uniform",
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
    generator: torch.Generator | None = None,
    alpha: float = 1.5,
    beta: float = 1.0,
    s: float = 0.999,
    eps: float = 0.0,
) -> Tensor:
    """Sample flow times ``tau`` in wamlab's convention (0 = data, 1 = noise).

    Args:
        batch_size: number of times B (>= 0).
        schedule: ``"uniform"``: ``tau = eps + (1 - eps) * U[0, 1)``.
            ``"beta"``: pi0 / RISE sampler mapped to wamlab's convention,
            ``tau = (1 - s) + s * xi`` with ``xi ~ Beta(alpha, beta)``; with the default
            ``Beta(1.5, 1)`` it emphasises the noisy end (tau near 1) and stays in
            ``[1 - s, 1]``. See the module docstring for the derivation.
        device, dtype: of the result (default device CPU, default dtype torch's).
        generator: optional ``torch.Generator`` on ``device``; both schedules honour it.
        alpha, beta: Beta parameters (> 0); only for ``"beta"``.
        s: scale of the pi0 mapping, ``0 < s <= 1``; only for ``"beta"``.
        eps: lower bound of the uniform schedule, ``0 <= eps < 1``; only for ``"uniform"``.

    Returns:
        Tensor[B] of flow times.
    """
    if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 0:
        raise ValueError(f"batch_size must be a non-negative int, got {batch_size!r}")
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    dtype = dtype if dtype is not None else torch.get_default_dtype()
    if not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating dtype, got {dtype}")
    if schedule == "uniform":
        if not 0.0 <= eps < 1.0:
            raise ValueError(f"eps must be in [0, 1), got {eps}")
        u = torch.rand(batch_size, device=device, dtype=dtype, generator=generator)
        return eps + (1.0 - eps) * u if eps > 0 else u
    if not alpha > 0:
        raise ValueError(f"alpha must be > 0, got {alpha}")
    if not beta > 0:
        raise ValueError(f"beta must be > 0, got {beta}")
    if not 0.0 < s <= 1.0:
        raise ValueError(f"s must be in (0, 1], got {s}")
    xi = _sample_beta(batch_size, alpha, beta, device=device, dtype=dtype, generator=generator)
    return ((1.0 - s) + s * xi).to(dtype)


def to_pi0_time(tau: Tensor | float) -> Tensor | float:
    """wamlab time (0 = data) -> pi0 / GR00T / RISE time (1 = data): ``1 - tau``."""
    return 1.0 - tau


def from_pi0_time(tau_pi0: Tensor | float) -> Tensor | float:
    """pi0 / GR00T / RISE time (1 = data) -> wamlab time (0 = data): ``1 - tau'``."""
    return 1.0 - tau_pi0


def to_pi0_velocity(u: Tensor) -> Tensor:
    """wamlab velocity ``eps - x0`` -> pi0 velocity ``x0 - eps`` (the sign flips)."""
    return -u


def from_pi0_velocity(v_pi0: Tensor) -> Tensor:
    """pi0 velocity ``x0 - eps`` -> wamlab velocity ``eps - x0`` (the sign flips)."""
    return -v_pi0


# ----------------------------------------------------------------------------------
# the probability path


def _expand_time(tau: Tensor | float, like: Tensor, name: str = "tau") -> Tensor | float:
    """Broadcast a per-sample time over the trailing dims of ``like``.

    Accepts a Python number, a 0-d tensor, a Tensor[B] (B = like.shape[0]) that is
    reshaped to [B, 1, ..., 1], or a tensor that already has ``like.ndim`` dims.
    """
    if not isinstance(tau, Tensor):
        return float(tau)
    if tau.ndim == 0 or tau.ndim == like.ndim:
        return tau
    if tau.ndim == 1:
        if like.ndim == 0 or tau.shape[0] != like.shape[0]:
            raise ValueError(
                f"{name} of shape {tuple(tau.shape)} must have one entry per sample "
                f"of a tensor of shape {tuple(like.shape)}"
            )
        return tau.reshape(tau.shape[0], *([1] * (like.ndim - 1)))
    raise ValueError(
        f"{name} must be a scalar, [B] or have {like.ndim} dims, got shape {tuple(tau.shape)}"
    )


def interpolate(x0: Tensor, eps: Tensor, tau: Tensor | float) -> Tensor:
    """Point on the linear path: ``x_tau = (1 - tau) * x0 + tau * eps``.

    Args:
        x0: clean data, Tensor[B, ...].
        eps: noise, same shape as ``x0``.
        tau: float, 0-d tensor, Tensor[B] (broadcast over the remaining dims) or a
            tensor with ``x0.ndim`` dims broadcastable to ``x0``.

    Returns:
        Tensor[B, ...] like ``x0``.
    """
    if x0.shape != eps.shape:
        raise ValueError(f"eps shape {tuple(eps.shape)} must equal x0 shape {tuple(x0.shape)}")
    t = _expand_time(tau, x0)
    return (1.0 - t) * x0 + t * eps  # this form is exact at both ends


def velocity_target(x0: Tensor, eps: Tensor) -> Tensor:
    """Target velocity of the linear path, ``u = eps - x0`` (same shape as ``x0``)."""
    if x0.shape != eps.shape:
        raise ValueError(f"eps shape {tuple(eps.shape)} must equal x0 shape {tuple(x0.shape)}")
    return eps - x0


def clean_estimate(x_tau: Tensor, tau: Tensor | float, u: Tensor) -> Tensor:
    """Clean-sample estimate from a velocity: ``x0_hat = x_tau - tau * u``.

    Being-M0.7 App. A.3's ``m_hat_0 = m_tau - tau * u_theta``; exact when ``u`` is the
    true ``eps - x0``. ``tau`` broadcasts as in :func:`interpolate`. Shapes: x_tau and u
    Tensor[B, ...] (equal); returns Tensor[B, ...].
    """
    if x_tau.shape != u.shape:
        raise ValueError(f"u shape {tuple(u.shape)} must equal x_tau shape {tuple(x_tau.shape)}")
    return x_tau - _expand_time(tau, x_tau) * u


# ----------------------------------------------------------------------------------
# loss


def flow_loss(
    pred: Tensor,
    target: Tensor,
    mask: Tensor | None = None,
    *,
    reduction: str = "mean",
) -> Tensor:
    """Masked per-token squared error between predicted and target velocity.

    Args:
        pred, target: Tensor[B, ...] of the same shape (no silent broadcasting).
        mask: optional validity mask or non-negative weights, bool or float, aligned to
            the **leading** dims of ``pred``: [B], [B, T] or [B, T, D] for a
            Tensor[B, T, D] (a size-1 dim broadcasts). Missing trailing dims are added
            as size 1, so a [B, T] token mask covers every feature of its token.
        reduction:
            ``"mean"``: weighted mean over the masked elements, ``sum(w * e) / sum(w)``
            with ``w`` the mask broadcast to ``pred``'s shape (so a [B, T] mask counts
            D elements per token); returns 0 (not NaN) when the mask is all zero.
            ``"sum"``: ``sum(w * e)``.
            ``"none"``: elementwise ``w * e``, shape of ``pred``.
            ``"per_sample"``: Tensor[B], each sample's weighted mean over its own
            masked elements (0 for a sample with no valid element).

    ``e = (pred - target)**2``. Note the mean is per element, not the per-token sum of
    squares ``||.||_2^2`` the papers write: the two differ by the constant feature
    size D, which only rescales the learning rate.
    """
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    if pred.shape != target.shape:
        raise ValueError(
            f"pred shape {tuple(pred.shape)} must equal target shape {tuple(target.shape)}"
        )
    err = (pred - target).square()
    if mask is None:
        if reduction == "mean":
            return err.mean() if err.numel() > 0 else err.sum()
        if reduction == "sum":
            return err.sum()
        if reduction == "none":
            return err
        return err.reshape(err.shape[0], -1).mean(dim=1)

    if mask.ndim > pred.ndim:
        raise ValueError(
            f"mask of shape {tuple(mask.shape)} has more dims than pred {tuple(pred.shape)}"
        )
    w = mask.reshape(*mask.shape, *([1] * (pred.ndim - mask.ndim)))
    try:
        w = w.to(dtype=err.dtype).expand(pred.shape)
    except RuntimeError as exc:
        raise ValueError(
            f"mask of shape {tuple(mask.shape)} does not broadcast (leading-aligned) to "
            f"pred of shape {tuple(pred.shape)}"
        ) from exc
    weighted = err * w
    if reduction == "none":
        return weighted
    if reduction == "sum":
        return weighted.sum()
    if reduction == "mean":
        num, den = weighted.sum(), w.sum()
    else:  # per_sample
        num = weighted.reshape(pred.shape[0], -1).sum(dim=1)
        den = w.reshape(pred.shape[0], -1).sum(dim=1)
    ok = den > 0
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(num))


# ----------------------------------------------------------------------------------
# sampling


def shift_time(t: Tensor | float, shift: float) -> Tensor | float:
    """Timestep shift ``s * t / (1 + (s - 1) * t)`` (SD3-style), for ``shift = s > 0``.

    Monotone increasing on [0, 1] with 0 and 1 fixed; ``s = 1`` is the identity and
    ``s > 1`` moves every interior time toward the noise end (tau = 1), so a uniform
    grid spends more of its steps at high noise.
    """
    if not shift > 0:
        raise ValueError(f"shift must be > 0, got {shift}")
    if shift == 1.0:
        return t
    st = shift * t
    return st / (st + (1.0 - t))  # = s t / (1 + (s - 1) t), exactly 0 and 1 at the ends


def time_grid(
    num_steps: int,
    shift: float = 1.0,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
) -> Tensor:
    """Decreasing Euler grid from tau = 1 (noise) to tau = 0 (data).

    Returns Tensor[num_steps + 1] ``shift_time(linspace(1, 0, num_steps + 1), shift)``;
    the first entry is exactly 1 and the last exactly 0.
    """
    if not isinstance(num_steps, int) or isinstance(num_steps, bool) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive int, got {num_steps!r}")
    if not shift > 0:
        raise ValueError(f"shift must be > 0, got {shift}")
    grid = torch.linspace(1.0, 0.0, num_steps + 1, dtype=torch.float64)
    grid = shift_time(grid, shift)
    grid[0], grid[-1] = 1.0, 0.0
    return grid.to(device=device, dtype=dtype or torch.get_default_dtype())


def _check_streams(streams: Mapping[str, Tensor], what: str) -> tuple[list[str], Tensor]:
    """``(names, first stream)`` of a dict of streams: at least one, each a floating
    Tensor[B, ...] with B >= 1, all with the same B and device."""
    names = list(streams)
    if not names:
        raise ValueError(f"{what} must hold at least one stream")
    first = streams[names[0]]
    for name in names:
        x = streams[name]
        if x.ndim < 1 or x.shape[0] < 1 or not x.dtype.is_floating_point:
            raise ValueError(f"{what} {name!r} must be a floating Tensor[B, ...] with B >= 1, "
                             f"got {x.dtype} {tuple(x.shape)}")
        if x.shape[0] != first.shape[0] or x.device != first.device:
            raise ValueError(f"{what} {name!r} has batch {x.shape[0]} on {x.device}, stream {names[0]!r} "
                             f"has batch {first.shape[0]} on {first.device}: streams share B and device")
    return names, first


def euler_sample_streams(
    velocity_fn: StreamVelocityFn,
    noise: Mapping[str, Tensor],
    num_steps: int = 10,
    *,
    shift: float = 1.0,
    callback: StreamCallback | None = None,
    return_trajectory: bool = False,
) -> dict[str, Tensor] | tuple[dict[str, Tensor], list[dict[str, Tensor]]]:
    """Integrate several streams jointly from noise (tau = 1) to data (tau = 0), one time.

    Args:
        velocity_fn: ``velocity_fn(x, tau, step) -> u_hat`` with ``x`` the dict of the
            streams' states at the step's time, ``tau`` Tensor[B] (every entry equal to
            the grid time ``tau_step``) and ``step`` the grid index ``0, ..., N - 1`` (so a
            model can read states it cached at the same step of another rollout, Being-M0.7
            App. A.5). Returns a velocity for every stream, each of its stream's shape.
        noise: ``{name: Tensor[B, ...]}``, the start at tau = 1; every stream has the same
            B >= 1 and device, its own shape. The grid is built in the first stream's
            dtype and on its device.
        num_steps, shift: as :func:`euler_sample`.
        callback: ``callback(step, tau, x, u_hat)`` once per step, right after the
            velocity is evaluated, with the dicts ``x`` (the state at tau, before the
            update) and ``u_hat``.
        return_trajectory: also return the N + 1 states (dicts) from the noise on.

    Returns:
        ``{name: x at tau = 0}``; with ``return_trajectory`` a tuple ``(x, trajectory)``.
    """
    names, first = _check_streams(noise, "noise")
    grid = time_grid(num_steps, shift, device=first.device, dtype=first.dtype)
    batch = first.shape[0]
    state = {name: noise[name] for name in names}
    trajectory = [state] if return_trajectory else []
    for step in range(num_steps):
        tau = grid[step].repeat(batch)
        u_hat = velocity_fn(state, tau, step)
        if set(u_hat) != set(names):
            raise ValueError(f"velocity_fn returned streams {sorted(u_hat)}, expected {sorted(names)}")
        for name in names:
            if u_hat[name].shape != state[name].shape:
                raise ValueError(f"velocity_fn returned shape {tuple(u_hat[name].shape)} for {name!r}, "
                                 f"expected {tuple(state[name].shape)}")
        if callback is not None:
            callback(step, tau, state, dict(u_hat))
        dtau = grid[step] - grid[step + 1]
        state = {name: state[name] - u_hat[name] * dtau for name in names}
        if return_trajectory:
            trajectory.append(state)
    return (state, trajectory) if return_trajectory else state


def _as_stream(velocity_fn: VelocityFn, callback: Callback | None
               ) -> tuple[StreamVelocityFn, StreamCallback | None]:
    """A single-tensor velocity and callback as the one-stream ones of :func:`euler_sample_streams`."""

    def stream_velocity(x: dict[str, Tensor], tau: Tensor, step: int) -> dict[str, Tensor]:
        return {_ONE: velocity_fn(x[_ONE], tau)}

    if callback is None:
        return stream_velocity, None

    def stream_callback(step: int, tau: Tensor, x: dict[str, Tensor], u_hat: dict[str, Tensor]) -> None:
        callback(step, tau, x[_ONE], u_hat[_ONE])

    return stream_velocity, stream_callback


def _from_stream(result, return_trajectory: bool) -> Tensor | tuple[Tensor, list[Tensor]]:
    if not return_trajectory:
        return result[_ONE]
    x, trajectory = result
    return x[_ONE], [state[_ONE] for state in trajectory]


def euler_sample(
    velocity_fn: VelocityFn,
    noise: Tensor,
    num_steps: int = 10,
    *,
    shift: float = 1.0,
    callback: Callback | None = None,
    return_trajectory: bool = False,
) -> Tensor | tuple[Tensor, list[Tensor]]:
    """Integrate the flow ODE from noise (tau = 1) to data (tau = 0) with Euler steps.

    Args:
        velocity_fn: ``velocity_fn(x, tau) -> u_hat`` with x Tensor[B, ...] and tau
            Tensor[B] (every entry equal to the current grid time), returning a tensor
            of x's shape that estimates ``eps - x0``.
        noise: the starting sample x at tau = 1, Tensor[B, ...] (B >= 1; use a leading
            dim of 1 for a single sample). Its device and dtype are used throughout.
        num_steps: N >= 1 Euler steps (Being-M0.7 uses 10, LaST / RISE 4).
        shift: timestep shift of the grid (:func:`time_grid`), 1 = uniform.
        callback: ``callback(step, tau, x, u_hat)`` called once per step
            ``step = 0, ..., N - 1`` right after the velocity is evaluated, with tau
            Tensor[B] the step's time ``tau_step`` (decreasing from 1), x the state
            *at* tau (the velocity's input, before the update) and u_hat the velocity.
            ``clean_estimate(x, tau, u_hat)`` is then the step's prediction of x0.
        return_trajectory: also return the N + 1 states ``[x(tau_0 = 1) = noise, ...,
            x(tau_N = 0)]``.

    Returns:
        x at tau = 0, Tensor[B, ...]; with ``return_trajectory`` a tuple
        ``(x, trajectory)``.

    The one-stream case of :func:`euler_sample_streams`. No gradient mode is imposed:
    wrap the call in ``torch.no_grad()`` for inference.
    """
    stream_velocity, stream_callback = _as_stream(velocity_fn, callback)
    result = euler_sample_streams(stream_velocity, {_ONE: noise}, num_steps, shift=shift,
                                  callback=stream_callback, return_trajectory=return_trajectory)
    return _from_stream(result, return_trajectory)


# ----------------------------------------------------------------------------------
# a small config object for models


@dataclass
class FlowMatching:
    """Flow-matching settings a model carries; thin wrapper over the functions above.

    Attributes:
        schedule: training time sampler, ``"uniform"`` or ``"beta"`` (:func:`sample_time`).
        alpha, beta: Beta parameters of the ``"beta"`` schedule (default pi0's 1.5, 1).
        s: scale of the pi0 mapping, ``tau = (1 - s) + s * xi``.
        num_steps: Euler steps at inference.
        shift: timestep shift of the inference grid.
        noise_scale: inference only: the start of the ODE is ``x(tau = 1) = noise_scale *
            eps``, ``eps ~ N(0, I)`` (:meth:`prior`). 1 samples the learned distribution;
            0 integrates from the prior's mean, a deterministic map from observation to
            chunk (the choice ACT makes for its CVAE latent at test time). Training is
            unaffected: :meth:`noisy` always draws unit noise.
    """

    schedule: str = "uniform"
    alpha: float = 1.5
    beta: float = 1.0
    s: float = 0.999
    num_steps: int = 10
    shift: float = 1.0
    noise_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        for name in ("alpha", "beta", "shift"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not (isinstance(self.s, int | float) and 0.0 < self.s <= 1.0):
            raise ValueError(f"s must be in (0, 1], got {self.s!r}")
        if (
            not isinstance(self.num_steps, int)
            or isinstance(self.num_steps, bool)
            or self.num_steps < 1
        ):
            raise ValueError(f"num_steps must be a positive int, got {self.num_steps!r}")
        if not (isinstance(self.noise_scale, int | float) and not isinstance(self.noise_scale, bool)
                and math.isfinite(self.noise_scale) and self.noise_scale >= 0):
            raise ValueError(f"noise_scale must be a finite number >= 0, got {self.noise_scale!r}")

    def prior(
        self,
        shape: tuple[int, ...] | torch.Size,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """The start of sampling, ``noise_scale * eps`` with ``eps ~ N(0, I)`` of ``shape``.

        ``eps`` is drawn even when ``noise_scale`` is 0, so the generator advances alike
        for every scale."""
        eps = torch.randn(tuple(shape), device=device, dtype=dtype or torch.get_default_dtype(),
                          generator=generator)
        return eps if self.noise_scale == 1 else eps * self.noise_scale

    def sample_time(
        self,
        batch_size: int,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Tensor[B] of training times from this config's schedule."""
        return sample_time(
            batch_size,
            schedule=self.schedule,
            device=device,
            dtype=dtype,
            generator=generator,
            alpha=self.alpha,
            beta=self.beta,
            s=self.s,
        )

    def noisy_streams(
        self, x0: Mapping[str, Tensor], generator: torch.Generator | None = None
    ) -> tuple[dict[str, Tensor], Tensor, dict[str, Tensor], dict[str, Tensor]]:
        """Corrupt several clean streams for training with one flow time per sample.

        Args:
            x0: ``{name: Tensor[B, ...]}`` clean targets (floating point, one B and device).
            generator: optional generator on their device for tau and every eps.

        Returns:
            ``(x_tau, tau, eps, target)``: dicts ``{name: like x0[name]}`` of the noisy
            inputs, the noise and the target velocities ``eps - x0``, and tau Tensor[B],
            drawn first, in the first stream's dtype; then one eps per stream in the
            dict's order.
        """
        names, first = _check_streams(x0, "x0")
        tau = self.sample_time(first.shape[0], device=first.device, dtype=first.dtype, generator=generator)
        x_tau, eps, target = {}, {}, {}
        for name in names:
            x = x0[name]
            eps[name] = torch.randn(x.shape, device=x.device, dtype=x.dtype, generator=generator)
            x_tau[name], target[name] = interpolate(x, eps[name], tau), velocity_target(x, eps[name])
        return x_tau, tau, eps, target

    def noisy(
        self, x0: Tensor, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Corrupt clean data for training (the one-stream case of :meth:`noisy_streams`).

        Args:
            x0: Tensor[B, ...] clean targets (floating point).
            generator: optional generator on x0's device for both tau and eps.

        Returns:
            ``(x_tau, tau, eps, target)``: x_tau, eps, target = eps - x0 all shaped like
            x0, and tau Tensor[B].
        """
        x_tau, tau, eps, target = self.noisy_streams({_ONE: x0}, generator)
        return x_tau[_ONE], tau, eps[_ONE], target[_ONE]

    def sample_streams(
        self,
        velocity_fn: StreamVelocityFn,
        shapes: Mapping[str, tuple[int, ...] | torch.Size],
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        generator: torch.Generator | None = None,
        noise: Mapping[str, Tensor] | None = None,
        callback: StreamCallback | None = None,
        return_trajectory: bool = False,
    ) -> dict[str, Tensor] | tuple[dict[str, Tensor], list[dict[str, Tensor]]]:
        """Start every stream of ``shapes`` from :meth:`prior`, drawn in the dict's order,
        or from ``noise[name]`` exactly as given where ``noise`` has that stream, and run
        :func:`euler_sample_streams` with this config's ``num_steps`` and ``shift``."""
        given = dict(noise or {})
        if not set(given) <= set(shapes):
            raise ValueError(f"noise has streams {sorted(set(given) - set(shapes))} that shapes lacks")
        start = {}
        for name, shape in shapes.items():
            if name not in given:
                start[name] = self.prior(shape, device=device, dtype=dtype, generator=generator)
            elif tuple(given[name].shape) != tuple(shape):
                raise ValueError(f"noise {name!r} shape {tuple(given[name].shape)} must equal shape {tuple(shape)}")
            else:
                start[name] = given[name]
        return euler_sample_streams(velocity_fn, start, self.num_steps, shift=self.shift,
                                    callback=callback, return_trajectory=return_trajectory)

    def sample(
        self,
        velocity_fn: VelocityFn,
        shape: tuple[int, ...] | torch.Size,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
        callback: Callback | None = None,
        return_trajectory: bool = False,
    ) -> Tensor | tuple[Tensor, list[Tensor]]:
        """Start from :meth:`prior` of ``shape`` (or from ``noise`` exactly as given) and
        run :func:`euler_sample` with this config's ``num_steps`` and ``shift`` (the
        one-stream case of :meth:`sample_streams`)."""
        stream_velocity, stream_callback = _as_stream(velocity_fn, callback)
        result = self.sample_streams(stream_velocity, {_ONE: shape}, device=device, dtype=dtype,
                                     generator=generator, noise=None if noise is None else {_ONE: noise},
                                     callback=stream_callback, return_trajectory=return_trajectory)
        return _from_stream(result, return_trajectory)
