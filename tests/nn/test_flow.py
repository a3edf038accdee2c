"""Tests for wamlab.nn.flow: the one flow-matching convention (0 = data, 1 = noise)."""

from __future__ import annotations

import math

import pytest
import torch

from wamlab.nn import flow
from wamlab.nn.flow import (
    FlowMatching,
    clean_estimate,
    euler_sample,
    euler_sample_streams,
    flow_loss,
    from_pi0_time,
    from_pi0_velocity,
    interpolate,
    sample_time,
    shift_time,
    time_grid,
    to_pi0_time,
    to_pi0_velocity,
    velocity_target,
)


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# ---------------------------------------------------------------- the path


def test_interpolation_endpoints_and_broadcast():
    x0 = torch.randn(3, 4, 5, generator=_gen(0))
    eps = torch.randn(3, 4, 5, generator=_gen(1))
    assert torch.equal(interpolate(x0, eps, torch.zeros(3)), x0)
    assert torch.equal(interpolate(x0, eps, torch.ones(3)), eps)
    assert torch.equal(interpolate(x0, eps, 0.0), x0)
    tau = torch.tensor([0.0, 0.25, 1.0])
    x = interpolate(x0, eps, tau)
    torch.testing.assert_close(x[1], 0.75 * x0[1] + 0.25 * eps[1])
    with pytest.raises(ValueError, match="tau"):
        interpolate(x0, eps, torch.zeros(4))
    with pytest.raises(ValueError, match="eps"):
        interpolate(x0, eps[:, :2], tau)


def test_velocity_is_time_derivative_of_path():
    x0 = torch.randn(2, 3, dtype=torch.float64, generator=_gen(0))
    eps = torch.randn(2, 3, dtype=torch.float64, generator=_gen(1))
    tau = torch.tensor([0.3, 0.8], dtype=torch.float64, requires_grad=True)
    x = interpolate(x0, eps, tau)
    (dx_dtau,) = torch.autograd.grad(x.sum(), tau)
    u = velocity_target(x0, eps)
    torch.testing.assert_close(dx_dtau, u.sum(dim=1))
    # central finite difference, elementwise
    h = 1e-6
    fd = (interpolate(x0, eps, tau.detach() + h) - interpolate(x0, eps, tau.detach() - h)) / (2 * h)
    torch.testing.assert_close(fd, u, atol=1e-8, rtol=1e-7)


def test_clean_estimate_inverts_the_path():
    x0 = torch.randn(4, 6, generator=_gen(0))
    eps = torch.randn(4, 6, generator=_gen(1))
    tau = torch.rand(4, generator=_gen(2))
    x_tau = interpolate(x0, eps, tau)
    torch.testing.assert_close(clean_estimate(x_tau, tau, velocity_target(x0, eps)), x0)


# ---------------------------------------------------------------- time samplers


def test_uniform_schedule_range_and_generator():
    a = sample_time(1000, generator=_gen(3))
    b = sample_time(1000, generator=_gen(3))
    assert a.shape == (1000,) and a.dtype == torch.get_default_dtype()
    assert torch.equal(a, b)
    assert 0.0 <= a.min() and a.max() < 1.0
    c = sample_time(1000, eps=0.2, generator=_gen(3), dtype=torch.float64)
    assert c.dtype == torch.float64 and c.min() >= 0.2


def _ks_distance(samples: torch.Tensor, cdf) -> float:
    x, _ = torch.sort(samples.double())
    n = x.numel()
    f = cdf(x)
    upper = torch.arange(1, n + 1, dtype=torch.float64) / n - f
    lower = f - torch.arange(0, n, dtype=torch.float64) / n
    return float(torch.maximum(upper, lower).max())


def test_beta_schedule_matches_pi0_mapping():
    """tau = 1 - s * (1 - xi), xi ~ Beta(1.5, 1): CDF ((t - (1 - s)) / s) ** 1.5."""
    s, n = 0.999, 20000
    tau = sample_time(n, schedule="beta", generator=_gen(4), dtype=torch.float64)
    assert torch.equal(tau, sample_time(n, schedule="beta", generator=_gen(4), dtype=torch.float64))
    assert tau.min() >= 1 - s and tau.max() <= 1.0
    # emphasises the noisy end: E[xi] = a / (a + 1) = 0.6
    assert abs(float(tau.mean()) - ((1 - s) + s * 0.6)) < 0.01
    ks = _ks_distance(tau, lambda t: ((t - (1 - s)) / s).clamp(0, 1) ** 1.5)
    assert ks < 1.36 / math.sqrt(n) * 1.5  # well inside the 5% KS band
    # the same samples through the pi0 convention: tau' = s * (1 - xi) emphasises tau' -> 0
    tau_pi0 = to_pi0_time(tau)
    assert float(tau_pi0.mean()) < 0.5


