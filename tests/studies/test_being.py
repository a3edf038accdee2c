"""wamlab.studies.being: streams, stats, table, one tiny training job on synthetic episodes."""

import dataclasses

import numpy as np
import pytest
import torch

from wamlab import keys
from wamlab.models.being import data as bd
from wamlab.studies import being as study

pytestmark = pytest.mark.usefixtures("one_thread")


def _episode(T, seed, robot=True, P=5, D=96):
    from wamlab.sim.motion import encode_motion

    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.normal(0, 0.02, (T, 3)), 0) + [0, 0, 1.3]
    R = np.tile(np.eye(3), (T, 1, 1))
    hands = pos[:, None] + [[0.3, 0.2, -0.3], [0.3, -0.2, -0.3]] + rng.normal(0, 0.01, (T, 2, 3))
    feet = pos[:, None] + [[0, 0.1, -1.3], [0, -0.1, -1.3]]
    m = encode_motion(head_pos=pos, head_rot=R, hands=hands, feet=feet)
    tokens = rng.normal(0, 1, (T, 1 + 8 * 8, D)).astype(np.float32)  # the cpu encoder's CLS + 8 x 8 patches
    latents = bd.pool_tokens(torch.from_numpy(tokens), int(round((P - 1) ** 0.5))).numpy()
    return bd.Episode(latents=latents, keypoints=bd.episode_keypoints(m),
                      state=rng.normal(0, 1, (T, 35)).astype(np.float32) if robot else None,
                      action=rng.normal(0, 1, (T, 16)).astype(np.float32) if robot else None,
                      task="Walk to the table and pick up the cup.", length=T, tokens=tokens)


def _streams():
    human = [_episode(30, s, robot=False) for s in range(3)]
    return {"robot": [_episode(30, 10 + s) for s in range(2)], "test": [_episode(30, 20)],
            "human_vm": human[:1], "human_v": [human[1].without(motion=True)],
            "human_m": [human[2].without(video=True)]}


def test_quick_config_is_small_and_the_full_one_states_trials():
    q, f = study.BeingStudyConfig.make(quick=True), study.BeingStudyConfig.make()
    assert q.eval_episodes == 1 and q.pretrain_steps < 10 and q.workers == 1
    assert f.eval_episodes >= 5 and f.tasks == ("MovePick", "PickMovePlace")
    assert set(f.human_tasks) >= set(f.tasks)
    cfgs = study._collect_cfgs(f)
    assert cfgs["human/MovePick"].embodiment == "human"
    assert cfgs["robot/MovePick"].seed != cfgs["test/MovePick"].seed  # held-out evaluation seeds
    assert cfgs["human/MovePick"].episodes == f.human_paired + f.human_video + f.human_motion


def test_windows_use_the_runtime_query_offsets():
    from wamlab.policy import make_config

    pc = make_config("being", "cpu")
    w = study.windows(_streams()["robot"], pc, with_query=True)
    assert sorted(set(w.index[:, 2].tolist())) == [0, 8, 16]  # queries between two refreshes (24 steps)
    w0 = study.windows(_streams()["robot"], pc, with_query=False)
    assert len(w0) == 60 and not w0[0][keys.MASK_ACTION]


def test_stats_and_normalizer():
    from wamlab.policy import make_config

    s = _streams()
    stats = study.compute_stats(s, make_config("being", "cpu"))
    assert len(stats["latent_mean"]) == 96 and len(stats["motion_mean"]) == 22
    norm = study.normalizer(stats)
    act = torch.from_numpy(np.concatenate([e.action for e in s["robot"]]))
    out = norm.normalize({keys.ACTION: act})[keys.ACTION]
    assert float(out.min()) >= -1.5 and float(out.max()) <= 1.5
    back = norm.unnormalize({keys.ACTION: out})[keys.ACTION]
    torch.testing.assert_close(back, act, atol=1e-5, rtol=0)


def test_table1_rows_count_successes_over_trials():
    rows = [{"method": m, "task": t, "trials": 5, "successes": k, "tp": k / 5}
            for m, ks in (("flow_dit", (1, 0)), ("being", (3, 2))) for t, k in zip(("A", "B"), ks)]
    tab = study.table1(rows, ("A", "B"))
    assert tab[0]["Overall"] == "1/10" and tab[1]["Overall"] == "5/10"
    assert tab[1]["A"] == "3/5" and tab[1]["Overall SR"] == 0.5
    assert abs(tab[1]["mean TP"] - 0.5) < 1e-12
    assert study.PAPER_TABLE1["Being-M0.7"]["Overall"] == "7/15"


def test_a_few_pretraining_and_posttraining_steps_on_the_streams(tmp_path):
    from torch.utils.data import ConcatDataset

    from wamlab.policy import make_policy
    from wamlab.train import TrainConfig, train

    s = _streams()
    torch.manual_seed(0)
    pol = make_policy("being", preset="cpu", device="cpu", stage="pretrain", text_encoder="hashing",
                      prior_dim=32, prior_heads=2, expert_dim=32, expert_heads=2)
    c = pol.config
    stats = study.compute_stats(s, c)
    pol.set_stats(stats["latent_mean"], stats["latent_std"], stats["motion_mean"], stats["motion_std"])
    data = ConcatDataset([study.windows(s[n], c, with_query=False, stride=3)
                          for n in ("robot", "human_vm", "human_v", "human_m")])
    res = train(pol, data, TrainConfig(steps=3, batch_size=8, out_dir=str(tmp_path / "pre"), progress=False,
                                       log_every=1), normalizer=study.normalizer(stats))
    assert np.isfinite(res.metrics["loss"]) and res.metrics["motion"] > 0 and res.metrics["video"] > 0
    post = make_policy("being", dataclasses.replace(c, stage="posttrain"))
    post.load_state_dict(pol.state_dict())
    res = train(post, study.windows(s["robot"], c, with_query=True, stride=3),
                TrainConfig(steps=2, batch_size=8, out_dir=str(tmp_path / "post"), progress=False, log_every=1),
                normalizer=study.normalizer(stats))
    assert res.metrics["action"] > 0
    assert torch.equal(post.latent_std, pol.latent_std)  # stats travel with the weights
