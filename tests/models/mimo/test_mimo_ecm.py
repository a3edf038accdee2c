"""ECM-Net encoder (wamlab.models.mimo.ecm): the formula, padding, linear cost."""

import math

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from wamlab.models.mimo.ecm import AdditiveAttention, ECMEncoder, masked_softmax
from wamlab.nn.attention import capture_attention

KINDS = ("ecm", "softmax", "fastformer", "swiftformer")


pytestmark = pytest.mark.usefixtures("one_thread")


def test_additive_attention_matches_the_papers_steps_in_a_loop():
    torch.manual_seed(0)
    d, n = 6, 5
    att = AdditiveAttention(d)
    x = torch.randn(2, n, d)
    out = att(x)
    for b in range(2):
        q = [att.q(x[b, i]) for i in range(n)]
        k = [att.k(x[b, i]) for i in range(n)]
        scores = torch.tensor([float((q[i] @ att.w_a).detach()) / math.sqrt(d) for i in range(n)])  # Q_a = Q w_a
        alpha = [math.exp(s) / sum(math.exp(t) for t in scores) for s in scores]
        g = sum(alpha[i] * q[i] for i in range(n))  # global query by weighted summation
        for i in range(n):
            ref = q[i] + att.norm(att.proj(g * k[i]))  # elementwise with K, project, normalise, add to Q
            assert torch.allclose(out[b, i], ref, atol=1e-5)


def test_masked_softmax_gives_padding_no_weight():
    s = torch.tensor([[1.0, 2.0, 3.0]])
    w = masked_softmax(s, torch.tensor([[True, False, True]]))
    assert w[0, 1] == 0 and torch.allclose(w.sum(), torch.tensor(1.0))


@pytest.mark.parametrize("kind", KINDS)
def test_padded_actions_never_reach_z(kind):
    torch.manual_seed(0)
    enc = ECMEncoder(kind, state_dim=3, action_dim=2, dim=8, latent_dim=4, n_layers=2, n_heads=2, max_len=6)
    with torch.no_grad():
        enc.head.weight.normal_()  # make mu depend visibly on the input
    s, a = torch.randn(2, 3), torch.randn(2, 6, 2)
    pad = torch.zeros(2, 6, dtype=torch.bool)
    pad[:, 4:] = True
    mu, logvar = enc(s, a, pad)
    a2 = a.clone()
    a2[:, 4:] += 100.0
    mu2, logvar2 = enc(s, a2, pad)
    assert mu.shape == (2, 4) and torch.allclose(mu, mu2, atol=1e-5) and torch.allclose(logvar, logvar2, atol=1e-5)
    a2[:, 0] += 1.0
    assert not torch.allclose(enc(s, a2, pad)[0], mu)


def test_head_starts_at_the_prior():
    enc = ECMEncoder("ecm", state_dim=3, action_dim=2, dim=8, latent_dim=4)
    mu, logvar = enc(torch.randn(5, 3), torch.randn(5, 7, 2))
    assert mu.abs().max() < 0.05 and logvar.abs().max() < 0.05


def _flops(enc, n):
    s, a = torch.randn(1, 3), torch.randn(1, n, 2)
    # capture_attention: the explicit softmax path (FlopCounterMode does not count SDPA on CPU)
    with capture_attention(enc), FlopCounterMode(display=False) as fc, torch.no_grad():
        enc(s, a)
    return fc.get_total_flops()


@pytest.mark.parametrize("kind", ["ecm", "fastformer", "swiftformer"])
def test_linear_variants_cost_is_affine_in_length_softmax_is_not(kind):
    torch.manual_seed(0)
    mk = lambda k: ECMEncoder(k, state_dim=3, action_dim=2, dim=16, latent_dim=4, n_layers=1, max_len=512)  # noqa: E731
    enc, soft = mk(kind), mk("softmax")
    f = [_flops(enc, n) for n in (63, 127, 255)]  # N = n + 1 tokens: 64, 128, 256
    assert f[2] - f[1] == 2 * (f[1] - f[0])  # exactly linear: equal cost per added token
    g = [_flops(soft, n) for n in (63, 127, 255)]
    assert g[2] - g[1] > 2.5 * (g[1] - g[0])  # the quadratic term shows