def test_beta_schedule_general_parameters_via_gamma():
    scipy_stats = pytest.importorskip("scipy.stats")
    n = 20000
    xi = sample_time(
        n, schedule="beta", alpha=2.0, beta=3.0, s=1.0, generator=_gen(5), dtype=torch.float64
    )
    ks = _ks_distance(xi, lambda t: torch.from_numpy(scipy_stats.beta.cdf(t.numpy(), 2.0, 3.0)))
    assert ks < 1.36 / math.sqrt(n) * 1.5
    xi1 = sample_time(
        n, schedule="beta", alpha=1.0, beta=2.0, s=1.0, generator=_gen(6), dtype=torch.float64
    )
    assert abs(float(xi1.mean()) - 1.0 / 3.0) < 0.01


def test_sample_time_validates_arguments():
    with pytest.raises(ValueError, match="schedule"):
        sample_time(4, schedule="logit")
    with pytest.raises(ValueError, match="alpha"):
        sample_time(4, schedule="beta", alpha=0.0)
    with pytest.raises(ValueError, match="s must"):
        sample_time(4, schedule="beta", s=1.5)
    with pytest.raises(ValueError, match="batch_size"):
        sample_time(-1)


def test_pi0_conversions_round_trip():
    tau = torch.rand(8, generator=_gen(7))
    assert torch.equal(from_pi0_time(to_pi0_time(tau)), tau)
    assert to_pi0_time(0.0) == 1.0  # wamlab data is pi0's tau' = 1
    x0 = torch.randn(8, 3, generator=_gen(8))
    eps = torch.randn(8, 3, generator=_gen(9))
    # pi0 path tau' * x0 + (1 - tau') * eps is the same point; its velocity is x0 - eps
    tp = to_pi0_time(tau)[:, None]
    torch.testing.assert_close(interpolate(x0, eps, tau), tp * x0 + (1 - tp) * eps)
    u = velocity_target(x0, eps)
    torch.testing.assert_close(to_pi0_velocity(u), x0 - eps)
    assert torch.equal(from_pi0_velocity(to_pi0_velocity(u)), u)


# ---------------------------------------------------------------- loss


def test_flow_loss_masks():
    g = _gen(10)
    pred, target = torch.randn(2, 3, 4, generator=g), torch.randn(2, 3, 4, generator=g)
    err = (pred - target) ** 2
    torch.testing.assert_close(flow_loss(pred, target), err.mean())
    token_mask = torch.tensor([[True, False, True], [False, False, False]])
    expected = err[0, [0, 2]].mean()
    torch.testing.assert_close(flow_loss(pred, target, token_mask), expected)
    torch.testing.assert_close(flow_loss(pred, target, token_mask.float()), expected)
    sample_mask = torch.tensor([0.0, 1.0])
    torch.testing.assert_close(flow_loss(pred, target, sample_mask), err[1].mean())
    per_sample = flow_loss(pred, target, token_mask, reduction="per_sample")
    assert per_sample.shape == (2,)
    torch.testing.assert_close(per_sample, torch.stack([expected, torch.tensor(0.0)]))
    none = flow_loss(pred, target, token_mask, reduction="none")
    assert none.shape == pred.shape and torch.all(none[1] == 0)
    torch.testing.assert_close(
        flow_loss(pred, target, token_mask, reduction="sum"), err[0, [0, 2]].sum()
    )
    feature_mask = torch.zeros(2, 3, 4)
    feature_mask[0, 0, 1] = 1.0
    torch.testing.assert_close(flow_loss(pred, target, feature_mask), err[0, 0, 1])
    # float weights give a weighted mean
    w = torch.tensor([[1.0, 3.0, 0.0], [0.0, 0.0, 0.0]])
    torch.testing.assert_close(
        flow_loss(pred, target, w), (err[0, 0].sum() + 3 * err[0, 1].sum()) / (4 * 4.0)
    )


def test_flow_loss_all_zero_mask_is_zero_with_finite_grad():
    pred = torch.randn(2, 3, 4, requires_grad=True)
    target = torch.randn(2, 3, 4)
    loss = flow_loss(pred, target, torch.zeros(2, 3, dtype=torch.bool))
    assert loss.item() == 0.0
    loss.backward()
    assert torch.all(pred.grad == 0)
    ps = flow_loss(pred, target, torch.zeros(2), reduction="per_sample")
    assert torch.equal(ps, torch.zeros(2))


