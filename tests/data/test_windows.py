"""WindowDataset padding semantics vs a slow reference; mixtures, sampler, collate."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from wamlab import keys
from wamlab.data import (
    DatasetWriter,
    FeatureError,
    FeatureSpec,
    MixedDataset,
    WamDataset,
    WindowDataset,
    collate,
    mixed_sampler,
)

IMG = keys.image_key("head")
WRIST = keys.image_key("wrist_left")
POSE = keys.camera_pose_key("head")


def _random_pose(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q, rng.standard_normal(3)
    return T.astype(np.float32)


def _write(root, lengths, *, images=True, motion=True, action=True, human=False, seed=0):
    feats: dict[str, FeatureSpec] = {}
    if images:
        feats[IMG] = FeatureSpec.image(4, 3)
        feats[WRIST] = FeatureSpec.image(4, 3)
    feats[keys.OBS_STATE] = FeatureSpec.vector(2)
    if motion:
        feats[keys.OBS_MOTION] = FeatureSpec.vector(3)
    feats[keys.OBS_TRACKS] = FeatureSpec("float32", (5, 3))
    feats[keys.OBS_TRACKS_VISIBLE] = FeatureSpec("bool", (5,))
    feats[POSE] = FeatureSpec("float32", (4, 4))
    if action:
        feats[keys.ACTION] = FeatureSpec.vector(2)
        feats[keys.ACTION_AVAILABLE] = FeatureSpec.scalar("bool")
    feats[keys.EMBODIMENT] = FeatureSpec.string()
    w = DatasetWriter(root, 20, feats)
    rng = np.random.default_rng(seed)
    for e, n in enumerate(lengths):
        fr: dict[str, object] = {}
        for k, s in feats.items():
            if s.is_image:
                fr[k] = rng.integers(0, 256, (n, *s.shape)).astype(np.uint8)
            elif k == keys.ACTION:
                fr[k] = np.stack([100 * e + np.arange(n), -np.arange(n)], 1).astype(np.float32)
            elif k == keys.ACTION_AVAILABLE:
                fr[k] = np.full(n, not human)
            elif k == keys.EMBODIMENT:
                fr[k] = "human" if human else "robot"
            elif k == POSE:
                fr[k] = np.stack([_random_pose(rng) for _ in range(n)])
            elif s.dtype == "bool":
                fr[k] = rng.random((n, *s.shape)) > 0.3
            else:
                fr[k] = rng.standard_normal((n, *s.shape)).astype(np.float32)
        w.add_episode(fr, f"task {e}")
    w.finalize()
    return WamDataset(root)


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    return _write(tmp_path_factory.mktemp("w") / "robot", (1, 6, 13))


def _reference(ds, ep, t, K, H, d, future, flow):
    """Slow, obviously-correct windows from whole episodes."""
    E = ds.episode(ep)
    T = len(E[keys.ACTION])
    c = lambda i: min(max(i, 0), T - 1)  # noqa: E731
    out = {}
    ctx = [t - d * (K - 1 - k) for k in range(K)]
    for k in (IMG, keys.OBS_STATE, keys.OBS_MOTION):
        out[k] = np.stack([E[k][c(i)] for i in ctx])
        out[k + "_is_pad"] = np.array([i < 0 for i in ctx])
    out[keys.ACTION] = np.stack([E[keys.ACTION][c(t + h)] for h in range(H)])
    out["action_is_pad"] = np.array([t + h >= T for h in range(H)])
    for k, offs in future.items():
        name = "future." + k[len("observation."):]
        out[name] = np.stack([E[k][c(t + d * o)] for o in offs])
        out[name + "_is_pad"] = np.array([not 0 <= t + d * o < T for o in offs])
    if flow:
        pose = E[POSE][t].astype(np.float64)
        tr = []
        for j in range(flow):
            p = E[keys.OBS_TRACKS][c(t + d * j)].astype(np.float64)
            tr.append(np.linalg.inv(pose) @ np.c_[p, np.ones(len(p))].T)
        tracks = np.stack([x[:3].T for x in tr])
        out["future.tracks"] = tracks
        out["future.scene_flow"] = tracks - tracks[0]
        out["future.tracks_is_pad"] = np.array([t + d * j >= T for j in range(flow)])
        out["future.tracks_visible"] = np.stack(
            [E[keys.OBS_TRACKS_VISIBLE][c(t + d * j)] for j in range(flow)])
    return out


@pytest.mark.parametrize("K,H,d,future,flow", [
    (1, 4, 1, {}, None),
    (3, 5, 2, {WRIST: (2, 4, 6, 8)}, 4),
    (5, 20, 3, {keys.OBS_MOTION: (-1, 0, 1, 5)}, 16),
])
def test_windows_match_slow_reference(robot, K, H, d, future, flow):
    w = WindowDataset(robot, context=K, horizon=H, decimation=d, future=future, flow_window=flow,
                      keys=[IMG, keys.OBS_STATE, keys.OBS_MOTION], flow_camera_key=POSE,
                      image_dtype="uint8")
    assert len(w) == 20
    for i in range(len(w)):
        ep, t = w.locate(i)
        ref = _reference(robot, ep, t, K, H, d, future, flow)
        s = w[i]
        for k, v in ref.items():
            got = s[k].numpy()
            if k in (IMG, "future.images.wrist_left"):
                got = got.transpose(0, 2, 3, 1)  # [K, 3, H, W] -> [K, H, W, 3]
            np.testing.assert_allclose(got, v, rtol=1e-5, atol=1e-5, err_msg=f"{k} sample {i}")
        assert s[keys.TASK] == f"task {ep}" and s[keys.EMBODIMENT] == "robot"
        assert int(s[keys.INDEX]) == robot.episode_range(ep).start + t
        # padded actions repeat the episode's last action
        last = robot.episode(ep, [keys.ACTION])[keys.ACTION][-1]
        np.testing.assert_array_equal(s[keys.ACTION][s["action_is_pad"]].numpy(),
                                      np.broadcast_to(last, (int(s["action_is_pad"].sum()), 2)))


def test_image_tensors_and_masks(robot):
    w = WindowDataset(robot, context=2, horizon=3)
    s = w[7]
    assert s[IMG].dtype == torch.float32 and s[IMG].shape == (2, 3, 4, 3)
    assert 0.0 <= float(s[IMG].min()) and float(s[IMG].max()) <= 1.0
    ep, t = w.locate(7)
    assert (ep, t) == (2, 0) and s[IMG + "_is_pad"].tolist() == [True, False]
    raw = robot.episode(ep, [IMG])[IMG][t]
    np.testing.assert_allclose(s[IMG][1].numpy().transpose(1, 2, 0) * 255, raw, atol=1e-4)
    assert bool(s[keys.MASK_VIDEO]) and bool(s[keys.MASK_MOTION]) and bool(s[keys.MASK_ACTION])
    assert keys.OBS_TRACKS in s and keys.EMBODIMENT not in w.obs_keys
    with pytest.raises(FeatureError, match="observation.nope"):
        WindowDataset(robot, keys=["observation.nope"])
    sub = WindowDataset(robot, episodes=[2], horizon=2)
    assert len(sub) == 13 and sub.locate(0) == (2, 0)


@pytest.fixture(scope="module")
def mixture(tmp_path_factory, robot):
    d = tmp_path_factory.mktemp("mix")
    human = _write(d / "human", (4, 5), action=True, human=True, seed=1)  # video + motion
    video = _write(d / "video", (3,), action=False, motion=False, seed=2)  # video only
    motion = _write(d / "motion", (8,), images=False, action=False, seed=3)  # motion only
    kw = dict(context=2, horizon=4, keys=[IMG, keys.OBS_MOTION], allow_missing=True)
    return MixedDataset([
        (WindowDataset(robot, **kw), 0.5, "robot"),
        (WindowDataset(human, **kw), 0.2, "human"),
        (WindowDataset(video, **kw), 0.2, "video"),
        (WindowDataset(motion, **kw), 0.1, "motion"),
    ])


def test_modality_masks_per_source(mixture):
    by = {name: mixture[mixture.offsets[i]] for i, name in enumerate(mixture.names)}
    masks = {n: tuple(bool(s[m]) for m in (keys.MASK_VIDEO, keys.MASK_MOTION, keys.MASK_ACTION))
             for n, s in by.items()}
    assert masks == {"robot": (True, True, True), "human": (True, True, False),
                     "video": (True, False, False), "motion": (False, True, False)}
    assert by["human"][keys.EMBODIMENT] == "human" and by["robot"][keys.SOURCE] == "robot"
    assert keys.ACTION not in by["video"] and IMG not in by["motion"]


def test_collate_zero_fills_missing_modalities(mixture):
    idx = [mixture.offsets[i] + 1 for i in range(4)]
    b = collate([mixture[i] for i in idx])
    assert b[keys.SOURCE] == ["robot", "human", "video", "motion"]
    assert b[keys.ACTION].shape == (4, 4, 2) and b[IMG].shape == (4, 2, 3, 4, 3)
    assert b[keys.ACTION][2:].abs().sum() == 0 and b["action_is_pad"][2:].all()
    assert b[IMG][3].abs().sum() == 0 and b[IMG + "_is_pad"][3].all()
    assert b[keys.OBS_MOTION][2].abs().sum() == 0
    assert b[keys.MASK_ACTION].tolist() == [True, False, False, False]
    assert b[keys.MASK_VIDEO].tolist() == [True, True, True, False]
    assert b[keys.MASK_MOTION].tolist() == [True, True, False, True]
    with pytest.raises(FeatureError, match="disagree"):
        collate([{"x": torch.zeros(2)}, {"x": torch.zeros(3)}])


class _Range(torch.utils.data.Dataset):
    def __init__(self, n):
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return {"x": torch.tensor(i)}


def test_mixed_sampler_gives_source_proportions(mixture):
    mixed = MixedDataset([(_Range(10), 3.0, "small"), (_Range(1000), 1.0, "big"),
                          (_Range(97), 6.0, "mid")])
    n = 40_000
    sampler = mixed_sampler(mixed, n, torch.Generator().manual_seed(0))
    counts = np.zeros(3)
    for i in sampler:
        counts[mixed.locate(int(i))[0]] += 1
    np.testing.assert_allclose(counts / n, [0.3, 0.1, 0.6], atol=0.012)
    # within a source, samples are uniform
    counts = np.zeros(4)
    for i in mixed_sampler(mixture, 20_000, torch.Generator().manual_seed(1)):
        counts[mixture.locate(int(i))[0]] += 1
    np.testing.assert_allclose(counts / 20_000, [0.5, 0.2, 0.2, 0.1], atol=0.015)
    with pytest.raises(ValueError):
        MixedDataset([(_Range(3), 0.0, "a")])
    with pytest.raises(ValueError):
        MixedDataset([(_Range(3), 1.0, "a"), (_Range(3), 1.0, "a")])


def test_dataloader_with_workers(mixture):
    loader = DataLoader(mixture, batch_size=8, num_workers=2, collate_fn=collate,
                        sampler=mixed_sampler(mixture, 32, torch.Generator().manual_seed(0)))
    batches = list(itertools.islice(loader, 4))
    assert len(batches) == 4 and batches[0][IMG].shape[0] == 8
