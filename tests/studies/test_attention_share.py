"""FLOMO Fig. 5 study: action-query attention shares by layer."""

import numpy as np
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
from wamlab.models.flomo.model import GROUPS, FlomoPolicy
from wamlab.nn.attention import capture_attention
from wamlab.studies import attention_share as A

pytestmark = pytest.mark.usefixtures("one_thread")


def _policy():
    torch.manual_seed(0)
    p = FlomoPolicy(FlomoConfig.from_preset("test", variant="flomo_video", device="cpu"))
    for blk in p.net.blocks:  # non-trivial attention: random q/k scales
        torch.nn.init.normal_(blk.attn.q.weight, std=0.5)
        torch.nn.init.normal_(blk.attn.k.weight, std=0.5)
    return p


def _batch(c, b=3):
    g = torch.Generator().manual_seed(1)
    f, ch, s = len(c.flow_frames), c.latent_channels, c.latent_size
    return {obs_latent_key("head"): torch.randn(b, ch, s, s, generator=g),
            FUTURE_FLOW_LATENT: torch.randn(b, f, ch, s, s, generator=g),
            FUTURE_VIDEO_LATENT: torch.randn(b, f, ch, s, s, generator=g),
            keys.ACTION: torch.randn(b, c.chunk_size, c.action_dim, generator=g), keys.TASK: ["t"] * b}


def test_shares_from_probs_equal_a_direct_loop():
    g = torch.Generator().manual_seed(0)
    probs = torch.softmax(torch.randn(2, 3, 7, 7, generator=g), -1)
    groups = torch.tensor([0, 0, 1, 2, 2, 3, 3])
    queries = groups == 3
    got = A.shares_from_probs(probs, groups, queries)
    want = torch.zeros(4)
    count = 0
    for b in range(2):
        for h in range(3):
            for i in range(7):
                if not queries[i]:
                    continue
                count += 1
                for j in range(7):
                    want[groups[j]] += probs[b, h, i, j]
    torch.testing.assert_close(got, want / count)
    torch.testing.assert_close(got.sum(), torch.tensor(1.0))


def test_layer_shares_sum_to_one_and_match_the_captured_probabilities():
    p = _policy()
    batch = _batch(p.config)
    shares = A.action_attention_shares(p, batch, seed=0)
    L = len(p.net.blocks)
    assert shares.shape == (L, len(GROUPS))
    np.testing.assert_allclose(shares.sum(1), 1.0, atol=1e-6)
    # direct computation: rerun the same planning cycle and average by hand
    groups = p.net.token_groups().numpy()
    act = np.where(groups == GROUPS.index("action"))[0]
    with capture_attention(p.net) as rec:
        p.sample(batch, generator=torch.Generator().manual_seed(0))
    for layer in range(L):
        calls = [r.probs.numpy() for r in rec if r.name == f"blocks.{layer}.attn"]
        assert len(calls) == p.config.num_inference_steps
        direct = np.zeros(len(GROUPS))
        for P in calls:
            rows = P[:, :, act, :]  # [B, H, |A|, N]
            for gi in range(len(GROUPS)):
                direct[gi] += rows[..., groups == gi].sum(-1).mean()
        np.testing.assert_allclose(shares[layer], direct / len(calls), rtol=1e-5, atol=1e-7)
    # the untrained network's shares differ between groups and from uniform
    assert not np.allclose(shares, shares[:, :1])
    mod = A.renormalise(shares)
    np.testing.assert_allclose(mod.sum(1), 1.0)
    np.testing.assert_allclose(mod[:, 1] / mod[:, 2], shares[:, 1] / shares[:, 2])


def test_summarise_ratio_and_rows():
    s = np.zeros((2, 3, 4))
    s[..., 0], s[..., 1], s[..., 2], s[..., 3] = 0.1, 0.45, 0.15, 0.3  # image, flow, video, action
    out = A.summarise(s)
    assert out["ratio_motion_over_video_mean"] == pytest.approx(3.0)
    assert out["layer_avg_share"]["flow"] == pytest.approx(0.45 / 0.7)
    assert out["motion_gt_video_late_all_seeds"] is True
    assert len(out["rows"]) == 6 and out["rows"][0]["raw_action"] == pytest.approx(0.3)


def test_split_holds_out_whole_robot_episodes_and_keeps_human_windows():
    n = 12
    emb = ["robot"] * 8 + ["human"] * 4
    src = ["robot"] * 8 + ["human"] * 4
    ep = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3, 0, 0, 1, 1])
    w = LatentWindows({keys.EPISODE_INDEX: ep, "x": torch.arange(n)},
                      {keys.EMBODIMENT: emb, keys.SOURCE: src, keys.TASK: ["t"] * n})
    train, test = A.split_episodes(w, 0.25, seed=0)
    assert sorted(train + test) == list(range(n)) and not set(train) & set(test)
    assert len(test) == 2 and all(emb[i] == "robot" for i in test)
    assert ep[test[0]] == ep[test[1]] and all(i in train for i in range(8, 12))
    assert A.split_episodes(w, 0.25, seed=0) == (train, test)
