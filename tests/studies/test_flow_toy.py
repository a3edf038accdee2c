import math

import torch

from wamlab.studies import flow_toy


def test_sliced_wasserstein_matches_closed_form_for_a_translation():
    # For b = a + mu, every projection is shifted by theta.mu, so
    # SW_2^2 = E[(theta.mu)^2] = |mu|^2 / d (uniform unit theta in d dims).
    g = torch.Generator().manual_seed(0)
    a = torch.randn(4000, 2, generator=g, dtype=torch.float64)
    mu = torch.tensor([0.6, -0.8], dtype=torch.float64)
    sw = flow_toy.sliced_wasserstein(a, a + mu, n_projections=4000)
    assert math.isclose(sw, float(mu.norm()) / math.sqrt(2), rel_tol=0.03)
    assert flow_toy.sliced_wasserstein(a, a.flip(0)) < 1e-12  # a permutation is distance 0


def test_toy_samples_are_deterministic_and_named():
    a = flow_toy.toy_samples("eight_gaussians", 100, torch.Generator().manual_seed(3))
    b = flow_toy.toy_samples("eight_gaussians", 100, torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    radii = a.norm(dim=1)
    assert 1.4 < float(radii.mean()) < 2.6
    try:
        flow_toy.toy_samples("spiral", 3)
    except ValueError as exc:
        assert "spiral" in str(exc)
    else:
        raise AssertionError("unknown distribution accepted")


def test_short_training_beats_untrained_model_by_a_wide_margin():
    trained = flow_toy.train_toy_flow("eight_gaussians", steps=1000, seed=0)
    assert trained.losses[-1] < trained.losses[0]
    untrained = flow_toy.ToyRun(flow_toy.VelocityMLP(), [], "eight_gaussians", "uniform")
    kw = dict(steps_list=(1, 16), shifts=(1.0,), n=1000)
    one_step, good = flow_toy.sampling_sweep(trained, **kw)
    bad = flow_toy.sampling_sweep(untrained, **kw)[1]
    assert good["sliced_w2"] < 0.5 * bad["sliced_w2"]
    # one Euler step of a multi-modal flow lands between the modes: much worse than 16
    assert good["sliced_w2"] < one_step["sliced_w2"]
    assert good["floor_sliced_w2"] < good["sliced_w2"]
