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


# ---- the study's configs and its quick path (synthetic windows, the test preset)

import dataclasses  # noqa: E402

from wamlab.errors import ConfigError  # noqa: E402
from wamlab.studies.flomo_pipeline import DataConfig, Source  # noqa: E402


def test_full_config_trains_three_seeds_to_a_plateau_and_keeps_checkpoints():
    full = A.StudyConfig.full()
    assert full == A.full_config() and A.quick_config() == A.StudyConfig.quick()
    assert len(full.seeds) >= 3
    assert (full.eval_every, full.patience, full.min_delta) == (100, 5, 0.01)  # the policy benchmark's plateau
    assert full.save_every > 0 and full.mid_steps % full.save_every == 0
    assert {s.embodiment for s in full.data.sources} == {"robot", "human"}


@pytest.mark.parametrize(("field", "value"), [
    ("seeds", ()), ("seeds", (0, 0)), ("mid_steps", 0), ("eval_every", 0), ("patience", 0), ("held_out", 1.0),
    ("save_every", -1), ("lr_ft", 0.0), ("mid_weights", (("play", 1.0),)), ("eval_windows", 0),
])
def test_a_bad_field_is_named_in_one_line(field, value):
    with pytest.raises(ConfigError, match=rf"^StudyConfig\.{field} ") as err:
        dataclasses.replace(A.StudyConfig.quick(), **{field: value})
    assert "\n" not in str(err.value)


def test_the_quick_path_records_curves_stop_steps_and_shares_over_training(tmp_path, monkeypatch, latent_windows):
    monkeypatch.setenv("WAMLAB_CACHE", str(tmp_path))
    data = DataConfig(sources=(Source("robot", "PutInBowl", 4), Source("human", "PutInBowl", 1, "human")),
                      flow_frames=(5, 15))
    cfg = dataclasses.replace(A.StudyConfig.quick(), data=data, preset="test", batch_size=4, held_out=0.25)
    out = A.run_on_windows(cfg, latent_windows(16, 4))
    n_layers = FlomoConfig.from_preset("test").n_layers
    assert out["shares"].shape == (2, n_layers, len(GROUPS))
    assert out["n_held_out"] == 4 and out["n_test"] == 4
    assert [(r["seed"], r["stage"]) for r in out["training"]] == [(0, "mid"), (0, "ft"), (1, "mid"), (1, "ft")]
    for row in out["training"]:
        cap = cfg.mid_steps if row["stage"] == "mid" else cfg.ft_steps
        curve = [c for c in out["curves"] if (c["seed"], c["stage"]) == (row["seed"], row["stage"])]
        assert row["step_cap"] == cap and 0 < row["stop_step"] <= cap
        assert row["stop_reason"] in ("plateau", "max_steps") and row["converged"] in (True, False)
        assert [c["step"] for c in curve] == list(range(cfg.eval_every, row["stop_step"] + 1, cfg.eval_every))
        assert row["best_val_loss"] == min(c["val_loss"] for c in curve)
        assert row["best_step"] in [c["step"] for c in curve]
    for seed in cfg.seeds:
        mine = [r for r in out["trajectory"] if r["seed"] == seed]
        mid_best = next(r["best_step"] for r in out["training"] if (r["seed"], r["stage"]) == (seed, "mid"))
        assert mine[0]["step"] == 0 and mine[0]["stage"] == "mid"  # the initial weights
        assert [r["stage_step"] for r in mine if r["stage"] == "mid"][1:] == list(
            range(cfg.save_every, next(t["stop_step"] for t in out["training"]
                                       if (t["seed"], t["stage"]) == (seed, "mid")) + 1, cfg.save_every))
        assert all(r["step"] == mid_best + r["stage_step"] for r in mine if r["stage"] == "ft")
        ft_start = next(r for r in mine if r["stage"] == "ft")
        mid_at_best = [r for r in mine if r["stage"] == "mid" and r["stage_step"] == mid_best]
        assert ft_start["stage_step"] == 0  # fine-tuning starts from mid-training's best checkpoint
        if mid_at_best:  # a kept checkpoint of the best step holds the same weights
            assert ft_start["share_flow"] == pytest.approx(mid_at_best[0]["share_flow"])
        for r in mine:
            assert r["share_image"] + r["share_flow"] + r["share_video"] == pytest.approx(1.0)
    summary = A.summarise(out["shares"])
    assert summary["interval"]["level"] == 0.95 and len(summary["per_layer"]) == n_layers * 3


def test_layer_bands_of_identical_seeds_have_zero_width_and_match_a_t_interval():
    s = np.random.default_rng(0).dirichlet(np.ones(len(GROUPS)), size=(1, 3))
    same = A.layer_bands(np.repeat(s, 3, axis=0))
    np.testing.assert_allclose(same["lo"], same["mean"])
    np.testing.assert_allclose(same["hi"], same["mean"])
    three = np.random.default_rng(1).dirichlet(np.ones(len(GROUPS)), size=(3, 2))
    bands = A.layer_bands(three)
    mod = A.renormalise(three)
    t_975_df2 = 4.302652729911275  # Student t, 97.5th percentile, 2 degrees of freedom
    half = t_975_df2 * mod.std(axis=0, ddof=1) / np.sqrt(3)
    np.testing.assert_allclose(bands["lo"], mod.mean(0) - half)
    np.testing.assert_allclose(bands["hi"], mod.mean(0) + half)
    assert np.isnan(A.layer_bands(three[:1])["lo"]).all()  # one seed: no interval


def test_the_shares_over_training_figure_has_one_panel_per_stage():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from wamlab.studies.plots.attention_share import plot_shares_over_training

    rows = [{"seed": seed, "stage": stage, "stage_step": step, "step": step, "share_image": 0.2,
             "share_flow": 0.4 + 0.01 * seed, "share_video": 0.4 - 0.01 * seed, "raw_action": 0.1}
            for seed in range(3) for stage in ("mid", "ft") for step in (0, 250, 500)]
    training = [{"seed": seed, "stage": stage, "best_step": 250} for seed in range(3) for stage in ("mid", "ft")]
    fig = plot_shares_over_training(rows, training)
    mid, ft = fig.axes[:2]
    assert mid.get_xlabel() == "mid-training step" and ft.get_xlabel() == "fine-tuning step"
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["image", "motion (scene flow)", "video"]
    assert len(mid.collections) == 3  # one band per modality
    plt.close("all")