def test_flow_loss_validates():
    pred = torch.randn(2, 3, 4)
    with pytest.raises(ValueError, match="target"):
        flow_loss(pred, torch.randn(2, 3, 1))
    with pytest.raises(ValueError, match="mask"):
        flow_loss(pred, pred, torch.ones(3, 3))
    with pytest.raises(ValueError, match="reduction"):
        flow_loss(pred, pred, reduction="avg")


# ---------------------------------------------------------------- shift and grid


def test_shift_time_properties():
    t = torch.linspace(0, 1, 101, dtype=torch.float64)
    assert torch.equal(shift_time(t, 1.0), t)
    for s in (0.3, 3.0, 5.0):
        y = shift_time(t, s)
        assert y[0] == 0.0 and y[-1] == 1.0
        assert torch.all(y[1:] > y[:-1])
    assert torch.all(shift_time(t[1:-1], 3.0) > t[1:-1])  # s > 1 pushes toward noise
    with pytest.raises(ValueError, match="shift"):
        shift_time(t, 0.0)


def test_time_grid():
    g = time_grid(4)
    torch.testing.assert_close(g, torch.tensor([1.0, 0.75, 0.5, 0.25, 0.0]))
    gs = time_grid(10, shift=5.0, dtype=torch.float64)
    assert gs.shape == (11,) and gs[0] == 1.0 and gs[-1] == 0.0 and torch.all(gs[1:] < gs[:-1])
    with pytest.raises(ValueError, match="num_steps"):
        time_grid(0)


# ---------------------------------------------------------------- Euler sampler


@pytest.mark.parametrize("num_steps", [1, 3, 10])
@pytest.mark.parametrize("shift", [1.0, 4.0])
def test_euler_recovers_x0_with_exact_linear_path_field(num_steps, shift):
    """For a single data point x0 the exact field is u(x, tau) = (x - x0) / tau, constant
    along each straight path, so Euler lands exactly on x0 for any grid."""
    x0 = torch.randn(3, 5, dtype=torch.float64, generator=_gen(11))
    noise = torch.randn(3, 5, dtype=torch.float64, generator=_gen(12))

    def field(x, tau):
        return (x - x0) / tau[:, None]

    out = euler_sample(field, noise, num_steps, shift=shift)
    torch.testing.assert_close(out, x0, atol=1e-12, rtol=0)
    # the constant velocity eps - x0 of each sample's own path gives the same result
    out2 = euler_sample(lambda x, tau: noise - x0, noise, num_steps, shift=shift)
    torch.testing.assert_close(out2, x0, atol=1e-12, rtol=0)


def test_euler_on_gaussian_data_uses_analytic_marginal_field():
    """Data N(mu, sigma^2): x_tau ~ N(m, v) with m = (1 - tau) mu, v = (1 - tau)^2 sigma^2
    + tau^2, and the marginal field E[eps - x0 | x_tau = x] is
    u = -mu + (tau - (1 - tau) sigma^2) / v * (x - m). Its flow maps eps to mu + sigma eps."""
    mu, sigma, n = 2.0, 0.5, 4000

    def field(x, tau):
        t = tau[:, None]
        m = (1 - t) * mu
        v = (1 - t) ** 2 * sigma**2 + t**2
        return -mu + (t - (1 - t) * sigma**2) / v * (x - m)

    noise = torch.randn(n, 1, dtype=torch.float64, generator=_gen(13))
    exact = mu + sigma * noise
    out = euler_sample(field, noise, 400)
    # per-sample: the exact flow map up to Euler's global O(1/N) error (measured ~2.9 / N)
    torch.testing.assert_close(out, exact, atol=4.0 / 400, rtol=0)
    # first order: doubling N halves the error
    err = [float((euler_sample(field, noise, k) - exact).abs().max()) for k in (100, 200)]
    assert 1.8 < err[0] / err[1] < 2.2
    # distribution: mean within 4 standard errors of mu, std within 4 s.e. + Euler bias
    assert abs(float(out.mean()) - mu) < 4 * sigma / math.sqrt(n)
    assert abs(float(out.std()) - sigma) < 4 * sigma / math.sqrt(2 * n) + 4.0 / 400


def test_euler_callback_and_trajectory():
    calls = []
    noise = torch.randn(2, 3, generator=_gen(14))

    def cb(step, tau, x, u_hat):
        calls.append((step, tau.clone(), x.clone(), u_hat.clone()))

    out, traj = euler_sample(lambda x, tau: x, noise, 5, callback=cb, return_trajectory=True)
    assert [c[0] for c in calls] == list(range(5))
    taus = torch.stack([c[1] for c in calls])
    assert taus.shape == (5, 2) and torch.all(taus[:, 0] == taus[:, 1])
    assert torch.all(taus[1:, 0] < taus[:-1, 0]) and taus[0, 0] == 1.0
    assert len(traj) == 6 and torch.equal(traj[0], noise) and torch.equal(traj[-1], out)
    for step, (_, _, x, _) in enumerate(calls):
        assert torch.equal(x, traj[step])  # callback sees the state at tau, before the update
    with pytest.raises(ValueError, match="velocity_fn"):
        euler_sample(lambda x, tau: x[:, :1], noise, 2)


# ---------------------------------------------------------------- several streams


def _field(x, tau):
    return 0.5 * x + tau.view(-1, *([1] * (x.ndim - 1))) * x.square()


def test_one_stream_sampler_equals_the_single_tensor_sampler_bit_for_bit():
    fm = FlowMatching(num_steps=7, shift=3.0, noise_scale=0.5)
    single = fm.sample(_field, (3, 4, 2), generator=_gen(20))
    streams = fm.sample_streams(lambda x, tau, step: {"a": _field(x["a"], tau)}, {"a": (3, 4, 2)},
                                generator=_gen(20))
    assert list(streams) == ["a"] and torch.equal(streams["a"], single)

    calls, stream_calls = [], []
    noise = torch.randn(3, 4, 2, generator=_gen(21))
    out, traj = euler_sample(_field, noise, 5, shift=2.0, return_trajectory=True,
                             callback=lambda step, tau, x, u: calls.append((step, tau, x, u)))
    out2, traj2 = euler_sample_streams(lambda x, tau, step: {"a": _field(x["a"], tau)}, {"a": noise}, 5, shift=2.0,
                                       return_trajectory=True,
                                       callback=lambda step, tau, x, u: stream_calls.append((step, tau, x, u)))
    assert torch.equal(out2["a"], out) and len(traj2) == len(traj) == 6
    assert all(torch.equal(t2["a"], t) for t2, t in zip(traj2, traj))
    for (n, tau, x, u), (n2, tau2, x2, u2) in zip(calls, stream_calls, strict=True):
        assert n == n2 and torch.equal(tau, tau2) and torch.equal(x, x2["a"]) and torch.equal(u, u2["a"])


def test_one_stream_noising_equals_the_single_tensor_noising_bit_for_bit():
    for schedule in ("uniform", "beta"):
        fm = FlowMatching(schedule=schedule)
        x0 = torch.randn(5, 3, 2, generator=_gen(22))
        x_tau, tau, eps, target = fm.noisy(x0, generator=_gen(23))
        s_tau, s_time, s_eps, s_target = fm.noisy_streams({"a": x0}, generator=_gen(23))
        assert torch.equal(s_time, tau)
        for got, want in ((s_tau, x_tau), (s_eps, eps), (s_target, target)):
            assert list(got) == ["a"] and torch.equal(got["a"], want)
        torch.manual_seed(24)  # the global generator alike
        a = fm.noisy(x0)
        torch.manual_seed(24)
        b = fm.noisy_streams({"a": x0})
        assert torch.equal(a[0], b[0]["a"]) and torch.equal(a[1], b[1])


def test_streams_share_one_time_and_draw_in_dict_order():
    fm = FlowMatching(schedule="beta")
    x0 = {"motion": torch.randn(4, 6, generator=_gen(25)), "video": torch.randn(4, 2, 3, 5, generator=_gen(26))}
    x_tau, tau, eps, target = fm.noisy_streams(x0, generator=_gen(27))
    g = _gen(27)  # tau first, then one eps per stream in the dict's order
    want_tau = fm.sample_time(4, generator=g)
    want_eps = {name: torch.randn(x.shape, generator=g) for name, x in x0.items()}
    assert torch.equal(tau, want_tau)
    for name, x in x0.items():
        assert torch.equal(eps[name], want_eps[name])
        assert torch.equal(x_tau[name], interpolate(x, want_eps[name], tau))
        assert torch.equal(target[name], want_eps[name] - x)
    with pytest.raises(ValueError, match="batch"):
        fm.noisy_streams({"a": torch.zeros(2, 3), "b": torch.zeros(3, 3)})
    with pytest.raises(ValueError, match="at least one"):
        fm.noisy_streams({})


def test_joint_sampling_of_independent_streams_equals_sampling_each_alone():
    """With a velocity that treats the streams separately, the joint Euler integration is
    each stream's own integration on the same grid; the prior draws follow the dict order."""
    fm = FlowMatching(num_steps=6, shift=5.0)
    shapes = {"action": (2, 4, 3), "flow": (2, 5)}
    steps = []

    def velocity(x, tau, step):
        steps.append(step)
        return {name: _field(v, tau) for name, v in x.items()}

    joint = fm.sample_streams(velocity, shapes, generator=_gen(28))
    assert steps == list(range(6))
    g = _gen(28)
    for name, shape in shapes.items():
        assert torch.equal(joint[name], fm.sample(_field, shape, generator=g))
    given = torch.ones(2, 5)  # a stream given as noise is used exactly, the others drawn
    partial = fm.sample_streams(velocity, shapes, generator=_gen(28), noise={"flow": given})
    assert torch.equal(partial["flow"], euler_sample(_field, given, 6, shift=5.0))
    assert torch.equal(partial["action"], joint["action"])
    with pytest.raises(ValueError, match="velocity_fn returned streams"):
        fm.sample_streams(lambda x, tau, step: {"action": x["action"]}, shapes)
    with pytest.raises(ValueError, match="shapes lacks"):
        fm.sample_streams(velocity, shapes, noise={"video": given})
    with pytest.raises(ValueError, match="must equal shape"):
        fm.sample_streams(velocity, shapes, noise={"flow": torch.ones(2, 4)})


# ---------------------------------------------------------------- config object


def test_flow_matching_config():
    fm = FlowMatching(schedule="beta", num_steps=4)
    x0 = torch.randn(6, 2, 3, generator=_gen(15))
    x_tau, tau, eps, target = fm.noisy(x0, generator=_gen(16))
    assert tau.shape == (6,) and x_tau.shape == eps.shape == target.shape == x0.shape
    torch.testing.assert_close(x_tau, interpolate(x0, eps, tau))
    torch.testing.assert_close(target, eps - x0)
    assert torch.all(tau >= 1 - fm.s)
    out = fm.sample(lambda x, t: (x - x0[:1]) / t[:, None, None], (1, 2, 3), generator=_gen(17))
    assert out.shape == (1, 2, 3)
    torch.testing.assert_close(out, x0[:1], atol=1e-5, rtol=0)
    for bad in (
        dict(schedule="x"),
        dict(alpha=-1.0),
        dict(s=0.0),
        dict(num_steps=0),
        dict(shift=0.0),
        dict(num_steps=2.5),
    ):
        with pytest.raises(ValueError):
            FlowMatching(**bad)


def test_no_numpy_in_flow_module():
    import inspect

    assert "numpy" not in inspect.getsource(flow)


def test_functions_stay_on_the_input_device():
    """Run on the meta device: any helper tensor created on the CPU would raise."""
    x0 = torch.randn(2, 3, 4, device="meta")
    fm = FlowMatching(schedule="beta", num_steps=2, shift=3.0)
    x_tau, tau, eps, target = fm.noisy(x0)
    assert x_tau.device.type == tau.device.type == "meta"
    assert flow_loss(x_tau, target, torch.ones(2, 3, device="meta")).device.type == "meta"
    assert flow_loss(x_tau, target, reduction="per_sample").device.type == "meta"
    assert clean_estimate(x_tau, tau, target).device.type == "meta"
    assert euler_sample(lambda x, t: x, eps, 2, shift=3.0).device.type == "meta"
    assert sample_time(3, schedule="beta", alpha=2.0, beta=2.0, device="meta").device.type == "meta"


def test_noise_scale_scales_the_prior_and_zero_is_deterministic():
    from wamlab.nn.flow import FlowMatching, euler_sample

    def fn(x, t):
        return x * 0.5 + t.view(-1, 1)

    unit, half, zero = (FlowMatching(num_steps=3, noise_scale=s) for s in (1.0, 0.5, 0.0))
    eps = unit.prior((4, 2), generator=torch.Generator().manual_seed(0))
    assert torch.equal(half.prior((4, 2), generator=torch.Generator().manual_seed(0)), eps * 0.5)
    a = zero.sample(fn, (4, 2), generator=torch.Generator().manual_seed(1))
    b = zero.sample(fn, (4, 2), generator=torch.Generator().manual_seed(2))
    assert torch.equal(a, b) and torch.equal(a, euler_sample(fn, torch.zeros(4, 2), 3))
    given = torch.ones(4, 2)  # explicit noise is used exactly as given, whatever the scale
    assert torch.equal(zero.sample(fn, (4, 2), noise=given), euler_sample(fn, given, 3))
    with pytest.raises(ValueError, match="noise_scale"):
        FlowMatching(noise_scale=-1.0)
